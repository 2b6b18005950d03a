"""(context, physics) pairs: what a context encoder says about the episode it reads.

:func:`encode_contexts` applies an encoder to the stored history of every transition (one ``encode`` call per
chunk of rows); :func:`contexts_from_data` pairs those contexts with the episode's true physics;
:func:`collect_contexts` runs fresh episodes of one or more regimes first (random actions by default). The
result is a :class:`ContextSamples`, which :mod:`~torchrl_cadm.analysis.projection` embeds (PCA / t-SNE) and
probes (linear-probe R^2 of each physics parameter).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_cadm.analysis.collect import collect_transitions
from torchrl_cadm.data.buffer import HISTORY_KEYS, encoder_context
from torchrl_cadm.data.segments import TRAJ_KEY, episode_ids


@dataclass
class ContextSamples:
    """Contexts with the physics of the episode they come from.

    Attributes:
        context: ``[N, context_dim]`` encoder outputs.
        physics: ``{name: [N] or [N, p]}`` true parameters of each row's episode.
        episode: ``[N]`` episode id (unique across regimes after :meth:`cat`).
        regime_index: ``[N]`` index into ``regimes``.
        regimes: the regime names.
    """

    context: torch.Tensor
    physics: dict[str, torch.Tensor]
    episode: torch.Tensor
    regime_index: torch.Tensor
    regimes: tuple[str, ...]

    def __len__(self) -> int:
        return self.context.shape[0]

    @property
    def regime(self) -> list[str]:
        """The regime name of every row."""
        return [self.regimes[i] for i in self.regime_index.tolist()]

    def select(self, rows: torch.Tensor) -> ContextSamples:
        """The rows ``rows`` (a bool mask or indices)."""
        return ContextSamples(self.context[rows], {k: v[rows] for k, v in self.physics.items()}, self.episode[rows],
                              self.regime_index[rows], self.regimes)  # fmt: skip

    def of_regime(self, regime: str) -> ContextSamples:
        """The rows of one regime; a ``ValueError`` naming the held ones otherwise."""
        if regime not in self.regimes:
            raise ValueError(f"no samples of regime {regime!r}; these hold: {', '.join(self.regimes)}")
        return self.select(self.regime_index == self.regimes.index(regime))

    @classmethod
    def cat(cls, parts: Sequence[ContextSamples]) -> ContextSamples:
        """Join samples (regimes merged by name, episode ids offset so they stay distinct).

        Example:
            >>> a = ContextSamples(torch.zeros(2, 3), {"m": torch.ones(2)}, torch.tensor([0, 1]),
            ...                    torch.zeros(2, dtype=torch.long), ("train",))
            >>> b = ContextSamples.cat([a, a])
            >>> len(b), b.episode.tolist(), b.regimes
            (4, [0, 1, 2, 3], ('train',))
        """
        if not parts:
            raise ValueError("cat needs at least one ContextSamples")
        regimes = tuple(dict.fromkeys(r for p in parts for r in p.regimes))
        names = list(parts[0].physics)
        offset, episodes, regime_index = 0, [], []
        for p in parts:
            if list(p.physics) != names:
                raise ValueError(f"cannot join samples with physics {list(p.physics)} and {names}")
            episodes.append(p.episode - (int(p.episode.min()) if len(p) else 0) + offset)
            offset = int(episodes[-1].max()) + 1 if len(p) else offset
            remap = torch.tensor([regimes.index(r) for r in p.regimes], dtype=torch.long)
            regime_index.append(remap[p.regime_index])
        return cls(torch.cat([p.context for p in parts]),
                   {k: torch.cat([p.physics[k] for p in parts]) for k in names},
                   torch.cat(episodes), torch.cat(regime_index), regimes)  # fmt: skip


def physics_columns(physics: dict[str, torch.Tensor]) -> tuple[list[str], torch.Tensor]:
    """Physics as one ``[N, P]`` float matrix; vector parameters give one column each (``"crippled[2]"``).

    Example:
        >>> names, x = physics_columns({"mass": torch.ones(4), "crippled": torch.zeros(4, 2)})
        >>> names, tuple(x.shape)
        (['mass', 'crippled[0]', 'crippled[1]'], (4, 3))
    """
    names, cols = [], []
    for name, value in physics.items():
        value = value.reshape(value.shape[0], -1).float()
        if value.shape[1] == 1 and physics[name].dim() == 1:
            names.append(name)
        else:
            names += [f"{name}[{i}]" for i in range(value.shape[1])]
        cols.append(value)
    return names, torch.cat(cols, dim=1)


@torch.no_grad()
def encode_contexts(
    encoder,
    data: TensorDictBase,
    *,
    member: int | None = 0,
    batch_size: int = 4096,
    history_keys: tuple[NestedKey, ...] = HISTORY_KEYS,
) -> torch.Tensor:
    """The context of every row of ``data`` from its stored history: ``[N, context_dim]``.

    Args:
        encoder: a history encoder with ``encode(delta, action) -> [E, *B, ctx]`` (e.g.
            :class:`~torchrl_cadm.modules.ContextEncoder`).
        data: flat ``[N]`` tensordict with the history keys.
        member: which member's encoder for ensembles (``None``: the mean over members).
        batch_size: rows per ``encode`` call.
        history_keys: the delta, action and mask keys.

    Example:
        >>> from torchrl_cadm.modules import ContextEncoder
        >>> from tensordict import TensorDict
        >>> enc = ContextEncoder(obs_dim=3, action_dim=1, history_length=4, context_dim=2, ensemble_size=2)
        >>> td = TensorDict({("history", "observation_delta"): torch.randn(5, 4, 3),
        ...                  ("history", "action"): torch.randn(5, 4, 1)}, [5])
        >>> encode_contexts(enc, td, member=1).shape
        torch.Size([5, 2])
    """
    size = int(getattr(encoder, "ensemble_size", 1))
    if member is not None and not 0 <= member < size:
        raise ValueError(f"member must be None or in [0, {size}), got {member}")
    param = next(iter(encoder.parameters()), None)
    device = param.device if param is not None else torch.device("cpu")
    out = []
    for chunk in data.reshape(-1).split(batch_size):
        z = encoder_context(encoder, chunk.to(device), history_keys)  # [E, n, ctx]
        out.append((z.mean(0) if member is None else z[member]).cpu())
    return torch.cat(out)


def contexts_from_data(
    encoder,
    data: TensorDictBase,
    regime: str = "train",
    *,
    min_history: int = 1,
    member: int | None = 0,
    batch_size: int = 4096,
    history_keys: tuple[NestedKey, NestedKey, NestedKey] = HISTORY_KEYS,
    physics_key: str = "physics",
    traj_key: NestedKey = TRAJ_KEY,
) -> ContextSamples:
    """Pair the context of each row of ``data`` (rows with at least ``min_history`` real history slots) with
    its episode's physics.

    Args:
        encoder: as in :func:`encode_contexts`.
        data: flat ``[N]`` transitions with the history keys (delta, action, mask), ``(physics_key, name)``
            entries and episode ids (``traj_key``, else done flags).
        regime: the regime name recorded for these rows.
        min_history: rows whose history mask holds fewer real transitions are skipped (0 keeps every row;
            1, the default, drops each episode's first step, whose history is empty).
        member, batch_size: as in :func:`encode_contexts`.
        history_keys: delta, action and mask keys.
        physics_key: the physics sub-tensordict.
        traj_key: episode ids.

    Example:
        >>> from torchrl_cadm.analysis.collect import collect_transitions
        >>> from torchrl_cadm.modules import ContextEncoder
        >>> data = collect_transitions("pendulum", "train", num_episodes=2, steps=4, history_length=3)
        >>> s = contexts_from_data(ContextEncoder(3, 1, 3, context_dim=2), data, "train")
        >>> len(s), s.context.shape[1], sorted(s.physics)  # the first step of each episode is skipped
        (6, 2, ['length', 'mass'])
    """
    data = data.reshape(-1)
    keep = data.get(history_keys[2]).sum(-1) >= min_history
    data = data[keep]
    physics = data.get(physics_key)
    phys = {k: physics.get(k).float() for k in physics.keys()}
    context = encode_contexts(encoder, data, member=member, batch_size=batch_size, history_keys=history_keys)
    ids = episode_ids(data, traj_key)
    return ContextSamples(context, phys, ids, torch.zeros(len(ids), dtype=torch.long), (str(regime),))


def collect_contexts(
    encoder,
    task,
    regimes: Sequence[str] = ("train",),
    num_episodes: int = 10,
    *,
    steps: int | None = None,
    policy=None,
    seed: int = 0,
    min_history: int = 1,
    member: int | None = 0,
    num_envs: int | None = None,
) -> ContextSamples:
    """Run ``num_episodes`` fresh episodes per regime and return their (context, physics) pairs.

    Args:
        encoder: as in :func:`encode_contexts`; its ``history_length`` sets the env's K.
        task: a task name or :class:`~torchrl_cadm.envs.Task`.
        regimes: regime names.
        num_episodes, steps, policy, num_envs: see :func:`~torchrl_cadm.analysis.collect.collect_transitions`.
        seed: env seed of the first regime (regime ``i`` uses ``seed + 1000 * i``).
        min_history, member: see :func:`contexts_from_data`.

    Example:
        >>> from torchrl_cadm.modules import ContextEncoder
        >>> s = collect_contexts(ContextEncoder(3, 1, 3, context_dim=2), "pendulum", ("train", "extreme"),
        ...                      num_episodes=2, steps=4)
        >>> len(s), s.regimes, s.episode.unique().tolist()
        (12, ('train', 'extreme'), [0, 1, 2, 3])
    """
    parts = []
    for i, regime in enumerate(regimes):
        data = collect_transitions(task, regime, num_episodes, steps=steps, policy=policy, num_envs=num_envs,
                                   seed=seed + 1000 * i, history_length=int(encoder.history_length))  # fmt: skip
        parts.append(contexts_from_data(encoder, data, regime, min_history=min_history, member=member))
    return ContextSamples.cat(parts)


__all__ = ["ContextSamples", "collect_contexts", "contexts_from_data", "encode_contexts", "physics_columns"]
