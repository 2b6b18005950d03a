"""PPO and its context-conditioned versions (the paper's Table 2): Vanilla PPO, Stacked PPO, PPO + CaDM, PPO + PC,
PPO + EP.

    python recipes/ppo.py method=ppo|stacked_ppo|ppo_cadm|ppo_pc|ppo_ep env.task=cartpole \\
        [collector.total_frames=500000] [key=value ...]

PPO + CaDM also needs ``context.cadm_run_dir=<a cadm_vanilla run directory of the same task>``.

Composition: the method's policy input, actor, critic, GAE and ``ClipPPOLoss`` (``build_ppo``; both the loss and
the collecting actor on plain tensors, bit-equal to TorchRL's modules: ``torchrl_cadm.modelfree.fused``); a TorchRL
``Collector`` over ``make_env(task, "train", num_envs)`` gives ``frames_per_batch`` frames with the current actor; the
learning rate, the clip range and the value clip decay linearly to 0 over the run (the original's schedule);
``update`` scales the rewards, writes the advantages and runs ``epochs`` x ``minibatches`` PPO steps drawn without
replacement (a replay buffer's ``SamplerWithoutReplacement`` draws); every ``eval.every_frames`` frames (and at the end) the deterministic
policy is evaluated on the train / moderate / extreme corners. The run directory, resume, logging and checkpoints
are the package's ``Run``. Values: torchrl_cadm/conf/model_free/model_free.yaml (composed by recipes/config/ppo.yaml; checked by
``torchrl_cadm.modelfree.config``).
"""

import time

import numpy as np
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cadm.envs import episode_steps, get_task, make_env
from torchrl_cadm.modelfree import build_ppo, encoder_run
from torchrl_cadm.modelfree.policies import clips_actions
from torchrl_cadm.modelfree.ppo import PPO, EpisodeReturns, update
from torchrl_cadm.training import evaluate, make_eval_env
from torchrl_cadm.training.cli import hydra_main
from torchrl_cadm.training.collection import prepare_env
from torchrl_cadm.training.harness import Run, parameters


def main(cfg=None, *, argv=None, explicit=None, hooks=(), verbose=True) -> dict:
    """Run the recipe, or continue a run (``resume=<run dir>``).

    Args:
        cfg: the config: hydra's, or a dict of the values to change (the rest from the config's defaults).
        argv, explicit, hooks, verbose: see :meth:`torchrl_cadm.training.harness.Run.start`.

    Returns:
        the content of ``results.json``.

    Example:
        >>> out = main({"method": "stacked_ppo", "env": {"task": "pendulum"},
        ...             "collector": {"total_frames": 4000}})   # doctest: +SKIP
        >>> out["status"]   # doctest: +SKIP
        'complete'
    """
    with Run.start(cfg, kind=PPO, argv=argv, explicit=explicit, hooks=hooks, verbose=verbose,
                   save_config=False) as run:  # validated config, run directory, resume checks, seed
        cfg = run.cfg
        e, c, ev = cfg["env"], cfg["collector"], cfg["eval"]
        task = get_task(e["task"])
        parts = build_ppo(cfg, task, train_probe=not run.has_checkpoint, verbose=verbose)
        if cfg["method"] == "ppo_cadm":  # the env's history must be what the pretrained encoder reads
            e["history_length"] = int(parts["conditioning"].history_length)
        run.save_config()
        params = parameters(parts["actor"], parts["critic"], trainable_only=True)  # a frozen encoder left out
        optimizer = torch.optim.Adam(params, lr=float(cfg["optim"]["lr"]), eps=float(cfg["optim"]["eps"]),
                                     foreach=True)  # one kernel per step for all tensors: the same values, faster
        models = {"actor": parts["actor"], "critic": parts["critic"], "reward_scaler": parts["reward_scaler"]}
        restored = run.restore(modules=models, optimizer=optimizer)
        updates, frames = run.iteration or 0, restored.get("frames", 0)
        train_curve = list(restored.get("train_curve", []))
        probe_curve = list(restored.get("probe_curve", [])) if run.iteration is not None else parts["probe_log"] or []
        encoder = encoder_run(cfg)
        run.results_fields(lambda: {"frames": frames, "train_curve": train_curve,
                                    **({"encoder_run": encoder} if encoder else {}),
                                    **({"probe_curve": probe_curve} if probe_curve else {})})

        steps = episode_steps(task, e["max_episode_steps"])
        transforms = parts["env_transforms"]  # PPO + PC / EP's state primer
        clip = clips_actions(task, cfg["networks"]["distribution"])  # a Gaussian actor's samples leave the bounds
        env = prepare_env(make_env(task, "train", num_envs=e["num_envs"], seed=cfg["seed"], device=cfg["device"],
                                   history_length=e["history_length"], clip_actions=clip), steps, transforms)
        eval_env, layout = None, None
        if ev["episodes_per_corner"] > 0:
            eval_env, layout = make_eval_env(task, ev["regimes"], ev["episodes_per_corner"],
                                             history_length=e["history_length"], device=cfg["device"],
                                             clip_actions=clip)
            eval_env = prepare_env(eval_env, steps, transforms)
        run.close_at_end(env, eval_env)
        fpb, total = c["frames_per_batch"], c["total_frames"]
        lr0, clip0 = float(cfg["optim"]["lr"]), float(cfg["loss"]["clip_epsilon"])
        total_updates = max(1, -(-total // fpb))
        episode_returns = EpisodeReturns(e["num_envs"])
        bar = run.progress_bar(total, initial=frames, unit="frames")

        def evaluate_now() -> dict | None:
            if eval_env is None:
                return None
            with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
                return evaluate(eval_env, layout, parts["policy"], seed=ev["seed"], max_steps=steps)

        def counters() -> dict:  # the checkpoint's own entries
            return {"frames": frames, "train_curve": train_curve, "probe_curve": probe_curve}

        if frames == 0 and eval_env is not None:  # the untrained policy: iteration 0 of the curve
            run.history.append({"iteration": 0, "frames": 0, "eval": evaluate_now()})
            run.checkpoint(iteration=updates, modules=models, optimizer=optimizer, extra=counters())
        collector = None
        if frames < total:
            env.set_seed(cfg["seed"] * 100_003 + updates)
            collector = Collector(env, parts["policy"], frames_per_batch=fpb, total_frames=total - frames,
                                  device=cfg["device"])
            run.close_at_end(collector)
        last = time.time()
        for data in collector or ():
            t0 = time.time()
            collect_s = t0 - last  # this batch's collection (and the last record's logging)
            frac = 1.0 - updates / total_updates if cfg["optim"]["anneal"] else 1.0
            for group in optimizer.param_groups:
                group["lr"] = lr0 * frac
            parts["loss"].clip_epsilon.copy_(clip0 * frac)
            if parts["loss"].clip_value is not None:  # ClipPPOLoss copies clip_epsilon's value at construction
                parts["loss"].clip_value.copy_(clip0 * frac)
            finished = episode_returns(data)
            losses = update(parts, data, optimizer, cfg, params)
            collector.update_policy_weights_()
            updates += 1
            frames += data.numel()
            point = {"update": updates, "frames": frames, "episodes": len(finished),
                     "return": float(np.mean(finished)) if finished else None, "collect_s": collect_s,
                     "update_s": time.time() - t0, **losses}
            train_curve.append(point)
            run.log({f"train/{k}": v for k, v in point.items() if k != "update"}, frames)
            bar.advance(data.numel(), f"train return {point['return']:.1f}" if finished else None)
            if frames // ev["every_frames"] > (frames - data.numel()) // ev["every_frames"] or frames >= total:
                record = {"iteration": updates, "frames": frames, "eval": evaluate_now()}
                scalars = {f"eval/{regime}/return": r["mean"] for regime, r in (record["eval"] or {}).items()}
                run.commit(record, iteration=updates, modules=models, optimizer=optimizer, extra=counters(),
                           scalars=scalars, log_step=frames)  # log, checkpoint, results, hooks
            last = time.time()
    return run.results()


if __name__ == "__main__":
    hydra_main("ppo", __file__, main)()  # bad config: exit 2; Ctrl-C: exit 130 after saving
