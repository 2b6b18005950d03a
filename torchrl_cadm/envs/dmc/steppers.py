"""Steppers of the dm_control tasks for :class:`~torchrl_cadm.envs.FusedTaskEnv`.

:class:`DMCLoopStepper` steps each suite environment directly (as :class:`~torchrl_cadm.envs.dmc.sims.FlatDMControlEnv`
does inside TorchRL's ``DMControlEnv``: warnings cleared, physics errors logged rather than raised, the observation
dict flattened in the suite's key order into float32, ``LAST`` time steps read as truncation when the discount is 1
and termination otherwise), without the TorchRL wrapper's tensordict work per simulator.

:class:`DMCDirectStepper` goes one level lower for the suite tasks it knows (cheetah-run, walker-walk / -run /
-stand): it advances each ``MjData`` with the same MuJoCo calls as ``Physics.step``, then reads the observations of
all envs from their raw ``MjData`` and computes the suite's reward for all of them in one vectorized call of
dm_control's own ``rewards.tolerance``. The suite's per-step Python (``control.Environment.step``, the task's
``get_observation`` / ``get_reward`` through dm_control's named indexers, the ``TimeStep``) is skipped; the results
are the suite's bit for bit (tested against the serial backend).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from dm_control.suite import base as suite_base
from dm_control.utils import rewards as dm_rewards
from dm_env import StepType

from torchrl_cadm.envs.dmc.sims import FlatDMControlEnv


def _check_handles(handles) -> tuple:
    if not handles or not all(isinstance(h, FlatDMControlEnv) for h in handles):
        raise ValueError("a dm_control stepper needs FlatDMControlEnv handles")
    return tuple(handles)


class DMCLoopStepper:
    """Step ``FlatDMControlEnv`` handles through their suite environments, into batched numpy arrays.

    Args:
        handles: the simulators' :class:`~torchrl_cadm.envs.dmc.sims.FlatDMControlEnv` (one task).

    Example:
        >>> from torchrl_cadm.envs import get_task
        >>> handles = [get_task("dmc_cheetah_run").make_base_env() for _ in range(2)]
        >>> for h in handles:
        ...     _ = h.reset()
        >>> DMCLoopStepper(handles).step(np.zeros((2, 6), dtype=np.float32))[0].shape
        (2, 17)
    """

    def __init__(self, handles):
        self.handles = _check_handles(handles)
        self._keys = list(handles[0]._obs_keys)
        self._obs_dim = int(handles[0].observation_spec["observation"].shape[-1])

    def _flat(self, observation) -> np.ndarray:
        return np.concatenate([np.asarray(observation[k], dtype=np.float32).reshape(-1) for k in self._keys])

    def step(self, commands: np.ndarray) -> tuple[np.ndarray, ...]:
        n = len(self.handles)
        obs = np.empty((n, self._obs_dim), dtype=np.float32)
        reward = np.empty(n)
        terminated, truncated = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        warned = np.zeros(n, dtype=bool)
        finite = np.ones(n, dtype=bool)
        for i, handle in enumerate(self.handles):
            suite = handle._env
            physics = suite.physics
            data = physics.data.ptr  # the raw MjData (cheaper views than dm_control's wrappers)
            data.warning.number[:] = 0
            # physics.suppress_physics_errors() written out (its context manager costs more than the toggle)
            raises = physics._warnings_cause_exception
            physics._warnings_cause_exception = False
            try:
                time_step = suite.step(commands[i])
            finally:
                physics._warnings_cause_exception = raises
            data = physics.data.ptr
            warned[i] = data.warning.number.any()
            if not np.isfinite(data.qpos.sum() + data.qvel.sum()):  # fast path: one check per env
                finite[i] = np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()
            obs[i] = self._flat(time_step.observation)
            reward[i] = time_step.reward
            if time_step.step_type == StepType.LAST:
                if np.isclose(time_step.discount, 1):
                    truncated[i] = True
                else:
                    terminated[i] = True
        _set_warned(self.handles, warned)
        return obs, reward, terminated, truncated, warned | ~finite

    def reset_sim(self, i: int) -> np.ndarray:
        """Reset simulator ``i`` (as ``FlatDMControlEnv.reset``) and return its flat observation."""
        handle = self.handles[i]
        vars(handle)["last_step_warned"] = False
        return self._flat(handle._env.reset().observation)

    def after_reset(self, rows: list[int]) -> None:
        """Nothing to do: every step reads the suite environments."""


def _set_warned(handles, warned: np.ndarray) -> None:
    for handle, flag in zip(handles, warned.tolist()):
        vars(handle)["last_step_warned"] = flag  # a plain attribute: skip nn.Module.__setattr__


# ---------------------------------------------------------------------------------------------- direct stepping
class _CheetahRun:
    """cheetah-run: observation ``[qpos[1:], qvel]``; reward ``tolerance(speed, (8, inf), margin=8, linear, 0)``
    of the torso subtree's x-velocity (``Cheetah.get_observation`` / ``get_reward``)."""

    def __init__(self, suite):
        from dm_control.suite import cheetah

        model = suite.physics.model
        self.speed_adr = int(model.sensor_adr[model.name2id("torso_subtreelinvel", "sensor")])
        self.run_speed = cheetah._RUN_SPEED

    def observe(self, data, row: np.ndarray) -> float:
        nq = data.qpos.shape[0]
        row[: nq - 1] = data.qpos[1:]
        row[nq - 1:] = data.qvel
        return data.sensordata[self.speed_adr]

    def reward(self, speed: np.ndarray) -> np.ndarray:
        return dm_rewards.tolerance(speed, bounds=(self.run_speed, float("inf")), margin=self.run_speed,
                                    value_at_margin=0, sigmoid="linear")


class _PlanarWalker:
    """walker-stand / -walk / -run: observation ``[xmat[1:, (xx, xz)], torso z, qvel]``; reward standing (height
    tolerance) x upright, times the move tolerance of the torso subtree's x-velocity when ``move_speed > 0``
    (``PlanarWalker.get_observation`` / ``get_reward``)."""

    def __init__(self, suite):
        from dm_control.suite import walker

        model = suite.physics.model
        self.torso = int(model.name2id("torso", "body"))
        self.speed_adr = int(model.sensor_adr[model.name2id("torso_subtreelinvel", "sensor")])
        self.stand_height = walker._STAND_HEIGHT
        self.move_speed = suite.task._move_speed
        self.n_orient = 2 * (model.nbody - 1)

    def observe(self, data, row: np.ndarray) -> tuple[float, float, float]:
        k = self.n_orient
        row[:k] = data.xmat[1:, (0, 2)].ravel()
        height = data.xpos[self.torso, 2]
        row[k] = height
        row[k + 1:] = data.qvel
        return height, data.xmat[self.torso, 8], data.sensordata[self.speed_adr]

    def reward(self, signals: np.ndarray) -> np.ndarray:
        height, upright, speed = signals.T
        standing = dm_rewards.tolerance(height, bounds=(self.stand_height, float("inf")),
                                        margin=self.stand_height / 2)
        stand_reward = (3 * standing + (1 + upright) / 2) / 4
        if self.move_speed == 0:
            return stand_reward
        move_reward = dm_rewards.tolerance(speed, bounds=(self.move_speed, float("inf")),
                                           margin=self.move_speed / 2, value_at_margin=0.5, sigmoid="linear")
        return stand_reward * (5 * move_reward + 1) / 6


_DIRECT_TASKS = {("cheetah", "Cheetah"): _CheetahRun, ("walker", "PlanarWalker"): _PlanarWalker}


def _direct_task(handle):
    """The direct reader of ``handle``'s suite task, or ``None`` when the task is not one :class:`DMCDirectStepper`
    knows exactly (a subclass, or a task that overrides the per-step hooks, is stepped by the suite)."""
    suite = handle._env
    task = suite.task
    reader = _DIRECT_TASKS.get((type(task).__module__.rsplit(".", 1)[-1], type(task).__name__))
    hooks_are_base = all(getattr(type(task), name) is getattr(suite_base.Task, name)
                         for name in ("before_step", "after_step", "get_termination"))
    if reader is None or not hooks_are_base or getattr(suite, "_flat_observation", False):
        return None
    return reader(suite)


class DMCDirectStepper(DMCLoopStepper):
    """Step the suite tasks it knows through their raw ``MjData``, with batched observations and rewards.

    The physics calls are ``Physics.step``'s (``mj_step2``, ``mj_step`` for the other sub-steps, ``mj_step1``; one
    ``mj_step`` under RK4 or when ``legacy_step`` is off), the control is copied into ``ctrl`` as
    ``Physics.set_control`` does, the suite env's step counter and ``LAST`` step at its time limit are kept, and MuJoCo
    warnings are read (not raised) as :class:`DMCLoopStepper` does. Use :meth:`supports` to check a set of handles.

    Args:
        handles: the simulators' :class:`~torchrl_cadm.envs.dmc.sims.FlatDMControlEnv` (one task).

    Example:
        >>> from torchrl_cadm.envs import get_task
        >>> handles = [get_task("dmc_walker_walk").make_base_env() for _ in range(2)]
        >>> for h in handles:
        ...     _ = h.reset()
        >>> DMCDirectStepper.supports(handles)
        True
        >>> obs, reward, *_ = DMCDirectStepper(handles).step(np.zeros((2, 6), dtype=np.float32))
        >>> obs.shape, reward.shape
        ((2, 24), (2,))
    """

    def __init__(self, handles):
        super().__init__(handles)
        if not self.supports(handles):
            raise ValueError("DMCDirectStepper supports cheetah-run and walker stand / walk / run only; "
                             "step other suite tasks with DMCLoopStepper")
        self._readers = [_direct_task(handle) for handle in self.handles]
        self._sims: list = []
        self.after_reset(range(len(self.handles)))

    @staticmethod
    def supports(handles) -> bool:
        """Whether every handle's suite task is one this stepper reproduces exactly."""
        return bool(handles) and all(isinstance(h, FlatDMControlEnv) and _direct_task(h) is not None
                                     for h in handles)

    def after_reset(self, rows) -> None:
        """Re-read what each step uses of the simulators (their ``MjModel`` / ``MjData`` may be new objects)."""
        rk4 = mujoco.mjtIntegrator.mjINT_RK4.value
        sims = [None] * len(self.handles) if not self._sims else self._sims
        for i in rows:
            suite = self.handles[i]._env
            physics = suite.physics
            model = physics.model.ptr
            # "split": Physics.step's legacy sequence mj_step2, mj_step(n - 1), mj_step1; else one mj_step (+ mj_step1)
            split = physics.legacy_step and model.opt.integrator != rk4
            sims[i] = (suite, model, physics.data.ptr, suite._n_sub_steps, split, physics.legacy_step)
        self._sims = sims

    def step(self, commands: np.ndarray) -> tuple[np.ndarray, ...]:
        n = len(self.handles)
        obs = np.empty((n, self._obs_dim), dtype=np.float32)
        signals = [None] * n
        truncated = np.zeros(n, dtype=bool)
        warned = np.zeros(n, dtype=bool)
        finite = np.ones(n, dtype=bool)
        readers = self._readers
        for i, (suite, model, data, nstep, split, legacy) in enumerate(self._sims):
            data.warning.number[:] = 0
            np.copyto(data.ctrl, commands[i])
            if split:
                mujoco.mj_step2(model, data)
                if nstep > 1:
                    mujoco.mj_step(model, data, nstep - 1)
                mujoco.mj_step1(model, data)
            else:
                mujoco.mj_step(model, data, nstep)
                if legacy:
                    mujoco.mj_step1(model, data)
            warned[i] = data.warning.number.any()
            if not math.isfinite(data.qpos.sum() + data.qvel.sum()):
                finite[i] = np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()
            signals[i] = readers[i].observe(data, obs[i])
            suite._step_count += 1
            if suite._step_count >= suite._step_limit:  # the suite's time limit: a LAST step with discount 1
                suite._reset_next_step = True
                truncated[i] = True
        reward = readers[0].reward(np.asarray(signals, dtype=np.float64))
        _set_warned(self.handles, warned)
        return obs, reward, np.zeros(n, dtype=bool), truncated, warned | ~finite
