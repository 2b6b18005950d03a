"""The instability guard: a simulator that blows up ends the episode as truncated, never with NaN data."""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from torchrl_cadm.envs.task import Task, get_task


class InstabilityGuard(Transform):
    """Truncate the episode when the step produced a non-finite observation or reward or the task reports
    the simulator unstable (``task.unstable(base_env)``, e.g. MuJoCo warnings).

    On such a step a ``RuntimeWarning`` is issued, the observation is replaced by the last finite one
    (the observation before the step), the reward by zero, and ``truncated`` and ``done`` are set.
    Place it directly on the env that owns the simulator, after :class:`RandomizePhysics`.

    Args:
        task: a :class:`Task` or its name (for ``task.unstable``).
        observation_key: key of the observation. Defaults to ``"observation"``.
        reward_key: key of the reward. Defaults to ``"reward"``.
        base_env: the env passed to ``task.unstable`` (defaults to the parent's ``base_env``).

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> task = get_task("pendulum")
        >>> env = TransformedEnv(task.make_base_env(), InstabilityGuard(task))
        >>> bool(env.rollout(3)["next", "observation"].isfinite().all())
        True
    """

    def __init__(self, task: Task | str, *, observation_key="observation", reward_key="reward", base_env=None):
        self.task = get_task(task)
        self.observation_key = observation_key
        self.reward_key = reward_key
        super().__init__(in_keys=[observation_key, reward_key], out_keys=[observation_key, reward_key])
        self._base_env = base_env
        self._last_obs: torch.Tensor | None = None
        self.num_unstable = 0

    @property
    def simulator(self):
        if self._base_env is not None:
            return self._base_env
        return self.parent.base_env

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        obs = tensordict_reset.get(self.observation_key)
        self._last_obs = torch.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0).clone()
        tensordict_reset.set(self.observation_key, self._last_obs.clone())
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        obs = next_tensordict.get(self.observation_key)
        reward = next_tensordict.get(self.reward_key)
        unstable = self.task.unstable(self.simulator)
        # fast path (every normal step): one reduction; NaN/Inf anywhere makes the sum non-finite
        if not unstable and bool(torch.isfinite(obs.sum() + reward.sum())):
            self._last_obs = obs
            return next_tensordict
        batch = next_tensordict.batch_size
        nb = len(batch)
        bad = ~torch.isfinite(obs).reshape(*batch, -1).all(-1) | ~torch.isfinite(reward).reshape(*batch, -1).all(-1)
        if unstable:
            bad = torch.ones_like(bad)
        if bad.any():
            self.num_unstable += int(bad.sum())
            warnings.warn(
                f"{self.task.name}: the simulation went unstable (non-finite state or reward, or simulator "
                "warning); the episode is truncated",
                RuntimeWarning,
                stacklevel=2,
            )
            last = self._last_obs if self._last_obs is not None else torch.zeros_like(obs)
            obs = torch.where(bad.reshape(*batch, *[1] * (obs.ndim - nb)), last, obs)
            obs = torch.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0)
            reward = torch.where(bad.reshape(*batch, *[1] * (reward.ndim - nb)), torch.zeros_like(reward), reward)
            next_tensordict.set(self.observation_key, obs)
            next_tensordict.set(self.reward_key, reward)
            for key in ("truncated", "done"):
                flag = next_tensordict.get(key, None)
                if flag is not None:
                    next_tensordict.set(key, flag | bad.reshape(flag.shape))
        self._last_obs = obs
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}(task={self.task.name!r})"
