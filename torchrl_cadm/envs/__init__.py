"""Tasks with randomized physics, the transforms that randomize them and keep history, and make_env.

Importing this package registers every task (classic control, and the MuJoCo / dm_control families when
their modules are present) and the gymnasium ids ``torchrl_cadm/<Task>-v0``.
"""

import importlib

from torchrl_cadm.envs.base import Task, check_regime, get_task, register_task, task_names
from torchrl_cadm.envs.presets import REGIMES, TASK_PRESETS
from torchrl_cadm.envs import classic  # noqa: F401  (registers cartpole, pendulum)

# task families written by other pieces; imported when present so their tasks register
for _module in ("mujoco_tasks", "dmc"):
    try:
        importlib.import_module(f"torchrl_cadm.envs.{_module}")
    except ModuleNotFoundError as _err:
        if _err.name != f"torchrl_cadm.envs.{_module}":
            raise

from torchrl_cadm.envs.factory import BACKENDS, default_backend, make_env, make_single_env
from torchrl_cadm.envs.fused import FusedTaskEnv
from torchrl_cadm.envs.guard import InstabilityGuard
from torchrl_cadm.envs.history import TransitionHistory
from torchrl_cadm.envs.randomize import RandomizePhysics, regime_corners, sample_parameters
from torchrl_cadm.envs.registration import register_gymnasium_envs

register_gymnasium_envs()

__all__ = [
    "BACKENDS",
    "FusedTaskEnv",
    "REGIMES",
    "TASK_PRESETS",
    "InstabilityGuard",
    "RandomizePhysics",
    "Task",
    "TransitionHistory",
    "check_regime",
    "default_backend",
    "get_task",
    "make_env",
    "make_single_env",
    "regime_corners",
    "register_gymnasium_envs",
    "register_task",
    "sample_parameters",
    "task_names",
]
