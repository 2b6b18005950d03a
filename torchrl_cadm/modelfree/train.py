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
import sys
import time
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch

from torchrl_cadm.modelfree.build import build_ppo
from torchrl_cadm.modelfree.config import METHOD_LABELS, ppo_departures, resolve_ppo_config
from torchrl_cadm.modelfree.ppo import EpisodeReturns, trainable_parameters, update
from torchrl_cadm.training import checkpoint as ckpt
from torchrl_cadm.training import run_dir as rd
from torchrl_cadm.training.report import format_table, summarize_run

#: what a resumed run may change; everything else comes from the run directory's config
_RESUMABLE = ("collector.total_frames", "progress", "logger")



def _resume_config(cfg: Mapping) -> dict:
    """The saved config of the run ``cfg["resume"]`` with the :data:`_RESUMABLE` values of ``cfg`` applied."""
    from omegaconf import OmegaConf

    try:
        saved = OmegaConf.create(rd.load_config(str(cfg["resume"])))
    except FileNotFoundError as err:
        raise ValueError(f"resume={cfg['resume']!r} is not a run directory ({err})") from None
    given = OmegaConf.create({k: v for k, v in cfg.items() if k != "resume"})
    for path in _RESUMABLE:
        value = OmegaConf.select(given, path)
        if value is not None:
            OmegaConf.update(saved, path, value)
    saved = OmegaConf.to_container(saved)
    saved.update(resume=None, run_dir=os.path.abspath(str(cfg["resume"])))
    return resolve_ppo_config(saved)



def train_ppo(cfg: Mapping | None = None, *, argv: Sequence[str] | None = None,
              hooks: Sequence[Callable[[dict], None]] = (), verbose: bool = True) -> dict:
    """Run (or resume) one PPO recipe; the config is validated before any env, model or file is made.

    Args:
        cfg: a PPO config (see :mod:`torchrl_cadm.modelfree.config`); ``resume=<run dir>`` continues that run
            (only ``collector.total_frames``, ``progress`` and ``logger`` may change).
        argv: the command line recorded in ``results.json`` (default ``sys.argv``).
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
    from torchrl_cadm.training.loop import log_scalars, make_logger, seed_everything, set_episode_length

    start = time.time()
    cfg = dict(cfg or {})
    resuming = bool(cfg.get("resume"))
    cfg = _resume_config(cfg) if resuming else resolve_ppo_config(cfg)
    e, c, ev = cfg["env"], cfg["collector"], cfg["eval"]
    task = get_task(e["task"])
    naming = {"method": cfg["method"], "task": task.name, "preset": "ppo", "seed": cfg["seed"],
              "run_dir": cfg["run_dir"]}
    run_dir = rd.make_run_dir(naming, reuse=resuming)
    if cfg["threads"]:
        torch.set_num_threads(cfg["threads"])
    seed_everything(cfg["seed"])
    parts = build_ppo(cfg, task, train_probe=not os.path.isfile(os.path.join(run_dir, ckpt.CHECKPOINT_NAME)),
                      verbose=verbose)
    if cfg["method"] == "ppo_cadm":  # the env's history must be what the pretrained encoder reads
        e["history_length"] = int(parts["conditioning"].history_length)
    rd.save_config(run_dir, cfg)
    departures = ppo_departures(cfg)
    if verbose:
        note = "the paper's protocol" if not departures else "NOT the paper's protocol: " + "; ".join(departures)
        print(f"[torchrl_cadm] {cfg['method']} on {task.name} ({note})\n[torchrl_cadm] run directory: {run_dir}",
              flush=True)
    params = trainable_parameters(parts["actor"], parts["critic"])
    optimizer = torch.optim.Adam(params, lr=float(cfg["optim"]["lr"]), eps=float(cfg["optim"]["eps"]))
    models = {"actor": parts["actor"], "critic": parts["critic"], "reward_scaler": parts["reward_scaler"]}
    history: list[dict] = []
    train_curve: list[dict] = []
    probe_curve = parts["probe_log"] or []
    frames, updates, elapsed = 0, 0, 0.0
    origin = rd.provenance()  # the commit and tree the run starts from (kept across resumes)
    ckpt_path = os.path.join(run_dir, ckpt.CHECKPOINT_NAME)
    if os.path.isfile(ckpt_path):
        state = ckpt.load_checkpoint(ckpt_path, cfg["device"])
        for name, module in models.items():
            module.load_state_dict(state["models"][name])
        optimizer.load_state_dict(state["optimizer"])
        ckpt.set_rng_state(state["rng"])
        updates, extra = state["iteration"], state["extra"]
        frames, elapsed = extra["frames"], extra["elapsed_s"]
        history, train_curve = list(extra["history"]), list(extra["train_curve"])
        probe_curve = list(extra.get("probe_curve", []))
        origin = extra.get("provenance", origin)
        if verbose:
            print(f"[torchrl_cadm] resumed after {frames} frames ({updates} updates)", flush=True)
    logger = make_logger(cfg, run_dir)
    if logger is not None and frames == 0:
        logger.log_hparams({k: str(v) for k, v in cfg.items()})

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
    fpb, total = c["frames_per_batch"], c["total_frames"]
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(fpb, device=cfg["device"]),
                                    sampler=SamplerWithoutReplacement())
    lr0, clip0 = float(cfg["optim"]["lr"]), float(cfg["loss"]["clip_epsilon"])
    total_updates = max(1, -(-total // fpb))
    episode_returns = EpisodeReturns(e["num_envs"])
    status = "running"
    bar = None
    if cfg["progress"]:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, initial=frames, desc=f"{cfg['method']}/{task.name}", unit="frames",
                   dynamic_ncols=True)

    encoder_run = _encoder_run(cfg)

    def results() -> dict:
        meta = rd.run_metadata(list(argv if argv is not None else sys.argv), start, origin)
        meta["wall_time_s"] = round(elapsed + time.time() - start, 3)
        meta["session_wall_time_s"] = round(time.time() - start, 3)
        return {"metadata": meta, "status": status, "method": cfg["method"],
                "method_label": METHOD_LABELS[cfg["method"]], "task": task.name, "seed": cfg["seed"],
                "preset": "ppo", "paper_protocol": not departures, "protocol_departures": departures,
                "config": cfg, "frames": frames, "iterations": history, "train_curve": train_curve,
                **({"encoder_run": encoder_run} if encoder_run else {}),
                **({"probe_curve": probe_curve} if probe_curve else {}), "summary": summarize_run(history)}

    def evaluate_now() -> dict | None:
        if eval_env is None:
            return None
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            return evaluate(eval_env, layout, parts["policy"], seed=ev["seed"], max_steps=steps)

    def save() -> None:
        state = {"iteration": updates, "models": {k: m.state_dict() for k, m in models.items()},
                 "optimizer": optimizer.state_dict(), "rng": ckpt.rng_state(),
                 "extra": {"frames": frames, "elapsed_s": elapsed + time.time() - start, "history": history,
                           "train_curve": train_curve, "probe_curve": probe_curve, "provenance": origin}}
        ckpt.save_checkpoint(ckpt_path, state)
        rd.write_json(os.path.join(run_dir, rd.RESULTS_NAME), results())
        if history:
            rd.plot_learning_curve(history, os.path.join(run_dir, rd.CURVE_NAME),
                                   title=f"{METHOD_LABELS[cfg['method']]} on {task.name}",
                                   xlabel=f"PPO update ({fpb} frames each)")

    collector = None
    try:
        if frames == 0 and eval_env is not None:  # the untrained policy: iteration 0 of the curve
            history.append({"iteration": 0, "frames": 0, "eval": evaluate_now()})
            save()
        if frames < total:
            env.set_seed(cfg["seed"] * 100_003 + updates)
            collector = Collector(env, parts["policy"], frames_per_batch=fpb, total_frames=total - frames,
                                  device=cfg["device"])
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
            log_scalars(logger, {f"train/{k}": v for k, v in point.items() if k not in ("update",)}, frames)
            if bar is not None:
                bar.update(data.numel())
                if finished:
                    bar.set_postfix_str(f"train return {point['return']:.1f}")
            due = frames // ev["every_frames"] > (frames - data.numel()) // ev["every_frames"]
            if due or frames >= total:
                record = {"iteration": updates, "frames": frames, "eval": evaluate_now()}
                history.append(record)
                scalars = {}
                for regime, result in (record["eval"] or {}).items():
                    scalars[f"eval/{regime}/return"] = result["mean"]
                log_scalars(logger, scalars, frames)
                save()
                for hook in hooks:
                    hook(record)
        status = "complete"
    except KeyboardInterrupt:
        status = "interrupted"
    finally:
        if bar is not None:
            bar.close()
        if collector is not None:
            collector.shutdown(close_env=False)
        env.close()
        if eval_env is not None:
            eval_env.close()
    out = results()
    rd.write_json(os.path.join(run_dir, rd.RESULTS_NAME), out)
    if verbose:
        if status == "interrupted":
            print(f"[torchrl_cadm] interrupted; continue with resume={run_dir}", flush=True)
        title = f"{METHOD_LABELS[cfg['method']]} on {task.name} ({frames} frames, {out['metadata']['wall_time_s']:.0f} s)"
        print(format_table(out["summary"], title), flush=True)
    return out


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
