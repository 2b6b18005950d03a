"""The classic-control simulators: gymnasium's CartPole and Pendulum with the CaDM rewards and starts.

``RandomCartPoleEnv``: gymnasium's ``CartPoleEnv`` dynamics, reward 1 while the *next* state is inside the thresholds
(:data:`CARTPOLE_X_LIMIT`, :data:`CARTPOLE_THETA_LIMIT`: |x| < 2.4, |theta| < 12 degrees) and 0 on the failing
step, which ends the episode. Termination is decided on the float32 observation the agent sees.

``RandomPendulumEnv``: the reference dynamics ``theta_dot += (3g/(2l) sin(theta) + 3/(m l^2) u) dt`` (gymnasium's),
observation ``[cos theta, sin theta, theta_dot]``. The agent-facing action is ``a`` in ``[-1, 1]`` and the applied
torque is ``u = 2a`` (as the original's action rescaling); the reward is on the current state,
``-(theta^2 + 0.1 theta_dot^2 + 0.001 a^2)``. Episodes start hanging down, ``theta ~ U[7pi/8, 9pi/8]`` (wrapped to
``[-pi, pi]``), ``theta_dot ~ U[-0.2, 0.2]``, as in the original CaDM env (``reset_mode="uniform"`` gives
gymnasium's ``theta ~ U[-pi, pi]``, ``theta_dot ~ U[-1, 1]``).

Both keep their physics as env attributes (what the tasks randomize) and can step a batch of envs at once
(:class:`~torchrl_cadm.envs.steppers.BatchSteppedEnv`).
"""

from __future__ import annotations

import math

import gymnasium
import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.envs.classic_control.pendulum import PendulumEnv, angle_normalize

from torchrl_cadm.envs.steppers import BatchSteppedEnv

CARTPOLE_X_LIMIT = 2.4
CARTPOLE_THETA_LIMIT = 12 * 2 * math.pi / 360
PENDULUM_RESET_MODES = ("down", "uniform")


def _sq(x: np.ndarray) -> np.ndarray:
    """``x ** 2`` as scalar Python / numpy computes it (C ``pow``), elementwise; numpy's array ``x ** 2`` is ``x * x``,
    which differs in the last bit now and then."""
    return np.float_power(x, 2)


class RandomCartPoleEnv(BatchSteppedEnv, CartPoleEnv):
    """gymnasium CartPole whose reward is 1 on surviving steps and 0 on the failing one.

    ``step`` is gymnasium's ``CartPoleEnv.step``; :meth:`step_batch` (the fused backend) is the same
    operations in the same order over a batch of envs, bit-identical (tested), reading the physics attributes
    (``force_mag``, ``length``, ``polemass_length``, ...) of each env at every step. The batched step does not
    keep gymnasium's counter of steps past a termination (which only feeds a warning).

    Example:
        >>> env = RandomCartPoleEnv()
        >>> obs, _ = env.reset(seed=0)
        >>> env.step(1)[1]
        1.0
    """

    _physics_attributes = ("force_mag", "polemass_length", "total_mass", "gravity", "length", "masspole", "tau")

    def step(self, action):
        obs, _, _, truncated, info = super().step(action)
        failed = bool(abs(obs[0]) > CARTPOLE_X_LIMIT or abs(obs[2]) > CARTPOLE_THETA_LIMIT)
        return obs, 0.0 if failed else 1.0, failed, truncated, info

    @classmethod
    def step_batch(cls, envs, action, physics, state):
        force_mag, polemass_length, total_mass, gravity, length, masspole, tau = physics
        x, x_dot, theta, theta_dot = state.T
        force = np.where(np.asarray(action).reshape(-1) == 1, force_mag, -force_mag)
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        temp = (force + polemass_length * np.square(theta_dot) * sintheta) / total_mass
        thetaacc = (gravity * sintheta - costheta * temp) / (
            length * (4.0 / 3.0 - masspole * np.square(costheta) / total_mass))
        xacc = temp - polemass_length * thetaacc * costheta / total_mass
        new = np.empty_like(state)
        if envs[0].kinematics_integrator == "euler":
            np.add(x, tau * x_dot, out=new[:, 0])
            np.add(x_dot, tau * xacc, out=new[:, 1])
            np.add(theta, tau * theta_dot, out=new[:, 2])
            np.add(theta_dot, tau * thetaacc, out=new[:, 3])
        else:  # semi-implicit euler
            np.add(x_dot, tau * xacc, out=new[:, 1])
            np.add(x, tau * new[:, 1], out=new[:, 0])
            np.add(theta_dot, tau * thetaacc, out=new[:, 3])
            np.add(theta, tau * new[:, 3], out=new[:, 2])
        for env, row in zip(envs, new):
            env.state = row
        obs = new.astype(np.float32)
        failed = (np.abs(obs[:, 0]) > CARTPOLE_X_LIMIT) | (np.abs(obs[:, 2]) > CARTPOLE_THETA_LIMIT)
        return obs, np.where(failed, 0.0, 1.0), failed, new


class RandomPendulumEnv(BatchSteppedEnv, PendulumEnv):
    """gymnasium Pendulum with actions in ``[-1, 1]`` (torque ``2a``), cost ``0.001 a^2`` and a hanging start.

    ``step`` is scalar numpy math per env; :meth:`step_batch` (the fused backend) is the same over a batch of
    envs, bit-identical (tested: scalar ``x ** 2`` is C ``pow``, so the batch uses ``np.float_power(x, 2)``, not
    numpy's ``x * x``), reading the physics attributes (``m``, ``l``, ``g``, ...) of each env at every step.

    Args:
        render_mode: gymnasium's render mode.
        reset_mode: the initial-state distribution. ``"down"`` (default, the original CaDM env's): hanging near
            the bottom, ``theta ~ U[7pi/8, 9pi/8]`` wrapped to ``[-pi, pi]``, ``theta_dot ~ U[-0.2, 0.2]``, so every
            episode needs a swing-up. ``"uniform"``: gymnasium's ``theta ~ U[-pi, pi]``, ``theta_dot ~ U[-1, 1]``.

    Example:
        >>> env = RandomPendulumEnv()
        >>> obs, _ = env.reset(seed=0)
        >>> env.action_space.high, bool(obs[0] < -0.9)   # cos(theta) near -1: hanging down
        (array([1.], dtype=float32), True)
    """

    _physics_attributes = ("m", "l", "g", "dt", "max_torque", "max_speed")

    def __init__(self, render_mode=None, reset_mode: str = "down"):
        if reset_mode not in PENDULUM_RESET_MODES:
            raise ValueError(f"unknown reset_mode {reset_mode!r}; valid choices: {', '.join(PENDULUM_RESET_MODES)}")
        super().__init__(render_mode=render_mode, g=10.0)
        self.reset_mode = reset_mode
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        if self.reset_mode == "uniform":
            return super().reset(seed=seed, options=options)
        gymnasium.Env.reset(self, seed=seed)  # seeds self.np_random
        theta, thdot = self.np_random.uniform(low=(0.875 * np.pi, -0.2), high=(1.125 * np.pi, 0.2))
        self.state = np.array([angle_normalize(theta), thdot])
        self.last_u = None
        return self._get_obs(), {}

    def step(self, action):
        th, thdot = self.state
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        u = self.max_torque * a
        cost = angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * a**2
        newthdot = thdot + (3 * self.g / (2 * self.l) * np.sin(th) + 3.0 / (self.m * self.l**2) * u) * self.dt
        newthdot = np.clip(newthdot, -self.max_speed, self.max_speed)
        self.state = np.array([th + newthdot * self.dt, newthdot])
        self.last_u = u
        return self._get_obs(), -float(cost), False, False, {}

    @classmethod
    def step_batch(cls, envs, action, physics, state):
        m, length, g, dt, max_torque, max_speed = physics
        th, thdot = state.T
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(len(envs), -1)[:, 0], -1.0, 1.0)
        u = max_torque * a
        cost = _sq(angle_normalize(th)) + 0.1 * _sq(thdot) + 0.001 * _sq(a)
        newthdot = thdot + (3 * g / (2 * length) * np.sin(th) + 3.0 / (m * _sq(length)) * u) * dt
        new = np.empty_like(state)
        np.clip(newthdot, -max_speed, max_speed, out=new[:, 1])
        np.add(th, new[:, 1] * dt, out=new[:, 0])
        for env, row, torque in zip(envs, new, u.tolist()):
            env.state = row
            env.last_u = torque
        obs = np.empty((len(envs), 3), dtype=np.float32)
        obs[:, 0] = np.cos(new[:, 0])
        obs[:, 1] = np.sin(new[:, 0])
        obs[:, 2] = new[:, 1]
        return obs, -cost, np.zeros(len(envs), dtype=bool), new
