"""Summaries of a run's per-iteration evaluations: the best and the final iteration, and a printed table.

The paper selects "the model with the highest average return during training" and reports its test
returns; we pick the evaluated iteration with the highest mean return on the ``train`` regime (on the mean
over the evaluated regimes when ``train`` is not evaluated) and report every regime at that iteration,
beside the final iteration's returns.

Example:
    >>> history = [{"iteration": 0, "eval": {"train": {"mean": 1.0, "std": 0.0}}},
    ...            {"iteration": 1, "eval": {"train": {"mean": 3.0, "std": 0.5}}}]
    >>> summarize_run(history)["best"]["iteration"]
    1
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def _selection_score(evaluation: Mapping) -> float:
    if "train" in evaluation:
        return evaluation["train"]["mean"]
    return sum(v["mean"] for v in evaluation.values()) / len(evaluation)


def _entry(record: Mapping) -> dict:
    return {"iteration": record["iteration"],
            "returns": {r: {"mean": v["mean"], "std": v["std"]} for r, v in record["eval"].items()}}


def summarize_run(history: Sequence[Mapping]) -> dict:
    """``{"best": {...}, "final": {...}}`` over the evaluated iterations of ``history`` (``{}`` if none).

    Each entry is ``{"iteration": i, "returns": {regime: {"mean", "std"}}}``.
    """
    evaluated = [h for h in history if h.get("eval")]
    if not evaluated:
        return {}
    best = max(evaluated, key=lambda h: _selection_score(h["eval"]))
    return {"best": _entry(best), "final": _entry(evaluated[-1]),
            "selection": "highest mean return on the train regime (paper: best iteration during training)"}


def format_table(summary: Mapping, title: str = "") -> str:
    """A small text table: rows best / final, columns the regimes, cells ``mean +- std``."""
    if not summary:
        return f"{title}\n(no evaluation yet)"
    regimes = list(summary["final"]["returns"])
    head = f"{'':>16}" + "".join(f"{r:>20}" for r in regimes)
    lines = [title, head] if title else [head]
    for name in ("best", "final"):
        entry = summary[name]
        label = f"{name} (it {entry['iteration']})"
        cells = "".join(f"{entry['returns'][r]['mean']:>11.1f} +-{entry['returns'][r]['std']:>6.1f}" for r in regimes)
        lines.append(f"{label:>16}{cells}")
    return "\n".join(lines)


def _stats(values) -> dict:
    v = values.tolist()
    return {"mean": float(np.mean(v)), "std": float(np.std(v)), "returns": v}


def iteration_record(iteration: int, *, random_actions: bool, frames: int, collect_returns, fit,
                     evaluation: Mapping | None, time_s: Mapping[str, float],
                     collected_physics: Sequence[Mapping] | None = None) -> dict:
    """The ``results.json`` record of one model-based iteration.

    Args:
        iteration: its number.
        random_actions: whether it collected with random actions.
        frames: the replay buffer's size after it.
        collect_returns: the ``[episodes]`` returns of its collected episodes (a tensor).
        fit: its :class:`~torchrl_cadm.training.fit.FitResult`.
        evaluation: :func:`~torchrl_cadm.training.evaluate.evaluate`'s result, or ``None``.
        time_s: seconds per phase.
        collected_physics: the physics of each collected episode
            (:func:`~torchrl_cadm.training.collection.episode_physics`), recorded when given.

    Example:
        >>> import torch
        >>> from torchrl_cadm.training.fit import FitResult
        >>> r = iteration_record(0, random_actions=True, frames=20, collect_returns=torch.tensor([1.0, 3.0]),
        ...                      fit=FitResult(train_loss=[0.5]), evaluation=None, time_s={"fit": 1.0})
        >>> r["collect_return"]
        {'mean': 2.0, 'std': 1.0, 'returns': [1.0, 3.0]}
    """
    record = {"iteration": iteration, "random_actions": random_actions, "frames": frames,
              "collect_return": _stats(collect_returns), "fit": fit.as_dict(), "eval": evaluation,
              "time_s": dict(time_s)}
    if collected_physics is not None:
        record["collected_physics"] = list(collected_physics)
    return record


def physics_draws(episodes: Sequence[Mapping]) -> dict[str, int]:
    """How often each combination of physics parameters was drawn: ``{"mass=0.75, damping=1.0": count}``, most
    frequent first (ties in order of first appearance).

    Example:
        >>> physics_draws([{"mass": 1.0}, {"mass": 2.0}, {"mass": 1.0}])
        {'mass=1.0': 2, 'mass=2.0': 1}
    """
    counts: dict[str, int] = {}
    for episode in episodes:
        key = ", ".join(f"{name}={value}" for name, value in episode.items())
        counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: -kv[1]))


def run_totals(history: Sequence[Mapping]) -> dict:
    """Run-level facts of a model-based history: seconds per phase summed over the iterations (``time_s``) and,
    when the records hold them, how often each physics combination was collected (``physics_draws``).

    Example:
        >>> run_totals([{"time_s": {"fit": 1.0}, "collected_physics": [{"mass": 1.0}]},
        ...             {"time_s": {"fit": 2.0}, "collected_physics": [{"mass": 1.0}]}])
        {'time_s': {'fit': 3.0}, 'physics_draws': {'mass=1.0': 2}}
    """
    totals: dict[str, float] = {}
    for record in history:
        for phase, seconds in (record.get("time_s") or {}).items():
            totals[phase] = round(totals.get(phase, 0.0) + float(seconds), 3)
    out: dict = {"time_s": totals} if totals else {}
    episodes = [e for record in history for e in record.get("collected_physics") or ()]
    if episodes:
        out["physics_draws"] = physics_draws(episodes)
    return out


def iteration_scalars(record: Mapping, fit) -> dict:
    """What the logger gets of an :func:`iteration_record`: collection, fit losses, times, evaluation per regime
    and corner."""
    scalars = {"train/collect_return": record["collect_return"]["mean"], "train/frames": record["frames"],
               "fit/train_loss": fit.train_loss[-1] if fit.train_loss else None,
               "fit/valid_loss": fit.valid_loss[-1] if fit.valid_loss else None,
               **{f"time/{k}": v for k, v in record["time_s"].items()}}
    for regime, ev in (record["eval"] or {}).items():
        scalars[f"eval/{regime}/return"] = ev["mean"]
        scalars.update({f"eval/{regime}/corner{c}": corner["mean"] for c, corner in enumerate(ev["corners"])})
    return scalars
