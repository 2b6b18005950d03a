"""``DMCLoopStepper``: the dm_control tasks' step for :class:`~torchrl_cadm.envs.FusedTaskEnv`.

Each suite environment is stepped directly (as :class:`~torchrl_cadm.envs.dmc.FlatDMControlEnv` does inside
TorchRL's ``DMControlEnv``: warnings cleared, physics errors logged rather than raised, the observation dict
flattened in the suite's key order into float32, ``LAST`` time steps read as truncation when the discount is 1
and termination otherwise), without the TorchRL wrapper's tensordict work per simulator.
"""

from __future__ import annotations

import numpy as np
from dm_env import StepType

from torchrl_cadm.envs.dmc import FlatDMControlEnv


class DMCLoopStepper:
    """Step ``FlatDMControlEnv`` handles through their suite environments, into batched numpy arrays.

    Args:
        handles: the simulators' :class:`~torchrl_cadm.envs.dmc.FlatDMControlEnv` (one task).

    Example:
        >>> from torchrl_cadm.envs import get_task
        >>> handles = [get_task("dmc_cheetah_run").make_base_env() for _ in range(2)]
        >>> for h in handles:
        ...     _ = h.reset()
        >>> DMCLoopStepper(handles).step(np.zeros((2, 6), dtype=np.float32))[0].shape
        (2, 17)
    """

    def __init__(self, handles):
        if not handles or not all(isinstance(h, FlatDMControlEnv) for h in handles):
            raise ValueError("DMCLoopStepper needs FlatDMControlEnv handles")
        self.handles = tuple(handles)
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
        for handle, flag in zip(self.handles, warned.tolist()):
            vars(handle)["last_step_warned"] = flag  # a plain attribute: skip nn.Module.__setattr__
        return obs, reward, terminated, truncated, warned | ~finite

    def reset_sim(self, i: int) -> np.ndarray:
        """Reset simulator ``i`` (as ``FlatDMControlEnv.reset``) and return its flat observation."""
        handle = self.handles[i]
        vars(handle)["last_step_warned"] = False
        return self._flat(handle._env.reset().observation)

    def after_reset(self, rows: list[int]) -> None:
        """Nothing to do: every step reads the suite environments."""
