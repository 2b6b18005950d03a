"""Model predictive path integral control (MPPI), batched like the other shooting planners."""

from __future__ import annotations

import torch

from torchrl_cadm.planners.base import ShootingPlannerBase

__all__ = ["MPPIPlanner"]


class MPPIPlanner(ShootingPlannerBase):
    """Batched MPPI over ``B`` envs, ``N`` candidates, ``P`` particles and ``E`` members.

    The information-theoretic MPPI update of Williams et al. ("Information theoretic MPC for model-based
    reinforcement learning", ICRA 2017), with the filtered exploration noise of Nagabandi et al. ("Deep dynamics
    models for learning dexterous manipulation", CoRL 2019, PDDM). In normalised action units (``[-1, 1]`` maps to
    the task's bounds), each of ``optim_steps`` updates perturbs the current plan ``u`` with Gaussian noise,
    ``a_n = clip(u + noise_std * eps_n)``, ``eps_n`` white along the horizon or, with ``smoothing = b > 0``, filtered
    as ``eps_t = b * eps_{t-1} + (1 - b) * z_t`` (smoother action sequences); scores every sequence by its imagined
    particle-mean return ``R_n``, and sets ``u = sum_n w_n a_n`` with ``w = softmax(R / temperature)``. With
    ``normalize_returns`` (the default) ``R`` is first standardised over each env's candidates, so that the
    temperature does not depend on the task's reward scale (``temperature = 0.5`` gives a candidate one standard
    deviation above the mean ``e^2`` times the weight of an average one). The first action of ``u`` is applied;
    ``u`` shifted by one step with a zero last step warm-starts the next call, per env, reset when the env's
    ``is_init`` is True (or its step count is 0).

    TorchRL's ``MPPIPlanner`` is the TD-MPC variant (Hansen et al., 2022): exponential weights over the top-k
    candidates and an adapted standard deviation, rolled out through ``env.rollout``.

    Args:
        env: a :class:`~torchrl_cadm.planners.DynamicsModelEnv` (continuous actions).
        planning_horizon: ``H`` (30).
        optim_steps: MPPI updates per call (1: the classic one update per real step, the warm start carrying the
            plan over).
        num_candidates: ``N`` (200).
        temperature: ``lambda > 0`` of the weights (0.5, on standardised returns).
        noise_std: exploration noise in normalised action units (0.5).
        smoothing: ``b`` in ``[0, 1)``, the noise filter (0: white noise).
        normalize_returns: standardise the returns over each env's candidates before weighting (``True``).
        warm_start: shift the previous plan (``False``: start from zero every call).
        **kwargs: see :class:`~torchrl_cadm.planners.base.ShootingPlannerBase` (particles, propagation, sample, seed,
            keys).

    Example:
        >>> from torchrl_cadm.planners import DynamicsModelEnv
        >>> from torchrl_cadm.planners.toy_problems import PointMass, LinearModel
        >>> env = DynamicsModelEnv(LinearModel(2, dt=0.5), PointMass(2, target=0.25))
        >>> planner = MPPIPlanner(env, planning_horizon=2, optim_steps=5, num_candidates=500, temperature=0.1, seed=0)
        >>> td = env.reset(env.full_observation_spec.zero())
        >>> planner(td)["action"].sub(0.5).abs().max().item() < 0.1   # one step of 0.5 reaches 0.25
        True
    """

    def __init__(self, env, planning_horizon: int = 30, optim_steps: int = 1, num_candidates: int = 200, *,
                 temperature: float = 0.5, noise_std: float = 0.5, smoothing: float = 0.0,
                 normalize_returns: bool = True, warm_start: bool = True, **kwargs):
        super().__init__(env, planning_horizon, num_candidates, **kwargs)
        if self.discrete:
            raise ValueError("MPPIPlanner needs continuous actions; use RandomShootingPlanner for discrete tasks")
        if not temperature > 0 or not noise_std > 0 or not 0.0 <= smoothing < 1.0 or optim_steps < 1:
            raise ValueError(f"need temperature > 0, noise_std > 0, 0 <= smoothing < 1, optim_steps >= 1; got "
                             f"temperature={temperature}, noise_std={noise_std}, smoothing={smoothing}, "
                             f"optim_steps={optim_steps}")
        self.optim_steps, self.temperature, self.noise_std = optim_steps, temperature, noise_std
        self.smoothing, self.normalize_returns, self.warm_start = smoothing, normalize_returns, warm_start
        self.reset()

    def reset(self) -> None:
        self.last_plan: torch.Tensor | None = None  # the plan [B, H, A] (normalised units) of the last call
        self._prev_plan: torch.Tensor | None = None

    def _initial_plan(self, b: int, episode_start, like: torch.Tensor) -> torch.Tensor:
        shape = (b, self.planning_horizon, self.action_dim)
        prev = self._prev_plan
        if not self.warm_start or prev is None or prev.shape != shape:
            return torch.zeros(shape, dtype=like.dtype, device=like.device)
        return prev if episode_start is None else prev.masked_fill(episode_start.view(b, 1, 1), 0.0)

    def _noise(self, shape) -> torch.Tensor:
        eps = self.draw(torch.randn, shape)
        if self.smoothing:
            for t in range(1, shape[-2]):  # H small steps along the horizon, on the whole batch at once
                eps[..., t, :].mul_(1.0 - self.smoothing).add_(eps[..., t - 1, :], alpha=self.smoothing)
        return eps

    def weights(self, returns: torch.Tensor) -> torch.Tensor:
        """``[B, N]`` MPPI weights of ``returns [B, N]`` (softmax over each env's candidates)."""
        if self.normalize_returns:
            std = returns.std(1, keepdim=True, unbiased=False)
            returns = (returns - returns.mean(1, keepdim=True)) / std.clamp_min(1e-8)
        return torch.softmax(returns / self.temperature, dim=1)

    def plan(self, obs, context, episode_start=None):
        b = obs.shape[0]
        plan = self._initial_plan(b, episode_start, obs)
        for _ in range(self.optim_steps):
            eps = self._noise((b, self.num_candidates, self.planning_horizon, self.action_dim))
            cand = eps.mul_(self.noise_std).add_(plan.unsqueeze(1)).clamp_(-1.0, 1.0)
            w = self.weights(self.returns(obs, self.to_action(cand), context))
            plan = torch.einsum("bn,bnha->bha", w, cand)
        self.last_plan = plan
        if self.warm_start:
            self._prev_plan = self._shift(plan)
        return self.to_action(plan[:, 0].clone())
