"""Steppers: one env step of all the simulators of a :class:`~torchrl_cadm.envs.FusedTaskEnv`, into numpy arrays.

Every stepper has ``step(commands) -> (obs [n, obs_dim] float32, reward [n], terminated [n], truncated [n],
unstable [n])`` (bool flags; ``unstable`` is what ``task.unstable`` reports for each simulator) and
``after_reset(rows)``, called after the simulators ``rows`` were reset one by one; a stepper may define
``reset_sim(i) -> obs`` when its simulators are not gymnasium envs (dm_control). ``commands`` are the agent's
actions as a numpy array (category indices for discrete tasks). :func:`make_stepper` takes the task's own
batched stepper (:meth:`Task.make_stepper <torchrl_cadm.envs.task.Task.make_stepper>`: the MuJoCo and dm_control
families have one), else :class:`BatchedSimStepper` for :class:`BatchSteppedEnv` classes such as the
classic-control envs, else :class:`LoopStepper`, which calls each simulator's gymnasium ``step``.
"""

from __future__ import annotations

import operator

import numpy as np

from torchrl_cadm.envs.task import Task


def step_matches_batch(cls: type, batch_method: str) -> bool:
    """Whether ``cls``'s ``step`` is one its batched method reproduces: the nearest class in the MRO that defines
    ``step`` also defines ``batch_method`` (a subclass that overrides ``step`` only must be stepped one by one).

    Example:
        >>> from torchrl_cadm.envs.classic.sims import RandomPendulumEnv
        >>> step_matches_batch(RandomPendulumEnv, "step_batch")
        True
    """
    for klass in cls.__mro__:
        if "step" in vars(klass):
            return batch_method in vars(klass)
    return False


class BatchSteppedEnv:
    """Mixin for a gymnasium env class that can also step several of its envs at once (:meth:`step_batch`).

    ``step_batch`` must give exactly what the class's own ``step`` gives env by env (each family tests it);
    :class:`BatchedSimStepper` uses it for the fused backend unless a subclass overrides ``step`` (then its own
    ``step`` is called per env). The class names the env attributes its dynamics read
    (``_physics_attributes``, read again after every reset) and keeps its state in ``env.state``.
    """

    _physics_attributes: tuple[str, ...] = ()

    @classmethod
    def batch_physics(cls, envs) -> np.ndarray:
        """The ``_physics_attributes`` of ``envs`` as float64 ``[len(_physics_attributes), n]`` (one row each)."""
        get = operator.attrgetter(*cls._physics_attributes)
        return np.array([get(env) for env in envs], dtype=np.float64).reshape(len(envs), -1).T.copy()

    @staticmethod
    def batch_state(envs) -> np.ndarray:
        """The envs' ``state`` as float64 ``[n, state_dim]``."""
        return np.array([env.state for env in envs], dtype=np.float64).reshape(len(envs), -1)

    @classmethod
    def step_batch(cls, envs, action: np.ndarray, physics: np.ndarray,
                   state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Step ``envs`` with ``action`` (``[n, ...]``) from ``state`` (:meth:`batch_state`) under ``physics``
        (:meth:`batch_physics`); write each env's new state into it (``env.state``) and return
        ``(obs [n, D] float32, reward [n] float64, terminated [n] bool, new state [n, state_dim])``."""
        raise NotImplementedError


class BatchedSimStepper:
    """Step simulators of one :class:`BatchSteppedEnv` class with a single :meth:`~BatchSteppedEnv.step_batch`.

    The physics attributes and the state of all simulators are kept as arrays between steps and re-read for the
    simulators :meth:`after_reset` names (the fused env changes physics and state only at resets).

    Args:
        sims: the gymnasium envs (see :meth:`supports`).

    Example:
        >>> from torchrl_cadm.envs.classic.sims import RandomPendulumEnv
        >>> sims = [RandomPendulumEnv() for _ in range(3)]
        >>> for sim in sims:
        ...     _ = sim.reset(seed=0)
        >>> BatchedSimStepper(sims).step(np.zeros((3, 1)))[1].shape
        (3,)
    """

    def __init__(self, sims):
        if not self.supports(sims):
            raise ValueError("BatchedSimStepper needs envs of one BatchSteppedEnv class that keep its step")
        self.sims = tuple(sims)
        self.env_class = type(sims[0])
        self._physics = self.env_class.batch_physics(self.sims)
        # None until every simulator has a state (a gymnasium env has none before its first reset)
        self._state = None if any(getattr(sim, "state", None) is None for sim in self.sims) else self.env_class.batch_state(self.sims)
        n = len(self.sims)
        self._no_flags = np.zeros(n, dtype=bool)
        self._no_flags.flags.writeable = False  # returned every step: nobody may write into it

    @staticmethod
    def supports(sims) -> bool:
        """Whether ``sims`` are a non-empty sequence of one :class:`BatchSteppedEnv` class whose ``step`` is the one
        ``step_batch`` reproduces (no subclass below the class defining ``step_batch`` overrides ``step``)."""
        if not sims or not isinstance(sims[0], BatchSteppedEnv):
            return False
        cls = type(sims[0])
        return step_matches_batch(cls, "step_batch") and all(type(sim) is cls for sim in sims)

    def step(self, commands: np.ndarray) -> tuple[np.ndarray, ...]:
        if self._state is None:
            self._state = self.env_class.batch_state(self.sims)
        obs, reward, terminated, self._state = self.env_class.step_batch(self.sims, commands, self._physics,
                                                                         self._state)
        return obs, reward, terminated, self._no_flags.copy(), self._no_flags

    def after_reset(self, rows: list[int]) -> None:
        """Re-read the physics and the state of the simulators ``rows`` (just reset, maybe with new physics)."""
        reset = [self.sims[i] for i in rows]
        self._physics[:, rows] = self.env_class.batch_physics(reset)
        fresh = self.env_class.batch_state(reset)
        if self._state is None:
            self._state = np.full((len(self.sims), fresh.shape[1]), np.nan)
        else:
            self._state = self._state.copy()  # the other envs' state rows are views into the old array
        self._state[rows] = fresh


class LoopStepper:
    """Step each simulator with its gymnasium ``step`` in a Python loop; ``task.unstable(handle)`` per simulator.

    Args:
        task: the task.
        handles: the simulators' TorchRL wrappers (what ``task.unstable`` takes).
        sims: the gymnasium envs inside ``handles``.

    Example:
        >>> from torchrl_cadm.envs import get_task
        >>> task = get_task("pendulum")
        >>> handles = [task.make_base_env() for _ in range(2)]
        >>> sims = [task.gym_env(h) for h in handles]
        >>> for sim in sims:
        ...     _ = sim.reset(seed=0)
        >>> LoopStepper(task, handles, sims).step(np.zeros((2, 1)))[0].shape
        (2, 3)
    """

    def __init__(self, task: Task, handles, sims):
        self.task = task
        self.handles = list(handles)
        self.sims = list(sims)
        self._check_unstable = type(task).unstable is not Task.unstable

    def step(self, commands: np.ndarray) -> tuple[np.ndarray, ...]:
        n, task = len(self.sims), self.task
        obs = np.empty((n, task.obs_dim), dtype=np.float32)
        reward = np.empty(n, dtype=np.float32)
        terminated = np.empty(n, dtype=bool)
        truncated = np.empty(n, dtype=bool)
        unstable = np.zeros(n, dtype=bool)
        for i, sim in enumerate(self.sims):
            obs[i], reward[i], terminated[i], truncated[i], _ = sim.step(
                int(commands[i]) if task.discrete else commands[i])
            if self._check_unstable:
                unstable[i] = task.unstable(self.handles[i])
        return obs, reward, terminated, truncated, unstable

    def after_reset(self, rows: list[int]) -> None:
        """Called after the simulators ``rows`` were reset (nothing to do: the loop reads each simulator)."""


class UnstableOverride:
    """A batched stepper whose ``unstable`` flags are replaced by the task's own check of each handle.

    Args:
        stepper: the batched stepper.
        task: the task (a subclass that overrides ``unstable``).
        handles: the simulators' TorchRL wrappers (what ``task.unstable`` takes).
    """

    def __init__(self, stepper, task: Task, handles):
        self.stepper, self.task, self.handles = stepper, task, list(handles)

    def step(self, commands: np.ndarray) -> tuple[np.ndarray, ...]:
        *out, _ = self.stepper.step(commands)
        unstable = np.array([self.task.unstable(handle) for handle in self.handles], dtype=bool)
        return (*out, unstable)

    def after_reset(self, rows: list[int]) -> None:
        self.stepper.after_reset(rows)


def with_task_unstable(stepper, task: Task, handles, reproduced):
    """``stepper``, whose ``unstable`` flags are what the function ``reproduced`` reports, made to report what
    ``task.unstable`` does: ``stepper`` itself when the task's class keeps ``reproduced``, else an
    :class:`UnstableOverride` of it.

    Example:
        >>> from torchrl_cadm.envs import get_task
        >>> task = get_task("pendulum")
        >>> handles = [task.make_base_env()]
        >>> stepper = BatchedSimStepper([task.gym_env(h) for h in handles])
        >>> with_task_unstable(stepper, task, handles, Task.unstable) is stepper
        True
    """
    if type(task).unstable is reproduced:
        return stepper
    return UnstableOverride(stepper, task, handles)


def make_stepper(task: Task, handles, sims):
    """The fastest stepper that gives ``sims``' own results: the task's batched stepper
    (:meth:`~torchrl_cadm.envs.task.Task.make_stepper`), else :class:`BatchedSimStepper` where it
    :meth:`~BatchedSimStepper.supports` them, else :class:`LoopStepper`.

    Args:
        task: the task.
        handles: the simulators' TorchRL wrappers.
        sims: the gymnasium envs inside ``handles`` (as ``task.gym_env(handle)``).
    """
    stepper = task.make_stepper(handles, sims)
    if stepper is not None:
        return stepper
    if BatchedSimStepper.supports(sims):
        return with_task_unstable(BatchedSimStepper(sims), task, handles, Task.unstable)
    return LoopStepper(task, handles, sims)
