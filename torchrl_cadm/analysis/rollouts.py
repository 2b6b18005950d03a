"""Open-loop imagined rollouts of a world model under the real actions, next to the real trajectory.

:func:`open_loop` rolls every ensemble member from a real state under a given action sequence, the context held
fixed over the horizon as the planner holds it (the encoder reads the history at the start state only), through
the planners' model hooks (:mod:`torchrl_cadm.planners.model_api`: ``predict``, or ``init_rollout_state`` /
``rollout_step`` for stateful models). :func:`compare_rollout` does it for one stored episode and returns the
real and imagined states with the error per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_cadm.analysis.collect import select_episodes
from torchrl_cadm.data.buffer import HISTORY_KEYS, encoder_context
from torchrl_cadm.data.segments import TRAJ_KEY, episode_ids
from torchrl_cadm.planners import model_api


def model_device(module) -> torch.device:
    """The device of ``module``'s first parameter (CPU for a module without any)."""
    param = next(iter(module.parameters()), None) if hasattr(module, "parameters") else None
    return torch.device("cpu") if param is None else param.device


def history_context(encoder, data: TensorDictBase, history_keys=HISTORY_KEYS) -> torch.Tensor | None:
    """Member-leading context ``[E, *B, ctx]`` of the steps of ``data`` (``None`` without encoder; the oracle
    ``PhysicsContext`` reads the physics entries instead of the history)."""
    return None if encoder is None else encoder_context(encoder, data, history_keys)


@torch.no_grad()
def open_loop(model, obs: torch.Tensor, actions: torch.Tensor, context: torch.Tensor | None = None, *,
              sample: bool = False) -> torch.Tensor:
    """Imagined states ``[E, B, H, obs_dim]`` (``s_{t+1} .. s_{t+H}``) of every member from ``obs`` under ``actions``.

    Args:
        model: a dynamics model (``predict``; optional ``init_rollout_state`` / ``rollout_step``).
        obs: ``[B, obs_dim]`` real start states.
        actions: ``[B, H, act_dim]`` the actions taken from there.
        context: member-leading ``[E|1, B, ctx]`` (held fixed over the horizon), or ``None``.
        sample: sample probabilistic members (default: their mean).

    Example:
        >>> class Drift:  # s' = s + a
        ...     ensemble_size = 2
        ...     def predict(self, s, a, context=None, sample=True):
        ...         return s + a
        >>> out = open_loop(Drift(), torch.zeros(1, 1), torch.ones(1, 3, 1))
        >>> out.shape, out[0, 0, :, 0].tolist()
        (torch.Size([2, 1, 3, 1]), [1.0, 2.0, 3.0])
    """
    if obs.dim() != 2 or actions.dim() != 3 or actions.shape[0] != obs.shape[0]:
        raise ValueError(f"expected obs [B, D] and actions [B, H, A], got {tuple(obs.shape)}, {tuple(actions.shape)}")
    members = model_api.ensemble_size(model)
    state = model_api.init_rollout_state(model, context, (members, obs.shape[0]))
    current = obs.unsqueeze(0).expand(members, *obs.shape)
    actions = actions.to(obs.dtype)
    out = []
    for h in range(actions.shape[1]):
        act = actions[:, h].unsqueeze(0).expand(members, *actions[:, h].shape)
        current, state = model_api.rollout_step(model, current, act, context, state, sample=sample)
        out.append(current)
    return torch.stack(out, dim=2)


@dataclass
class RolloutComparison:
    """A real trajectory and the model's open-loop imagination of it.

    Attributes:
        true: ``[H + 1, obs_dim]`` real states ``s_t .. s_{t+H}``.
        predicted: ``[E, H + 1, obs_dim]`` imagined states per member (row 0 is the real ``s_t``).
        error: ``[H]`` MSE over state dims of the member-mean prediction at each step ``t+1 .. t+H``.
        episode: the episode id; start: the start step inside the episode.
        physics: the episode's parameters.
    """

    true: torch.Tensor
    predicted: torch.Tensor
    error: torch.Tensor
    episode: int
    start: int
    physics: dict[str, list]

    def as_dict(self) -> dict:
        """JSON-ready summary (errors per step, episode, start, physics)."""
        return {"episode": self.episode, "start": self.start, "physics": self.physics, "horizon": len(self.error),
                "error_per_step": self.error.tolist()}  # fmt: skip


@torch.no_grad()
def compare_rollout(
    model,
    data: TensorDictBase,
    encoder=None,
    *,
    episode: int | None = None,
    start: int | None = None,
    horizon: int | None = None,
    sample: bool = False,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    next_observation_key: NestedKey = ("next", "observation"),
    history_keys: tuple[NestedKey, ...] = HISTORY_KEYS,
    physics_key: str = "physics",
    traj_key: NestedKey = TRAJ_KEY,
) -> RolloutComparison:
    """Roll ``model`` open loop from step ``start`` of one stored episode under its real actions.

    Args:
        model: the world model.
        data: flat transitions in time order inside each episode (e.g. from
            :func:`~torchrl_cadm.analysis.collect.collect_transitions`).
        encoder: the model's context encoder (its context of the history at ``start`` is held fixed), or ``None``.
        episode: the episode id (default: the first one).
        start: start step inside the episode (default: the encoder's history length, so its history is full,
            capped to the episode).
        horizon: imagined steps (default: to the end of the episode).
        sample: sample probabilistic members.
        observation_key, action_key, next_observation_key, history_keys, physics_key, traj_key: keys.

    Example:
        >>> from torchrl_cadm.analysis.collect import collect_transitions
        >>> from torchrl_cadm.modules import CaDMWorldModel
        >>> data = collect_transitions("pendulum", num_episodes=1, steps=6, history_length=0)
        >>> cmp = compare_rollout(CaDMWorldModel("pendulum", hidden=(8,)), data, horizon=4)
        >>> cmp.true.shape, cmp.predicted.shape, cmp.error.shape
        (torch.Size([5, 3]), torch.Size([1, 5, 3]), torch.Size([4]))
    """
    ids = episode_ids(data.reshape(-1), traj_key)
    episode = int(ids[0]) if episode is None else int(episode)
    ep = select_episodes(data.reshape(-1), [episode], traj_key)
    n = ep.shape[0]
    if n == 0:
        raise ValueError(f"no episode {episode}; the data holds {ids.unique().tolist()[:20]}")
    if start is None:
        start = min(int(getattr(encoder, "history_length", 0)) if encoder is not None else 0, n - 1)
    if not 0 <= start < n:
        raise ValueError(f"start must be in [0, {n}) for episode {episode} of {n} steps, got {start}")
    horizon = n - start if horizon is None else int(horizon)
    if not 1 <= horizon <= n - start:
        raise ValueError(f"horizon must be in [1, {n - start}] from step {start} of a {n}-step episode, got {horizon}")
    device = model_device(model)
    ep = ep.to(device)
    obs = ep.get(observation_key)
    s0 = obs[start : start + 1]
    actions = ep.get(action_key)[start : start + horizon].unsqueeze(0)
    context = None
    if encoder is not None:
        context = history_context(encoder, ep[start : start + 1], history_keys)
    pred = open_loop(model, s0, actions, context, sample=sample)[:, 0]  # [E, H, D]
    true = torch.cat([s0, ep.get(next_observation_key)[start : start + horizon]])
    predicted = torch.cat([s0.unsqueeze(0).expand(pred.shape[0], 1, -1), pred], dim=1)
    error = (pred.mean(0) - true[1:]).pow(2).mean(-1)
    phys = ep.get(physics_key)
    physics = {k: phys.get(k)[start].tolist() for k in phys.keys()}
    return RolloutComparison(true.cpu(), predicted.cpu(), error.cpu(), episode, start, physics)


__all__ = ["RolloutComparison", "compare_rollout", "history_context", "model_device", "open_loop"]
