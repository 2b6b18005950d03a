"""A synthetic hidden-parameter task and its data, generated directly as tensordicts (no simulator).

A damped point mass on a line: state ``s = (x, v)``, action ``a`` in ``[-1, 1]``, and an actuator gain
``g`` that is drawn once per episode and never observed::

    v' = v + dt * (-c * v + g * a)
    x' = x + dt * v'

The gain is identifiable from the history (``dv = dt (-c v + g a)`` and ``dx = dt v'``), so a context
encoder can recover it, while a context-free model can only predict with the average gain. Data comes
with the contract's keys: ``observation``, ``action``, ``("next", "observation")``, ``("next", "done")``,
``("collector", "traj_ids")``, ``("physics", "gain")`` and the history keys (right-aligned, newest last,
zeros and mask False before the episode's first transitions).
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDict

from torchrl_cadm.envs.task import Task


class DampedGainTask(Task):
    """:class:`~torchrl_cadm.envs.task.Task` view of the synthetic system (model side only, not registered)."""

    name = "synthetic_damped_gain"
    parameter_names = ("gain",)
    obs_dim = 2
    action_dim = 1
    discrete = False
    action_low, action_high = -1.0, 1.0
    episode_length = 50

    def make_base_env(self, device="cpu"):
        raise NotImplementedError("the synthetic task has no simulator; use damped_gain_data")

    def get_physics(self, base_env):
        raise NotImplementedError

    def set_physics(self, base_env, params):
        raise NotImplementedError

    def reward(self, obs, action, next_obs):
        return -next_obs[..., 0].abs()


def damped_gain_data(
    gains: Sequence[float] | torch.Tensor,
    *,
    episodes_per_gain: int = 4,
    episode_length: int = 50,
    history_length: int = 5,
    dt: float = 0.1,
    damping: float = 0.5,
    seed: int = 0,
    first_traj_id: int = 0,
) -> TensorDict:
    """Random-action episodes of the damped system, ``episodes_per_gain`` for each gain, flat ``[N]``.

    Args:
        gains: the hidden gains; each episode uses one of them.
        episodes_per_gain: episodes per gain value.
        episode_length: steps per episode.
        history_length: ``K`` of the history keys.
        dt: time step.
        damping: the (known, fixed) damping ``c``.
        seed: torch seed of the initial states and actions.
        first_traj_id: trajectory id of the first episode (to keep ids unique across datasets).

    Returns:
        a flat ``[num_episodes * episode_length]`` tensordict, episodes stored one after the other.

    Example:
        >>> td = damped_gain_data([0.5, 1.5], episodes_per_gain=2, episode_length=10)
        >>> td.shape, td["history", "observation_delta"].shape
        (torch.Size([40]), torch.Size([40, 5, 2]))
    """
    gen = torch.Generator().manual_seed(seed)
    g = torch.as_tensor(gains, dtype=torch.float32).repeat_interleave(episodes_per_gain)
    n_ep, T, K = g.numel(), episode_length, history_length
    states = torch.empty(n_ep, T + 1, 2)
    states[:, 0] = torch.randn(n_ep, 2, generator=gen) * torch.tensor([1.0, 0.5])
    actions = torch.rand(n_ep, T, 1, generator=gen) * 2 - 1
    for t in range(T):
        x, v = states[:, t, 0], states[:, t, 1]
        v_next = v + dt * (-damping * v + g * actions[:, t, 0])
        states[:, t + 1, 0] = x + dt * v_next
        states[:, t + 1, 1] = v_next
    delta = states[:, 1:] - states[:, :-1]
    # history at step t = transitions t-K .. t-1, right-aligned: pad K empty transitions in front
    pad_delta = torch.cat([torch.zeros(n_ep, K, 2), delta], 1)
    pad_action = torch.cat([torch.zeros(n_ep, K, 1), actions], 1)
    pad_mask = torch.cat([torch.zeros(n_ep, K, dtype=torch.bool), torch.ones(n_ep, T, dtype=torch.bool)], 1)
    window = torch.arange(T).unsqueeze(-1) + torch.arange(K)  # [T, K] padded positions
    done = torch.zeros(n_ep, T, 1, dtype=torch.bool)
    done[:, -1] = True
    data = TensorDict(
        {
            "observation": states[:, :-1],
            "action": actions,
            ("next", "observation"): states[:, 1:],
            ("next", "done"): done,
            ("collector", "traj_ids"): (torch.arange(n_ep) + first_traj_id).unsqueeze(-1).expand(n_ep, T),
            ("physics", "gain"): g.unsqueeze(-1).expand(n_ep, T),
            ("history", "observation_delta"): pad_delta[:, window],
            ("history", "action"): pad_action[:, window],
            ("history", "mask"): pad_mask[:, window],
        },
        batch_size=[n_ep, T],
    )
    return data.reshape(-1)


def damped_gain_episode(policy, gains: Sequence[float], *, steps: int = 40, history_length: int = 5,
                        dt: float = 0.1, damping: float = 0.5, seed: int = 0) -> torch.Tensor:
    """Closed loop on the damped system: one episode per gain, all stepped together, ``policy`` choosing each action
    from a tensordict with the contract's keys (observation, the history of the last ``history_length`` transitions,
    the true gain under ``("physics", "gain")`` for an oracle). Returns the ``[len(gains)]`` returns of
    :meth:`DampedGainTask.reward` (``-|x'|``: drive the mass to 0 and keep it there)."""
    gen = torch.Generator().manual_seed(seed)
    g = torch.as_tensor(gains, dtype=torch.float32)
    b, k = g.numel(), history_length
    state = torch.randn(b, 2, generator=gen) * torch.tensor([1.0, 0.3])
    deltas, actions, mask = torch.zeros(b, k, 2), torch.zeros(b, k, 1), torch.zeros(b, k, dtype=torch.bool)
    total = torch.zeros(b)
    for _ in range(steps):
        td = TensorDict({"observation": state, ("history", "observation_delta"): deltas, ("history", "action"): actions,
                         ("history", "mask"): mask, ("physics", "gain"): g}, [b])
        with torch.no_grad():
            action = policy(td)["action"].clamp(-1.0, 1.0)
        v_next = state[:, 1] + dt * (-damping * state[:, 1] + g * action[:, 0])
        next_state = torch.stack([state[:, 0] + dt * v_next, v_next], -1)
        total += DampedGainTask().reward(state, action, next_state)
        deltas = torch.cat([deltas[:, 1:], (next_state - state).unsqueeze(1)], 1)
        actions = torch.cat([actions[:, 1:], action.unsqueeze(1)], 1)
        mask = torch.cat([mask[:, 1:], torch.ones(b, 1, dtype=torch.bool)], 1)
        state = next_state
    return total
