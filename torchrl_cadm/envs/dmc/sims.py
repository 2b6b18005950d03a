"""``FlatDMControlEnv``: TorchRL's ``DMControlEnv`` with the suite's observations as one float32 vector.

The observation is the suite's observation dict concatenated, in the suite's key order, into one float32 vector
``"observation"``; actions and rewards are float32 too.
"""

from __future__ import annotations

import numpy as np
import torch
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.libs.dm_control import DMControlEnv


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
