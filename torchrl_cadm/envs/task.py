"""The :class:`Task` interface (one benchmark task, its physics parameters and its batched torch functions) and
the registry of tasks.

A task knows how to build its bare simulator as a TorchRL env, how to read and write its physics
parameters on that simulator, and how to compute its reward / termination / model pre- and
post-processing on batched torch tensors (for the planner and the model). Everything else
(randomization at reset, history, batching over envs) is generic and lives in transforms.
"""

from __future__ import annotations

import abc
from typing import Mapping

import numpy as np
import torch

from torchrl_cadm.envs.presets import REGIMES, TASK_PRESETS


# gymnasium ids of the paper's tasks (others: CamelCase of the name)
_GYM_IDS = {
    "cartpole": "CartPole",
    "pendulum": "Pendulum",
    "halfcheetah": "HalfCheetah",
    "crippled_halfcheetah": "CrippledHalfCheetah",
    "ant": "Ant",
    "slim_humanoid": "SlimHumanoid",
}


class Task(abc.ABC):
    """A benchmark task with randomizable physics.

    Subclasses set the class attributes and implement the abstract methods. Reward and done
    functions take batched tensors with any leading shape and must equal the env's own reward
    on real transitions (tested for every task).

    Attributes:
        name: registry name (``"cartpole"``, ``"halfcheetah"``, ...).
        parameter_names: names of the physics parameters, as in the presets.
        obs_dim: size of the ``"observation"`` vector (float32).
        action_dim: size of the ``"action"`` vector (one-hot width for discrete tasks).
        discrete: whether actions are one-hot discrete.
        action_low / action_high: bounds of continuous actions (``None`` for discrete tasks).
        episode_length: steps before truncation.
    """

    name: str
    parameter_names: tuple[str, ...]
    obs_dim: int
    action_dim: int
    discrete: bool = False
    action_low: float | None = -1.0
    action_high: float | None = 1.0
    episode_length: int

    # ---------------------------------------------------------------- simulator
    @abc.abstractmethod
    def make_base_env(self, device: str | torch.device = "cpu"):
        """Build the bare TorchRL env (float32 ``"observation"``, no randomization, no history)."""

    @abc.abstractmethod
    def get_physics(self, base_env) -> dict[str, np.ndarray]:
        """Read the current physics parameters from ``base_env`` (in preset units)."""

    @abc.abstractmethod
    def set_physics(self, base_env, params: Mapping[str, np.ndarray]) -> None:
        """Apply ``params`` (preset units: multipliers of nominal values for MuJoCo tasks)."""

    def np_random(self, base_env) -> np.random.Generator:
        """The simulator's own seeded generator (seeded by ``env.set_seed``), used for parameter draws."""
        return base_env._env.unwrapped.np_random

    def unstable(self, base_env) -> bool:
        """Whether the simulator went unstable in the last step (e.g. MuJoCo warnings); default never."""
        return False

    def parameter_shape(self, name: str) -> tuple[int, ...]:
        """Shape of one parameter value (``()`` for scalars, ``(6,)`` for the crippled mask)."""
        return ()

    def check_parameters(self, names) -> None:
        """Raise a ``ValueError`` naming the valid parameters if any of ``names`` is not one of them."""
        unknown = [n for n in names if n not in self.parameter_names]
        if unknown:
            raise ValueError(
                f"unknown parameter(s) {unknown} for task {self.name!r}; "
                f"valid parameters: {', '.join(self.parameter_names)}"
            )

    def encode_parameter(self, name: str, value) -> np.ndarray:
        """Turn one preset entry into the parameter's float32 array of shape :meth:`parameter_shape`.

        Scalar parameters are taken as they are. A vector-shaped parameter (the crippled mask) is given
        in the presets as the list of its active indices and is encoded as a 0/1 mask.

        Example:
            >>> task.encode_parameter("crippled", [4, 5])   # doctest: +SKIP
            array([0., 0., 0., 0., 1., 1.], dtype=float32)
        """
        shape = self.parameter_shape(name)
        if shape == ():
            return np.asarray(value, dtype=np.float32).reshape(())
        mask = np.zeros(shape, dtype=np.float32)
        mask[np.asarray(value, dtype=np.int64)] = 1.0
        return mask

    @property
    def gym_id(self) -> str | None:
        """Name of the gymnasium id ``torchrl_cadm/<gym_id>-v0`` (``None``: no gymnasium env, e.g. dm_control)."""
        if self.name.startswith("dmc_"):
            return None
        return _GYM_IDS.get(self.name, "".join(part.capitalize() for part in self.name.split("_")))

    def gym_env(self, base_env):
        """The gymnasium env inside ``base_env`` (what :meth:`set_physics` changes), for the gymnasium wrapper."""
        return base_env._env

    @property
    def fusable(self) -> bool:
        """Whether :class:`~torchrl_cadm.envs.FusedTaskEnv` can hold the task's simulators (default: the task is
        built on a gymnasium env, :attr:`gym_id` is not ``None``)."""
        return self.gym_id is not None

    def make_stepper(self, handles, sims):
        """The batched stepper of the task's family for the simulators of a fused env, or ``None`` (default).

        Without one, :func:`~torchrl_cadm.envs.steppers.make_stepper` picks a generic stepper. A stepper returned
        here must report as ``unstable`` what :meth:`unstable` reports for each handle
        (:func:`~torchrl_cadm.envs.steppers.with_task_unstable` keeps that when a subclass overrides it).

        Args:
            handles: the simulators' TorchRL wrappers (from :meth:`make_base_env`).
            sims: the simulators inside ``handles`` (as :meth:`gym_env` gives them).
        """
        return None

    # ---------------------------------------------------------------- torch functions
    @abc.abstractmethod
    def reward(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """Batched reward ``r(s_t, a_t, s_{t+1})`` with shape ``obs.shape[:-1]``."""

    def done(self, next_obs: torch.Tensor) -> torch.Tensor:
        """Batched termination flag with shape ``next_obs.shape[:-1]`` (default: never)."""
        return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)

    def obs_preproc(self, obs: torch.Tensor) -> torch.Tensor:
        """Observation as the dynamics model sees it (default: identity)."""
        return obs

    @property
    def proc_obs_dim(self) -> int:
        return self.obs_preproc(torch.zeros(1, self.obs_dim)).shape[-1]

    def targ_proc(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """Forward-model target (default: the state difference)."""
        return next_obs - obs

    def obs_postproc(self, obs: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`targ_proc`: next observation from a predicted target."""
        return obs + pred

    # ---------------------------------------------------------------- presets
    def regime_corners(self, regime: str) -> list[dict[str, list]]:
        """The corners of ``regime`` (see :mod:`torchrl_cadm.envs.presets`)."""
        check_regime(regime)
        if self.name not in TASK_PRESETS:
            raise ValueError(
                f"task {self.name!r} has no preset regimes; pass a list of corners as the regime "
                "or override Task.regime_corners"
            )
        return TASK_PRESETS[self.name]["regimes"][regime]


def host_device(device: str | torch.device | None) -> torch.device | None:
    """The ``device`` argument for a simulator wrapper: ``None`` (device-less) on CPU, else the device.

    A device-less ``GymWrapper`` skips a per-step ``TensorDict.to(device)``; its tensors are CPU tensors anyway.

    Example:
        >>> host_device("cpu") is None
        True
    """
    if device is None or torch.device(device).type == "cpu":
        return None
    return torch.device(device)


def check_regime(regime: str) -> str:
    """Return ``regime`` if it is one of :data:`REGIMES`, else raise a ``ValueError`` listing them."""
    if regime not in REGIMES:
        raise ValueError(f"unknown regime {regime!r}; valid regimes: {', '.join(REGIMES)}")
    return regime


_TASKS: dict[str, type[Task]] = {}
_REGISTER_HOOKS: list = []


def register_task(cls: type[Task]) -> type[Task]:
    """Class decorator adding a :class:`Task` subclass to the registry under ``cls.name``.

    The hooks given to :func:`on_task_registered` (the gymnasium registration) are called with the new class.
    """
    _TASKS[cls.name] = cls
    for hook in _REGISTER_HOOKS:
        hook(cls)
    return cls


def on_task_registered(hook) -> None:
    """Call ``hook(cls)`` for every task class :func:`register_task` registers from now on (once per hook)."""
    if hook not in _REGISTER_HOOKS:
        _REGISTER_HOOKS.append(hook)


def registered_tasks() -> dict[str, type[Task]]:
    """The registered task classes by name, sorted by name (a copy: registering goes through :func:`register_task`).

    Example:
        >>> registered_tasks()["pendulum"].__name__
        'PendulumTask'
    """
    return {name: _TASKS[name] for name in task_names()}


def task_names() -> list[str]:
    """Names of the registered tasks, sorted."""
    return sorted(_TASKS)


def get_task(name: str | Task) -> Task:
    """Return the task called ``name`` (or ``name`` itself if it is already a :class:`Task`)."""
    if isinstance(name, Task):
        return name
    if name not in _TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(task_names())}")
    return _TASKS[name]()


def episode_steps(task: str | Task, max_episode_steps: int | None = None) -> int:
    """Steps per episode: ``max_episode_steps`` when given, else the task's own episode length."""
    return max_episode_steps or get_task(task).episode_length
