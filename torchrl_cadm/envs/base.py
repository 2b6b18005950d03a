"""The :class:`Task` interface: one benchmark task, its physics parameters and its batched torch functions.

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
        return TASK_PRESETS[self.name]["regimes"][check_regime(regime)]


def check_regime(regime: str) -> str:
    if regime not in REGIMES:
        raise ValueError(f"unknown regime {regime!r}; valid regimes: {', '.join(REGIMES)}")
    return regime


_TASKS: dict[str, type[Task]] = {}


def register_task(cls: type[Task]) -> type[Task]:
    """Class decorator adding a :class:`Task` subclass to the registry under ``cls.name``."""
    _TASKS[cls.name] = cls
    return cls


def task_names() -> list[str]:
    return sorted(_TASKS)


def get_task(name: str | Task) -> Task:
    """Return the task called ``name`` (or ``name`` itself if it is already a :class:`Task`)."""
    if isinstance(name, Task):
        return name
    if name not in _TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(task_names())}")
    return _TASKS[name]()
