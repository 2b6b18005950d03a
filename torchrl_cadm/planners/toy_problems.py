"""Tiny known-answer problems for planner tests, examples and docs (no simulator needed).

``PointMass`` is a task whose optimum is known in closed form; ``LinearModel`` is an exact
(optionally ensembled, optionally context-shifted) integrator model for it.
"""

from __future__ import annotations

import torch

__all__ = ["PointMass", "LinearModel"]


class PointMass:
    """Reach ``target`` with a single integrator: ``s' = s + dt * a``, reward ``-|s' - target|^2 - c |a|^2``.

    Args:
        dim: state and action size.
        target: goal position (scalar or ``[dim]``).
        action_cost: ``c``.
        bound: actions in ``[-bound, bound]``.
        discrete: one-hot actions ``[left, right]`` (``dim == 1`` only, ``action_dim = 2``).
        done_radius: ``done`` when any coordinate leaves ``[-done_radius, done_radius]`` (``None``: never).

    Example:
        >>> task = PointMass(2, target=0.5)
        >>> task.reward(torch.zeros(2), torch.zeros(2), torch.full((2,), 0.5)).item()
        -0.0
    """

    obs_dim: int
    action_dim: int

    def __init__(self, dim: int = 1, target=0.0, action_cost: float = 0.0, bound: float = 1.0,
                 discrete: bool = False, done_radius: float | None = None):
        if discrete and dim != 1:
            raise ValueError("discrete PointMass supports dim=1 only")
        self.obs_dim = dim
        self.discrete = discrete
        self.action_dim = 2 if discrete else dim
        self.action_low, self.action_high = (None, None) if discrete else (-bound, bound)
        self.bound = bound
        self.target = torch.as_tensor(target, dtype=torch.float32)
        self.action_cost = action_cost
        self.done_radius = done_radius

    def reward(self, obs, action, next_obs):
        cost = (next_obs - self.target.to(next_obs)).pow(2).sum(-1)
        return -cost - self.action_cost * action.pow(2).sum(-1)

    def done(self, next_obs):
        if self.done_radius is None:
            return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)
        return next_obs.abs().amax(-1) > self.done_radius


class LinearModel(torch.nn.Module):
    """Exact model of :class:`PointMass`: ``s' = s + dt * a (+ context[..., :dim])``.

    Member ``e`` adds ``member_offset * e`` to every coordinate (``0`` by default: all members
    agree). Discrete one-hot actions ``[left, right]`` move by ``dt * bound * (right - left)``.

    Args:
        dim: state size.
        ensemble_size: ``E``.
        context_dim: ``0`` (no context) or ``>= dim``: the context's first ``dim`` entries are added.
        dt: step length.
        member_offset: per-member bias.
        discrete: actions are one-hot ``[left, right]``.
        bound: move per unit action in discrete mode.
    """

    def __init__(self, dim: int = 1, ensemble_size: int = 1, context_dim: int = 0, dt: float = 1.0,
                 member_offset: float = 0.0, discrete: bool = False, bound: float = 1.0):
        super().__init__()
        self.dim, self.ensemble_size, self.context_dim, self.dt = dim, ensemble_size, context_dim, dt
        self.discrete, self.bound = discrete, bound
        self.register_buffer("offset", member_offset * torch.arange(ensemble_size, dtype=torch.float32))
        self.probabilistic = False

    def predict(self, obs, action, context=None, sample=True):
        move = self.bound * (action[..., 1:2] - action[..., 0:1]) if self.discrete else action
        shape = (self.ensemble_size,) + (1,) * (obs.dim() - 1)
        out = obs + self.dt * move + self.offset.view(shape)
        if self.context_dim and context is not None:
            out = out + context[..., : self.dim]
        return out
