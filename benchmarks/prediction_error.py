"""Held-out one-step prediction error of Vanilla DM vs Vanilla+CaDM on train, moderate and extreme physics.

Random-action episodes from the training parameter set train both models (same data, epochs, batch
size and segment sampling; Vanilla DM with the ``"future"`` mode and no context, Vanilla+CaDM with the
``"future_backward"`` mode, K = M = 10, beta = 0.5). Fresh random-action episodes from each regime
(``train`` = new episodes from the training set) are the held-out data. The error is the MSE of the
mean one-step prediction in raw observation units, averaged over state dimensions and transitions.

Writes ``benchmarks/results/prediction_error.json`` (per task, method and regime the mean held-out
error, plus per-episode errors with their physics, the fit curves and the run metadata) and
``benchmarks/results/prediction_error_<task>.png`` (error against mass, the paper's Figure 4b).

Run: ``python benchmarks/prediction_error.py`` (defaults: ~10 min per task on 2 shared cores), or one
process per task (``--tasks pendulum`` / ``--tasks halfcheetah``: each merges its entry into the same file);
``--quick --out /tmp/x.json`` for a smoke run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _meta import run_metadata  # noqa: E402

from torchrl_cadm.envs import get_task  # noqa: E402
from torchrl_cadm.envs.factory import make_env  # noqa: E402
from torchrl_cadm.modules import BackwardModel, CaDMWorldModel, ContextEncoder  # noqa: E402
from torchrl_cadm.objectives import CaDMLoss  # noqa: E402
from torchrl_cadm.training.fit import fit_model, one_step_prediction_error  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
REGIMES = ("train", "moderate", "extreme")
METHODS = ("vanilla_dm", "vanilla_cadm")
#: (epochs, waves of train episodes) per task, sized for ~15 min on a shared 2-core CPU
DEFAULTS = {"pendulum": (30, 3), "halfcheetah": (8, 1)}
KEEP = ("observation", "action", ("next", "observation"), ("history", "observation_delta"), ("history", "action"),
        ("history", "mask"))  # fmt: skip


def collect(task_name: str, regime: str, num_envs: int, waves: int, steps: int, seed: int, history: int, first_id=0):
    """``waves`` rollouts of ``steps`` random-action steps on ``num_envs`` envs, flat, one traj id per episode."""
    env = make_env(task_name, regime, num_envs=num_envs, seed=seed, history_length=history)
    task = get_task(task_name)
    parts = []
    for w in range(waves):
        td = env.rollout(steps, break_when_any_done=False)  # a new rollout resets: new physics per env
        if steps >= task.episode_length and not bool(td["next", "done"][:, steps - 1].all()):
            raise RuntimeError("expected every episode to end at the last step of a wave")
        out = td.select(*KEEP)
        for name in task.parameter_names:
            out.set(("physics", name), td["physics", name])
        ids = first_id + w * num_envs + torch.arange(num_envs)
        out.set(("collector", "traj_ids"), ids.unsqueeze(-1).expand(num_envs, steps).clone())
        parts.append(out.reshape(-1))
    env.close()
    return torch.cat(parts)


def build(method: str, task_name: str, history: int, hidden: tuple[int, ...]) -> CaDMLoss:
    task = get_task(task_name)
    if method == "vanilla_dm":
        return CaDMLoss(CaDMWorldModel(task, hidden=hidden), mode="future")
    forward = CaDMWorldModel(task, context_dim=10, hidden=hidden)
    encoder = ContextEncoder(task.obs_dim, task.action_dim, history, context_dim=10,
                             action_normalizer=forward.action_normalizer)  # fmt: skip
    return CaDMLoss(forward, encoder, BackwardModel.from_forward(forward), beta=0.5, mode="future_backward")


def per_episode(errors: torch.Tensor, data, task_name: str) -> list[dict]:
    rows = []
    traj = data["collector", "traj_ids"]
    for tid in torch.unique(traj).tolist():
        sel = traj == tid
        row = {"traj_id": tid, "error": errors[sel].mean().item()}
        for name in get_task(task_name).parameter_names:
            row[name] = data["physics", name][sel][0].tolist()
        rows.append(row)
    return rows


def plot(task_name: str, episodes: dict, train_range: tuple[float, float], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.axvspan(*train_range, color="pink", alpha=0.4, label="training range")
    for method, rows in episodes.items():
        masses = sorted({r["mass"] for r in rows})
        means = [sum(r["error"] for r in rows if r["mass"] == m) / sum(r["mass"] == m for r in rows) for m in masses]
        ax.plot(masses, means, marker="o", label=method.replace("_", " "))
        ax.scatter([r["mass"] for r in rows], [r["error"] for r in rows], s=8, alpha=0.35)
    ax.set_yscale("log")
    ax.set_xlabel("mass (multiplier)" if task_name != "pendulum" else "mass")
    ax.set_ylabel("one-step MSE (raw units)")
    ax.set_title(f"{task_name}: held-out one-step prediction error")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["pendulum", "halfcheetah"])
    parser.add_argument("--epochs", type=int, default=None, help="default: 30 pendulum, 8 halfcheetah")
    parser.add_argument("--train-envs", type=int, default=10)
    parser.add_argument("--train-waves", type=int, default=None, help="default: 3 pendulum, 1 halfcheetah")
    parser.add_argument("--test-envs", type=int, default=10)
    parser.add_argument("--test-steps", type=int, default=200)
    parser.add_argument("--hidden", type=int, nargs="+", default=[200, 200, 200, 200])
    parser.add_argument("--history", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="1 is fastest on a shared, loaded 2-core box")
    parser.add_argument("--quick", action="store_true", help="tiny smoke run (not a result)")
    parser.add_argument("--out", default=os.path.join(RESULTS, "prediction_error.json"))
    args = parser.parse_args(argv)
    start = time.time()
    torch.set_num_threads(args.threads)
    command = sys.argv if argv is None else ["benchmarks/prediction_error.py", *argv]
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    for task_name in args.tasks:
        entry = run_task(task_name, args)
        entry["meta"] = run_metadata(command, start)
        write_entry(args.out, task_name, entry)
        print("wrote", task_name, "to", args.out, flush=True)


METRIC = ("one-step MSE of the mean prediction, raw observation units, mean over state dims and held-out "
          "transitions; 'train' = new episodes with training-set physics")  # fmt: skip


def write_entry(path: str, task_name: str, entry: dict) -> None:
    """Merge one task's results into the JSON file (other tasks' entries, e.g. from a parallel run, are kept)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    result = {"metric": METRIC, "tasks": {}}
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        result["tasks"] = old.get("tasks", {})
    result["tasks"][task_name] = entry
    result["mean_error"] = {name: t["mean_error"] for name, t in result["tasks"].items()}
    with open(path, "w") as f:
        json.dump(result, f, indent=1)


def run_task(task_name: str, args) -> dict:
    """Collect, fit both methods and evaluate them on one task; returns its JSON entry (and writes its plot)."""
    task = get_task(task_name)
    epochs, waves = DEFAULTS.get(task_name, (5, 1))
    epochs = args.epochs if args.epochs is not None else epochs
    waves = args.train_waves if args.train_waves is not None else waves
    train_steps, test_steps, hidden = task.episode_length, args.test_steps, tuple(args.hidden)
    if args.quick:
        epochs, waves, train_steps, test_steps, hidden = 1, 1, min(100, train_steps), 50, (32, 32)
    t0 = time.time()
    train = collect(task_name, "train", args.train_envs, waves, train_steps, args.seed, args.history)
    tests = {
        regime: collect(task_name, regime, args.test_envs, 1, test_steps, args.seed + 1000 + i, args.history,
                        first_id=10**6)  # fmt: skip
        for i, regime in enumerate(REGIMES)
    }
    config = {"epochs": epochs, "train_transitions": len(train), "train_episodes": args.train_envs * waves,
              "test_transitions_per_regime": len(tests["train"]), "hidden": list(hidden),
              "history_length": args.history, "segment_length": args.history, "batch_size": args.batch_size,
              "threads": args.threads, "collect_s": round(time.time() - t0, 1)}  # fmt: skip
    summary, episodes, fits = {}, {}, {}
    for method in METHODS:
        torch.manual_seed(args.seed)
        loss = build(method, task_name, args.history, hidden)
        t1 = time.time()
        fit = fit_model(loss, train, epochs=epochs, batch_size=args.batch_size, segment_length=args.history,
                        seed=args.seed)  # fmt: skip
        fits[method] = {"train_loss": fit.train_loss, "valid_loss": fit.valid_loss, "fit_s": round(time.time() - t1, 1)}
        summary[method], rows = {}, []
        for regime, data in tests.items():
            err = one_step_prediction_error(loss.forward_model, data, loss.context_encoder)
            summary[method][regime] = err.mean().item()
            rows += [dict(r, regime=regime) for r in per_episode(err, data, task_name)]
        episodes[method] = rows
        print(task_name, method, {k: f"{v:.4g}" for k, v in summary[method].items()}, f"fit {fits[method]['fit_s']} s",
              flush=True)  # fmt: skip
    masses = [v for corner in task.regime_corners("train") for v in corner["mass"]]
    if not args.quick:
        plot(task_name, episodes, (min(masses), max(masses)),
             os.path.join(os.path.dirname(args.out), f"prediction_error_{task_name}.png"))  # fmt: skip
    return {"mean_error": summary, "config": config, "fit": fits, "per_episode": episodes}

if __name__ == "__main__":
    main()
