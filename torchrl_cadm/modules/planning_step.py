"""``PlanningStep``: a dynamics model's one-step prediction with everything that is constant over a plan folded in.

During one MPC plan the weights, the normalizer statistics and each env's context do not change. The
generic :meth:`~torchrl_cadm.modules.dynamics.CaDMWorldModel.predict` still recomputes their effect at every
imagined step: it normalizes the inputs, splits the first layer by input part, multiplies the context and
denormalizes the output. :class:`PlanningStep` does that work once per plan instead:

- the input normalizers are folded into the first layer (``((x - m) / s) @ W = x @ (W / s) - (m / s) @ W``);
- the context term and all constant shifts become a per-(member, env) bias of the first layer;
- the target denormalizer is folded into the last layer's mean columns, and into the noise scale
  (``exp(logvar / 2) * s``) of probabilistic members.

Each step is then ``obs_preproc``, one concatenation, one batched matmul per layer (the first batched over
``E * B``), the activations and ``obs_postproc`` (one ``addcmul`` when the task's post-processing is
``obs * keep + pred``, which is checked on random probes at construction). The result equals ``predict`` up to float rounding, and
with the same RNG state it draws the same noise.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["PlanningStep"]


def _postproc_keep(task, dim: int, like: torch.Tensor) -> torch.Tensor | None:
    """``keep`` if ``task.obs_postproc(obs, pred) == obs * keep + pred`` with ``keep`` in {0, 1} (checked on random
    probes), else ``None``. Then one ``addcmul`` replaces the task's slicing and concatenation at every step."""
    if getattr(task, "target_dim", dim) != dim:
        return None
    zeros = like.new_zeros(1, dim)
    keep = task.obs_postproc(like.new_ones(1, dim), zeros)
    if keep.shape != (1, dim) or not bool(((keep == 0) | (keep == 1)).all()):
        return None
    gen = torch.Generator(device=like.device).manual_seed(0)
    obs = torch.randn(8, dim, generator=gen, device=like.device, dtype=like.dtype) * 3
    pred = torch.randn(8, dim, generator=gen, device=like.device, dtype=like.dtype)
    try:
        ok = torch.equal(task.obs_postproc(obs, pred), obs * keep + pred)
    except (RuntimeError, ValueError, IndexError):
        return None
    return keep[0] if ok else None


def _scale_shift(normalizer) -> tuple[torch.Tensor, torch.Tensor]:
    """``(s, m)`` with ``normalize(x) = (x - m) / s``."""
    if normalizer.identity:
        ones = torch.ones_like(normalizer.std)
        return ones, torch.zeros_like(normalizer.mean)
    return normalizer.std + normalizer.eps, normalizer.mean


class PlanningStep:
    """One imagined step of an ``_EnsembleDynamics`` model (forward or backward) for a fixed context.

    Built by :meth:`CaDMWorldModel.planning_step`; not a ``Module`` (it holds detached tensors derived
    from the model's parameters at construction, so it must be rebuilt after the model changes: the
    planners build one per plan).

    Args:
        model: a :class:`~torchrl_cadm.modules.CaDMWorldModel` (or :class:`BackwardModel`).
        context: member-leading context ``[E|1, B, 1, ..., 1, ctx]`` (as from
            :func:`~torchrl_cadm.planners.rollout.member_context`), ``[E|1, B, ctx]``, or ``None`` for a model
            without context (then ``B`` is read from the first step's input).
        sample: sample probabilistic members (``False``: their mean).

    Call it with ``obs [E|1, B, *rows, obs_dim]`` and ``action [E|1, B, *rows, act_dim]`` (broadcastable views
    are fine); it returns ``[E, B, *rows, obs_dim]``.

    Example:
        >>> from torchrl_cadm.modules import CaDMWorldModel
        >>> model = CaDMWorldModel("pendulum", context_dim=4, ensemble_size=2, probabilistic=True)
        >>> ctx = torch.randn(2, 3, 1, 4)                      # [E, B, 1, ctx]
        >>> step = model.planning_step(ctx, sample=False)
        >>> obs, act = torch.randn(2, 3, 5, 3), torch.rand(2, 3, 5, 1)
        >>> torch.allclose(step(obs, act), model.predict(obs, act, ctx, sample=False), atol=1e-5)
        True
    """

    def __init__(self, model, context: torch.Tensor | None, sample: bool = True):
        net = model.net
        first, last = net.layers[0], net.layers[-1]
        e = model.ensemble_size
        self.ensemble_size = e
        self.task = model.task
        self.activation = net._activation_ if net._activation_ is not None else net.activation
        self.probabilistic, self.sample = model.probabilistic, bool(sample)
        self.target_dim = model.target_dim
        with torch.no_grad():
            pre, act = model.proc_obs_dim, model.action_dim
            s_obs, m_obs = _scale_shift(model.obs_normalizer)
            s_act, m_act = _scale_shift(model.action_normalizer)
            w = first.weight.detach()
            w_obs, w_act = w[:, :pre] / s_obs[:, None], w[:, pre : pre + act] / s_act[:, None]
            self._w_in = torch.cat([w_obs, w_act], 1)  # [E, pre + act, H]
            shift = first.bias.detach() - (m_obs @ w_obs + m_act @ w_act).unsqueeze(1)  # [E, 1, H]
            self._bias_in = shift
            if model.context_dim:
                if context is None:
                    raise ValueError(f"this model takes a context of width {model.context_dim}; got context=None")
                ctx = context.reshape(context.shape[0], -1, context.shape[-1])
                if ctx.shape[0] not in (1, e):
                    raise ValueError(f"context must be member-leading [E or 1, B, ..., ctx] with E={e}, "
                                     f"got {tuple(context.shape)}")
                self._bias_in = shift + torch.matmul(ctx, w[:, pre + act :])  # [E, B, H]
            self._hidden = [(layer.weight.detach(), layer.bias.detach()) for layer in net.layers[1:-1]]
            s_t, m_t = _scale_shift(model.target_normalizer)
            t = self.target_dim
            w_l, b_l = last.weight.detach(), last.bias.detach()
            w_mean, b_mean = w_l[..., :t] * s_t, b_l[..., :t] * s_t + m_t
            if self.probabilistic:
                self._w_out = torch.cat([w_mean, w_l[..., t:]], -1)
                self._b_out = torch.cat([b_mean, b_l[..., t:]], -1)
                self._max_logvar, self._min_logvar = model.max_logvar.detach(), model.min_logvar.detach()
                self._log_scale = 2.0 * s_t.log()  # noise in raw units: exp((logvar + 2 log s) / 2)
            else:
                self._w_out, self._b_out = w_mean, b_mean
            self._keep = _postproc_keep(self.task, model.obs_dim, w_l) if t == model.obs_dim else None
        self._batch = None  # B, known from the context or from the first call
        self._last_shapes, self._shape = None, None
        self._w_in_per_env = None

    def _first_layer_weights(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Weights ``[E * B, in, H]`` and bias ``[E * B, 1, H]`` of the first layer, built once per plan."""
        if self._batch != batch:
            e, (_, i, h) = self.ensemble_size, self._w_in.shape
            bias = self._bias_in.expand(e, batch, h) if self._bias_in.shape[1] in (1, batch) else None
            if bias is None:
                raise ValueError(f"the context has {self._bias_in.shape[1]} envs but the input has {batch}")
            self._w_in_per_env = self._w_in[:, None].expand(e, batch, i, h).reshape(e * batch, i, h)
            self._bias_per_env = bias.reshape(e * batch, 1, h)
            self._batch = batch
        return self._w_in_per_env, self._bias_per_env

    def __call__(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        # no no_grad() wrapper here (it costs more per call than a small step's elementwise work): the weights are
        # detached, and the planners call it under no_grad
        e = self.ensemble_size
        key = (obs.shape, action.shape)
        if key != self._last_shapes:  # torch.broadcast_shapes costs more than a small step's matmul
            self._shape = (e, *torch.broadcast_shapes(obs.shape[:-1], action.shape[:-1])[1:])
            self._last_shapes = key
        shape = self._shape
        x = torch.cat([self.task.obs_preproc(obs).expand(*shape, -1), action.expand(*shape, -1)], -1)
        w_in, b_in = self._first_layer_weights(shape[1])
        h = torch.baddbmm(b_in, x.reshape(e * shape[1], -1, x.shape[-1]), w_in)
        h = h.reshape(e, -1, h.shape[-1])
        for weight, bias in self._hidden:
            h = torch.baddbmm(bias, self.activation(h), weight)
        out = torch.baddbmm(self._b_out, self.activation(h), self._w_out)
        out = out.reshape(*shape, out.shape[-1])
        if self.probabilistic:
            t = self.target_dim
            mean, raw_logvar = out[..., :t], out[..., t:]
            if self.sample:
                logvar = self._max_logvar - F.softplus(self._max_logvar - raw_logvar)
                logvar = self._min_logvar + F.softplus(logvar - self._min_logvar)
                noise_std = torch.exp(0.5 * (logvar + self._log_scale))
                out = torch.addcmul(mean, torch.randn_like(mean), noise_std)
            else:
                out = mean
        if self._keep is not None:
            return torch.addcmul(out, obs, self._keep)
        return self.task.obs_postproc(obs, out)
