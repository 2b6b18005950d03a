"""The PPO loop of the model-free recipes (``recipes/ppo.py``): collect, advantages, minibatch epochs, evaluate.

One update (sizes from the config, the paper's by default):

1. a TorchRL :class:`~torchrl.collectors.Collector` over ``make_env(task, "train", num_envs)`` gives
   ``frames_per_batch`` frames (10 envs x 200 steps) with the current actor;
2. the rewards are divided by the running std of the discounted return (:class:`~torchrl_cadm.modelfree.normalization.RewardScaler`,
   ``loss.scale_rewards``), then :class:`~torchrl.objectives.value.GAE` writes advantages and value targets (once
   per batch, as the original);
3. ``epochs`` passes over the batch in ``minibatches`` minibatches drawn without replacement from a replay
   buffer, each minimizing :class:`~torchrl.objectives.ClipPPOLoss` (plus ``beta * KL`` for PPO + PC), gradient
   norm clipped; the learning rate, the clip range and the value clip decay linearly to 0 over the run (the
   original's schedule); then the policy input's running normalizer takes in the batch, so that the next batch is
   collected and updated under the same statistics;
4. every ``eval.every_frames`` frames (and at the end) the deterministic policy is evaluated on the train /
   moderate / extreme corners (:func:`~torchrl_cadm.training.evaluate.make_eval_env`, a fixed seed), the
   results and learning curve are written and a checkpoint is saved atomically.

``resume=<run dir>`` reloads the weights, normalizers, optimizer, counters and RNG states of the last checkpoint
and continues (the collection envs start fresh episodes). Ctrl-C stops after writing the results so far.

Example:
    >>> out = train_ppo({"method": "ppo", "env": {"task": "pendulum", "num_envs": 2},
    ...                  "collector": {"frames_per_batch": 40, "total_frames": 80},
    ...                  "eval": {"every_frames": 80, "episodes_per_corner": 1, "regimes": ["train"]},
    ...                  "logger": "none", "progress": False}, verbose=False)   # doctest: +SKIP
    >>> out["status"]                                                          # doctest: +SKIP
    'complete'
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch

from torchrl_cadm.modelfree.build import build_ppo
from torchrl_cadm.modelfree.ppo import PPO, EpisodeReturns, update
from torchrl_cadm.training import run_dir as rd
from torchrl_cadm.training.collection import set_episode_length
from torchrl_cadm.training.harness import Run, parameters


def train_ppo(cfg: Mapping | None = None, *, argv: Sequence[str] | None = None, explicit: set[str] | None = None,
              hooks: Sequence[Callable[[dict], None]] = (), verbose: bool = True) -> dict:
    """Run (or resume) one PPO recipe; the config is validated before any env, model or file is made.

    Args:
        cfg: a PPO config (see :mod:`torchrl_cadm.modelfree.config`); ``resume=<run dir>`` continues that run
            (only ``collector.total_frames``, ``progress`` and ``logger`` may change).
        argv: the command line recorded in ``results.json`` (default ``sys.argv``).
        explicit: the keys given explicitly (see :meth:`~torchrl_cadm.training.harness.Run.start`).
        hooks: called with each evaluation record after its checkpoint (tests use one to interrupt).
        verbose: print the protocol note and the final table.

    Returns:
        the content of ``results.json``.
    """
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_cadm.envs import get_task, make_env
    from torchrl_cadm.training.evaluate import evaluate, make_eval_env

    with Run.start(cfg, kind=PPO, argv=argv, explicit=explicit, hooks=hooks, verbose=verbose,
                   save_config=False) as run:
        cfg = run.cfg
        e, c, ev = cfg["env"], cfg["collector"], cfg["eval"]
        task = get_task(e["task"])
        parts = build_ppo(cfg, task, train_probe=not run.has_checkpoint, verbose=verbose)
        if cfg["method"] == "ppo_cadm":  # the env's history must be what the pretrained encoder reads
            e["history_length"] = int(parts["conditioning"].history_length)
        run.save_config()
        params = parameters(parts["actor"], parts["critic"], trainable_only=True)
        optimizer = torch.optim.Adam(params, lr=float(cfg["optim"]["lr"]), eps=float(cfg["optim"]["eps"]))
        models = {"actor": parts["actor"], "critic": parts["critic"], "reward_scaler": parts["reward_scaler"]}
        restored = run.restore(modules=models, optimizer=optimizer)
        updates = run.iteration or 0
        frames = restored.get("frames", 0)
        train_curve = list(restored.get("train_curve", []))
        probe_curve = list(restored.get("probe_curve", [])) if run.iteration is not None else parts["probe_log"] or []
        encoder_run = _encoder_run(cfg)
        run.results_fields(lambda: {"frames": frames, "train_curve": train_curve,
                                    **({"encoder_run": encoder_run} if encoder_run else {}),
                                    **({"probe_curve": probe_curve} if probe_curve else {})})

        steps = e["max_episode_steps"] or task.episode_length
        env = make_env(task, "train", num_envs=e["num_envs"], seed=cfg["seed"], device=cfg["device"],
                       history_length=e["history_length"])
        set_episode_length(env, steps)
        primer = getattr(parts["conditioning"], "make_tensordict_primer", None)  # PPO + EP carries z across steps
        if primer is not None:
            env = env.append_transform(primer())
        eval_env, layout = None, None
        if ev["episodes_per_corner"] > 0:
            eval_env, layout = make_eval_env(task, ev["regimes"], ev["episodes_per_corner"],
                                             history_length=e["history_length"], device=cfg["device"])
            set_episode_length(eval_env, steps)
            if primer is not None:
                eval_env = eval_env.append_transform(primer())
        run.close_at_end(env, eval_env)
        fpb, total = c["frames_per_batch"], c["total_frames"]
        buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(fpb, device=cfg["device"]),
                                        sampler=SamplerWithoutReplacement())
        lr0, clip0 = float(cfg["optim"]["lr"]), float(cfg["loss"]["clip_epsilon"])
        total_updates = max(1, -(-total // fpb))
        episode_returns = EpisodeReturns(e["num_envs"])
        bar = run.progress_bar(total, initial=frames, unit="frames")

        def evaluate_now() -> dict | None:
            if eval_env is None:
                return None
            with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
                return evaluate(eval_env, layout, parts["policy"], seed=ev["seed"], max_steps=steps)

        def checkpoint_extra() -> dict:
            return {"frames": frames, "train_curve": train_curve, "probe_curve": probe_curve}

        if frames == 0 and eval_env is not None:  # the untrained policy: iteration 0 of the curve
            run.history.append({"iteration": 0, "frames": 0, "eval": evaluate_now()})
            run.checkpoint(iteration=updates, modules=models, optimizer=optimizer, extra=checkpoint_extra())
        collector = None
        if frames < total:
            env.set_seed(cfg["seed"] * 100_003 + updates)
            collector = Collector(env, parts["policy"], frames_per_batch=fpb, total_frames=total - frames,
                                  device=cfg["device"])
            run.close_at_end(collector)
        for data in collector or ():
            t0 = time.time()
            frac = 1.0 - updates / total_updates if cfg["optim"]["anneal"] else 1.0
            for group in optimizer.param_groups:
                group["lr"] = lr0 * frac
            parts["loss"].clip_epsilon.copy_(clip0 * frac)
            if parts["loss"].clip_value is not None:  # ClipPPOLoss copies clip_epsilon's value at construction
                parts["loss"].clip_value.copy_(clip0 * frac)
            finished = episode_returns(data)
            losses = update(parts, data, buffer, optimizer, cfg, params)
            collector.update_policy_weights_()
            updates += 1
            frames += data.numel()
            point = {"update": updates, "frames": frames, "episodes": len(finished),
                     "return": float(np.mean(finished)) if finished else None, "update_s": time.time() - t0,
                     **losses}
            train_curve.append(point)
            run.log({f"train/{k}": v for k, v in point.items() if k not in ("update",)}, frames)
            bar.advance(data.numel(), f"train return {point['return']:.1f}" if finished else None)
            due = frames // ev["every_frames"] > (frames - data.numel()) // ev["every_frames"]
            if due or frames >= total:
                record = {"iteration": updates, "frames": frames, "eval": evaluate_now()}
                scalars = {f"eval/{regime}/return": result["mean"] for regime, result in (record["eval"] or {}).items()}
                run.commit(record, iteration=updates, modules=models, optimizer=optimizer, extra=checkpoint_extra(),
                           scalars=scalars, log_step=frames)
    return run.results()


def _encoder_run(cfg) -> dict | None:
    """Where PPO + CaDM's frozen encoder comes from: its run directory and that run's commit and tree (so the
    tables can check that the encoder and the PPO runs come from one version of the code)."""
    run_dir = (cfg.get("context") or {}).get("cadm_run_dir") if cfg["method"] == "ppo_cadm" else None
    if not run_dir:
        return None
    path = os.path.join(run_dir, rd.RESULTS_NAME)
    meta = {}
    if os.path.isfile(path):
        with open(path) as f:
            meta = json.load(f).get("metadata", {})
    return {"run_dir": os.path.abspath(run_dir), "commit": meta.get("commit", "unknown"),
            "git_dirty": meta.get("git_dirty"), **({"resumed_at": meta["resumed_at"]} if "resumed_at" in meta else {})}
