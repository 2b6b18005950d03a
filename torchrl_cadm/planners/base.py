"""Shared machinery of the shooting planners: reading the TensorDict, bounds, RNG, particles."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.modules.planners import MPCPlannerBase

from torchrl_cadm.planners import model_api
from torchrl_cadm.precision import check_precision, precision_context
from torchrl_cadm.planners.rollout import check_propagation, imagined_returns, member_context, particle_layout

__all__ = ["ShootingPlannerBase"]


class ShootingPlannerBase(MPCPlannerBase):
    """Base of the planners: plans a batch of envs at once in plain tensors.

    Subclasses implement :meth:`plan` on plain tensors. ``planning(td)`` reads the
    observation ``[*batch, obs_dim]`` and the optional context (``[*batch, ctx]`` or
    ``[*batch, E, ctx]``) and the episode-start flags, flattens the batch to ``B`` envs, calls
    ``plan`` under ``torch.no_grad()`` and returns ``[*batch, act_dim]`` actions.

    Args:
        env: a :class:`~torchrl_cadm.planners.DynamicsModelEnv` (gives model, task, specs).
        planning_horizon: ``H``.
        num_candidates: ``N`` action sequences per env (per iteration).
        num_particles: ``P`` per candidate, a multiple of the model's ensemble size.
        propagation: ``"ts_inf"`` or ``"ts_1"``.
        sample: sample probabilistic members during imagination.
        seed: seed of the planner's own RNG (``None``: torch's global RNG).
        batch_invariant_noise: draw env row ``r``'s noise from its own stream seeded ``seed + r``, so
            planning env ``r`` alone (with seed ``seed + r``) gives the same plan as row ``r`` of a batch.
        compile: ``torch.compile`` the imagined trajectory (models with ``planning_step``, TS-inf): the
            per-op overhead of the horizon loop goes; every new (envs, candidates) shape compiles once (tens of
            seconds on a CPU), so it pays off in long runs. Needs a working C++ compiler on CPU.
        precision: ``"fp32"`` (default), ``"bf16"`` (the model's matmuls under bf16 autocast; fast on GPUs and
            AMX CPUs, many times slower on AVX2-only CPUs) or ``"tf32"`` (CUDA); states, returns, CEM statistics
            and weights stay fp32 (:mod:`torchrl_cadm.precision`).
        is_init_key / step_count_key: episode-start flags (``is_init`` True or step count 0) reset
            the warm start of those envs.
        action_key: where the action is written.
    """

    def __init__(self, env, planning_horizon: int = 30, num_candidates: int = 200, *, num_particles: int = 1,
                 propagation: str = "ts_inf", sample: bool = True, seed: int | None = None,
                 batch_invariant_noise: bool = False, compile: bool = False, precision: str = "fp32",
                 is_init_key="is_init",
                 step_count_key="step_count", action_key="action"):
        super().__init__(env, action_key=action_key)
        if planning_horizon < 1 or num_candidates < 1:
            raise ValueError("planning_horizon and num_candidates must be >= 1")
        self.model, self.task = env.dynamics, env.task
        self.ensemble_size = model_api.ensemble_size(self.model)
        particle_layout(num_particles, self.ensemble_size)
        self.planning_horizon, self.num_candidates = planning_horizon, num_candidates
        self.num_particles, self.propagation = num_particles, check_propagation(propagation)
        self.sample = sample
        self.observation_key, self.context_key = env.observation_key, env.context_key
        self.uses_context = model_api.context_dim(self.model) > 0
        self.is_init_key, self.step_count_key = is_init_key, step_count_key
        self.discrete = bool(getattr(self.task, "discrete", False))
        self.action_dim = self.task.action_dim
        if self.discrete:
            low, high = torch.zeros(self.action_dim), torch.ones(self.action_dim)
        else:
            low = torch.as_tensor(self.task.action_low, dtype=torch.float32).expand(self.action_dim)
            high = torch.as_tensor(self.task.action_high, dtype=torch.float32).expand(self.action_dim)
        self.register_buffer("_mid", ((low + high) / 2).to(env.device), persistent=False)
        self.register_buffer("_half", ((high - low) / 2).to(env.device), persistent=False)
        self._unit_bounds = bool((low == -1).all() and (high == 1).all())  # to_action is the identity
        self.batch_invariant_noise = batch_invariant_noise
        self._plan_step = None  # set inside planning()
        self.compile = bool(compile)
        self.precision = check_precision(precision, env.device)
        self.manual_seed(seed)

    # ------------------------------------------------------------------ RNG
    def manual_seed(self, seed: int | None) -> None:
        """(Re)seed the planner's RNG; ``None`` uses torch's global RNG."""
        if self.batch_invariant_noise and seed is None:
            raise ValueError("batch_invariant_noise=True needs a seed")
        self.seed = seed
        self._generators: list[torch.Generator] = []
        self.generator = None
        if seed is not None:
            self.generator = torch.Generator(device=self._mid.device).manual_seed(seed)

    def _row_generators(self, batch: int) -> list[torch.Generator]:
        while len(self._generators) < batch:
            g = torch.Generator(device=self._mid.device).manual_seed(self.seed + len(self._generators))
            self._generators.append(g)
        return self._generators[:batch]

    def draw(self, fn, shape, **kwargs) -> torch.Tensor:
        """Noise ``fn(shape, generator=..., device=..., **kwargs)`` with env rows ``shape[0]``."""
        device = self._mid.device
        if self.generator is not None and self.generator.device != device:
            self.manual_seed(self.seed)  # the planner moved to another device: restart its streams there
        if not self.batch_invariant_noise:
            return fn(shape, generator=self.generator, device=device, **kwargs)
        rows = [fn((1, *shape[1:]), generator=g, device=device, **kwargs) for g in self._row_generators(shape[0])]
        return torch.cat(rows, 0)

    @staticmethod
    def _shift(seq: torch.Tensor) -> torch.Tensor:
        """Drop the first step along the horizon (dim -2) and append zeros (a warm start for the next call)."""
        return torch.cat([seq[..., 1:, :], torch.zeros_like(seq[..., :1, :])], -2)

    # ------------------------------------------------------------------ actions
    def to_action(self, u: torch.Tensor) -> torch.Tensor:
        """Map normalised actions in ``[-1, 1]`` to the task's bounds."""
        if self._unit_bounds:
            return u
        return torch.addcmul(self._mid, u, self._half)

    def returns(self, obs: torch.Tensor, actions: torch.Tensor, context: torch.Tensor | None) -> torch.Tensor:
        """``[B, N]`` particle-mean returns of ``actions [B, N, H, A]`` (real units)."""
        return imagined_returns(self.model, self.task, obs, actions, context, num_particles=self.num_particles,
                                propagation=self.propagation, sample=self.sample, generator=self.generator,
                                step=self._plan_step, compile=self.compile)

    # ------------------------------------------------------------------ TensorDict boundary
    def _episode_start(self, td: TensorDictBase, batch: int) -> torch.Tensor | None:
        for key, is_start in ((self.is_init_key, lambda x: x.bool()), (self.step_count_key, lambda x: x == 0)):
            if key is not None and key in td.keys(True):
                return is_start(td.get(key)).reshape(batch, -1).any(-1)
        return None

    @torch.no_grad()
    def planning(self, td: TensorDictBase) -> torch.Tensor:
        obs = td.get(self.observation_key)
        lead = obs.shape[:-1]
        batch = lead.numel()
        obs = obs.reshape(batch, obs.shape[-1])
        context = None
        if self.uses_context:
            ctx = td.get(self.context_key)
            context = member_context(ctx.reshape(batch, *ctx.shape[len(lead):]), self.ensemble_size, batch)
        # the model's planning step, once per plan (context and weights are fixed over the plan's iterations); its
        # folded weights are computed in fp32, only the imagined steps run at the planner's precision
        self._plan_step = model_api.planning_step(self.model, context, sample=self.sample)
        try:
            with precision_context(self.precision, obs.device):
                action = self.plan(obs, context, self._episode_start(td, batch))
        finally:
            self._plan_step = None
        return action.reshape(*lead, self.action_dim)

    def plan(self, obs: torch.Tensor, context: torch.Tensor | None, episode_start: torch.Tensor | None):
        """Plan for ``B`` envs: ``obs [B, obs_dim]``, member-leading ``context [E, B, 1, 1, ctx]``,
        ``episode_start [B]`` bool (or ``None``); returns ``[B, act_dim]`` actions."""
        raise NotImplementedError

    def reset(self) -> None:
        """Forget any warm-start state (all envs start a new episode)."""
