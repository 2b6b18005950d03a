"""CartPole (force, pole length) and Pendulum (mass, length) as :class:`~torchrl_cadm.envs.task.Task` s.

The simulators are those of :mod:`torchrl_cadm.envs.classic.sims`, wrapped in TorchRL's ``GymWrapper``; the physics
parameters are the envs' attributes, in absolute units. CartPole has two discrete actions (one-hot in TorchRL); its
torch ``reward`` / ``done`` test the thresholds on the float32 observation, as the env does, so they equal the
env's exactly. Pendulum's torch reward is the env's cost on the current state.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch
from torchrl.envs import GymWrapper

from torchrl_cadm.envs.classic.sims import (
    CARTPOLE_THETA_LIMIT,
    CARTPOLE_X_LIMIT,
    RandomCartPoleEnv,
    RandomPendulumEnv,
)
from torchrl_cadm.envs.presets import TASK_PRESETS
from torchrl_cadm.envs.task import Task, host_device, register_task


class _ClassicTask(Task):
    """Shared parts of the classic-control tasks (a gymnasium env with physics as attributes)."""

    env_class: type
    attributes: dict[str, str]  # parameter name -> env attribute

    def make_base_env(self, device="cpu"):
        return GymWrapper(self.env_class(), device=host_device(device))

    def get_physics(self, base_env) -> dict[str, np.ndarray]:
        env = base_env._env.unwrapped
        return {name: np.asarray(getattr(env, attr), dtype=np.float32) for name, attr in self.attributes.items()}

    def set_physics(self, base_env, params: Mapping[str, np.ndarray]) -> None:
        self.check_parameters(params)
        env = base_env._env.unwrapped
        for name, value in params.items():
            setattr(env, self.attributes[name], float(value))
        self._after_set(env)

    def _after_set(self, env) -> None:
        pass


@register_task
class CartPoleTask(_ClassicTask):
    """CartPole with randomized push force and pole half-length (masspole fixed at 0.1).

    Example:
        >>> task = CartPoleTask()
        >>> task.reward(torch.zeros(4), torch.tensor([1.0, 0.0]), torch.tensor([0.0, 0.0, 0.3, 0.0]))
        tensor(0.)
    """

    name = "cartpole"
    parameter_names = ("force", "length")
    obs_dim = 4
    action_dim = 2
    discrete = True
    action_low = None
    action_high = None
    episode_length = TASK_PRESETS["cartpole"]["episode_length"]
    env_class = RandomCartPoleEnv
    attributes = {"force": "force_mag", "length": "length"}

    def _after_set(self, env) -> None:
        env.polemass_length = env.masspole * env.length

    def done(self, next_obs: torch.Tensor) -> torch.Tensor:
        return (next_obs[..., 0].abs() > CARTPOLE_X_LIMIT) | (next_obs[..., 2].abs() > CARTPOLE_THETA_LIMIT)

    def reward(self, obs, action, next_obs):
        return (~self.done(next_obs)).to(next_obs.dtype)


@register_task
class PendulumTask(_ClassicTask):
    """Pendulum with randomized mass and length; actions in ``[-1, 1]`` scaled to torques in ``[-2, 2]``.

    Example:
        >>> task = PendulumTask()
        >>> task.reward(torch.tensor([1.0, 0.0, 0.0]), torch.tensor([1.0]), torch.zeros(3))
        tensor(-0.0010)
    """

    name = "pendulum"
    parameter_names = ("mass", "length")
    obs_dim = 3
    action_dim = 1
    action_low = -1.0
    action_high = 1.0
    episode_length = TASK_PRESETS["pendulum"]["episode_length"]
    env_class = RandomPendulumEnv
    attributes = {"mass": "m", "length": "l"}

    def reward(self, obs, action, next_obs):
        theta = torch.atan2(obs[..., 1], obs[..., 0])
        a = action[..., 0].clamp(-1.0, 1.0)
        return -(theta**2 + 0.1 * obs[..., 2] ** 2 + 0.001 * a**2)
