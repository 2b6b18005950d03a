"""How much the learned CaDM context tells about the physics: linear-probe R^2, trained vs random-init encoder.

Trains Vanilla + CaDM (the ``cadm_vanilla`` method's own models, built from its config with the ``cpu``
preset's sizes) with ``fit_model`` on random-action episodes of the training parameter set, then runs the
analysis tools on fresh random-action episodes of the train / moderate / extreme regimes:

- the contexts' linear-probe R^2 of each physics parameter (ridge on 70 % of the episodes, R^2 on the rest),
  pooled over regimes and per regime, for the trained encoder, the same encoder at its random initialization
  (normalizers fitted, no training) and the raw flattened history (Stacked DM's "encoder", no parameters);
- the PCA / t-SNE embeddings, the one-step and k-step errors against mass, and open-loop rollouts of the
  trained model (the figures).

Writes ``benchmarks/results/context_analysis.json`` and ``benchmarks/results/context_analysis_*.png``.
Run: ``python benchmarks/context_analysis.py`` (about 5 min on 2 shared cores, 1 torch thread);
``--quick --out /tmp/x.json`` for a smoke run (not a result).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _meta import run_metadata  # noqa: E402

from torchrl_cadm.analysis import collect_contexts, collect_transitions  # noqa: E402
from torchrl_cadm.analysis.run import analyze_models, context_report, finite_or_none  # noqa: E402
from torchrl_cadm.envs import get_task  # noqa: E402
from torchrl_cadm.modules import StackedHistoryEncoder  # noqa: E402
from torchrl_cadm.training.config import resolve_config  # noqa: E402
from torchrl_cadm.training.fit import fit_model  # noqa: E402
from torchrl_cadm.training.methods import get_method  # noqa: E402
from torchrl_cadm.training.run_dir import write_json  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
REGIMES = ("train", "moderate", "extreme")


def build(task_name: str, seed: int, quick: bool):
    """The ``cadm_vanilla`` method's parts (encoder, forward and backward model, loss) at the ``cpu`` sizes."""
    cfg = resolve_config({"task": task_name, "method": "cadm_vanilla", "preset": "tiny" if quick else "cpu",
                          "seed": seed, "progress": False})  # fmt: skip
    spec = get_method("cadm_vanilla")
    torch.manual_seed(seed)
    return cfg, spec.build(spec, get_task(task_name), cfg)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="pendulum")
    parser.add_argument("--train-episodes", type=int, default=30)
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--episodes", type=int, default=20, help="held-out episodes per regime")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="tiny smoke run (not a result)")
    parser.add_argument("--out", default=os.path.join(RESULTS, "context_analysis.json"))
    args = parser.parse_args(argv)
    start = time.time()
    torch.set_num_threads(args.threads)
    command = sys.argv if argv is None else ["benchmarks/context_analysis.py", *argv]
    cfg, trained = build(args.task, args.seed, args.quick)
    _, untrained = build(args.task, args.seed + 1, args.quick)
    m = cfg["model"]
    k, steps = m["history_length"], (40 if args.quick else None)
    epochs, train_eps, test_eps = (1, 3, 4) if args.quick else (args.epochs, args.train_episodes, args.episodes)

    t0 = time.time()
    data = collect_transitions(args.task, "train", train_eps, steps=steps, seed=args.seed, history_length=k)
    collect_s = time.time() - t0
    fit = fit_model(trained.loss, data, epochs=epochs, batch_size=cfg["protocol"]["batch_size"],
                    segment_length=m["future_length"], seed=args.seed, progress=False)  # fmt: skip
    fit_s = time.time() - t0 - collect_s
    untrained.loss.fit_normalizers(data)  # the same statistics, random weights
    raw = StackedHistoryEncoder(get_task(args.task).obs_dim, get_task(args.task).action_dim, k)
    raw.fit_normalizers(data["history", "observation_delta"], data["history", "action"], data["history", "mask"])
    print(f"fit {fit_s:.0f} s, valid loss {fit.valid_loss[-1]:.4g}", flush=True)

    fig_dir = tempfile.mkdtemp(prefix="context_analysis-")
    held_out = dict(num_episodes=test_eps, steps=steps, seed=args.seed + 54_321)  # the same episodes for all three
    report = analyze_models(trained.world_model, trained.encoder, args.task, regimes=REGIMES, history_length=k,
                            out_dir=fig_dir, label="Vanilla + CaDM", **held_out)  # fmt: skip
    contexts = {"trained": report["contexts"]}
    for name, encoder in (("random_init", untrained.encoder), ("raw_history", raw)):
        samples = collect_contexts(encoder, args.task, REGIMES, min_history=k, **held_out)
        contexts[name] = context_report(samples, out_dir=None, title="", use_tsne=False, seed=held_out["seed"])
        contexts[name].pop("files")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    stem = os.path.splitext(os.path.abspath(args.out))[0]
    files = []
    for path in report.pop("files"):
        dest = f"{stem}_{os.path.basename(path)}"
        shutil.copyfile(path, dest)
        files.append(os.path.relpath(dest, os.path.dirname(os.path.abspath(args.out))))
    shutil.rmtree(fig_dir, ignore_errors=True)
    probe = {name: c["probe_r2"] for name, c in contexts.items()}
    result = {
        "what": "linear-probe R^2 of each physics parameter from the context (ridge on 70% of the held-out "
                "episodes, R^2 on the other 30%, split by episode), pooled over regimes ('all') and per regime; "
                "error: the trained model's open-loop k-step MSE in raw units, mean over held-out episodes",  # fmt: skip
        "task": args.task, "probe_r2": probe,
        "pca_explained_variance_ratio": {name: c["pca_explained_variance_ratio"] for name, c in contexts.items()},
        "error": report["errors"],
        "config": {"method": "cadm_vanilla", "preset": cfg["preset"], "model": m, "epochs": epochs,
                   "train_episodes": train_eps, "train_transitions": len(data), "test_episodes_per_regime": test_eps,
                   "batch_size": cfg["protocol"]["batch_size"], "threads": args.threads, "quick": args.quick},
        "fit": {"train_loss": fit.train_loss, "valid_loss": fit.valid_loss, "collect_s": round(collect_s, 1),
                "fit_s": round(fit_s, 1)},
        "trained_report": report, "contexts": contexts, "figures": files,
        "meta": run_metadata(command, start),
    }  # fmt: skip
    write_json(args.out, finite_or_none(result))
    for name, p in probe.items():
        print(name, {reg: {k2: None if v is None else round(v, 3) for k2, v in vals.items()}
                     for reg, vals in finite_or_none(p).items()})  # fmt: skip
    print("wrote", args.out, "in", round(time.time() - start), "s", flush=True)


if __name__ == "__main__":
    main()
