"""``DynamicsModelEnv``: a plain-tensor dynamics model and a task as a TorchRL model-based env.

It gives the planners their specs (observation, optional context, action, reward, done) and
lets TorchRL's own tools (``rollout``, the stock ``CEMPlanner``) run on the same model. The
fast planners in this package do not step it: they call the model directly.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Composite, OneHot, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from torchrl_cadm.planners import model_api
from torchrl_cadm.planners.rollout import member_context, particle_layout

__all__ = ["DynamicsModelEnv", "ModelStep"]


class ModelStep(TensorDictModuleBase):
    """One model step as a TensorDict module writing root ``observation``, ``reward``, ``done``.

    With ``num_particles=None`` each state is one trajectory through member ``member``; with
    ``num_particles=P`` the observation carries a particle dim ``[*b, P, obs_dim]``, particle
    ``p`` uses member ``p % E`` and its own member's context, and the reward is the particle mean.

    Args:
        world_model: model with ``predict`` (member-leading plain tensors).
        task: gives ``reward`` / ``done``.
        num_particles: particles per state, or ``None``.
        member: member used when ``num_particles`` is ``None``.
        observation_key / context_key / action_key: keys read (and ``observation_key`` written).
    """

    def __init__(self, world_model, task, *, num_particles=None, member=0,
                 observation_key="observation", context_key="context", action_key="action"):
        super().__init__()
        self.model = world_model
        self.task = task
        self.num_particles = num_particles
        self.member = member
        self.ensemble_size = model_api.ensemble_size(world_model)
        self.observation_key, self.context_key, self.action_key = observation_key, context_key, action_key
        self.uses_context = model_api.context_dim(world_model) > 0
        self.in_keys = [observation_key, action_key] + ([context_key] if self.uses_context else [])
        self.out_keys = [observation_key, "reward", "done"]

    def _context(self, td: TensorDictBase, flat: int) -> torch.Tensor | None:
        if not self.uses_context:
            return None
        ctx = td.get(self.context_key)
        return ctx.reshape(flat, *ctx.shape[td.batch_dims:])

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs, act = td.get(self.observation_key), td.get(self.action_key)
        batch = td.batch_size
        flat = batch.numel()
        ctx = self._context(td, flat)
        if self.num_particles is None:
            o = obs.reshape(1, flat, 1, 1, obs.shape[-1])
            c = None
            if ctx is not None:
                c = member_context(ctx, self.ensemble_size, flat)[self.member : self.member + 1]
            a = act.reshape(1, flat, 1, 1, act.shape[-1])
            nxt = model_api.rollout_step(_OneMember(self.model, self.member), o, a, c, None)[0]
            rew, done = self.task.reward(o, a, nxt), self.task.done(nxt)
            td.set(self.observation_key, nxt.reshape(obs.shape))
        else:
            e, p = self.ensemble_size, self.num_particles
            j = particle_layout(p, e)
            # particle p = j' * E + e  ->  member-leading [E, flat, 1, J]
            o = obs.reshape(flat, j, e, obs.shape[-1]).permute(2, 0, 1, 3)[:, :, None]
            a = act.reshape(1, flat, 1, 1, act.shape[-1]).expand(e, flat, 1, j, act.shape[-1])
            c = member_context(ctx, e, flat) if ctx is not None else None
            nxt = self.model.predict(o, a, c)
            rew, done = self.task.reward(o, a, nxt), self.task.done(nxt)
            td.set(self.observation_key, nxt[:, :, 0].permute(1, 2, 0, 3).reshape(obs.shape))
            rew, done = rew.mean((0, 3)), done.all(0).all(-1)
        td.set("reward", rew.reshape(*batch, 1))
        td.set("done", done.reshape(*batch, 1))
        return td


class _OneMember:
    """A view of a model restricted to one member (the member-leading dim becomes size 1)."""

    def __init__(self, model, member: int):
        self.model, self.member = model, member
        self.ensemble_size = model_api.ensemble_size(model)

    def predict(self, obs, action, context=None, sample=True):
        if self.ensemble_size == 1:
            return self.model.predict(obs, action, context, sample=sample)
        e = self.ensemble_size
        shape = (e, *obs.shape[1:])
        ctx = None if context is None else context.expand(e, *context.shape[1:])
        out = self.model.predict(obs.expand(shape), action.expand(e, *action.shape[1:]), ctx, sample=sample)
        return out[self.member : self.member + 1]


def _action_spec(task, device):
    if getattr(task, "discrete", False):
        return OneHot(task.action_dim, device=device, dtype=torch.float32)
    low = torch.as_tensor(task.action_low, dtype=torch.float32).expand(task.action_dim)
    high = torch.as_tensor(task.action_high, dtype=torch.float32).expand(task.action_dim)
    return Bounded(low=low.clone(), high=high.clone(), shape=(task.action_dim,), device=device)


class DynamicsModelEnv(ModelBasedEnvBase):
    """A world model plus a task as a (batch-unlocked) TorchRL model-based env.

    ``reset(td)`` returns the given start states (real observations, and the context when the
    model uses one), so ``rollout(H, policy, auto_reset=False, tensordict=start)`` imagines from
    real states; the context is carried unchanged through the rollout.

    Args:
        world_model: model with ``predict``, ``ensemble_size``, ``context_dim`` (see ``model_api``).
        task: the task (default: ``world_model.task``); gives ``obs_dim``, ``action_dim``,
            ``discrete``, ``action_low/high``, ``reward``, ``done``.
        per_member_context: the context spec is ``[E, ctx]`` (one per member's encoder) instead of
            ``[ctx]``.
        num_particles: give the observation a particle dim ``[P, obs_dim]`` (TS-infinity inside
            each step, reward averaged over particles) so that stock planners can use particles.
        member: member used without particles.
        observation_key / context_key / action_key: TensorDict keys.
        device: the env's device.

    Example:
        >>> from torchrl_cadm.planners.toy_problems import PointMass, LinearModel
        >>> env = DynamicsModelEnv(LinearModel(2), PointMass(2))
        >>> start = env.reset(env.full_observation_spec.zero())
        >>> env.rollout(3, auto_reset=False, tensordict=start)["next", "reward"].shape
        torch.Size([3, 1])
    """

    def __init__(self, world_model, task=None, *, per_member_context=False, num_particles=None, member=0,
                 observation_key="observation", context_key="context", action_key="action", device="cpu"):
        task = task if task is not None else getattr(world_model, "task", None)
        if task is None:
            raise ValueError("DynamicsModelEnv needs a task (argument or world_model.task)")
        step = ModelStep(world_model, task, num_particles=num_particles, member=member,
                         observation_key=observation_key, context_key=context_key, action_key=action_key)
        super().__init__(step, device=device)
        self.task = task
        self.dynamics = world_model
        self.observation_key, self.context_key = observation_key, context_key
        obs_shape = (task.obs_dim,) if num_particles is None else (num_particles, task.obs_dim)
        specs = {observation_key: Unbounded(obs_shape, device=self.device)}
        cdim = model_api.context_dim(world_model)
        if cdim > 0:
            ctx_shape = (model_api.ensemble_size(world_model), cdim) if per_member_context else (cdim,)
            specs[context_key] = Unbounded(ctx_shape, device=self.device)
        self.observation_spec = Composite(specs)
        self.state_spec = Composite({k: v.clone() for k, v in specs.items()})
        self.action_spec = _action_spec(task, self.device)
        self.reward_spec = Unbounded((1,), device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is None:
            return self.full_observation_spec.zero()
        return tensordict.select(*self.observation_spec.keys(True, True), strict=False).clone()
