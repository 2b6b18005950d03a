"""The serial and parallel backends of ``make_env``: TorchRL's ``SerialEnv`` / ``ParallelEnv`` of randomized envs.

Each worker is :func:`make_single_env` (the simulator, :class:`~torchrl_cadm.envs.randomize.RandomizePhysics`,
:class:`~torchrl_cadm.envs.guard.InstabilityGuard`); the history, the step counting and ``is_init``
(:func:`batch_transforms`) act on the whole batch at once.
"""

from __future__ import annotations

import functools

import torch
from torchrl.envs import Compose, InitTracker, ParallelEnv, SerialEnv, StepCounter, TransformedEnv

from torchrl_cadm.envs.guard import InstabilityGuard
from torchrl_cadm.envs.history import TransitionHistory
from torchrl_cadm.envs.randomize import RandomizePhysics, regime_corners
from torchrl_cadm.envs.task import Task, get_task, registered_tasks


def make_single_env(task: Task | str, regime="train", device="cpu") -> TransformedEnv:
    """One randomized env: ``task.make_base_env()`` + :class:`RandomizePhysics` + :class:`InstabilityGuard`.

    Args:
        task: a :class:`Task` or its name.
        regime: regime name or custom corners (see :func:`~torchrl_cadm.envs.randomize.regime_corners`).
        device: torch device of the env.

    Example:
        >>> env = make_single_env("pendulum", "extreme")
        >>> _ = env.set_seed(0)
        >>> sorted(env.reset()["physics"].keys())
        ['length', 'mass']
    """
    task = get_task(task)
    base = task.make_base_env(device)
    transforms = Compose(RandomizePhysics(task, regime, base_env=base), InstabilityGuard(task, base_env=base))
    return TransformedEnv(base, transforms)


def batch_transforms(task: Task, history_length: int) -> Compose:
    """The transforms over a batch of :func:`make_single_env` workers: :class:`TransitionHistory` (when
    ``history_length > 0``), ``StepCounter(max_steps=task.episode_length)``, ``InitTracker()``.

    Example:
        >>> [type(t).__name__ for t in batch_transforms(get_task("pendulum"), 0)]
        ['StepCounter', 'InitTracker']
    """
    transforms = []
    if history_length > 0:
        transforms.append(TransitionHistory(history_length, task.obs_dim, task.action_dim))
    transforms += [StepCounter(max_steps=task.episode_length), InitTracker()]
    return Compose(*transforms)


def make_serial_env(task: Task | str, regime="train", num_envs: int = 1, device: str | torch.device = "cpu",
                    history_length: int = 10, *, parallel: bool = False,
                    mp_start_method: str | None = None) -> TransformedEnv:
    """``TransformedEnv(SerialEnv|ParallelEnv(num_envs, make_single_env), batch_transforms(task, history_length))``,
    unseeded.

    Args:
        task: a :class:`Task` or its name (a registered task reaches the workers by name).
        regime: a regime name or a custom list of corners.
        num_envs: number of workers.
        device: device of the env and its outputs.
        history_length: K of :class:`TransitionHistory` (0: no history).
        parallel: a :class:`~torchrl.envs.ParallelEnv` (one process per env) instead of a
            :class:`~torchrl.envs.SerialEnv`.
        mp_start_method: multiprocessing start method of the ``ParallelEnv`` workers (``None``: TorchRL's).

    Example:
        >>> env = make_serial_env("cartpole", num_envs=2, history_length=5)
        >>> env.batch_size
        torch.Size([2])
    """
    task = get_task(task)
    if not isinstance(regime, str):
        regime = regime_corners(task, regime)
    registered = registered_tasks().get(task.name) is type(task)
    create = functools.partial(make_single_env, task.name if registered else task, regime, device)
    if parallel:
        extra = {} if mp_start_method is None else {"mp_start_method": mp_start_method}
        batched = ParallelEnv(num_envs, create, device=device, **extra)
    else:
        batched = SerialEnv(num_envs, create, device=device)
    return TransformedEnv(batched, batch_transforms(task, history_length))
