"""dm_control suite tasks with randomized mass and damping: ``dmc_cheetah_run`` and ``dmc_walker_walk``.

An extension none of the original codebases have. The simulator is TorchRL's ``DMControlEnv``
(subclassed as :class:`FlatDMControlEnv`) so that the observation is the suite's observation dict
concatenated, in the suite's key order, into one float32 vector ``"observation"``; actions and
rewards are float32 too. ``mass`` multiplies every ``body_mass`` and ``damping`` every
``dof_damping`` of the nominal model, as for HalfCheetah, with the parameter sets of
:data:`DMC_PRESETS` (the HalfCheetah sets: same spirit, same numbers).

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
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.libs.dm_control import DMControlEnv

from torchrl_cadm.envs.base import check_regime, host_device, register_task
from torchrl_cadm.envs.mujoco_tasks import _MassDampingTask

_MASS_DAMPING_REGIMES = {
    "train": [{"mass": [0.75, 0.85, 1.0, 1.15, 1.25], "damping": [0.75, 0.85, 1.0, 1.15, 1.25]}],
    "moderate": [{"mass": [0.4, 0.5], "damping": [0.4, 0.5]}, {"mass": [1.5, 1.6], "damping": [1.5, 1.6]}],
    "extreme": [{"mass": [0.2, 0.3], "damping": [0.2, 0.3]}, {"mass": [1.7, 1.8], "damping": [1.7, 1.8]}],
}

DMC_PRESETS: dict[str, dict] = {
    "dmc_cheetah_run": {"episode_length": 1000, "regimes": _MASS_DAMPING_REGIMES},
    "dmc_walker_walk": {"episode_length": 1000, "regimes": _MASS_DAMPING_REGIMES},
}
"""Parameter sets of the dm_control tasks (multipliers of the nominal model), as package data."""


class FlatDMControlEnv(DMControlEnv):
    """``DMControlEnv`` with one float32 ``"observation"`` vector, float32 actions and rewards.

    It also keeps the nominal ``body_mass`` / ``dof_damping`` (copied once, at construction) and
    whether MuJoCo warned during the last step (``last_step_warned``); physics errors are logged
    instead of raised so the instability guard can end the episode.

    Args:
        env_name: dm_control domain (``"cheetah"``, ``"walker"``, ...).
        task_name: the domain's task (``"run"``, ``"walk"``, ...).
        **kwargs: forwarded to ``DMControlEnv`` (``device``, ``from_pixels`` is not supported).

    Example:
        >>> env = FlatDMControlEnv("walker", "walk")
        >>> env.rollout(2)["next", "observation"].shape
        torch.Size([2, 24])
    """

    def __init__(self, env_name: str, task_name: str, **kwargs):
        if kwargs.get("from_pixels"):
            raise ValueError("FlatDMControlEnv supports state observations only (from_pixels=False)")
        super().__init__(env_name, task_name, **kwargs)
        self.nominal_body_mass = self.model.body_mass.copy()
        self.nominal_dof_damping = self.model.dof_damping.copy()
        self.last_step_warned = False
        self._shared_rng = None

    @property
    def physics(self):
        return self._env.physics

    @property
    def model(self):
        return self._env.physics.model

    @property
    def data(self):
        return self._env.physics.data

    def state_is_finite(self) -> bool:
        return bool(np.isfinite(self.data.qpos).all() and np.isfinite(self.data.qvel).all())

    def _make_specs(self, env) -> None:
        super()._make_specs(env)
        self._obs_keys = list(self._env.observation_spec())
        dim = sum(max(1, int(np.prod(s.shape))) for s in self._env.observation_spec().values())
        self.observation_spec = Composite(
            observation=Unbounded((dim,), dtype=torch.float32, device=self.device), device=self.device
        )
        action = self.action_spec
        self.action_spec = Bounded(
            low=action.space.low.float(), high=action.space.high.float(), shape=action.shape,
            dtype=torch.float32, device=self.device,
        )
        self.reward_spec = Unbounded((1,), dtype=torch.float32, device=self.device)

    def _output_transform(self, timestep_tuple):
        obs, *rest = super()._output_transform(timestep_tuple)
        flat = np.concatenate([np.asarray(obs[k], dtype=np.float32).reshape(-1) for k in self._obs_keys])
        return ({"observation": flat}, *rest)

    def _reset(self, tensordict=None, **kwargs):
        self.last_step_warned = False
        return super()._reset(tensordict, **kwargs)

    def _step(self, tensordict):
        physics = self._env.physics
        physics.data.warning.number[:] = 0
        with physics.suppress_physics_errors():
            out = super()._step(tensordict)
        self.last_step_warned = bool(physics.data.warning.number.any())
        return out


def _linear_tolerance_above(x: torch.Tensor, lower: float, margin: float, value_at_margin: float) -> torch.Tensor:
    """dm_control ``rewards.tolerance(x, bounds=(lower, inf), margin, sigmoid='linear')``."""
    d = (lower - x).clamp_min(0.0) / margin * (1.0 - value_at_margin)
    return torch.where(d < 1.0, 1.0 - d, torch.zeros_like(d))


def _gaussian_tolerance_above(x: torch.Tensor, lower: float, margin: float, value_at_margin: float = 0.1):
    """dm_control ``rewards.tolerance(x, bounds=(lower, inf), margin, sigmoid='gaussian')``."""
    scale = math.sqrt(-2.0 * math.log(value_at_margin))
    d = (lower - x).clamp_min(0.0) / margin
    return torch.exp(-0.5 * (d * scale) ** 2)


class DMCTask(_MassDampingTask):
    """A dm_control suite task with mass and damping multipliers (see the module docstring).

    Subclasses set ``domain``, ``task``, ``obs_dim``, ``action_dim`` and ``speed_index`` (the
    observation entry used in place of the torso subtree's x-velocity) and implement
    :meth:`reward_from_speed`.
    """

    domain: str
    task: str
    speed_index: int
    reward_is_exact = False

    def regime_corners(self, regime: str) -> list[dict[str, list]]:
        return DMC_PRESETS[self.name]["regimes"][check_regime(regime)]

    def make_base_env(self, device: str | torch.device = "cpu"):
        return FlatDMControlEnv(self.domain, self.task, device=host_device(device))

    def make_gym_env(self, **kwargs):
        raise ValueError(f"{self.name!r} is a dm_control task and has no gymnasium env; use make_base_env")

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
