"""dm_control suite tasks with randomized mass and damping: ``dmc_cheetah_run`` and ``dmc_walker_walk``.

An extension none of the original codebases have. The simulator is
:class:`~torchrl_cadm.envs.dmc.sims.FlatDMControlEnv` (the suite's observations as one float32 vector).
``mass`` multiplies every ``body_mass`` and ``damping`` every ``dof_damping`` of the nominal model, as for
HalfCheetah, with the parameter sets of :data:`~torchrl_cadm.envs.presets.DMC_PRESETS` (the HalfCheetah sets:
same spirit, same numbers).

Rewards are dm_control's own. They depend on the torso subtree's centre-of-mass velocity, which
is not part of the observation, so the torch :meth:`~DMCTask.reward` is an **approximation** that
uses the root joint's x-velocity instead (``reward_is_exact = False``); every other term is exact.

Example:
    >>> from torchrl_cadm.envs.dmc import DMCCheetahRunTask
    >>> task = DMCCheetahRunTask()
    >>> env = task.make_base_env()
    >>> env.observation_spec["observation"].shape
    torch.Size([17])
    >>> task.set_physics(env, {"mass": 0.2, "damping": 1.8})
    >>> {k: round(float(v), 6) for k, v in task.get_physics(env).items()}
    {'mass': 0.2, 'damping': 1.8}
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchrl_cadm.envs.dmc.sims import FlatDMControlEnv
from torchrl_cadm.envs.mujoco.tasks import MassDampingTask, MujocoTask
from torchrl_cadm.envs.presets import DMC_PRESETS
from torchrl_cadm.envs.steppers import with_task_unstable
from torchrl_cadm.envs.task import check_regime, host_device, register_task


def _linear_tolerance_above(x: torch.Tensor, lower: float, margin: float, value_at_margin: float) -> torch.Tensor:
    """dm_control ``rewards.tolerance(x, bounds=(lower, inf), margin, sigmoid='linear')``."""
    d = (lower - x).clamp_min(0.0) / margin * (1.0 - value_at_margin)
    return torch.where(d < 1.0, 1.0 - d, torch.zeros_like(d))


def _gaussian_tolerance_above(x: torch.Tensor, lower: float, margin: float, value_at_margin: float = 0.1):
    """dm_control ``rewards.tolerance(x, bounds=(lower, inf), margin, sigmoid='gaussian')``."""
    scale = math.sqrt(-2.0 * math.log(value_at_margin))
    d = (lower - x).clamp_min(0.0) / margin
    return torch.exp(-0.5 * (d * scale) ** 2)


class DMCTask(MassDampingTask):
    """A dm_control suite task with mass and damping multipliers.

    Subclasses set ``domain``, ``task``, ``obs_dim``, ``action_dim`` and ``speed_index`` (the
    observation entry used in place of the torso subtree's x-velocity) and implement
    :meth:`reward_from_speed`.
    """

    domain: str
    task: str
    speed_index: int
    reward_is_exact = False
    fusable = True

    def regime_corners(self, regime: str) -> list[dict[str, list]]:
        return DMC_PRESETS[self.name]["regimes"][check_regime(regime)]

    def make_base_env(self, device: str | torch.device = "cpu"):
        return FlatDMControlEnv(self.domain, self.task, device=host_device(device))

    def make_gym_env(self, **kwargs):
        raise ValueError(f"{self.name!r} is a dm_control task and has no gymnasium env; use make_base_env")

    def make_stepper(self, handles, sims):
        """A :class:`~torchrl_cadm.envs.dmc.steppers.DMCDirectStepper` for the suite tasks it knows, else a
        :class:`~torchrl_cadm.envs.dmc.steppers.DMCLoopStepper`."""
        from torchrl_cadm.envs.dmc.steppers import DMCDirectStepper, DMCLoopStepper  # loads dm_control's suite

        stepper = DMCDirectStepper if DMCDirectStepper.supports(handles) else DMCLoopStepper
        return with_task_unstable(stepper(handles), self, handles, MujocoTask.unstable)

    def _sim(self, base_env):
        env = base_env
        while not isinstance(env, FlatDMControlEnv):
            if not hasattr(env, "base_env"):
                raise ValueError(f"{type(base_env).__name__} does not contain a FlatDMControlEnv")
            env = env.base_env
        return env

    def np_random(self, base_env) -> np.random.Generator:
        """A ``Generator`` sharing the bit stream of the suite task's ``RandomState`` (reseeded by ``set_seed``)."""
        sim = self._sim(base_env)
        state = sim._env.task.random
        if sim._shared_rng is None or sim._shared_rng[0] is not state:
            sim._shared_rng = (state, np.random.Generator(state._bit_generator))
        return sim._shared_rng[1]

    def reward(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """Approximate dm_control reward: the root x-velocity stands in for the subtree COM velocity."""
        return self.reward_from_speed(next_obs, next_obs[..., self.speed_index])

    def reward_from_speed(self, next_obs: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        """dm_control's reward given the next observation and the torso subtree x-velocity ``speed``."""
        raise NotImplementedError


@register_task
class DMCCheetahRunTask(DMCTask):
    """dm_control cheetah-run: obs ``[qpos[1:] (8), qvel (9)]``, reward ``clip(speed / 10, 0, 1)``.

    Example:
        >>> DMCCheetahRunTask().obs_dim
        17
    """

    name = "dmc_cheetah_run"
    domain, task = "cheetah", "run"
    obs_dim, action_dim = 17, 6
    episode_length = DMC_PRESETS["dmc_cheetah_run"]["episode_length"]
    speed_index = 8  # qvel of the root x slide
    run_speed = 10.0

    def reward_from_speed(self, next_obs: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        return _linear_tolerance_above(speed, self.run_speed, self.run_speed, 0.0)


@register_task
class DMCWalkerWalkTask(DMCTask):
    """dm_control walker-walk: obs ``[orientations (14), height (1), qvel (9)]``.

    Reward ``stand * (5 move + 1) / 6`` with ``stand = (3 tol(height) + (1 + upright) / 2) / 4``;
    ``upright`` (the torso's ``xmat zz``) equals its ``xx`` (``obs[0]``) for this planar body.

    Example:
        >>> DMCWalkerWalkTask().obs_dim
        24
    """

    name = "dmc_walker_walk"
    domain, task = "walker", "walk"
    obs_dim, action_dim = 24, 6
    episode_length = DMC_PRESETS["dmc_walker_walk"]["episode_length"]
    upright_index, height_index = 0, 14
    speed_index = 16  # qvel of the root x slide (qvel order: rootz, rootx, rooty, ...)
    stand_height, walk_speed = 1.2, 1.0

    def reward_from_speed(self, next_obs: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        standing = _gaussian_tolerance_above(next_obs[..., self.height_index], self.stand_height, self.stand_height / 2)
        upright = (1.0 + next_obs[..., self.upright_index]) / 2.0
        stand = (3.0 * standing + upright) / 4.0
        move = _linear_tolerance_above(speed, self.walk_speed, self.walk_speed / 2, 0.5)
        return stand * (5.0 * move + 1.0) / 6.0
