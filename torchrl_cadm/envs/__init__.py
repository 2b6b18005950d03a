"""Tasks with randomized physics, the transforms that randomize them and keep history, and make_env."""

from torchrl_cadm.envs.base import Task, get_task, register_task, task_names
from torchrl_cadm.envs.presets import REGIMES, TASK_PRESETS

__all__ = ["REGIMES", "TASK_PRESETS", "Task", "get_task", "register_task", "task_names"]
