"""What a planner needs from a dynamics model, with defaults for stateless models.

The planners only rely on the plain-tensor contract of ``docs/design.md``:

- ``model.predict(obs, action, context=None, sample=True) -> next_obs`` on member-leading
  tensors ``[E, *b, features]`` (the context broadcastable to ``[E, *b, ctx]``);
- ``model.ensemble_size`` (default 1) and ``model.context_dim`` (default 0);
- optionally ``model.init_rollout_state(context, batch_shape)`` and
  ``model.rollout_step(obs, action, context, state)`` for recurrent or adapted models;
- optionally ``model.planning_step(context, sample) -> step`` with ``step(obs, action) -> next_obs``:
  ``predict`` for a context held fixed over one plan, with the per-plan constants precomputed
  (stateless models only; the planners build one per plan).

The helpers below call the model's own hooks when it has them and fall back to the stateless
defaults otherwise, so a planner never needs to know which kind of model it drives.
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["ensemble_size", "context_dim", "init_rollout_state", "planning_step", "rollout_step"]


def ensemble_size(model) -> int:
    """Number of ensemble members of ``model`` (1 when the attribute is absent).

    Example:
        >>> class M: ensemble_size = 5
        >>> ensemble_size(M())
        5
    """
    return int(getattr(model, "ensemble_size", 1))


def context_dim(model) -> int:
    """Size of the context vector ``model`` consumes (0 when the attribute is absent)."""
    return int(getattr(model, "context_dim", 0) or 0)


def init_rollout_state(model, context: torch.Tensor | None, batch_shape: torch.Size | tuple) -> Any:
    """Initial rollout state of ``model`` for imagined rows of shape ``batch_shape``.

    Args:
        model: the dynamics model.
        context: member-leading context ``[E, B, 1, 1, ctx]`` (or ``None``).
        batch_shape: member-leading row shape, ``(E, B, N, P // E)`` in the planners.

    Returns:
        whatever ``model.init_rollout_state`` returns, or ``None`` for stateless models.

    Example:
        >>> init_rollout_state(object(), None, (1, 2, 3, 1)) is None
        True
    """
    hook = getattr(model, "init_rollout_state", None)
    if hook is None:
        return None
    return hook(context, tuple(batch_shape))


def planning_step(model, context: torch.Tensor | None, *, sample: bool = True):
    """The model's per-plan step function ``step(obs, action) -> next_obs``, or ``None`` if it has none.

    Example:
        >>> planning_step(object(), None) is None
        True
    """
    hook = getattr(model, "planning_step", None)
    if hook is None:
        return None
    return hook(context, sample=sample)


def rollout_step(model, obs, action, context, state, *, sample: bool = True):
    """One imagined step: ``(next_obs, next_state)``.

    Uses ``model.rollout_step`` when the model defines it, else ``model.predict`` with the
    state passed through unchanged.

    Args:
        model: the dynamics model.
        obs: ``[E, *b, obs_dim]`` raw observations.
        action: ``[E, *b, act_dim]`` actions (may be an expanded view).
        context: context broadcastable to ``[E, *b, ctx]``, or ``None``.
        state: the rollout state (``None`` for stateless models).
        sample: draw from probabilistic members (``False``: their mean).

    Example:
        >>> class Shift:
        ...     def predict(self, obs, action, context=None, sample=True):
        ...         return obs + action
        >>> o = torch.zeros(1, 2, 3); a = torch.ones(1, 2, 3)
        >>> rollout_step(Shift(), o, a, None, None)[0].sum().item()
        6.0
    """
    hook = getattr(model, "rollout_step", None)
    if hook is None:
        return model.predict(obs, action, context, sample=sample), state
    return hook(obs, action, context, state)
