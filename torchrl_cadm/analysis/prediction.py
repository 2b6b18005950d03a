"""Prediction error against the physics parameter: one-step and k-step open-loop errors per episode, binned.

- :func:`k_step_prediction_error`: per start transition, the MSE (raw units, mean over state dims) of the state
  predicted ``k`` steps ahead under the real actions, context from the history at the start held fixed. ``k = 1``
  is :func:`~torchrl_cadm.training.fit.one_step_prediction_error`.
- :func:`episode_errors`: those errors averaged per episode, next to the episode's physics.
- :func:`bin_errors`: mean / std / count of per-episode errors per value (or bin) of one parameter: the
  paper's error-vs-mass curve.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_cadm.analysis.rollouts import history_context, model_device, open_loop
from torchrl_cadm.data.buffer import HISTORY_KEYS
from torchrl_cadm.data.segments import TRAJ_KEY, SegmentIndex, episode_ids
from torchrl_cadm.training.fit import one_step_prediction_error


@torch.no_grad()
def k_step_prediction_error(
    model,
    data: TensorDictBase,
    encoder=None,
    *,
    horizon: int = 1,
    member: int | None = None,
    sample: bool = False,
    batch_size: int = 1024,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    next_observation_key: NestedKey = ("next", "observation"),
    history_keys: tuple[NestedKey, ...] = HISTORY_KEYS,
    traj_key: NestedKey = TRAJ_KEY,
    dim_weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Open-loop ``horizon``-step error of every start with ``horizon`` steps left in its episode.

    Each member rolls its own trajectory; the error is that of the member mean (or of ``member``) at the last step.

    Args:
        model: the world model (``predict``).
        data: flat transitions in time order inside each episode.
        encoder: the model's context encoder, or ``None``.
        horizon: ``k`` (1: :func:`~torchrl_cadm.training.fit.one_step_prediction_error`).
        member: ``None``: the member mean; an index: that member.
        sample: sample probabilistic members (``horizon > 1`` only; one-step errors use the mean).
        batch_size: starts per batch.
        observation_key, action_key, next_observation_key, history_keys, traj_key: keys.
        dim_weights: ``None``: the plain mean of the squared errors over state dims; an ``[obs_dim]`` tensor: the
            mean of the squared errors times these weights (``1 / std**2`` of the training observations gives the
            error in units of each dimension's spread, so no dimension dominates by its scale).

    Returns:
        ``(error [S], start [S])``: errors and the storage indices of their start transitions.

    Example:
        >>> from torchrl_cadm.analysis.collect import collect_transitions
        >>> from torchrl_cadm.modules import CaDMWorldModel
        >>> data = collect_transitions("pendulum", num_episodes=2, steps=6, history_length=0)
        >>> err, start = k_step_prediction_error(CaDMWorldModel("pendulum", hidden=(8,)), data, horizon=4)
        >>> err.shape, start.tolist()  # 3 starts per 6-step episode have 4 steps left
        (torch.Size([6]), [0, 1, 2, 6, 7, 8])
    """
    data = data.reshape(-1)
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")

    def reduce(sq):  # [S, obs_dim] squared errors -> [S]
        return sq.mean(-1) if dim_weights is None else (sq * dim_weights.to(sq)).mean(-1)

    if horizon == 1:
        sq = one_step_prediction_error(model, data, encoder, observation_key=observation_key, action_key=action_key,
                                       next_observation_key=next_observation_key, history_keys=history_keys,
                                       batch_size=batch_size, member=member, reduction="none")  # fmt: skip
        return reduce(sq.cpu()), torch.arange(data.shape[0])
    size = int(getattr(model, "ensemble_size", 1))
    if member is not None and not 0 <= member < size:
        raise ValueError(f"member must be None or in [0, {size}), got {member}")
    index, mask = SegmentIndex(episode_ids(data, traj_key), horizon).segments(torch.arange(data.shape[0]))
    full = mask.all(1)
    starts, index = torch.arange(data.shape[0])[full], index[full]
    device = model_device(model)
    obs, action = data.get(observation_key), data.get(action_key)
    next_obs = data.get(next_observation_key)
    errors = []
    for rows in torch.arange(starts.numel()).split(batch_size):
        seg, s = index[rows], starts[rows]
        context = None
        if encoder is not None:
            context = history_context(encoder, data[s].to(device), history_keys)
        pred = open_loop(model, obs[s].to(device), action[seg].to(device), context, sample=sample)[:, :, -1]
        pred = pred.mean(0) if member is None else pred[member]
        errors.append(reduce((pred.cpu() - next_obs[seg[:, -1]]).pow(2)))
    return (torch.cat(errors) if errors else torch.zeros(0)), starts


@dataclass
class EpisodeErrors:
    """Mean prediction error of each episode, with its physics.

    Attributes:
        episode: ``[G]`` episode ids.
        physics: ``{name: [G] or [G, p]}``.
        error: ``{horizon: [G]}`` mean error per episode (``nan`` where no start had ``horizon`` steps left).
        count: ``{horizon: [G]}`` number of starts averaged.
        regime: the regime name recorded for these episodes.
    """

    episode: torch.Tensor
    physics: dict[str, torch.Tensor]
    error: dict[int, torch.Tensor]
    count: dict[int, torch.Tensor]
    regime: str = "train"

    def rows(self) -> list[dict]:
        """One JSON-ready dict per episode (``episode``, ``regime``, physics, ``error_k<h>``)."""
        out = []
        for g in range(self.episode.numel()):
            row = {"episode": int(self.episode[g]), "regime": self.regime}
            row.update({k: v[g].tolist() for k, v in self.physics.items()})
            row.update({f"error_k{h}": float(e[g]) for h, e in self.error.items()})
            out.append(row)
        return out


def episode_errors(model, data: TensorDictBase, encoder=None, *, horizons: Sequence[int] = (1,),
                   regime: str = "train", physics_key: str = "physics", traj_key: NestedKey = TRAJ_KEY,
                   **kwargs) -> EpisodeErrors:
    """:func:`k_step_prediction_error` for each horizon, averaged per episode.

    Args:
        model, data, encoder: as in :func:`k_step_prediction_error`.
        horizons: the ``k`` values.
        regime: recorded in the result.
        physics_key: the physics sub-tensordict of ``data``.
        traj_key: episode ids.
        **kwargs: passed to :func:`k_step_prediction_error` (``member``, ``batch_size``, keys).

    Example:
        >>> from torchrl_cadm.analysis.collect import collect_transitions
        >>> from torchrl_cadm.modules import CaDMWorldModel
        >>> data = collect_transitions("pendulum", num_episodes=2, steps=6, history_length=0)
        >>> res = episode_errors(CaDMWorldModel("pendulum", hidden=(8,)), data, horizons=(1, 3))
        >>> res.episode.tolist(), res.count[1].tolist(), res.count[3].tolist()
        ([0, 1], [6, 6], [4, 4])
    """
    data = data.reshape(-1)
    ids = episode_ids(data, traj_key)
    uniq, dense = torch.unique(ids, return_inverse=True)
    first = torch.full((uniq.numel(),), ids.numel(), dtype=torch.long).scatter_reduce(
        0, dense, torch.arange(ids.numel()), reduce="amin")
    phys = data.get(physics_key)
    physics = {k: phys.get(k)[first] for k in phys.keys()}
    errors, counts = {}, {}
    for h in horizons:
        err, starts = k_step_prediction_error(model, data, encoder, horizon=int(h), traj_key=traj_key, **kwargs)
        group = dense[starts]
        total = torch.zeros(uniq.numel(), dtype=torch.float64).index_add_(0, group, err.double())
        count = torch.zeros(uniq.numel(), dtype=torch.long).index_add_(0, group, torch.ones_like(group))
        errors[int(h)] = torch.where(count > 0, total / count.clamp_min(1), torch.nan).float()
        counts[int(h)] = count
    return EpisodeErrors(uniq, physics, errors, counts, str(regime))


def bin_errors(values: torch.Tensor, errors: torch.Tensor, bins: int | Sequence[float] | None = None) -> dict:
    """Mean, std and count of ``errors`` per value (or bin) of ``values``; ``nan`` errors are ignored.

    Args:
        values: ``[G]`` the parameter of each episode.
        errors: ``[G]`` their errors.
        bins: ``None``: one bin per distinct value (the parameter sets are discrete) when there are at most 30,
            else 10 equal-width bins; an int: that many equal-width bins; a sequence: the bin edges.

    Returns:
        ``{"center", "mean", "std", "count"}`` lists over the non-empty bins, sorted by center.

    Example:
        >>> b = bin_errors(torch.tensor([1.0, 1.0, 2.0]), torch.tensor([0.1, 0.3, 0.5]))
        >>> b["center"], [round(m, 3) for m in b["mean"]], b["count"]
        ([1.0, 2.0], [0.2, 0.5], [2, 1])
    """
    values, errors = values.reshape(-1).double(), errors.reshape(-1).double()
    ok = torch.isfinite(errors) & torch.isfinite(values)
    values, errors = values[ok], errors[ok]
    if values.numel() == 0:
        return {"center": [], "mean": [], "std": [], "count": []}
    uniq = torch.unique(values)
    if bins is None and uniq.numel() <= 30:
        centers, which = torch.unique(values, return_inverse=True)
    else:
        if bins is None or isinstance(bins, int):
            n = 10 if bins is None else int(bins)
            lo, hi = float(values.min()), float(values.max())
            edges = torch.linspace(lo, hi if hi > lo else lo + 1.0, n + 1, dtype=torch.float64)
        else:
            edges = torch.as_tensor(list(bins), dtype=torch.float64)
        which = (torch.bucketize(values, edges, right=True) - 1).clamp(0, edges.numel() - 2)
        inside = (values >= edges[0]) & (values <= edges[-1])
        values, errors, which = values[inside], errors[inside], which[inside]
        centers = (edges[:-1] + edges[1:]) / 2
    k = centers.numel()
    count = torch.zeros(k, dtype=torch.float64).index_add_(0, which, torch.ones_like(errors))
    total = torch.zeros(k, dtype=torch.float64).index_add_(0, which, errors)
    mean = total / count.clamp_min(1)
    sq = torch.zeros(k, dtype=torch.float64).index_add_(0, which, (errors - mean[which]).pow(2))
    std = (sq / count.clamp_min(1)).sqrt()
    keep = count > 0
    return {"center": centers[keep].tolist(), "mean": mean[keep].tolist(), "std": std[keep].tolist(),
            "count": count[keep].long().tolist()}  # fmt: skip


__all__ = ["EpisodeErrors", "bin_errors", "episode_errors", "k_step_prediction_error"]
