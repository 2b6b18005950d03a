"""``fit_model``: fit a dynamics loss on every segment of a replay buffer for a number of epochs.

Procedure (the original's ``fit``, without its inert early stop):

1. refit every normalizer on all stored data (``loss_module.fit_normalizers``);
2. split the segment starts into train and held-out sets by whole episodes;
3. for ensembles, draw one bootstrap resample of the train starts per member, once per call, and
   shuffle each member's resample every epoch; batches are ``[E, batch_size, M]``;
4. per epoch: one pass over the train segments (Adam steps on the sum of the ``loss_*`` entries), then
   the held-out loss (forward + backward prediction terms, no regularizers) with every member on the
   same held-out segments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_cadm.data.buffer import HISTORY_KEYS, gather_segments
from torchrl_cadm.data.segments import DONE_KEY, TRAJ_KEY, SegmentIndex, bootstrap_starts, episode_ids

PREDICTION_TERMS = ("loss_forward", "loss_backward")


@dataclass
class FitResult:
    """Per-epoch losses of :func:`fit_model`.

    Attributes:
        train_loss: mean over the epoch's batches of the prediction loss (``loss_forward + loss_backward``).
        valid_loss: held-out prediction loss after each epoch (``nan`` without held-out episodes).
        metrics: per-epoch means of every entry of the loss output, as ``"train/<name>"`` and
            ``"valid/<name>"`` (e.g. ``"valid/mse_forward"``, ``"train/loss_weight_decay"``).
        num_train_segments, num_valid_segments: sizes of the split.
    """

    train_loss: list[float] = field(default_factory=list)
    valid_loss: list[float] = field(default_factory=list)
    metrics: dict[str, list[float]] = field(default_factory=dict)
    num_train_segments: int = 0
    num_valid_segments: int = 0

    def _log(self, prefix: str, values: dict[str, float]) -> None:
        for name, value in values.items():
            self.metrics.setdefault(f"{prefix}/{name}", []).append(value)

    def as_dict(self) -> dict:
        """Plain dict (JSON-ready)."""
        return {
            "train_loss": self.train_loss,
            "valid_loss": self.valid_loss,
            "metrics": self.metrics,
            "num_train_segments": self.num_train_segments,
            "num_valid_segments": self.num_valid_segments,
        }


def _all_data(buffer) -> TensorDictBase:
    if isinstance(buffer, TensorDictBase):
        return buffer.reshape(-1)
    if len(buffer) == 0:
        raise ValueError("cannot fit on an empty buffer")
    return buffer[:]


def _prediction_loss(out: TensorDictBase) -> torch.Tensor:
    return sum(out.get(k) for k in PREDICTION_TERMS if k in out.keys())


def _total_loss(out: TensorDictBase) -> torch.Tensor:
    return sum(v for k, v in out.items() if isinstance(k, str) and k.startswith("loss_"))


def _mean_entries(outs: list[TensorDictBase], weights: list[int]) -> dict[str, float]:
    total = float(sum(weights))
    return {
        k: sum(float(o.get(k)) * w for o, w in zip(outs, weights)) / total
        for k in outs[0].keys()
        if isinstance(k, str)
    }


@torch.no_grad()
def evaluate_segments(
    loss_module,
    data: TensorDictBase,
    index: SegmentIndex,
    starts: torch.Tensor,
    *,
    batch_size: int = 1024,
    keys=None,
) -> dict[str, float]:
    """Mean loss entries of ``loss_module`` over segments ``starts`` (every member sees the same segments).

    Args:
        loss_module: a :class:`~torchrl_cadm.objectives.CaDMLoss`.
        data: flat ``[N]`` tensordict of transitions.
        index: the segment index over ``data``.
        starts: 1-d segment starts.
        batch_size: segments per forward pass.
        keys: keys to gather (default ``loss_module.in_keys``).

    Returns:
        ``{name: value}`` for every entry of the loss output plus ``"prediction_loss"``, weighted by the
        number of segments per batch.
    """
    keys = list(loss_module.in_keys) if keys is None else keys
    device = _device(loss_module)
    outs, weights = [], []
    for chunk in starts.split(batch_size):
        seg = gather_segments(data, *index.segments(chunk), keys=keys).to(device)
        out = loss_module(seg)
        out.set("prediction_loss", _prediction_loss(out))
        outs.append(out.detach())
        weights.append(chunk.numel())
    return _mean_entries(outs, weights)


def _device(module) -> torch.device:
    param = next(iter(module.parameters()), None)
    return torch.device("cpu") if param is None else param.device


def fit_model(
    loss_module,
    buffer,
    *,
    epochs: int,
    batch_size: int = 256,
    optimizer: torch.optim.Optimizer | None = None,
    lr: float = 1e-3,
    valid_fraction: float = 0.1,
    segment_length: int | None = None,
    refit_normalizers: bool = True,
    seed: int | None = None,
    traj_key: NestedKey = TRAJ_KEY,
    done_key: NestedKey = DONE_KEY,
    progress: bool = False,
) -> FitResult:
    """Fit ``loss_module`` on all segments stored in ``buffer``.

    Args:
        loss_module: a :class:`~torchrl_cadm.objectives.CaDMLoss` (``fit_normalizers``, ``in_keys``,
            ``ensemble_size``; its output's ``loss_*`` entries are summed and minimized).
        buffer: a TorchRL replay buffer of transitions (all of ``buffer[:]`` is used) or a flat tensordict.

    Keyword Args:
        epochs: passes over the train segments.
        batch_size: segments per member per step (256 in the paper).
        optimizer: an optimizer over ``loss_module.parameters()``; pass the same one to every call to keep
            its state across iterations (default: a fresh ``Adam(lr)``).
        lr: learning rate of the default optimizer.
        valid_fraction: fraction of *episodes* held out (segments of one episode share transitions, so
            the split is by episode); 0 disables validation.
        segment_length: ``M`` (default: ``buffer.sampler.segment_length`` if the buffer has one, else 10).
        refit_normalizers: refit every normalizer on all data first.
        seed: seed of the split, bootstrap and shuffling (default: torch's global generator).
        traj_key, done_key: how episodes are found (see :func:`~torchrl_cadm.data.episode_ids`).
        progress: show a tqdm bar over epochs.

    Returns:
        a :class:`FitResult` with per-epoch train and held-out losses.

    Example:
        >>> # loss = CaDMLoss(fwd, enc, bwd); rb = make_replay_buffer(10**6); rb.extend(rollouts)
        >>> # result = fit_model(loss, rb, epochs=5)
        >>> # result.train_loss, result.valid_loss, result.metrics["valid/mse_forward"]
    """
    if epochs < 0 or batch_size < 1:
        raise ValueError(f"need epochs >= 0 and batch_size >= 1, got {epochs}, {batch_size}")
    if segment_length is None:
        segment_length = getattr(getattr(buffer, "sampler", None), "segment_length", 10)
    generator = None if seed is None else torch.Generator().manual_seed(seed)
    data = _all_data(buffer)
    if refit_normalizers:
        loss_module.fit_normalizers(data)
    index = SegmentIndex(episode_ids(data, traj_key, done_key), segment_length)
    train_starts, valid_starts = index.split_by_episode(valid_fraction, generator)
    ensemble_size = int(getattr(loss_module, "ensemble_size", 1))
    boot = bootstrap_starts(train_starts, ensemble_size, generator)  # [E or 1, N]
    if optimizer is None:
        optimizer = torch.optim.Adam(loss_module.parameters(), lr=lr)
    keys = list(loss_module.in_keys)
    device = _device(loss_module)
    result = FitResult(num_train_segments=train_starts.numel(), num_valid_segments=valid_starts.numel())
    n_batches = math.ceil(boot.shape[1] / batch_size)
    epoch_iter = range(epochs)
    if progress:
        from tqdm.auto import tqdm

        epoch_iter = tqdm(epoch_iter, desc="fit", unit="epoch")
    for _ in epoch_iter:
        order = torch.argsort(torch.rand(boot.shape, generator=generator), dim=1)
        shuffled = torch.gather(boot, 1, order)
        outs, weights = [], []
        loss_module.train()
        for b in range(n_batches):
            starts = shuffled[:, b * batch_size : (b + 1) * batch_size]
            seg = gather_segments(data, *index.segments(starts if ensemble_size > 1 else starts[0]), keys=keys)
            out = loss_module(seg.to(device))
            optimizer.zero_grad(set_to_none=True)
            _total_loss(out).backward()
            optimizer.step()
            out.set("prediction_loss", _prediction_loss(out))
            outs.append(out.detach())
            weights.append(starts.shape[1])
        train = _mean_entries(outs, weights)
        result.train_loss.append(train["prediction_loss"])
        result._log("train", train)
        if valid_starts.numel():
            loss_module.eval()
            valid = evaluate_segments(loss_module, data, index, valid_starts, keys=keys)
            loss_module.train()
            result.valid_loss.append(valid["prediction_loss"])
            result._log("valid", valid)
        else:
            result.valid_loss.append(float("nan"))
        if progress:
            epoch_iter.set_postfix(train=result.train_loss[-1], valid=result.valid_loss[-1])
    return result


@torch.no_grad()
def one_step_prediction_error(
    forward_model,
    data: TensorDictBase,
    context_encoder=None,
    *,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    next_observation_key: NestedKey = ("next", "observation"),
    history_keys: tuple[NestedKey, NestedKey] = HISTORY_KEYS[:2],
    batch_size: int = 4096,
    member: int | None = None,
    reduction: str = "mean",
) -> torch.Tensor:
    """Per-transition one-step error of the (mean) prediction in raw units: ``[N]`` MSE over state dims.

    The context of each transition comes from its own stored history; ensemble members are averaged
    (or one is chosen with ``member``).

    Args:
        forward_model: a ``CaDMWorldModel`` (``predict``).
        data: flat ``[N]`` tensordict of transitions.
        context_encoder: the model's encoder (``None`` for context-free models).
        observation_key, action_key, next_observation_key, history_keys: tensordict keys.
        batch_size: rows per forward pass.
        member: ``None`` (default): the error of the ensemble-mean prediction; an index: that member's.
        reduction: ``"mean"`` (default): ``[N]`` mean over state dims; ``"none"``: ``[N, obs_dim]`` squared errors.

    Example:
        >>> # err = one_step_prediction_error(loss.forward_model, test_data, loss.context_encoder)
        >>> # err.mean()
    """
    if reduction not in ("mean", "none"):
        raise ValueError(f"unknown reduction {reduction!r}; valid reductions: mean, none")
    size = int(getattr(forward_model, "ensemble_size", 1))
    if member is not None and not 0 <= member < size:
        raise ValueError(f"member must be None or in [0, {size}), got {member}")
    errors = []
    device = _device(forward_model)
    for chunk in data.reshape(-1).to(device).split(batch_size):
        obs, next_obs = chunk.get(observation_key), chunk.get(next_observation_key)
        action = chunk.get(action_key).to(obs.dtype)
        context = None
        if context_encoder is not None:
            delta, hist_action = (chunk.get(k) for k in history_keys)
            context = context_encoder.encode(delta, hist_action.to(delta.dtype))
        pred = forward_model.predict(obs.unsqueeze(0), action.unsqueeze(0), context, sample=False)
        pred = pred.mean(0) if member is None else pred[member]
        sq = (pred - next_obs).pow(2)
        errors.append(sq.mean(-1) if reduction == "mean" else sq)
    return torch.cat(errors)
