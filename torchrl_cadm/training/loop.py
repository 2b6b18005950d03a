"""The iteration loop every recipe shares: collect, fit, evaluate, log, checkpoint.

One iteration (the paper's protocol, sizes from the config):

1. collect ``episodes_per_iteration`` complete episodes with a TorchRL
   :class:`~torchrl.collectors.Collector` over ``make_env(task, regime="train")``: random actions in
   iteration 0, then the method's policy (context encoder, then planner);
2. extend the replay buffer (trajectory ids made unique across iterations) and ``fit_model`` on all of it;
3. evaluate on the train / moderate / extreme corners with a fixed evaluation seed, every episode of
   every regime batched into one planner call per step;
4. log (TorchRL loggers), write ``results.json`` and the learning curve, checkpoint atomically.

Every iteration depends only on the models, optimizer, buffer, RNG states and iteration number (the
collection env is reseeded from the run seed and the iteration), so ``resume=<run dir>`` continues a run
exactly where its last checkpoint left it. Ctrl-C stops after writing the results of the completed
iterations; the last checkpoint stays valid.

Example:
    >>> results = train({"task": "pendulum", "method": "vanilla_dm", "preset": "tiny",
    ...                  "progress": False})                                    # doctest: +SKIP
    >>> results["summary"]["final"]["returns"]["train"]["mean"]                 # doctest: +SKIP
"""

from __future__ import annotations

import os
import random
import sys
import time
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch

from torchrl_cadm.training import checkpoint as ckpt
from torchrl_cadm.training import run_dir as rd
from torchrl_cadm.training.config import episode_length, paper_departures, resolve_config, structural_departures
from torchrl_cadm.training.report import format_table, summarize_run

TRAJ_KEY = ("collector", "traj_ids")
# entries of a collected step the buffer does not need (the history of the next step, its physics)
_DROP_KEYS = (("next", "history"), ("next", "physics"))
# what a resumed run may change; everything else comes from the run directory's config
_RESUMABLE = {("protocol", "iterations"), ("progress",), ("logger",)}


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _resume_config(cfg: Mapping) -> dict:
    try:
        saved = rd.load_config(str(cfg["resume"]))
    except FileNotFoundError as err:
        raise ValueError(f"resume={cfg['resume']!r} is not a run directory ({err})") from None
    for path in _RESUMABLE:
        value = cfg
        for key in path:
            value = value.get(key) if isinstance(value, Mapping) else None
        if value is not None:
            target = saved
            for key in path[:-1]:
                target = target[key]
            target[path[-1]] = value
    saved["resume"] = None
    saved["run_dir"] = os.path.abspath(str(cfg["resume"]))
    return resolve_config(saved)


def make_logger(cfg: Mapping, run_dir: str):
    if cfg["logger"] == "none":
        return None
    from torchrl.record.loggers import get_logger

    kwargs = {"project": "torchrl_cadm"} if cfg["logger"] == "wandb" else {}
    return get_logger(cfg["logger"], logger_name=run_dir, experiment_name="logs", **kwargs)


def log_scalars(logger, values: Mapping[str, float], step: int) -> None:
    if logger is None:
        return
    for name, value in values.items():
        if value is not None and np.isfinite(value):
            logger.log_scalar(name, float(value), step=step)


def episodes_per_env(num_episodes: int, num_envs: int) -> list[int]:
    """How many episodes each of ``num_envs`` envs contributes to ``num_episodes`` (the first envs take the rest)."""
    if num_episodes < 1 or num_envs < 1:
        raise ValueError(f"need num_episodes >= 1 and num_envs >= 1, got {num_episodes}, {num_envs}")
    base, extra = divmod(num_episodes, num_envs)
    return [base + (i < extra) for i in range(num_envs)]


def collect(env, policy, num_episodes: int, seed: int, exclude_keys: Sequence = (),
            max_steps: int | None = None) -> tuple:
    """``num_episodes`` complete episodes from the ``[num_envs]`` batched ``env`` with a TorchRL ``Collector``
    (``policy=None``: random actions).

    Env ``i`` contributes its own first ``episodes_per_env(num_episodes, num_envs)[i]`` episodes, each kept to
    its end; steps an env takes past its quota are dropped. Which episodes are kept does not depend on how long
    they or other envs' episodes last, so ``returns`` is an unbiased sample of the policy's episode returns (a
    collector's ``trajs_per_batch`` keeps the first episodes to *finish*, which over-samples short ones).

    Args:
        env: a batched env whose episodes end (``("next", "done")``) within ``max_steps``.
        policy: the collection policy, or ``None`` for random actions.
        num_episodes: episodes in all.
        seed: the env seed (every call starts fresh episodes).
        exclude_keys: dropped from the returned steps (besides the next step's history and physics).
        max_steps: the longest episode (default: the env's ``StepCounter`` / ``FusedTaskEnv`` limit); it sets the
            collector's polling granularity only.

    Returns:
        ``(data, returns)``: the flat ``[frames]`` tensordict of steps (env by env, in time order) and the
        ``[num_episodes]`` returns in the same order.
    """
    from torchrl.collectors import Collector

    num_envs = env.batch_size.numel()
    if env.batch_dims != 1:
        raise ValueError(f"collect needs a [num_envs] batched env, got batch size {tuple(env.batch_size)}")
    quota = torch.tensor(episodes_per_env(num_episodes, num_envs))
    env.set_seed(seed)
    chunk = min(50, int(max_steps) if max_steps is not None else _episode_length(env))
    # a new collector resets the env: every call starts fresh episodes; do not set reset_at_each_iter
    collector = Collector(env, policy, frames_per_batch=num_envs * chunk, total_frames=-1)
    batches, finished = [], torch.zeros(num_envs, dtype=torch.long)
    try:
        for batch in collector:  # [num_envs, chunk]
            batches.append(batch.exclude(*_DROP_KEYS, *exclude_keys))
            finished += batch.get(("next", "done")).reshape(num_envs, -1).sum(-1).cpu()
            if bool((finished >= quota).all()):
                break
    finally:
        collector.shutdown(close_env=False)
    data = torch.cat(batches, dim=1)  # [num_envs, T]
    done = data.get(("next", "done")).reshape(num_envs, -1).long().cpu()
    # keep step t of env i while fewer than quota[i] of its episodes ended before t
    ended_before = done.cumsum(-1) - done
    keep = ended_before < quota.unsqueeze(-1)
    data = data[keep.to(data.device)]  # flat, env by env, time order within each env
    ids = data.get(TRAJ_KEY).reshape(-1).cpu()
    reward = data.get(("next", "reward")).reshape(-1).double().cpu()
    uniq, inv = torch.unique_consecutive(ids, return_inverse=True)
    returns = torch.zeros(uniq.numel(), dtype=torch.float64).index_add_(0, inv, reward)
    # one dtype across iterations: random one-hot actions come as int64, the planner's as float
    data.set("action", data.get("action").float())
    return data, returns


def _step_counter(env):
    """What holds the truncation limit ``max_steps`` of a ``make_env``-style env: a ``FusedTaskEnv`` (possibly
    under appended transforms) or the ``StepCounter`` of a ``TransformedEnv``."""
    from torchrl.envs import Compose, StepCounter, TransformedEnv

    from torchrl_cadm.envs import FusedTaskEnv

    current = env
    while True:
        if isinstance(current, FusedTaskEnv):
            return current
        if not isinstance(current, TransformedEnv):
            break
        transforms = current.transform
        for t in transforms if isinstance(transforms, Compose) else [transforms]:
            if isinstance(t, StepCounter):
                return t
        current = current.base_env
    raise ValueError(f"{env} has no StepCounter transform and is not a FusedTaskEnv")


def set_episode_length(env, steps: int) -> None:
    """Truncate the episodes of a ``make_env``-style env at ``steps`` (its ``StepCounter``'s or ``FusedTaskEnv``'s
    ``max_steps``)."""
    _step_counter(env).max_steps = int(steps)


def _episode_length(env) -> int:
    return int(_step_counter(env).max_steps)


def _parameters(parts) -> list[torch.nn.Parameter]:
    seen, params = set(), []
    for module in (*parts.modules.values(), parts.loss):
        for p in module.parameters():
            if id(p) not in seen:
                seen.add(id(p))
                params.append(p)
    return params


def _stats(values: torch.Tensor) -> dict:
    v = values.tolist()
    return {"mean": float(np.mean(v)), "std": float(np.std(v)), "returns": v}


class _Progress:
    def __init__(self, enabled: bool, total: int, initial: int, desc: str):
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=desc, unit="it", dynamic_ncols=True)

    def phase(self, text: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(text)

    def step_callback(self, label: str, total: int) -> Callable[[int], None] | None:
        if self.bar is None:
            return None

        def on_step(t: int) -> None:
            if t % 10 == 0 or t == total - 1:
                self.bar.set_postfix_str(f"{label} step {t + 1}/{total}")

        return on_step

    def advance(self, text: str) -> None:
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix_str(text)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def train(cfg: Mapping | None = None, *, argv: Sequence[str] | None = None,
          hooks: Sequence[Callable[[dict], None]] = (), verbose: bool = True) -> dict:
    """Run (or resume) one recipe: the config is validated before any env, model or file is made.

    Args:
        cfg: a recipe config (see :mod:`torchrl_cadm.training.config`); ``resume=<run dir>`` continues that
            run with its saved config (only ``protocol.iterations``, ``progress`` and ``logger`` may change).
        argv: the command line recorded in ``results.json`` (default ``sys.argv``).
        hooks: called with each iteration's record after its checkpoint (tests use one to interrupt).
        verbose: print the protocol note and the final table.

    Returns:
        the content of ``results.json`` (``status`` is ``"complete"`` or ``"interrupted"``; ``"running"`` in the
        file while the run goes on).
    """
    from torchrl_cadm.data import make_replay_buffer
    from torchrl_cadm.envs import get_task, make_env
    from torchrl_cadm.training.evaluate import evaluate, make_eval_env
    from torchrl_cadm.training.fit import fit_model
    from torchrl_cadm.methods import get_method

    start = time.time()
    cfg = dict(cfg or {})
    resuming = bool(cfg.get("resume"))
    cfg = _resume_config(cfg) if resuming else resolve_config(cfg)
    run_dir = rd.make_run_dir(cfg, reuse=resuming)
    rd.save_config(run_dir, cfg)
    p, m = cfg["protocol"], cfg["model"]
    departures = paper_departures(cfg)
    if verbose:
        note = "the paper's protocol" if not departures else "NOT the paper's protocol: " + "; ".join(departures)
        print(f"[torchrl_cadm] {cfg['method']} on {cfg['task']}, preset={cfg['preset']} ({note})\n"
              f"[torchrl_cadm] run directory: {run_dir}", flush=True)

    if cfg["threads"]:
        torch.set_num_threads(cfg["threads"])
    seed_everything(cfg["seed"])
    task = get_task(cfg["task"])
    spec = get_method(cfg["method"])
    parts = spec.build(spec, task, cfg)
    optimizer = torch.optim.Adam(_parameters(parts), lr=float(p["lr"]))
    steps = episode_length(cfg)
    capacity = p["iterations"] * p["episodes_per_iteration"] * steps + 1
    buffer = make_replay_buffer(capacity, segment_length=m["future_length"], batch_size=p["batch_size"])
    history: list[dict] = []
    first, next_traj, elapsed = 0, 0, 0.0
    origin = rd.provenance()  # the commit and tree the run starts from (kept across resumes)
    ckpt_path = os.path.join(run_dir, ckpt.CHECKPOINT_NAME)
    if os.path.isfile(ckpt_path):
        restored = ckpt.restore_training_state(ckpt.load_checkpoint(ckpt_path, cfg["device"]), modules=parts.modules,
                                               optimizer=optimizer, buffer=buffer)
        first = restored["iteration"] + 1
        history = list(restored["extra"]["history"])
        next_traj, elapsed = restored["extra"]["next_traj_id"], restored["extra"]["elapsed_s"]
        origin = restored["extra"].get("provenance", origin)
        if verbose:
            print(f"[torchrl_cadm] resumed after iteration {restored['iteration']}", flush=True)
    logger = make_logger(cfg, run_dir)
    if logger is not None and first == 0:
        logger.log_hparams({k: str(v) for k, v in cfg.items()})

    device = cfg["device"]
    collect_env = make_env(task, "train", num_envs=p["num_envs"], seed=cfg["seed"], device=device,
                           history_length=m["history_length"])
    set_episode_length(collect_env, steps)
    collect_env = _append_method_transforms(collect_env, parts)
    eval_env, layout = None, None
    if p["eval_episodes_per_corner"] > 0:
        eval_env, layout = make_eval_env(task, p["eval_regimes"], p["eval_episodes_per_corner"],
                                         history_length=m["history_length"], device=device)
        set_episode_length(eval_env, steps)
        eval_env = _append_method_transforms(eval_env, parts)
    status = "running"  # what results.json says while the run goes on
    bar = _Progress(bool(cfg["progress"]), p["iterations"], first, f"{cfg['method']}/{cfg['task']}")

    def results() -> dict:
        meta = rd.run_metadata(list(argv if argv is not None else sys.argv), start, origin)
        meta["wall_time_s"] = round(elapsed + time.time() - start, 3)
        meta["session_wall_time_s"] = round(time.time() - start, 3)
        return {"metadata": meta, "status": status, "method": cfg["method"], "method_label": spec.label,
                "task": cfg["task"], "seed": cfg["seed"], "preset": cfg["preset"],
                "paper_protocol": not departures, "protocol_departures": departures,
                "structural_departures": structural_departures(cfg["method"]), "config": cfg,
                "iterations": history, "summary": summarize_run(history)}

    try:
        for it in range(first, p["iterations"]):
            record = {"iteration": it}
            t0 = time.time()
            random_actions = it == 0 and bool(p["random_first_iteration"])
            bar.phase(f"collect ({'random' if random_actions else 'planner'})")
            data, ep_returns = collect(collect_env, None if random_actions else parts.policy,
                                       p["episodes_per_iteration"], seed=cfg["seed"] * 100_003 + it,
                                       exclude_keys=parts.exclude_keys)
            ids = data.get(TRAJ_KEY)
            data.set(TRAJ_KEY, ids + next_traj)
            next_traj += int(ids.max()) + 1
            buffer.extend(data)
            t1 = time.time()
            bar.phase("fit")
            fit = fit_model(parts.loss, buffer, epochs=p["epochs"], batch_size=p["batch_size"], optimizer=optimizer,
                            valid_fraction=float(p["valid_fraction"]), segment_length=m["future_length"],
                            batch_unit=p["batch_unit"], precision=p["fit_precision"])
            t2 = time.time()
            evaluation = None
            if eval_env is not None and (it % p["eval_every"] == 0 or it == p["iterations"] - 1):
                evaluation = evaluate(eval_env, layout, parts.policy, seed=p["eval_seed"],
                                      max_steps=steps, on_step=bar.step_callback("eval", steps))
            t3 = time.time()
            record.update(random_actions=random_actions, frames=len(buffer), collect_return=_stats(ep_returns),
                          fit=fit.as_dict(), eval=evaluation,
                          time_s={"collect": t1 - t0, "fit": t2 - t1, "eval": t3 - t2, "iteration": t3 - t0})
            history.append(record)
            scalars = {"train/collect_return": record["collect_return"]["mean"], "train/frames": len(buffer),
                       "fit/train_loss": fit.train_loss[-1] if fit.train_loss else None,
                       "fit/valid_loss": fit.valid_loss[-1] if fit.valid_loss else None,
                       **{f"time/{k}": v for k, v in record["time_s"].items()}}
            for regime, ev in (evaluation or {}).items():
                scalars[f"eval/{regime}/return"] = ev["mean"]
                scalars.update({f"eval/{regime}/corner{c}": corner["mean"] for c, corner in enumerate(ev["corners"])})
            log_scalars(logger, scalars, it)
            ckpt.save_checkpoint(ckpt_path, ckpt.training_state(
                iteration=it, modules=parts.modules, optimizer=optimizer, buffer=buffer,
                extra={"history": history, "next_traj_id": next_traj, "elapsed_s": elapsed + time.time() - start,
                       "provenance": origin}))
            _write_outputs(run_dir, results(), cfg)
            ev_text = " ".join(f"{r}={v['mean']:.1f}" for r, v in (evaluation or {}).items())
            bar.advance(f"it {it}: collect={record['collect_return']['mean']:.1f} {ev_text}")
            for hook in hooks:
                hook(record)
        status = "complete"
    except KeyboardInterrupt:
        status = "interrupted"
    finally:
        bar.close()
        collect_env.close()
        if eval_env is not None:
            eval_env.close()
    out = results()
    _write_outputs(run_dir, out, cfg)
    if verbose:
        if status == "interrupted":
            print(f"[torchrl_cadm] interrupted; the last checkpoint is in {run_dir}; continue with "
                  f"resume={run_dir}", flush=True)
        title = f"{spec.label} on {cfg['task']} (preset={cfg['preset']}, {len(history)} iterations, " \
                f"{out['metadata']['wall_time_s']:.0f} s)"
        print(format_table(out["summary"], title), flush=True)
    return out


def _append_method_transforms(env, parts):
    """Append the method's own env transforms (fresh instances per env), if it has any; return the env to use.

    On a ``TransformedEnv`` ``append_transform`` appends in place; on any other env (e.g. the fused backend's
    ``FusedTaskEnv``) it returns a new ``TransformedEnv``, hence the returned env."""
    for transform in (parts.env_transforms() if parts.env_transforms is not None else ()):
        env = env.append_transform(transform)
    return env


def _write_outputs(run_dir: str, results: dict, cfg: Mapping) -> None:
    rd.write_json(os.path.join(run_dir, rd.RESULTS_NAME), results)
    if any(h.get("eval") for h in results["iterations"]):
        rd.plot_learning_curve([h for h in results["iterations"] if h.get("eval")],
                               os.path.join(run_dir, rd.CURVE_NAME),
                               title=f"{results['method_label']} on {cfg['task']} (preset={cfg['preset']})")
