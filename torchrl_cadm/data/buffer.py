"""The replay buffer of transitions with their histories, and ``[B, M]`` segment batches drawn from it.

Each stored frame is one env step as written by ``make_env`` / a collector: ``observation``, ``action``,
the history keys (the K transitions *before* the step), ``("next", "observation")`` and the episode
markers. Because the history is stored with each step, a segment needs only its M future steps.

Two ways to get segments:

* :class:`SegmentSampler`, a TorchRL :class:`~torchrl.data.replay_buffers.Sampler`:
  ``rb.sample()`` on a buffer from :func:`make_replay_buffer` returns a ``[B, M]`` tensordict with
  ``"segment_mask"``.
* :func:`gather_segments` with a :class:`~torchrl_cadm.data.segments.SegmentIndex` over ``rb[:]``:
  what :func:`~torchrl_cadm.training.fit_model` uses for epochs, held-out splits and per-member bootstrap.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler

from torchrl_cadm.data.segments import DONE_KEY, TRAJ_KEY, SegmentIndex, episode_ids

HISTORY_KEYS: tuple[NestedKey, ...] = (
    ("history", "observation_delta"),
    ("history", "action"),
    ("history", "mask"),
)
SEGMENT_MASK_KEY = "segment_mask"


def history_inputs(data: TensorDictBase, history_keys: Sequence[NestedKey] = HISTORY_KEYS):
    """``(delta, action, mask)`` of the history entries of ``data`` (what an encoder's ``encode`` takes).

    ``history_keys`` are the delta, action and (optionally) mask keys; the action is cast to the delta's dtype
    and the mask is ``None`` when its key is absent (every slot then counts as real).

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("history", "observation_delta"): torch.zeros(2, 3, 1),
        ...                  ("history", "action"): torch.zeros(2, 3, 1, dtype=torch.int64)}, [2])
        >>> [None if x is None else x.dtype for x in history_inputs(td)]
        [torch.float32, torch.float32, None]
    """
    delta = data.get(history_keys[0])
    action = data.get(history_keys[1]).to(delta.dtype)
    mask = data.get(history_keys[2], None) if len(history_keys) > 2 else None
    return delta, action, (None if mask is None else mask.bool())


def encoder_context(encoder, data: TensorDictBase, history_keys: Sequence[NestedKey] = HISTORY_KEYS) -> torch.Tensor:
    """Member-leading context ``[E (or 1), *B, ctx]`` that ``encoder`` gives the steps of ``data``.

    A history encoder (``ContextEncoder``, ``StackedHistoryEncoder``) reads the history entries (see
    :func:`history_inputs`); one with ``reads_history = False`` (the oracle ``PhysicsContext``) reads its own
    ``in_keys`` through ``encode_tensordict``.
    """
    if not getattr(encoder, "reads_history", True):
        return encoder.encode_tensordict(data).unsqueeze(0)
    delta, action, mask = history_inputs(data, history_keys)
    return encoder.encode(delta, action, mask=mask)


def gather_segments(
    data: TensorDictBase,
    index: torch.Tensor,
    mask: torch.Tensor,
    *,
    keys: Iterable[NestedKey] | None = None,
    history_keys: Sequence[NestedKey] = HISTORY_KEYS,
    mask_key: NestedKey = SEGMENT_MASK_KEY,
    history_index: torch.Tensor | None = None,
) -> TensorDictBase:
    """Gather segments ``index`` (shape ``[*S, M]``) from a flat ``[N]`` tensordict.

    The history keys are read only at each segment's first step (or at ``history_index``) and expanded
    (a view, no copy) over the M steps, since the loss reads the history of step 0 only.

    Args:
        data: flat ``[N]`` tensordict of transitions.
        index: ``[*S, M]`` storage indices (from :meth:`SegmentIndex.segments`).
        mask: ``[*S, M]`` validity, written under ``mask_key``.
        keys: keys to gather (default: all leaves of ``data``); history keys among them are handled as above.
        history_keys: keys gathered at the first step only.
        mask_key: where to write ``mask``.
        history_index: ``[*S]`` storage indices to read the history keys at (default ``index[..., 0]``).
            ``fit_model(batch_unit="sample")`` gathers one-step samples ``[B, 1]`` at step ``t + j`` of a
            segment with the history of its start ``t``, the context that step is trained with.

    Returns:
        a ``[*S, M]`` tensordict.

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.arange(5.).unsqueeze(-1),
        ...                  ("collector", "traj_ids"): torch.tensor([0, 0, 0, 1, 1])}, [5])
        >>> idx = SegmentIndex(episode_ids(td), segment_length=2)
        >>> seg = gather_segments(td, *idx.segments(torch.tensor([2, 3])))
        >>> seg["observation"].squeeze(-1).tolist(), seg["segment_mask"].tolist()
        ([[2.0, 2.0], [3.0, 4.0]], [[True, False], [True, True]])
        >>> one = gather_segments(td, torch.tensor([[4]]), torch.ones(1, 1, dtype=torch.bool),
        ...                       history_keys=["observation"], history_index=torch.tensor([3]))
        >>> one["observation"].flatten().tolist()  # read at the history index 3, not at step 4
        [3.0]
    """
    leaves = list(data.keys(True, True)) if keys is None else list(keys)
    present = set(data.keys(True, True))
    hist = [k for k in leaves if k in history_keys and k in present]
    rest = [k for k in leaves if k not in history_keys and k in present and k != mask_key]
    out = data.select(*rest)[index]
    if history_index is None:
        history_index = index[..., 0]
    elif tuple(history_index.shape) != tuple(index.shape[:-1]):
        raise ValueError(f"history_index must have the shape of index without its last dim, "
                         f"{tuple(index.shape[:-1])}; got {tuple(history_index.shape)}")
    if hist:
        first = data.select(*hist)[history_index]
        for key in hist:
            value = first.get(key)
            out.set(key, value.unsqueeze(index.ndim - 1).expand(*index.shape, *value.shape[index.ndim - 1 :]))
    out.set(mask_key, mask)
    return out


class SegmentSampler(Sampler):
    """TorchRL sampler of ``[B, M]`` segments that never cross an episode.

    ``storage`` indices come back as a ``[B, M]`` tensor (so the buffer returns a ``[B, M]`` tensordict)
    and ``info[mask_key]`` marks the steps inside the start's episode. Starts are uniform over stored
    steps (not over trajectories, unlike :class:`~torchrl.data.SliceSampler`). The episode index is
    rebuilt lazily after every ``extend``.

    Keep ``max_size`` large enough to hold all data: frames of an episode are ordered by storage
    position, which a wrapped-around circular storage breaks.

    Args:
        segment_length: ``M``.
        traj_key: per-frame trajectory id key (preferred).
        done_key: fallback episode-end key when ``traj_key`` is absent.
        mask_key: name of the validity entry.

    Example:
        >>> rb = make_replay_buffer(1000, segment_length=4, batch_size=8)
        >>> # rb.extend(rollout_td.reshape(-1)); seg = rb.sample()   # seg.shape == [8, 4]
    """

    def __init__(
        self,
        segment_length: int,
        *,
        traj_key: NestedKey = TRAJ_KEY,
        done_key: NestedKey = DONE_KEY,
        mask_key: NestedKey = SEGMENT_MASK_KEY,
    ):
        super().__init__()
        self.segment_length = segment_length
        self.traj_key = traj_key
        self.done_key = done_key
        self.mask_key = mask_key
        self._index: SegmentIndex | None = None

    def index(self, storage) -> SegmentIndex:
        """The (cached) segment index over the frames in ``storage``."""
        n = len(storage)
        if self._index is None or self._index.num_segments != n:
            data = storage.get(slice(0, n))  # a view for tensor storages: no copy of the other keys
            self._index = SegmentIndex(episode_ids(data, self.traj_key, self.done_key), self.segment_length)
        return self._index

    def extend(self, index: torch.Tensor) -> None:
        self._index = None

    def add(self, index: int) -> None:
        self._index = None

    def sample(self, storage, batch_size: int):
        if len(storage) == 0:
            raise RuntimeError("cannot sample segments from an empty storage")
        seg_index = self.index(storage)
        start = torch.randint(0, len(storage), (batch_size,), generator=self._rng)
        index, mask = seg_index.segments(start)
        return index, {self.mask_key: mask}

    def _empty(self):
        self._index = None

    def state_dict(self):
        return {}

    def load_state_dict(self, state_dict):
        self._index = None

    def dumps(self, path):
        return None

    def loads(self, path):
        self._index = None

    def __repr__(self):
        return f"{type(self).__name__}(segment_length={self.segment_length}, traj_key={self.traj_key!r})"


def make_replay_buffer(
    max_size: int,
    *,
    segment_length: int = 10,
    batch_size: int = 256,
    traj_key: NestedKey = TRAJ_KEY,
    done_key: NestedKey = DONE_KEY,
    storage=None,
) -> TensorDictReplayBuffer:
    """A :class:`~torchrl.data.TensorDictReplayBuffer` of transitions sampling ``[batch_size, M]`` segments.

    Args:
        max_size: storage capacity in frames (keep it above the total data: nothing is evicted in CaDM).
        segment_length: ``M``, the number of future steps per segment.
        batch_size: number of segments per ``rb.sample()``.
        traj_key: trajectory-id key (TorchRL collectors write ``("collector", "traj_ids")``).
        done_key: fallback episode-end key.
        storage: a TorchRL storage (default ``LazyTensorStorage(max_size)``).

    Example:
        >>> rb = make_replay_buffer(10_000, segment_length=10, batch_size=256)
        >>> rb.sampler.segment_length
        10
    """
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(max_size) if storage is None else storage,
        sampler=SegmentSampler(segment_length, traj_key=traj_key, done_key=done_key),
        batch_size=batch_size,
    )
