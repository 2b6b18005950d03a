"""``MujocoBatchStepper``: one env step of many CaDM MuJoCo simulators, the math batched across them.

The per-simulator work is only what MuJoCo must do for each one (write ``ctrl``, ``mj_step`` for
``frame_skip`` substeps, ``mj_rnePostConstraint`` as gymnasium does, copy ``qpos`` / ``qvel`` out);
controls, observations, rewards and the instability flags are computed for all simulators at once with
the env class's batched :meth:`~torchrl_cadm.envs.mujoco.sims.CaDMMujocoEnv.batch_ctrl` /
``batch_outputs``, written to give bit for bit what the class's scalar ``step`` gives env by env (tested).
"""

from __future__ import annotations

import mujoco
import numpy as np

from torchrl_cadm.envs.mujoco.sims import CaDMMujocoEnv
from torchrl_cadm.envs.steppers import step_matches_batch


class MujocoBatchStepper:
    """Step ``envs`` (CaDM MuJoCo gymnasium envs of one class) together, as ``env.step`` would one by one.

    The simulators' ``MjData`` arrays are read through views made once at construction (MuJoCo never
    reallocates them). The envs' own state is kept as ``env.step`` keeps it (``last_step_warned``, the
    stored forward velocity), so the envs can still be stepped or reset one by one.

    Args:
        envs: the gymnasium envs (see :meth:`supports`).

    Raises:
        ValueError: if :meth:`supports` is false for ``envs``.

    Example:
        >>> from torchrl_cadm.envs.mujoco.sims import CaDMHalfCheetahEnv
        >>> envs = [CaDMHalfCheetahEnv() for _ in range(2)]
        >>> for e in envs:
        ...     _ = e.reset(seed=0)
        >>> obs, reward, terminated, truncated, unstable = MujocoBatchStepper(envs).step(np.zeros((2, 6)))
        >>> obs.shape, reward.shape, unstable.tolist()
        ((2, 18), (2,), [False, False])
    """

    def __init__(self, envs):
        if not self.supports(envs):
            raise ValueError("MujocoBatchStepper needs CaDM MuJoCo envs of one class that keep the base step "
                             f"(got {sorted({type(env).__name__ for env in envs})})")
        self.envs = tuple(envs)
        self.env_class = type(envs[0])
        self.frame_skip = envs[0].frame_skip
        self._models = [env.model for env in envs]
        self._opts = [env.model.opt for env in envs]
        datas = [env.data for env in envs]
        views = [env.forward_position_view() for env in envs]
        self._forward = views[0] is not None
        self._per_env = [
            (m, d, d.ctrl, d.warning.number, d.qpos, d.qvel, v) for m, d, v in zip(self._models, datas, views)
        ]
        n, model = len(envs), envs[0].model
        self._qpos = np.empty((n, model.nq))
        self._qvel = np.empty((n, model.nv))
        self._warnings = np.empty((n, len(datas[0].warning.number)), dtype=datas[0].warning.number.dtype)
        self.after_reset(list(range(n)))

    @staticmethod
    def supports(envs) -> bool:
        """Whether ``envs`` can be stepped together: a non-empty sequence of one :class:`CaDMMujocoEnv`
        class whose ``step`` its ``batch_outputs`` reproduces (a subclass overriding ``step`` must be stepped by
        itself), with the same ``frame_skip`` and model sizes."""
        if not envs:
            return False
        cls = type(envs[0])
        if not isinstance(envs[0], CaDMMujocoEnv) or not step_matches_batch(cls, "batch_outputs"):
            return False
        first = envs[0]
        return all(type(env) is cls and env.frame_skip == first.frame_skip and env.model.nq == first.model.nq
                   and env.model.nv == first.model.nv for env in envs)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, ...]:
        """One env step of every simulator.

        Args:
            action: ``[n, nu]`` agent actions (any float dtype; used as float64, as ``env.step`` does).

        Returns:
            ``(obs [n, obs_dim] float32, reward [n] float64, terminated [n], truncated [n], unstable [n])``
            (bool flags); the tasks never terminate nor truncate; ``unstable`` is what ``MujocoTask.unstable`` reports: MuJoCo warned
            during the step or ``qpos`` / ``qvel`` are not finite.
        """
        n = len(self.envs)
        action = np.asarray(action, dtype=np.float64).reshape(n, -1)
        ctrl = self.env_class.batch_ctrl(action, self.envs)
        qpos, qvel, warnings = self._qpos, self._qvel, self._warnings
        x_before, x_after = np.zeros(n), np.zeros(n)
        frame_skip, forward = self.frame_skip, self._forward
        mj_step, mj_rne = mujoco.mj_step, mujoco.mj_rnePostConstraint
        for i, (model, data, ctrl_view, warning_view, qpos_view, qvel_view, x_view) in enumerate(self._per_env):
            if forward:
                x_before[i] = x_view[0]
            ctrl_view[:] = ctrl[i]
            warning_view[:] = 0
            mj_step(model, data, nstep=frame_skip)
            mj_rne(model, data)
            warnings[i] = warning_view
            qpos[i] = qpos_view
            qvel[i] = qvel_view
            if forward:
                x_after[i] = x_view[0]
        warned = warnings.any(-1)
        dt = self._dt
        velocity = (x_after - x_before) / dt
        obs, reward = self.env_class.batch_outputs(action, ctrl, velocity, qpos, qvel, dt)
        unstable = warned | ~(np.isfinite(qpos).all(-1) & np.isfinite(qvel).all(-1))
        for env, w, v in zip(self.envs, warned.tolist(), velocity.tolist()):
            env.last_step_warned = w
            if forward:
                env._x_velocity = v
        never = np.zeros(n, dtype=bool)
        return obs, reward, never, never.copy(), unstable

    def after_reset(self, rows: list[int]) -> None:
        """Re-read the simulators' step durations (everything else is read from ``MjData`` at every step)."""
        self._dt = np.array([opt.timestep for opt in self._opts]) * self.frame_skip
