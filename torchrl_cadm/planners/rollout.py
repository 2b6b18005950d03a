"""The imagined-rollout core every planner shares: candidate action sequences in, returns out.

Layout. For ``B`` real envs, ``N`` candidate sequences, ``P`` particles and ``E`` ensemble
members, the imagined rows are kept member-leading as ``[E, B, N, J, obs_dim]`` with
``J = P // E``: row ``(e, b, n, j)`` is particle ``p = j * E + e`` of candidate ``n`` of env
``b``, so particle ``p`` goes through member ``p % E`` (TS-infinity). The context of env ``b``
for member ``e`` is laid out once per plan as ``[E, B, 1, 1, ctx]`` and broadcast by the model,
so it stays with its env and its member for every step, candidate, particle and iteration.

TS-1 re-draws the member of every particle at each step by permuting the ``P`` particles of
each (env, candidate) pair before the step (a balanced re-draw: each member still gets ``J``
particles, so every step stays one batched pass per layer).

Returns are the mean over particles of the undiscounted sum of rewards; a particle's rewards
after its first predicted ``done`` are dropped (the reward of the ``done`` step itself counts),
and non-finite returns rank last.
"""

from __future__ import annotations

import functools

import torch

from torchrl_cadm.modules.planning_step import folded_step
from torchrl_cadm.planners import model_api

__all__ = ["PROPAGATIONS", "member_context", "particle_layout", "imagined_returns"]

PROPAGATIONS = ("ts_inf", "ts_1")


def check_propagation(propagation: str) -> str:
    if propagation not in PROPAGATIONS:
        raise ValueError(f"unknown propagation {propagation!r}; valid choices: {', '.join(PROPAGATIONS)}")
    return propagation


def particle_layout(num_particles: int, ensemble_size: int) -> int:
    """Particles per member ``J = P // E``; ``P`` must be a positive multiple of ``E``.

    Example:
        >>> particle_layout(20, 5)
        4
    """
    if num_particles < 1 or num_particles % ensemble_size:
        raise ValueError(
            f"num_particles ({num_particles}) must be a positive multiple of the ensemble size ({ensemble_size})"
        )
    return num_particles // ensemble_size


def member_context(context: torch.Tensor | None, ensemble_size: int, batch: int) -> torch.Tensor | None:
    """Lay out a per-env context as ``[E, B, 1, 1, ctx]`` (a view, no copy).

    Args:
        context: ``[B, ctx]`` (one context per env, shared by all members), ``[B, E, ctx]`` (one per
            member: each member's own encoder output) or ``None``.
        ensemble_size: ``E``.
        batch: ``B``.

    Example:
        >>> c = torch.arange(6.).view(3, 2, 1)          # 3 envs, 2 members
        >>> member_context(c, 2, 3)[1, 2].flatten()      # member 1 of env 2
        tensor([5.])
    """
    if context is None:
        return None
    if context.dim() == 2 and context.shape[0] == batch:
        out = context.expand(ensemble_size, *context.shape)
    elif context.dim() == 3 and context.shape[:2] == (batch, ensemble_size):
        out = context.transpose(0, 1)
    else:
        raise ValueError(
            f"context must have shape [B, ctx] or [B, E, ctx] with B={batch}, E={ensemble_size}; "
            f"got {tuple(context.shape)}"
        )
    return out[:, :, None, None, :]


def may_terminate(task) -> bool:
    """Whether ``task.done`` can ever be True (False for tasks keeping the never-done default of ``Task``)."""
    from torchrl_cadm.envs.task import Task

    done = getattr(type(task), "done", None)
    return done is not None and done is not Task.done


def _redraw_members(x: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """Permute the particles of ``x [E, B, N, J, *f]`` with ``perm [B, N, P]`` (TS-1 re-draw)."""
    e, b, n, j = x.shape[:4]
    flat = x.movedim(3, 1).reshape(e * j, b, n, *x.shape[4:])  # particle index p = e * J + j'
    idx = perm.permute(2, 0, 1).reshape(e * j, b, n, *([1] * (x.dim() - 4))).expand_as(flat)
    return flat.gather(0, idx).reshape(e, j, b, n, *x.shape[4:]).movedim(1, 3)


@torch.no_grad()
def imagined_returns(
    model,
    task,
    obs: torch.Tensor,
    actions: torch.Tensor,
    context: torch.Tensor | None = None,
    *,
    num_particles: int = 1,
    propagation: str = "ts_inf",
    sample: bool = True,
    generator: torch.Generator | None = None,
    step=None,
    compile: bool = False,
) -> torch.Tensor:
    """Particle-mean returns of candidate action sequences under ``model``.

    Args:
        model: dynamics model with ``predict`` (see :mod:`torchrl_cadm.planners.model_api`).
        task: gives batched ``reward(obs, action, next_obs)`` and ``done(next_obs)``.
        obs: ``[B, obs_dim]`` real start observations.
        actions: ``[B, N, H, act_dim]`` candidate sequences.
        context: ``[E, B, 1, 1, ctx]`` member-leading context (see :func:`member_context`) or ``None``.
        num_particles: ``P``, a multiple of the ensemble size.
        propagation: ``"ts_inf"`` (particle keeps its member) or ``"ts_1"`` (re-drawn each step).
        sample: sample probabilistic members (``False``: use their means).
        generator: RNG for the TS-1 re-draws.
        step: ``model.planning_step(context, sample)`` built for this very ``context`` and ``sample`` (a planner
            builds it once per plan and passes it to every iteration); ``None``: built here when the model has it.
        compile: run the whole imagined trajectory of a :class:`~torchrl_cadm.modules.planning_step.PlanningStep`
            as one ``torch.compile``-d function (the per-op overhead of the horizon loop goes; each new shape
            compiles once, tens of seconds on a CPU).

    Returns:
        ``[B, N]`` returns (mean over particles); ``-inf`` where non-finite.

    Example:
        >>> class Integrator:
        ...     ensemble_size = 1
        ...     def predict(self, obs, action, context=None, sample=True):
        ...         return obs + action
        >>> class Reach:
        ...     def reward(self, obs, action, next_obs): return -next_obs.pow(2).sum(-1)
        ...     def done(self, next_obs): return torch.zeros(next_obs.shape[:-1], dtype=torch.bool)
        >>> acts = torch.tensor([[[[-1.0]], [[0.0]]]])    # B=1, N=2, H=1, A=1
        >>> imagined_returns(Integrator(), Reach(), torch.ones(1, 1), acts)
        tensor([[ 0., -1.]])
    """
    check_propagation(propagation)
    e = model_api.ensemble_size(model)
    j = particle_layout(num_particles, e)
    b, n, h, _ = actions.shape
    rows = (e, b, n, j)
    state_obs = obs[None, :, None, None, :].expand(*rows, obs.shape[-1])
    model_state = model_api.init_rollout_state(model, context, rows)
    if propagation == "ts_1" and model_state is not None:
        raise ValueError("propagation 'ts_1' needs a stateless model; use 'ts_inf' for stateful models")
    steps = actions.movedim(2, 0)[:, None, :, :, None, :]  # [H, 1, B, N, 1, A] view
    if model_state is None and (propagation == "ts_inf" or e == 1):
        fast_step = step if step is not None else model_api.planning_step(model, context, sample=sample)
        if fast_step is not None:
            if compile and hasattr(fast_step, "spec"):
                total = _compiled_folded_returns()(fast_step.spec, fast_step.params_for(b), state_obs, steps)
            else:
                total = _returns_of_trajectory(fast_step, task, state_obs, steps)
            returns = total.mean(dim=(0, 3))
            return torch.where(torch.isfinite(returns), returns, torch.full_like(returns, -float("inf")))
    total = torch.zeros(rows, dtype=obs.dtype, device=obs.device)
    ended = torch.zeros(rows, dtype=torch.bool, device=obs.device) if may_terminate(task) else None
    for t in range(h):
        if propagation == "ts_1" and e > 1:
            perm = torch.rand(b, n, num_particles, device=obs.device, generator=generator).argsort(-1)
            state_obs = _redraw_members(state_obs, perm)
            total = _redraw_members(total.unsqueeze(-1), perm).squeeze(-1)
            if ended is not None:
                ended = _redraw_members(ended.unsqueeze(-1), perm).squeeze(-1)
        act = steps[t].expand(*rows, actions.shape[-1])
        next_obs, model_state = model_api.rollout_step(model, state_obs, act, context, model_state, sample=sample)
        reward = task.reward(state_obs, act, next_obs)
        if ended is not None:
            reward = reward.masked_fill(ended, 0.0)
            ended = ended | task.done(next_obs)
        total.add_(reward)
        state_obs = next_obs
    returns = total.mean(dim=(0, 3))
    return torch.where(torch.isfinite(returns), returns, torch.full_like(returns, -float("inf")))


def _returns_of_trajectory(step, task, start: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """Per-row returns ``[E, B, N, J]`` of a stateless rollout: the states of all steps are imagined first and
    the rewards (and the first-``done`` mask) computed for the whole horizon at once, rather than in ``H`` small
    calls per step (a row keeps its member, so the states of a row form one trajectory)."""
    states = [start]
    for t in range(steps.shape[0]):
        states.append(step(states[-1], steps[t]))
    seq = torch.stack(states)  # [H + 1, E, B, N, J, obs_dim]
    obs, next_obs = seq[:-1], seq[1:]
    act = steps.expand(*obs.shape[:-1], steps.shape[-1])
    reward = task.reward(obs, act, next_obs)
    if may_terminate(task):
        done = task.done(next_obs)
        ended_before = (done.cumsum(0) - done.long()) > 0  # a done at an earlier step
        reward = reward.masked_fill(ended_before, 0.0)
    return reward.sum(0)


def _folded_returns(spec, params, start: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """:func:`_returns_of_trajectory` of a folded planning step, as a pure function of its spec and tensors."""
    return _returns_of_trajectory(functools.partial(folded_step, spec, params), spec.task, start, steps)


@functools.cache
def _compiled_folded_returns():
    """``torch.compile`` of :func:`_folded_returns`, created on first use (shapes are static: one compile each).

    Compiled with inductor's ``fallback_random`` (the noise of probabilistic members from torch's own RNG, as in
    eager mode: inductor's generated RNG was 1.6x slower for PE-TS on a CPU)."""
    import torch._inductor.config as inductor_config

    compiled = torch.compile(_folded_returns, dynamic=False)

    def run(*args):
        with inductor_config.patch(fallback_random=True):  # compiles (first call of a shape) happen in here
            return compiled(*args)

    return run
