"""Cross-entropy-method MPC as in the CaDM reference, with warm start, particles and iCEM options."""

from __future__ import annotations

import math

import torch

from torchrl_cadm.planners.base import ShootingPlannerBase
from torchrl_cadm.planners.noise import colored_noise, truncated_normal

__all__ = ["CEMPlanner", "ICEMPlanner", "OUTPUTS"]

OUTPUTS = ("mean", "best")


class CEMPlanner(ShootingPlannerBase):
    """Batched CEM over ``B`` envs, ``N`` candidates, ``P`` particles and ``E`` members.

    All statistics live in normalised action units (``[-1, 1]`` maps to the task's bounds).
    Each iteration samples ``mean + sqrt(var') * z`` with ``z`` a standard normal truncated at
    ``truncation`` sigmas and ``var' = min(var, ((mean - lb) / truncation)**2, ((ub - mean) / truncation)**2)``
    (so samples stay in bounds), scores them with the imagined particle-mean return, and moves the
    distribution towards the ``top_k`` elites: ``mean = alpha * mean + (1 - alpha) * elite_mean``
    (the same for the variance). After ``optim_steps`` iterations it returns the first action of the
    final mean (``output="mean"``, as in the reference) or of the best sequence scored in any
    iteration (``output="best"``). The mean, shifted by one step with a zero last step, warm-starts
    the next call; an env's warm start is reset when its ``is_init`` is True (or its step count is 0).
    The variance restarts at ``init_var`` every call.

    iCEM options (Pinneri et al., 2020): ``noise_beta > 0`` samples colored noise with power
    spectrum ``1 / f**noise_beta`` along the horizon (clipped at ``truncation`` sigmas);
    ``keep_elites`` carries that fraction of each iteration's elites into the next iteration's
    population (and, shifted, into the first iteration of the next call);
    ``population_decay`` shrinks the population to ``N / decay**i`` in iteration ``i`` (never
    below ``top_k``); ``add_mean_last`` adds the mean itself to the last iteration's population.

    Args:
        env: a :class:`~torchrl_cadm.planners.DynamicsModelEnv` (continuous actions).
        planning_horizon: ``H`` (30).
        optim_steps: CEM iterations (5).
        num_candidates: ``N`` (200).
        top_k: elites (50).
        alpha: smoothing of mean and variance (0.1).
        init_var: initial variance in normalised units (0.25).
        truncation: truncation of the noise, in standard deviations (2.0).
        output: ``"mean"`` or ``"best"``.
        warm_start: shift the previous mean (``False``: start from zero every call).
        noise_beta, keep_elites, population_decay, add_mean_last: the iCEM options above.
        **kwargs: see :class:`~torchrl_cadm.planners.base.ShootingPlannerBase` (particles,
            propagation, sample, seed, keys).

    Example:
        >>> from torchrl_cadm.planners import DynamicsModelEnv
        >>> from torchrl_cadm.planners.toy_problems import PointMass, LinearModel
        >>> env = DynamicsModelEnv(LinearModel(2, dt=0.5), PointMass(2, target=0.25))
        >>> planner = CEMPlanner(env, planning_horizon=2, num_candidates=200, top_k=20, seed=0)
        >>> td = env.reset(env.full_observation_spec.zero())
        >>> planner(td)["action"].sub(0.5).abs().max().item() < 0.05   # one step of 0.5 reaches 0.25
        True
    """

    def __init__(self, env, planning_horizon: int = 30, optim_steps: int = 5, num_candidates: int = 200,
                 top_k: int = 50, *, alpha: float = 0.1, init_var: float = 0.25, truncation: float = 2.0,
                 output: str = "mean", warm_start: bool = True, noise_beta: float = 0.0, keep_elites: float = 0.0,
                 population_decay: float = 1.0, add_mean_last: bool = False, **kwargs):
        super().__init__(env, planning_horizon, num_candidates, **kwargs)
        if self.discrete:
            raise ValueError("CEMPlanner needs continuous actions; use RandomShootingPlanner for discrete tasks")
        if output not in OUTPUTS:
            raise ValueError(f"unknown output {output!r}; valid choices: {', '.join(OUTPUTS)}")
        if not 1 <= top_k <= num_candidates:
            raise ValueError(f"top_k must be in [1, num_candidates={num_candidates}], got {top_k}")
        if not 0.0 <= alpha < 1.0 or init_var <= 0 or truncation <= 0 or optim_steps < 1:
            raise ValueError("need 0 <= alpha < 1, init_var > 0, truncation > 0, optim_steps >= 1")
        if not 0.0 <= keep_elites <= 1.0 or population_decay < 1.0 or noise_beta < 0:
            raise ValueError("need 0 <= keep_elites <= 1, population_decay >= 1, noise_beta >= 0")
        self.optim_steps, self.top_k, self.alpha, self.init_var = optim_steps, top_k, alpha, init_var
        self.truncation, self.output, self.warm_start = truncation, output, warm_start
        self.noise_beta, self.population_decay, self.add_mean_last = noise_beta, population_decay, add_mean_last
        self.num_kept = math.ceil(keep_elites * top_k)
        self.reset()

    # ------------------------------------------------------------------ warm start
    def reset(self) -> None:
        self.last_plan: torch.Tensor | None = None  # final mean [B, H, A] (normalised units) of the last call
        self._prev_mean: torch.Tensor | None = None
        self._prev_elites: torch.Tensor | None = None

    def _initial_mean(self, b: int, episode_start, like: torch.Tensor) -> torch.Tensor:
        shape = (b, self.planning_horizon, self.action_dim)
        prev = self._prev_mean
        if not self.warm_start or prev is None or prev.shape != shape:
            self._prev_elites = None
            return torch.zeros(shape, dtype=like.dtype, device=like.device)
        if episode_start is not None:
            prev = prev.masked_fill(episode_start.view(b, 1, 1), 0.0)
            if self._prev_elites is not None:
                keep = ~episode_start.view(b, 1, 1, 1)
                fresh = torch.zeros_like(self._prev_elites)
                self._prev_elites = torch.where(keep, self._prev_elites, fresh)
        return prev

    # ------------------------------------------------------------------ sampling
    def population(self, i: int) -> int:
        """Candidates sampled in iteration ``i`` (population decay, at least ``top_k``)."""
        return max(self.top_k, int(round(self.num_candidates / self.population_decay**i)))

    def _noise(self, shape):
        if self.noise_beta == 0.0:
            return self.draw(truncated_normal, shape, bound=self.truncation)
        z = self.draw(colored_noise, shape, beta=self.noise_beta, time_dim=-2)
        return z.clamp_(-self.truncation, self.truncation)

    def _sample(self, mean, var, n):
        """``[B, n, H, A]`` normalised candidates around ``mean [B, H, A]``."""
        cap = ((1.0 - mean.abs()) / self.truncation).pow(2)
        std = torch.minimum(var, cap).sqrt()
        z = self._noise((mean.shape[0], n, *mean.shape[1:]))
        return torch.addcmul(mean.unsqueeze(1), z, std.unsqueeze(1)).clamp_(-1.0, 1.0)

    # ------------------------------------------------------------------ planning
    def plan(self, obs, context, episode_start=None):
        b = obs.shape[0]
        mean = self._initial_mean(b, episode_start, obs)
        var = torch.full_like(mean, self.init_var)
        kept = self._prev_elites
        best_ret = torch.full((b,), -float("inf"), device=obs.device)
        best_seq = mean
        rows = torch.arange(b, device=obs.device)
        for i in range(self.optim_steps):
            cand = self._sample(mean, var, self.population(i))
            extra = [kept] if kept is not None else []
            if self.add_mean_last and i == self.optim_steps - 1:
                extra.append(mean.unsqueeze(1))
            if extra:
                cand = torch.cat([cand, *extra], 1)
            ret = self.returns(obs, self.to_action(cand), context)
            top_ret, top_idx = ret.topk(self.top_k, dim=1)
            elites = cand[rows[:, None], top_idx]
            mean = self.alpha * mean + (1 - self.alpha) * elites.mean(1)
            var = self.alpha * var + (1 - self.alpha) * elites.var(1, unbiased=False)
            better = top_ret[:, 0] > best_ret
            best_ret = torch.where(better, top_ret[:, 0], best_ret)
            best_seq = torch.where(better.view(b, 1, 1), elites[:, 0], best_seq)
            kept = elites[:, : self.num_kept] if self.num_kept else None
        self.last_plan = mean
        if self.warm_start:
            self._prev_mean = self._shift(mean)
            self._prev_elites = self._shift(kept) if kept is not None else None
        first = mean[:, 0] if self.output == "mean" else best_seq[:, 0]
        return self.to_action(first.clone())  # not a view of the kept plan


class ICEMPlanner(CEMPlanner):
    """:class:`CEMPlanner` with the iCEM defaults: colored noise (``noise_beta=2``), 30 % of the
    elites kept, population decay 1.25, the mean added in the last iteration, best-sequence output.

    Example:
        >>> from torchrl_cadm.planners import DynamicsModelEnv
        >>> from torchrl_cadm.planners.toy_problems import PointMass, LinearModel
        >>> env = DynamicsModelEnv(LinearModel(1, dt=0.5), PointMass(1, target=0.25))
        >>> planner = ICEMPlanner(env, planning_horizon=5, num_candidates=64, top_k=8, seed=0)
        >>> planner.population(4)
        26
    """

    def __init__(self, env, planning_horizon: int = 30, optim_steps: int = 5, num_candidates: int = 200,
                 top_k: int = 50, *, noise_beta: float = 2.0, keep_elites: float = 0.3,
                 population_decay: float = 1.25, add_mean_last: bool = True, output: str = "best", **kwargs):
        super().__init__(env, planning_horizon, optim_steps, num_candidates, top_k, noise_beta=noise_beta,
                         keep_elites=keep_elites, population_decay=population_decay,
                         add_mean_last=add_mean_last, output=output, **kwargs)
