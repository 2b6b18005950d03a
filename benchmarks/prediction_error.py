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

from torchrl_cadm.analysis import bin_errors, collect_transitions, episode_errors  # noqa: E402
from torchrl_cadm.analysis.plots import close, plot_error_vs_parameter  # noqa: E402
from torchrl_cadm.analysis.run import train_range  # noqa: E402
from torchrl_cadm.envs import get_task  # noqa: E402
from torchrl_cadm.modules import BackwardModel, CaDMWorldModel, ContextEncoder  # noqa: E402
from torchrl_cadm.objectives import CaDMLoss  # noqa: E402
from torchrl_cadm.training.fit import fit_model  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
REGIMES = ("train", "moderate", "extreme")
METHODS = ("vanilla_dm", "vanilla_cadm")
#: (epochs, waves of train episodes) per task, sized for ~15 min on a shared 2-core CPU
DEFAULTS = {"pendulum": (30, 3), "halfcheetah": (8, 1)}
def build(method: str, task_name: str, history: int, hidden: tuple[int, ...]) -> CaDMLoss:
    task = get_task(task_name)
    if method == "vanilla_dm":
        return CaDMLoss(CaDMWorldModel(task, hidden=hidden), mode="future")
    forward = CaDMWorldModel(task, context_dim=10, hidden=hidden)
    encoder = ContextEncoder(task.obs_dim, task.action_dim, history, context_dim=10,
                             action_normalizer=forward.action_normalizer)  # fmt: skip
    return CaDMLoss(forward, encoder, BackwardModel.from_forward(forward), beta=0.5, mode="future_backward")


def per_episode(data, model, encoder, regime: str) -> tuple[float, list[dict]]:
    """Mean held-out one-step error of a regime and one row per episode (``traj_id``, ``error``, physics)."""
    res = episode_errors(model, data, encoder, horizons=(1,), regime=regime)
    rows = [{"traj_id": r.pop("episode"), "error": r.pop("error_k1"), **r} for r in res.rows()]
    errors = res.error[1].double()
    counts = res.count[1].double()
    return float((errors * counts).sum() / counts.sum()), rows  # the mean over transitions, as before


def plot(task_name: str, episodes: dict, path: str) -> None:
    """Error against mass per method (mean per mass value, training range shaded): the paper's Figure 4b."""
    task = get_task(task_name)
    curves = {}
    for method, rows in episodes.items():
        masses = torch.tensor([r["mass"] for r in rows]).reshape(len(rows), -1)[:, 0]
        curves[method.replace("_", " ")] = bin_errors(masses, torch.tensor([r["error"] for r in rows]))
    fig = plot_error_vs_parameter(curves, parameter="mass (multiplier)" if task_name != "pendulum" else "mass",
                                  train_range=train_range(task, "mass"), title=f"{task_name}: held-out one-step "
                                  "prediction error", path=path)  # fmt: skip
    close(fig)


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
    train = collect_transitions(task_name, "train", args.train_envs * waves, steps=train_steps, num_envs=args.train_envs,
                                seed=args.seed, history_length=args.history)  # fmt: skip
    tests = {
        regime: collect_transitions(task_name, regime, args.test_envs, steps=test_steps, seed=args.seed + 1000 + i,
                                    history_length=args.history, first_episode=10**6)  # fmt: skip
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
            summary[method][regime], regime_rows = per_episode(data, loss.forward_model, loss.context_encoder, regime)
            rows += regime_rows
        episodes[method] = rows
        print(task_name, method, {k: f"{v:.4g}" for k, v in summary[method].items()}, f"fit {fits[method]['fit_s']} s",
              flush=True)  # fmt: skip
    if not args.quick:
        plot(task_name, episodes, os.path.join(os.path.dirname(args.out), f"prediction_error_{task_name}.png"))
    return {"mean_error": summary, "config": config, "fit": fits, "per_episode": episodes}

if __name__ == "__main__":
    main()
