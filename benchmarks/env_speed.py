"""Steps per second of each task: the full ``make_env`` stack against the bare simulators, in one run.

For every task four variants step the same precomputed random actions (resetting at the end of each
episode), interleaved over ``--repeats`` rounds so that machine noise hits them alike; each variant's
median wall time is reported (and the minimum, the least disturbed round, under ``min_us_per_env_step``):

* ``bare``       -- the bare gymnasium env (``task.make_gym_env()``; dm_control: the suite env) in a Python loop;
* ``torchrl``    -- the bare TorchRL env (``task.make_base_env()``, i.e. ``GymWrapper`` / ``DMControlEnv``);
* ``single``     -- ``make_single_env``: + ``RandomizePhysics`` + ``InstabilityGuard``;
* ``make_env``   -- ``make_env(num_envs=1)``: + ``SerialEnv`` + ``TransitionHistory(10)`` + ``StepCounter``
  + ``InitTracker``;
* ``batched``    -- ``make_env(num_envs=--batch)`` stepping ``steps / batch`` batched steps (the per-batch costs
  of history and step counting are shared), reported as env steps per second;
* ``fused`` / ``fused_batched`` -- the same two with ``backend="fused"`` (:class:`~torchrl_cadm.envs.FusedTaskEnv`:
  the whole stack in one hand-written batched step; gymnasium-based tasks only, ``null`` for dm_control).

* ``bare_batched`` -- ``--batch`` bare simulators stepped in turn in one Python loop (the floor for any batched
  env: many simulators step slower than one, cache effects that the single ``bare`` loop hides).

``steps_per_s`` and ``overhead`` are those of ``make_env``'s default backend (``default_backend``); the other
backends' numbers are extra fields (``fused_*``, ``*_overhead`` per env step against ``bare``).

TorchRL envs are stepped with ``step_and_maybe_reset`` (the collectors' path). One JSON line per task is
printed (``task``, ``steps_per_s``, ``bare_steps_per_s``, ``overhead`` = time ratio - 1, plus the
intermediate variants) and everything is written to ``benchmarks/results/env_speed.json`` with run metadata.

Usage:
    python benchmarks/env_speed.py [--steps 2000] [--repeats 3] [--batch 10] [--tasks halfcheetah ant ...] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _meta import run_metadata  # noqa: E402

from torchrl_cadm.envs import get_task, make_env, make_single_env  # noqa: E402

DEFAULT_TASKS = ["halfcheetah", "crippled_halfcheetah", "ant", "slim_humanoid", "dmc_cheetah_run", "dmc_walker_walk"]


def _bare_env(task, seed: int):
    """The bare simulator: the gymnasium env (``task.make_gym_env()`` or the one in the base env), or the
    dm_control suite env."""
    if task.name.startswith("dmc_"):
        from dm_control import suite

        return suite.load(task.domain, task.task, task_kwargs={"random": seed})
    env = task.make_gym_env() if hasattr(task, "make_gym_env") else task.gym_env(task.make_base_env())
    env.reset(seed=seed)
    return env


def _bare_runner(task, actions: np.ndarray, episode: int):
    """A closure stepping the bare simulator through ``actions``."""
    env = _bare_env(task, 0)
    if task.name.startswith("dmc_"):

        def run():
            env.reset()
            for a in actions:
                if env.step(a).last():
                    env.reset()

        return run

    def run():
        env.reset()
        for i, a in enumerate(actions):
            env.step(a)
            if (i + 1) % episode == 0:
                env.reset()

    return run


def _bare_batched_runner(task, actions: np.ndarray, episode: int):
    """A closure stepping ``actions.shape[1]`` bare simulators in turn (``actions``: ``[T, num, ...]``): the least
    any batched env does; many simulators step slower than one (cache), which the single ``bare`` loop hides."""
    envs = [_bare_env(task, seed) for seed in range(actions.shape[1])]
    dmc = task.name.startswith("dmc_")

    def run():
        for env in envs:
            env.reset()
        for t, row in enumerate(actions):
            for env, a in zip(envs, row):
                out = env.step(a)
                if dmc and out.last():
                    env.reset()
            if not dmc and (t + 1) % episode == 0:
                for env in envs:
                    env.reset()

    return run


def _torchrl_runner(env, actions: torch.Tensor):
    """A closure stepping a TorchRL env; ``actions`` is ``[T, *env.action_spec.shape]``."""
    env.set_seed(0)
    if env.action_spec.dtype != actions.dtype:  # discrete tasks: one-hot actions
        actions = torch.nn.functional.one_hot(actions.argmax(-1), actions.shape[-1]).to(env.action_spec.dtype)

    def run():
        td = env.reset()
        for a in actions:
            td.set("action", a)
            _, td = env.step_and_maybe_reset(td)

    return run


def _time(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def bench_task(name: str, steps: int, repeats: int, profile: bool, batch: int) -> dict:
    task = get_task(name)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.0, 1.0, size=(steps, task.action_dim)).astype(np.float32)
    t_actions = torch.as_tensor(actions)
    if task.discrete:
        actions = actions.argmax(-1)
    episode = task.episode_length
    batched_actions = t_actions[: steps // batch * batch].view(-1, batch, task.action_dim)
    runners = {
        "bare": _bare_runner(task, actions, episode),
        "bare_batched": _bare_batched_runner(task, actions[: steps // batch * batch].reshape(
            -1, batch, *actions.shape[1:]), episode),
        "torchrl": _torchrl_runner(task.make_base_env(), t_actions),
        "single": _torchrl_runner(make_single_env(task, "train"), t_actions),
        "make_env": _torchrl_runner(make_env(task, "train", num_envs=1, seed=0), t_actions[:, None]),
        "batched": _torchrl_runner(make_env(task, "train", num_envs=batch, seed=0), batched_actions),
    }
    fused = task.gym_id is not None
    if fused:
        runners["fused"] = _torchrl_runner(make_env(task, "train", num_envs=1, seed=0, backend="fused"),
                                           t_actions[:, None])
        runners["fused_batched"] = _torchrl_runner(
            make_env(task, "train", num_envs=batch, seed=0, backend="fused"), batched_actions)
    for run in runners.values():  # warm-up
        _time(run)
    times = {k: [] for k in runners}
    for _ in range(repeats):
        for key, run in runners.items():
            times[key].append(_time(run))
    med = {k: statistics.median(v) for k, v in times.items()}
    env_steps = {k: steps // batch * batch if k.endswith("batched") else steps for k in runners}
    per_step = {k: med[k] / env_steps[k] for k in runners}

    def vs_bare_batched(key):
        return round(per_step[key] / per_step["bare_batched"] - 1.0, 3) if key in per_step else None

    def overhead(key):
        return round(per_step[key] / per_step["bare"] - 1.0, 3) if key in per_step else None

    def rate(key):
        return round(1.0 / per_step[key], 1) if key in per_step else None

    out = {
        "task": name,
        "steps_per_s": round(steps / med["make_env"], 1),
        "bare_steps_per_s": round(steps / med["bare"], 1),
        "overhead": round(med["make_env"] / med["bare"] - 1.0, 3),
        "torchrl_bare_steps_per_s": round(steps / med["torchrl"], 1),
        "overhead_vs_torchrl_bare": round(med["make_env"] / med["torchrl"] - 1.0, 3),
        "single_env_steps_per_s": round(steps / med["single"], 1),
        f"batched_{batch}_env_steps_per_s": rate("batched"),
        "default_backend": "serial",
        f"batched_{batch}_overhead": overhead("batched"),
        "fused_steps_per_s": rate("fused"),
        "fused_overhead": overhead("fused"),
        f"fused_batched_{batch}_env_steps_per_s": rate("fused_batched"),
        f"fused_batched_{batch}_overhead": overhead("fused_batched"),
        f"bare_batched_{batch}_steps_per_s": rate("bare_batched"),
        f"batched_{batch}_overhead_vs_bare_batched": vs_bare_batched("batched"),
        f"fused_batched_{batch}_overhead_vs_bare_batched": vs_bare_batched("fused_batched"),
        "us_per_env_step": {k: round(1e6 * v, 1) for k, v in per_step.items()},
        "min_us_per_env_step": {k: round(1e6 * min(v) / env_steps[k], 1) for k, v in times.items()},
        "steps": steps,
        "repeats": repeats,
    }
    if profile:
        out["profile_make_env"] = _profile(runners["make_env"])
        if fused:
            out["profile_fused"] = _profile(runners["fused"])
    return out


def _profile(run, top: int = 15) -> list[str]:
    prof = cProfile.Profile()
    prof.enable()
    run()
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(top)
    lines = [ln.strip() for ln in buf.getvalue().splitlines() if ln.strip()]
    start = next(i for i, ln in enumerate(lines) if ln.startswith("ncalls"))
    return lines[start : start + top + 1]


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--tasks", nargs="+", default=DEFAULT_TASKS)
    parser.add_argument("--batch", type=int, default=10, help="num_envs of the batched variant")
    parser.add_argument("--profile", action="store_true", help="add a cProfile top list of the make_env loop")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "env_speed.json"))
    args = parser.parse_args(argv)
    for name in args.tasks:
        get_task(name)  # unknown names fail before any timing
    start = time.time()
    torch.set_num_threads(1)
    results = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in args.tasks:
            row = bench_task(name, args.steps, args.repeats, args.profile, args.batch)
            print(json.dumps({k: v for k, v in row.items() if not k.startswith("profile_")}), flush=True)
            results.append(row)
    meta = run_metadata(sys.argv if argv is None else [sys.argv[0], *argv], start)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"meta": meta, "results": results}, indent=1) + "\n")
    return results


if __name__ == "__main__":
    main()
