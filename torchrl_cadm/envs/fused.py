"""``FusedTaskEnv``: the whole ``make_env`` stack in one TorchRL env with a hand-written batched hot path.

``make_env(backend="serial")`` composes TorchRL pieces (``SerialEnv`` of ``GymWrapper`` + ``RandomizePhysics`` +
``InstabilityGuard``, then ``TransitionHistory``, ``StepCounter``, ``InitTracker``); each piece costs a
TensorDict round trip per step. :class:`FusedTaskEnv` holds the ``num_envs`` simulators in-process, steps them
with its family's stepper (:mod:`torchrl_cadm.envs.steppers`) into numpy arrays and does the randomization, the
instability guard, the history, the step counting, ``is_init`` and the auto-reset with batched numpy ops,
building one TensorDict per output. Keys, shapes, dtypes, specs and (for the same seed and actions) every value
equal the serial backend's. It is ``make_env``'s default backend.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.base import NO_DEFAULT
from torchrl.envs import EnvBase

from torchrl_cadm.envs.randomize import draw_parameters, regime_corners
from torchrl_cadm.envs.serial import make_serial_env
from torchrl_cadm.envs.steppers import make_stepper
from torchrl_cadm.envs.task import Task, get_task

_REUSED = ("observation", "step_count")  # emitted root entries read back (by identity) at the next step
_HISTORY_SLOTS = (("observation_delta", "delta"), ("action", "hist_action"), ("mask", "mask"))


def _np(tensor: torch.Tensor) -> np.ndarray:
    """The tensor's numpy view (half the cost of ``detach().cpu().numpy()`` for plain CPU tensors)."""
    try:
        return tensor.numpy()
    except (RuntimeError, TypeError):  # requires grad, or not on the CPU
        return tensor.detach().cpu().numpy()


class FusedTaskEnv(EnvBase):
    """``num_envs`` randomized simulators of a task, fused into one batched TorchRL env.

    Equivalent to ``make_env(task, regime, num_envs, backend="serial")``: physics drawn at every (partial)
    reset with :func:`~torchrl_cadm.envs.randomize.sample_parameters`'s draw from each simulator's own seeded
    ``np_random`` and applied with ``task.set_physics`` before the simulator resets; the instability guard
    (non-finite observation / reward or ``task.unstable``: observation replaced by the last finite one, reward
    0, ``truncated`` and ``done`` set, a ``RuntimeWarning``); the last ``history_length`` transitions under
    ``("history", ...)``; ``step_count`` with truncation at ``task.episode_length``; ``is_init``. The specs
    are copied from a one-env serial ``make_env`` (:func:`~torchrl_cadm.envs.serial.make_serial_env`) built once
    at construction, so they cannot drift apart.

    ``set_seed(s)`` seeds simulator ``i`` with the ``i``-th seed of TorchRL's seed chain, as ``SerialEnv``
    does: the same seed gives the same parameter sequences and initial states as the serial backend.
    Tasks built on gymnasium simulators and the dm_control suite tasks are supported (:meth:`supports`).

    The simulators are stepped by the batched stepper of their family (``task.make_stepper``, see
    :func:`~torchrl_cadm.envs.steppers.make_stepper`: MuJoCo envs through their ``MjData`` with batched
    observations and rewards, classic-control envs with one numpy step for all, dm_control suite envs directly),
    or one by one through their gymnasium ``step`` for any other env class. The classic-control stepper keeps the simulators' physics attributes and state as arrays
    between resets: physics changed on a handle (``task.set_physics``) between resets takes effect at the
    simulator's next reset there (the MuJoCo and dm_control steppers read the model at every step).

    Args:
        task: a :class:`~torchrl_cadm.envs.Task` (built on a gymnasium env, or a dm_control task) or its name.
        regime: ``"train"``, ``"moderate"``, ``"extreme"`` or a custom list of corners.
        num_envs: number of simulators (batch size ``[num_envs]``).
        device: device of the outputs (the simulators run on the CPU).
        history_length: K of the transition history (0: no history keys).
        corners_per_env: optional, one regime per simulator (a name or a custom list of corners; e.g. one
            corner each, ``[[corner_a], [corner_b], ...]``): simulator ``i`` draws its physics from
            ``corners_per_env[i]`` instead of ``regime`` (``regime`` then only names the env), as a
            ``SerialEnv`` of ``make_single_env(task, corners_per_env[i])`` would.
        clip_actions: clip every action into the task's bounds before the simulators and the history see it
            (a Gaussian policy's samples leave the bounds); the input tensordict keeps the action it was given.
            Continuous tasks only; the serial backend has no such option.

    Attributes:
        max_steps: the truncation limit (``task.episode_length``; may be changed between episodes).
        num_unstable: how many env steps the instability guard has truncated.

    Raises:
        ValueError: unknown task or regime, a task :meth:`supports` refuses, bad ``num_envs`` /
            ``history_length``, ``corners_per_env`` not of length ``num_envs``, ``clip_actions`` on a discrete
            task.

    Example:
        >>> env = FusedTaskEnv("pendulum", "train", num_envs=3, history_length=4)
        >>> _ = env.set_seed(0)
        >>> td = env.rollout(5)
        >>> td["next", "history", "observation_delta"].shape
        torch.Size([3, 5, 4, 3])
    """

    def __init__(self, task: Task | str, regime="train", num_envs: int = 1, *,
                 device: str | torch.device = "cpu", history_length: int = 10, corners_per_env=None,
                 clip_actions: bool = False):
        task = get_task(task)
        if not self.supports(task):
            raise ValueError(
                f"backend 'fused' needs a task built on a gymnasium simulator or a dm_control suite task; "
                f"{task.name!r} is neither: use backend 'serial' or 'parallel'"
            )
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if isinstance(history_length, bool) or not isinstance(history_length, int) or history_length < 0:
            raise ValueError(f"history_length must be an int >= 0, got {history_length!r}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.task = task
        self.regime = regime
        self.corners = regime_corners(task, regime)
        if corners_per_env is None:
            self._env_corners = [self.corners] * num_envs
        else:
            if len(corners_per_env) != num_envs:
                raise ValueError(f"corners_per_env must give one regime per env ({num_envs}), "
                                 f"got {len(corners_per_env)}")
            self._env_corners = [regime_corners(task, corners) for corners in corners_per_env]
        self.num_envs = num_envs
        self.history_length = history_length
        self.max_steps = task.episode_length
        self.num_unstable = 0
        self._on_cpu = self.device is None or self.device.type == "cpu"
        self._copy_specs(regime)
        self._action_bounds = None
        if clip_actions:
            if task.discrete:
                raise ValueError(f"clip_actions is for continuous actions; {task.name!r} has discrete ones")
            space = self.full_action_spec[self.action_key].space
            self._action_bounds = (space.low, space.high)
        # the bare TorchRL wrappers are kept as handles (what task.set_physics / np_random / unstable take);
        # their simulators (gymnasium envs, dm_control suite envs) are stepped directly by the stepper
        self._handles = [task.make_base_env() for _ in range(num_envs)]
        self._sims = [task.gym_env(handle) for handle in self._handles]
        self._stepper = make_stepper(task, self._handles, self._sims)
        self._reset_sim = getattr(self._stepper, "reset_sim", None) or (lambda i: self._sims[i].reset()[0])
        self._last_obs = np.zeros((num_envs, task.obs_dim), dtype=np.float32)  # the guard's last finite obs
        self._true_column = np.ones((num_envs, 1), dtype=bool)
        # emitted tensors and the step's arrays (a plain dict: Module attribute assignment is slow on the hot path)
        self._cache: dict = {}
        self._physics = {  # float32 numpy arrays [num_envs, *shape]: the true parameters of every simulator
            name: np.zeros((num_envs, *task.parameter_shape(name)), dtype=np.float32) for name in task.parameter_names
        }

    @staticmethod
    def supports(task: Task | str) -> bool:
        """Whether the task can be fused (``task.fusable``: it is built on a gymnasium simulator, or it is a
        dm_control suite task).

        Example:
            >>> FusedTaskEnv.supports("halfcheetah"), FusedTaskEnv.supports("dmc_cheetah_run")
            (True, True)
        """
        return get_task(task).fusable

    @property
    def handles(self) -> tuple:
        """The simulators' bare TorchRL wrappers (what ``task.set_physics`` / ``task.np_random`` take), one per env."""
        return tuple(self._handles)

    # ------------------------------------------------------------------ specs
    def _copy_specs(self, regime) -> None:
        probe = make_serial_env(self.task, regime, num_envs=1, history_length=self.history_length)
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

    def _td(self, source: dict) -> TensorDict:
        """``TensorDict._new_unsafe(source, batch_size, device)`` (nested dicts become nested tensordicts), with the
        device set afterwards: the same tensordict without re-parsing the device for every node, a measurable
        share of a batch step."""
        if not self._on_cpu or self.device is None:
            return TensorDict._new_unsafe(source, batch_size=self.batch_size, device=self.device)
        td = TensorDict._new_unsafe(source, batch_size=self.batch_size)
        device = self.device
        td._device = device
        for key, value in source.items():
            if type(value) is dict:
                td._tensordict[key]._device = device
        return td

    def _physics_td(self) -> dict:
        """The episode's physics tensors, emitted (as RandomizePhysics does) as the same tensors every step.

        They are copies of the env's own values, and a copy is re-made if anything wrote into the emitted
        ones in place (their ``_version`` moved), so what is emitted is always the true physics."""
        emitted = self._cache.get("physics")
        if emitted is None or any(t._version != v for t, v in emitted[1]):
            tensors = {name: self._tensor(value.copy()) for name, value in self._physics.items()}
            emitted = (tensors, [(t, t._version) for t in tensors.values()])
            self._cache["physics"] = emitted
        return dict(emitted[0])

    def _input_array(self, tensordict: TensorDictBase, key: str, slot: str) -> np.ndarray:
        """``tensordict[key]`` as numpy: the array kept from the last emission when the tensor is the one emitted
        (it shares its memory, so in-place edits show), else a conversion."""
        tensor = tensordict._get_str(key, NO_DEFAULT)
        kept = self._cache.get(slot)
        if kept is not None and kept[0] is tensor:
            return kept[1]
        return _np(tensor)

    def _emit(self, slot: str, array: np.ndarray) -> torch.Tensor:
        tensor = self._tensor(array)
        if self._on_cpu:
            self._cache[slot] = (tensor, array)
        return tensor

    def _history_td(self, delta, action, mask) -> dict:
        return {"observation_delta": self._emit("delta", delta), "action": self._emit("hist_action", action),
                "mask": self._emit("mask", mask)}

    def _empty_history(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k, task = self.history_length, self.task
        return (np.zeros((n, k, task.obs_dim), dtype=np.float32), np.zeros((n, k, task.action_dim), dtype=np.float32),
                np.zeros((n, k), dtype=bool))

    # ------------------------------------------------------------------ reset
    def _reset_rows(self, rows: list[int]) -> np.ndarray:
        """Draw and apply new physics for the simulators ``rows``, reset them; return their (finite) observations."""
        task = self.task
        obs = np.empty((len(rows), task.obs_dim), dtype=np.float32)
        physics = self._physics
        for j, i in enumerate(rows):
            handle = self._handles[i]
            params = draw_parameters(task, self._env_corners[i], task.np_random(handle))
            task.set_physics(handle, params)
            for name, value in params.items():
                physics[name][i] = value
            obs[j] = self._reset_sim(i)
        self._stepper.after_reset(rows)
        self._cache["physics"] = None
        if not np.isfinite(obs).all():
            obs = np.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0)
        self._last_obs[rows] = obs
        return obs

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.num_envs
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            reset = np.ones(n, dtype=bool)
        else:
            reset = _np(reset.reshape(n, -1).any(-1))
        rows = reset.nonzero()[0].tolist()
        obs = self._last_obs.copy()
        if rows:
            obs[rows] = self._reset_rows(rows)
        step_count = None if tensordict is None else tensordict.get("step_count", None)
        step_count = np.zeros((n, 1), dtype=np.int64) if step_count is None else _np(step_count).reshape(n, 1).copy()
        step_count[rows] = 0
        truncated = step_count >= self.max_steps
        source = {
            "observation": self._emit("observation", obs),
            "physics": self._physics_td(),
            "step_count": self._emit("step_count", step_count),
            "is_init": self._tensor(reset[:, None].copy()),
            "done": self._tensor(truncated.copy()),
            "terminated": self._tensor(np.zeros((n, 1), dtype=bool)),
            "truncated": self._tensor(truncated),
        }
        if self.history_length:
            source["history"] = self._history_td(*self._empty_history(n))
        return self._td(source)

    # ------------------------------------------------------------------ step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n, task = self.num_envs, self.task
        action = tensordict._get_str("action", NO_DEFAULT)
        if self._action_bounds is not None:
            action = action.clamp(*self._action_bounds)
        commands = _np(action)
        if task.discrete:
            commands = commands.argmax(-1)
        obs, reward, terminated, truncated, unstable = self._stepper.step(commands)
        reward = np.asarray(reward, dtype=np.float32)  # as GymWrapper casts the float rewards
        if np.count_nonzero(unstable) or not np.isfinite(obs.sum() + reward.sum()):
            bad = unstable | ~np.isfinite(obs).all(-1) | ~np.isfinite(reward)
            self._guard(bad, obs, reward, truncated)
        history = self._next_history(tensordict, action, obs) if self.history_length else None
        self._last_obs[:] = obs  # in place: a Module attribute assignment costs more than the copy
        # the rest in numpy (cheaper per call than torch on these small arrays), wrapped without copies
        step_count = self._input_array(tensordict, "step_count", "step_count").reshape(n, 1) + 1
        terminated = terminated[:, None]
        truncated = truncated[:, None] | (step_count >= self.max_steps)
        done = terminated | truncated
        arrays = {"observation": obs, "terminated": terminated, "truncated": truncated, "done": done,
                  "step_count": step_count}
        source = {key: (self._emit(key, value) if key in _REUSED else self._tensor(value))
                  for key, value in arrays.items()}
        source["reward"] = self._tensor(reward[:, None])
        source["physics"] = self._physics_td()
        source["is_init"] = self._tensor(np.zeros((n, 1), dtype=bool))
        if history is not None:
            source["history"] = self._history_td(*history)
        # for the fast step_mdp / auto-reset of step_and_maybe_reset
        self._cache["last"] = (source, arrays, history)
        return self._td(source)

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

    def _next_history(self, tensordict: TensorDictBase, action: torch.Tensor, next_obs: np.ndarray):
        """Shift the input history by one transition and append ``(s' - s, a)`` (as ``TransitionHistory``)."""
        n, task = self.num_envs, self.task
        obs = self._input_array(tensordict, "observation", "observation")
        history = tensordict._get_str("history", None)
        if history is None:
            delta, hist_action, mask = self._empty_history(n)
        else:
            delta, hist_action, mask = (self._input_array(history, key, slot) for key, slot in _HISTORY_SLOTS)
        # fresh arrays (emitted tensors are never written again), the newest transition in the last slot
        new_delta = np.concatenate((delta[:, 1:], (next_obs - obs)[:, None]), axis=1)
        new_action = np.concatenate((hist_action[:, 1:], _np(action).reshape(n, 1, task.action_dim)), axis=1,
                                    dtype=np.float32)
        new_mask = np.concatenate((mask[:, 1:], self._true_column), axis=1)
        return new_delta, new_action, new_mask

    # ------------------------------------------------------------------ fast paths
    def step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``EnvBase.step`` without the generic post-processing ``_step`` output does not need (complete done
        keys, right shapes); partial steps (``"_step"``) and preset ``"next"`` entries take the generic path."""
        if tensordict._get_str("_step", None) is not None or tensordict._get_str("next", None) is not None:
            tensordict = super().step(tensordict)
            self._cache["last"] = None  # the generic path may have changed what _step returned
            return tensordict
        self._assert_tensordict_shape(tensordict)
        tensordict._set_str("next", self._step(tensordict), validated=True, inplace=False)
        return tensordict

    def _step_and_maybe_reset(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        """``step``, then TorchRL's ``step_mdp`` and ``maybe_reset`` written out for this env's own keys: the same
        root tensordict (the next entries but the reward, the other input entries kept; at a partial auto-reset
        the reset envs' entries replaced, and those of keys the reset does not write zeroed, as TorchRL does)."""
        if self._post_step_mdp_hooks is not None or self.__dict__.get("_torchrl_native_autoreset", False):
            return super()._step_and_maybe_reset(tensordict)
        if tensordict.device != self.device:
            tensordict = tensordict.to(self.device)
        tensordict = self.step(tensordict)
        last = self._cache.get("last")
        self._cache["last"] = None
        if last is None:  # the generic step path ran
            root = self._step_mdp(tensordict)
            return tensordict, self.maybe_reset(root)
        source, arrays, history = last
        done = arrays["done"].reshape(-1)
        entries = getattr(tensordict, "_tensordict", None)  # a TensorDict's own dict of entries
        extras = {key: value for key, value in (tensordict.items() if entries is None else entries.items())
                  if key not in source and key not in ("next", "_reset") or key == "reward"}
        if not np.count_nonzero(done):
            root = {key: dict(value) if isinstance(value, dict) else value
                    for key, value in source.items() if key != "reward"}
            root.update((key, value.copy() if isinstance(value, TensorDictBase) else value)
                        for key, value in extras.items())
            return tensordict, self._td(root)
        return tensordict, self._auto_reset(done, arrays, history, extras)

    def _auto_reset(self, done: np.ndarray, arrays: dict, history, extras: dict) -> TensorDictBase:
        """The root after a step in which the envs ``done`` ended: they are reset, the others carry on."""
        rows = done.nonzero()[0].tolist()
        obs = arrays["observation"].copy()
        obs[rows] = self._reset_rows(rows)
        step_count = arrays["step_count"].copy()
        step_count[rows] = 0
        carry_on = ~done[:, None]
        flags = {key: arrays[key] & carry_on for key in ("terminated", "truncated", "done")}
        if self.max_steps <= 0:  # what _reset writes for truncated / done
            flags["truncated"][rows] = flags["done"][rows] = True
        source = {
            "observation": self._emit("observation", obs),
            "physics": self._physics_td(),
            "step_count": self._emit("step_count", step_count),
            "is_init": self._tensor(done[:, None].copy()),
            **{key: self._tensor(value) for key, value in flags.items()},
        }
        if history is not None:
            delta, hist_action, mask = history
            keep = carry_on[:, :, None]  # a select, not a product: +0.0 in the reset rows, as a fresh history
            source["history"] = self._history_td(np.where(keep, delta, np.float32(0)),
                                                 np.where(keep, hist_action, np.float32(0)), mask & carry_on)
        if extras and not done.all():  # TorchRL pads the entries the reset does not write with zeros
            keep = None
            for key, value in extras.items():
                if isinstance(value, TensorDictBase):
                    keep = self._tensor(~done) if keep is None else keep
                    extras[key] = value.where(keep, other=value.empty(), pad=0)
                elif value.device.type == "cpu" and not value.requires_grad:
                    array = value.numpy().copy()  # numpy: cheaper than torch.where on these small arrays
                    array[rows] = 0
                    extras[key] = torch.from_numpy(array)
                else:
                    mask = torch.as_tensor(~done, device=value.device).reshape(-1, *[1] * (value.ndim - 1))
                    extras[key] = torch.where(mask, value, torch.zeros((), dtype=value.dtype, device=value.device))
        source.update(extras)
        return self._td(source)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for sim in getattr(self, "_sims", ()):
            sim.close()
        self._sims = []
        super().close(raise_if_closed=raise_if_closed)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(task={self.task.name!r}, regime={self.regime!r}, "
                f"num_envs={self.num_envs}, history_length={self.history_length})")

