"""``FusedTaskEnv``: the whole ``make_env`` stack in one TorchRL env with a hand-written batched hot path.

``make_env(backend="serial")`` composes TorchRL pieces (``SerialEnv`` of ``GymWrapper`` + ``RandomizePhysics`` +
``InstabilityGuard``, then ``TransitionHistory``, ``StepCounter``, ``InitTracker``); each piece costs a
TensorDict round trip per step. :class:`FusedTaskEnv` holds the ``num_envs`` gymnasium simulators in-process,
steps them in one Python loop into numpy arrays and does the randomization, the instability
guard, the history, the step counting and ``is_init`` with batched numpy ops, building one TensorDict per
batch step. Keys, shapes, dtypes, specs and (for the same seed and actions) every value equal ``make_env``'s.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from torchrl_cadm.envs.base import Task, get_task
from torchrl_cadm.envs.randomize import regime_corners, sample_parameters
from torchrl_cadm.envs.steppers import make_stepper

_HISTORY_ENTRIES = ("observation_delta", "action", "mask")


def _np(tensor: torch.Tensor) -> np.ndarray:
    """The tensor's numpy view (half the cost of ``detach().cpu().numpy()`` for plain CPU tensors)."""
    try:
        return tensor.numpy()
    except (RuntimeError, TypeError):  # requires grad, or not on the CPU
        return tensor.detach().cpu().numpy()


class FusedTaskEnv(EnvBase):
    """``num_envs`` randomized simulators of a gymnasium-based task, fused into one batched TorchRL env.

    Equivalent to ``make_env(task, regime, num_envs, backend="serial")``: physics drawn at every (partial)
    reset with :func:`~torchrl_cadm.envs.randomize.sample_parameters` from each simulator's own seeded
    ``np_random`` and applied with ``task.set_physics`` before the simulator resets; the instability guard
    (non-finite observation / reward or ``task.unstable``: observation replaced by the last finite one, reward
    0, ``truncated`` and ``done`` set, a ``RuntimeWarning``); the last ``history_length`` transitions under
    ``("history", ...)``; ``step_count`` with truncation at ``task.episode_length``; ``is_init``. The specs
    are copied from a one-env ``make_env`` built once at construction, so they cannot drift apart.

    ``set_seed(s)`` seeds simulator ``i`` with the ``i``-th seed of TorchRL's seed chain, as ``SerialEnv``
    does: the same seed gives the same parameter sequences and initial states as the serial backend.
    dm_control tasks (no gymnasium simulator) are not supported; use ``backend="serial"`` for them.

    Args:
        task: a :class:`~torchrl_cadm.envs.Task` (built on a gymnasium env) or its name.
        regime: ``"train"``, ``"moderate"``, ``"extreme"`` or a custom list of corners.
        num_envs: number of simulators (batch size ``[num_envs]``).
        device: device of the outputs (the simulators run on the CPU).
        history_length: K of the transition history (0: no history keys).

    Attributes:
        max_steps: the truncation limit (``task.episode_length``; may be changed between episodes).
        num_unstable: how many env steps the instability guard has truncated.

    Raises:
        ValueError: unknown task or regime, a task without a gymnasium simulator, bad ``num_envs`` /
            ``history_length``.

    Example:
        >>> env = FusedTaskEnv("pendulum", "train", num_envs=3, history_length=4)
        >>> _ = env.set_seed(0)
        >>> td = env.rollout(5)
        >>> td["next", "history", "observation_delta"].shape
        torch.Size([3, 5, 4, 3])
    """

    def __init__(self, task: Task | str, regime="train", num_envs: int = 1, *,
                 device: str | torch.device = "cpu", history_length: int = 10):
        task = get_task(task)
        if task.gym_id is None:
            raise ValueError(
                f"backend 'fused' needs a task built on a gymnasium simulator; {task.name!r} is not "
                "(dm_control tasks): use backend 'serial' or 'parallel'"
            )
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if isinstance(history_length, bool) or not isinstance(history_length, int) or history_length < 0:
            raise ValueError(f"history_length must be an int >= 0, got {history_length!r}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.task = task
        self.regime = regime
        self.corners = regime_corners(task, regime)
        self.num_envs = num_envs
        self.history_length = history_length
        self.max_steps = task.episode_length
        self.num_unstable = 0
        self._on_cpu = self.device is None or self.device.type == "cpu"
        self._copy_specs(regime)
        # the bare TorchRL wrappers are kept as handles (what task.set_physics / np_random / unstable take);
        # their gymnasium envs are stepped directly
        self._handles = [task.make_base_env() for _ in range(num_envs)]
        self._sims = [task.gym_env(handle) for handle in self._handles]
        self._stepper = make_stepper(task, self._handles, self._sims)
        self._last_obs = np.zeros((num_envs, task.obs_dim), dtype=np.float32)  # the guard's last finite obs
        self._last_source = [None]  # a mutable slot: Module attribute assignment is slow on the hot path
        self._physics = {
            name: torch.zeros(num_envs, *task.parameter_shape(name)) for name in task.parameter_names
        }

    @property
    def handles(self) -> tuple:
        """The simulators' bare TorchRL wrappers (what ``task.set_physics`` / ``task.np_random`` take), one per env."""
        return tuple(self._handles)

    # ------------------------------------------------------------------ specs
    def _copy_specs(self, regime) -> None:
        from torchrl_cadm.envs.factory import make_env

        probe = make_env(self.task, regime, num_envs=1, seed=None, history_length=self.history_length,
                         backend="serial")
        n = self.num_envs
        cpu = torch.device("cpu")

        def batched(spec):
            return spec.expand(n, *spec.shape).to(self.device or cpu)

        self.full_observation_spec = batched(probe.full_observation_spec_unbatched)
        self.full_reward_spec = batched(probe.full_reward_spec_unbatched)
        self.full_done_spec = batched(probe.full_done_spec_unbatched)
        self.full_action_spec = batched(probe.full_action_spec_unbatched)
        self.full_state_spec = batched(probe.full_state_spec_unbatched)
        # the probe's SerialEnv never started (no workers); closing it would change torch's thread count

    # ------------------------------------------------------------------ seeding
    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Seed simulator ``i`` with the ``i``-th seed of TorchRL's chain (as ``SerialEnv``); return the next seed."""
        for handle in self._handles:
            seed = handle.set_seed(seed, static_seed=static_seed)
        return seed

    def _set_seed(self, seed: int | None) -> None:
        self.set_seed(seed)

    # ------------------------------------------------------------------ helpers
    def _out(self, tensor: torch.Tensor) -> torch.Tensor:
        return tensor if self._on_cpu else tensor.to(self.device)

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        return self._out(torch.from_numpy(array))

    def _physics_td(self) -> dict:
        # fresh tensors each time: TorchRL may write partial-reset data into returned tensors in place
        return {name: self._out(value.clone()) for name, value in self._physics.items()}

    def _history_td(self, delta, action, mask) -> dict:
        return {"observation_delta": self._out(delta), "action": self._out(action), "mask": self._out(mask)}

    # ------------------------------------------------------------------ reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n, task = self.num_envs, self.task
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            reset = torch.ones(n, dtype=torch.bool)
        else:
            reset = reset.reshape(n, -1).any(-1).cpu()
        obs = self._last_obs.copy()
        drawn = {}
        for i in reset.nonzero().flatten().tolist():
            handle = self._handles[i]
            params = sample_parameters(task, self.corners, task.np_random(handle))
            task.set_physics(handle, params)
            drawn[i] = params
            obs[i] = self._sims[i].reset()[0]
        if drawn:
            index = torch.tensor(list(drawn))
            for name in task.parameter_names:
                values = torch.as_tensor(np.stack([drawn[i][name] for i in drawn]), dtype=torch.float32)
                self._physics[name] = self._physics[name].index_put((index,), values)
        obs = np.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0)
        self._last_obs[:] = obs
        done = torch.zeros(n, 1, dtype=torch.bool)
        step_count = None if tensordict is None else tensordict.get("step_count", None)
        if step_count is None:
            step_count = torch.zeros(n, 1, dtype=torch.int64)
        step_count = torch.where(reset.unsqueeze(-1), 0, step_count.cpu().reshape(n, 1))
        truncated = step_count >= self.max_steps
        source = {
            "observation": self._out(torch.from_numpy(obs.copy())),
            "physics": self._physics_td(),
            "step_count": self._out(step_count),
            "is_init": self._out(reset.unsqueeze(-1).clone()),
            "done": self._out(truncated.clone()),
            "terminated": self._out(done),
            "truncated": self._out(truncated),
        }
        if self.history_length:
            k = self.history_length
            source["history"] = self._history_td(
                torch.zeros(n, k, task.obs_dim), torch.zeros(n, k, task.action_dim),
                torch.zeros(n, k, dtype=torch.bool))
        return TensorDict._new_unsafe(source, batch_size=self.batch_size, device=self.device)

    # ------------------------------------------------------------------ step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n, task = self.num_envs, self.task
        action = tensordict.get("action")
        commands = action.detach().cpu().numpy()
        if task.discrete:
            commands = commands.argmax(-1)
        obs, reward, terminated, truncated, unstable = self._stepper.step(commands)
        reward = np.asarray(reward, dtype=np.float32)  # as GymWrapper casts the float rewards
        if unstable.any() or not np.isfinite(obs.sum() + reward.sum()):
            bad = unstable | ~np.isfinite(obs).all(-1) | ~np.isfinite(reward)
            self._guard(bad, obs, reward, truncated)
        self._last_obs[:] = obs  # in place: a Module attribute assignment costs more than the copy
        # the rest in numpy (cheaper per call than torch on these small arrays), wrapped without copies
        step_count = _np(tensordict.get("step_count")).reshape(n, 1) + 1
        terminated = terminated[:, None]
        truncated = truncated[:, None] | (step_count >= self.max_steps)
        source = {
            "observation": self._tensor(obs),
            "reward": self._tensor(reward[:, None]),
            "terminated": self._tensor(terminated),
            "truncated": self._tensor(truncated),
            "done": self._tensor(terminated | truncated),
            "physics": self._physics_td(),
            "step_count": self._tensor(step_count),
            "is_init": self._tensor(np.zeros((n, 1), dtype=bool)),
        }
        if self.history_length:
            source["history"] = self._next_history(tensordict, action, obs)
        self._last_source[0] = source  # the plain dicts, for the fast step_mdp of step_and_maybe_reset
        return TensorDict._new_unsafe(source, batch_size=self.batch_size, device=self.device)

    def _guard(self, bad: np.ndarray, obs: np.ndarray, reward: np.ndarray, truncated: np.ndarray) -> None:
        """The instability guard on the envs flagged ``bad`` (in place on the step's arrays)."""
        self.num_unstable += int(bad.sum())
        warnings.warn(
            f"{self.task.name}: the simulation went unstable (non-finite state or reward, or simulator "
            f"warning) in {int(bad.sum())} of {self.num_envs} envs; their episodes are truncated",
            RuntimeWarning,
            stacklevel=3,
        )
        obs[bad] = self._last_obs[bad]
        np.nan_to_num(obs, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
        reward[bad] = 0.0
        truncated |= bad

    def _next_history(self, tensordict: TensorDictBase, action: torch.Tensor, next_obs: np.ndarray) -> dict:
        """Shift the input history by one transition and append ``(s' - s, a)`` (as ``TransitionHistory``)."""
        n, k, task = self.num_envs, self.history_length, self.task
        obs = _np(tensordict.get("observation"))
        history = tensordict.get("history", None)
        if history is None:
            delta = np.zeros((n, k, task.obs_dim), dtype=np.float32)
            hist_action = np.zeros((n, k, task.action_dim), dtype=np.float32)
            mask = np.zeros((n, k), dtype=bool)
        else:
            delta, hist_action, mask = (_np(history.get(key)) for key in _HISTORY_ENTRIES)
        new_action = _np(action).astype(np.float32).reshape(n, 1, task.action_dim)
        return self._history_td(
            self._tensor(np.concatenate([delta[:, 1:], (next_obs - obs)[:, None]], axis=1)),
            self._tensor(np.concatenate([hist_action[:, 1:], new_action], axis=1)),
            self._tensor(np.concatenate([mask[:, 1:], np.ones((n, 1), dtype=bool)], axis=1)),
        )

    # ------------------------------------------------------------------ fast paths
    def step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``EnvBase.step`` without the generic post-processing ``_step`` output does not need (complete done
        keys, right shapes); partial steps (``"_step"``) and preset ``"next"`` entries take the generic path."""
        if "_step" in tensordict.keys() or "next" in tensordict.keys():
            tensordict = super().step(tensordict)
            self._last_source[0] = None  # the generic path may have changed what _step returned
            return tensordict
        self._assert_tensordict_shape(tensordict)
        tensordict._set_str("next", self._step(tensordict), validated=True, inplace=False)
        return tensordict

    def _step_and_maybe_reset(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        if self._post_step_mdp_hooks is not None or self.__dict__.get("_torchrl_native_autoreset", False):
            return super()._step_and_maybe_reset(tensordict)
        if tensordict.device != self.device:
            tensordict = tensordict.to(self.device)
        tensordict = self.step(tensordict)
        next_td = tensordict.get("next")
        # step_mdp: the next entries (reward aside) become the root, with new nested containers; the other root
        # entries (action, policy outputs, collector keys) are kept, as TorchRL's env._step_mdp does
        last = self._last_source[0]
        self._last_source[0] = None
        if last is not None:
            source = {key: dict(value) if isinstance(value, dict) else value
                      for key, value in last.items() if key != "reward"}
        else:  # the generic step path ran
            source = {key: value.copy() if isinstance(value, TensorDictBase) else value
                      for key, value in next_td.items() if key != "reward"}
        for key, value in tensordict.items():
            if key not in source and key not in ("next", "_reset"):
                source[key] = value.copy() if isinstance(value, TensorDictBase) else value
        root = TensorDict._new_unsafe(source, batch_size=self.batch_size, device=self.device)
        if next_td.get("done").any():
            root = self.maybe_reset(root)
        return tensordict, root

    def close(self, *, raise_if_closed: bool = True) -> None:
        for sim in getattr(self, "_sims", ()):
            sim.close()
        self._sims = []
        super().close(raise_if_closed=raise_if_closed)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(task={self.task.name!r}, regime={self.regime!r}, "
                f"num_envs={self.num_envs}, history_length={self.history_length})")

