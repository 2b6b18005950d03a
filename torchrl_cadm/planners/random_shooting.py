"""Random shooting: score uniform random action sequences, act with the best one's first action."""

from __future__ import annotations

import torch

from torchrl_cadm.planners.base import ShootingPlannerBase

__all__ = ["RandomShootingPlanner"]


def _uniform(shape, generator=None, device=None):
    return torch.empty(shape, device=device).uniform_(-1.0, 1.0, generator=generator)


def _categorical(shape, generator=None, device=None):
    *lead, n = shape
    return torch.randint(n, tuple(lead), generator=generator, device=device)


class RandomShootingPlanner(ShootingPlannerBase):
    """Random-shooting MPC (the reference planner of the classic tasks, GrBAL and ReBAL).

    Continuous actions are uniform in the task's bounds; discrete tasks (``task.discrete``, e.g.
    CartPole) get uniformly random one-hot actions. Each candidate is scored by the mean over
    particles of its imagined return; the first action of the best candidate is returned.

    Args:
        env: a :class:`~torchrl_cadm.planners.DynamicsModelEnv`.
        planning_horizon: ``H`` (30 in the CaDM reference).
        num_candidates: ``N`` (1000 for the classic tasks in the reference).
        **kwargs: see :class:`~torchrl_cadm.planners.base.ShootingPlannerBase` (particles,
            propagation, seed, keys).

    Example:
        >>> from torchrl_cadm.planners import DynamicsModelEnv
        >>> from torchrl_cadm.planners.toy_problems import PointMass, LinearModel
        >>> env = DynamicsModelEnv(LinearModel(1, discrete=True), PointMass(1, target=3.0, discrete=True))
        >>> planner = RandomShootingPlanner(env, planning_horizon=3, num_candidates=64, seed=0)
        >>> td = env.reset(env.full_observation_spec.zero())
        >>> planner(td)["action"]            # move right, towards the target
        tensor([0., 1.])
    """

    def plan(self, obs, context, episode_start=None):
        b, h, a = obs.shape[0], self.planning_horizon, self.action_dim
        if self.discrete:
            idx = self.draw(_categorical, (b, self.num_candidates, h, a))
            actions = torch.nn.functional.one_hot(idx, a).to(obs.dtype)
        else:
            actions = self.to_action(self.draw(_uniform, (b, self.num_candidates, h, a)))
        best = self.returns(obs, actions, context).argmax(-1)
        return actions[torch.arange(b, device=obs.device), best, 0]
