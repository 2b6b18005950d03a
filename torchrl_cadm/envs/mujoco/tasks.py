"""The paper's MuJoCo tasks: HalfCheetah, CrippledHalfCheetah, Ant and SlimHumanoid.

The simulators are the gymnasium subclasses of :mod:`torchrl_cadm.envs.mujoco.sims`, wrapped
in TorchRL's ``GymWrapper``. Physics parameters are multipliers of the nominal model values stored
once per env; CrippledHalfCheetah's ``crippled`` is a 0/1 float mask over the 6 actuators
(1 = crippled: its command is zeroed before it reaches the simulator). The torch rewards are
functions of ``(obs, action, next_obs)`` and equal the env's reward on real transitions.

Example:
    >>> import torch
    >>> from torchrl_cadm.envs.mujoco import HalfCheetahTask
    >>> task = HalfCheetahTask()
    >>> env = task.make_base_env()
    >>> task.set_physics(env, {"mass": 1.25, "damping": 0.75})
    >>> task.get_physics(env)["mass"]
    array(1.25)
    >>> td = env.rollout(3)
    >>> r = task.reward(td["observation"], td["action"], td["next", "observation"])
    >>> torch.allclose(r, td["next", "reward"].squeeze(-1), atol=1e-5)
    True
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from torchrl_cadm.envs.mujoco.sims import (
    ANT_ALIVE_BONUS,
    ANT_CTRL_COST,
    HALFCHEETAH_CTRL_COST,
    HUMANOID_ACTION_SCALE,
    HUMANOID_ALIVE_BONUS,
    HUMANOID_CTRL_COST,
    HUMANOID_HEALTHY_Z,
    HUMANOID_VELOCITY_WEIGHT,
    CaDMAntEnv,
    CaDMHalfCheetahEnv,
    CaDMSlimHumanoidEnv,
    unwrap_mujoco_env,
)
from torchrl_cadm.envs.mujoco.steppers import MujocoBatchStepper
from torchrl_cadm.envs.presets import TASK_PRESETS
from torchrl_cadm.envs.steppers import with_task_unstable
from torchrl_cadm.envs.task import Task, host_device, register_task


def _sq(action: torch.Tensor) -> torch.Tensor:
    return action.pow(2).sum(-1)


def _mean_ratio(values: np.ndarray, nominal: np.ndarray) -> np.ndarray:
    """The multiplier that maps ``nominal`` onto ``values`` (mean over entries with a nonzero nominal)."""
    nz = nominal != 0
    return np.asarray(float(np.mean(values[nz] / nominal[nz])))


def _scalar(name: str, value) -> float:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size != 1 or not np.isfinite(arr).all() or float(arr.reshape(())) <= 0:
        raise ValueError(f"parameter {name!r} must be one positive finite multiplier, got {value!r}")
    return float(arr.reshape(()))


def _subtree(model, root: str) -> np.ndarray:
    """Indices of body ``root`` and all its descendants in ``model``."""
    root_id = model.body(root).id
    out = []
    for b in range(model.nbody):
        cur = b
        while cur not in (0, root_id):
            cur = int(model.body_parentid[cur])
        if cur == root_id:
            out.append(b)
    return np.asarray(out, dtype=np.int64)


class MujocoTask(Task):
    """Common pieces of the MuJoCo tasks: env building, parameter checks, instability check.

    Subclasses set ``gym_env_class`` and implement ``_apply`` / ``_read``.
    """

    gym_env_class: type

    def make_gym_env(self, **kwargs):
        """The bare gymnasium env (no time limit, nominal physics).

        Args:
            **kwargs: forwarded to the env class (e.g. ``render_mode``).
        """
        return self.gym_env_class(**kwargs)

    def make_base_env(self, device: str | torch.device = "cpu"):
        """``GymWrapper`` of :meth:`make_gym_env`; on CPU it is built device-less (its tensors are CPU
        tensors anyway), which skips a per-step ``TensorDict.to(device)`` (~30 % of the wrapper's step)."""
        from torchrl.envs.libs.gym import GymWrapper

        return GymWrapper(self.make_gym_env(), device=host_device(device))

    def set_physics(self, base_env, params: Mapping[str, np.ndarray]) -> None:
        self.check_parameters(params)
        self._apply(self._sim(base_env), params)

    def get_physics(self, base_env) -> dict[str, np.ndarray]:
        return self._read(self._sim(base_env))

    def unstable(self, base_env) -> bool:
        """True if MuJoCo warned during the last step or the state is not finite."""
        env = self._sim(base_env)
        return bool(env.last_step_warned or not env.state_is_finite())

    def make_stepper(self, handles, sims):
        """A :class:`~torchrl_cadm.envs.mujoco.steppers.MujocoBatchStepper` of ``sims`` where it supports them."""
        if not MujocoBatchStepper.supports(sims):
            return None
        return with_task_unstable(MujocoBatchStepper(sims), self, handles, MujocoTask.unstable)

    def _sim(self, base_env):
        """The simulator object holding ``model``, ``data`` and the nominal physics."""
        return unwrap_mujoco_env(base_env)

    def _apply(self, env, params) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _read(self, env) -> dict[str, np.ndarray]:  # pragma: no cover - abstract
        raise NotImplementedError


class MassDampingTask(MujocoTask):
    """``mass`` scales every ``body_mass`` and ``damping`` every ``dof_damping`` of the nominal model."""

    parameter_names = ("mass", "damping")

    def _apply(self, env, params) -> None:
        if "mass" in params:
            env.model.body_mass[:] = env.nominal_body_mass * _scalar("mass", params["mass"])
        if "damping" in params:
            env.model.dof_damping[:] = env.nominal_dof_damping * _scalar("damping", params["damping"])

    def _read(self, env) -> dict[str, np.ndarray]:
        return {
            "mass": _mean_ratio(env.model.body_mass, env.nominal_body_mass),
            "damping": _mean_ratio(env.model.dof_damping, env.nominal_dof_damping),
        }


class _CheetahFunctions:
    """PETS model processing for the cheetah: drop the x-velocity input, angle as sin/cos."""

    def obs_preproc(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.cat([obs[..., 1:2], obs[..., 2:3].sin(), obs[..., 2:3].cos(), obs[..., 3:]], dim=-1)

    def targ_proc(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return torch.cat([next_obs[..., :1], next_obs[..., 1:] - obs[..., 1:]], dim=-1)

    def obs_postproc(self, obs: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
        return torch.cat([pred[..., :1], obs[..., 1:] + pred[..., 1:]], dim=-1)

    def reward(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return next_obs[..., 0] - HALFCHEETAH_CTRL_COST * _sq(action)


@register_task
class HalfCheetahTask(_CheetahFunctions, MassDampingTask):
    """HalfCheetah (gymnasium v5 model, frame_skip 5) with mass and damping multipliers.

    Observation (18): ``[(x_t - x_{t-1})/dt, qpos[1:], qvel]``; reward ``obs'[0] - 0.1 |a|^2``.

    Example:
        >>> HalfCheetahTask().proc_obs_dim
        18
    """

    name = "halfcheetah"
    episode_length = TASK_PRESETS["halfcheetah"]["episode_length"]
    obs_dim = 18
    action_dim = 6
    gym_env_class = CaDMHalfCheetahEnv


def crippled_mask(indices, num_actuators: int = 6) -> np.ndarray:
    """The 0/1 float mask (1 = crippled) of the actuators listed in ``indices``.

    Example:
        >>> crippled_mask([4, 5])
        array([0., 0., 0., 0., 1., 1.])
    """
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    if idx.size and (idx.min() < 0 or idx.max() >= num_actuators):
        raise ValueError(f"actuator indices must be in 0..{num_actuators - 1}, got {list(idx)}")
    mask = np.zeros(num_actuators)
    mask[idx] = 1.0
    return mask


@register_task
class CrippledHalfCheetahTask(_CheetahFunctions, MujocoTask):
    """HalfCheetah whose crippled actuators receive a zero command.

    ``crippled`` is a float mask of shape ``(6,)`` (1 = crippled). The presets list the crippled
    actuators' indices; ``Task.encode_parameter`` (or :func:`crippled_mask`) turns them into the mask
    that :meth:`set_physics` takes and ``("physics", "crippled")`` holds. The control cost is charged on the commanded
    action -- the one the agent chose and the planner sees -- so the planner's reward, which cannot
    know the mask, equals the env's.

    Example:
        >>> task = CrippledHalfCheetahTask()
        >>> env = task.make_base_env()
        >>> task.set_physics(env, {"crippled": crippled_mask([4, 5])})
        >>> task.get_physics(env)["crippled"]
        array([0., 0., 0., 0., 1., 1.])
    """

    name = "crippled_halfcheetah"
    episode_length = TASK_PRESETS["crippled_halfcheetah"]["episode_length"]
    parameter_names = ("crippled",)
    obs_dim = 18
    action_dim = 6
    gym_env_class = CaDMHalfCheetahEnv

    def parameter_shape(self, name: str) -> tuple[int, ...]:
        if name != "crippled":
            raise ValueError(f"unknown parameter {name!r} for task {self.name!r}; valid parameters: crippled")
        return (self.action_dim,)

    def _apply(self, env, params) -> None:
        if "crippled" in params:
            mask = np.asarray(params["crippled"], dtype=np.float64)
            if mask.shape != (self.action_dim,) or not np.isin(mask, (0.0, 1.0)).all():
                raise ValueError(f"'crippled' must be a 0/1 mask of shape ({self.action_dim},), got {mask!r}")
            env.actuator_mask = 1.0 - mask

    def _read(self, env) -> dict[str, np.ndarray]:
        return {"crippled": 1.0 - np.asarray(env.actuator_mask, dtype=np.float64)}


@register_task
class AntTask(MujocoTask):
    """Ant: the two front legs' body masses x ``mass``, the two back legs' x ``1 / mass``.

    Observation (28): ``[torso x-velocity, qpos[2:], qvel]``; reward ``obs'[0] - 0.005 |a|^2 + 0.05``.

    Example:
        >>> AntTask().proc_obs_dim
        27
    """

    name = "ant"
    episode_length = TASK_PRESETS["ant"]["episode_length"]
    parameter_names = ("mass",)
    obs_dim = 28
    action_dim = 8
    gym_env_class = CaDMAntEnv
    front_legs = ("front_left_leg", "front_right_leg")
    back_legs = ("back_leg", "right_back_leg")

    def _legs(self, env, legs) -> np.ndarray:
        return np.concatenate([_subtree(env.model, leg) for leg in legs])

    def _apply(self, env, params) -> None:
        if "mass" in params:
            m = _scalar("mass", params["mass"])
            front, back = self._legs(env, self.front_legs), self._legs(env, self.back_legs)
            env.model.body_mass[:] = env.nominal_body_mass
            env.model.body_mass[front] = env.nominal_body_mass[front] * m
            env.model.body_mass[back] = env.nominal_body_mass[back] / m

    def _read(self, env) -> dict[str, np.ndarray]:
        front = self._legs(env, self.front_legs)
        return {"mass": _mean_ratio(env.model.body_mass[front], env.nominal_body_mass[front])}

    def obs_preproc(self, obs: torch.Tensor) -> torch.Tensor:
        return obs[..., 1:]

    targ_proc = _CheetahFunctions.targ_proc
    obs_postproc = _CheetahFunctions.obs_postproc

    def reward(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return next_obs[..., 0] - ANT_CTRL_COST * _sq(action) + ANT_ALIVE_BONUS


@register_task
class SlimHumanoidTask(MassDampingTask):
    """SlimHumanoid: gymnasium's humanoid (dt 0.015) with mass and damping multipliers.

    Observation (45): ``[qpos[2:], qvel]`` (``obs[0]`` is the torso height, ``obs[22]`` the root
    x-velocity). The agent-facing action is in ``[-1, 1]^17`` and the simulator gets ``0.4 a``.
    Reward ``(0.25 / 0.015) obs'[22] - 0.1 |0.4 a|^2 + 5 [1 <= obs'[0] <= 2]``.

    Example:
        >>> SlimHumanoidTask().obs_dim
        45
    """

    name = "slim_humanoid"
    episode_length = TASK_PRESETS["slim_humanoid"]["episode_length"]
    obs_dim = 45
    action_dim = 17
    gym_env_class = CaDMSlimHumanoidEnv
    dt = 0.003 * 5
    z_index = 0
    x_velocity_index = 22

    def reward(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        ctrl = HUMANOID_ACTION_SCALE * action.clamp(-1.0, 1.0)
        z = next_obs[..., self.z_index]
        low, high = HUMANOID_HEALTHY_Z
        alive = ((z >= low) & (z <= high)).to(next_obs.dtype) * HUMANOID_ALIVE_BONUS
        velocity = HUMANOID_VELOCITY_WEIGHT / self.dt * next_obs[..., self.x_velocity_index]
        return velocity - HUMANOID_CTRL_COST * _sq(ctrl) + alive
