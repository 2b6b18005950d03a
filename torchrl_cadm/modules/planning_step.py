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
``E * B``), the activations and ``obs_postproc`` (one select when the task's post-processing is
``obs * keep + pred``, which is checked on random probes at construction). The result equals ``predict`` up to
float rounding, and with the same RNG state it draws the same noise.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import torch
import torch.nn.functional as F

__all__ = ["PlanningStep", "folded_step"]


def _postproc_keep(task, dim: int, like: torch.Tensor) -> torch.Tensor | None:
    """``keep`` if ``task.obs_postproc(obs, pred) == obs * keep + pred`` with ``keep`` in {0, 1} (checked on random
    probes), else ``None`` (returned as a bool mask). Then one select replaces the task's slicing and concatenation
    at every step."""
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
    return keep[0].bool() if ok else None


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

    Call it with ``obs [E|1, B|1, *rows, obs_dim]`` and ``action [E|1, B|1, *rows, act_dim]`` with the same number
    of dims (sizes of 1 and expanded views broadcast); it returns ``[E, B, *rows, obs_dim]``. Models without a hidden
    layer have no planning step (``predict`` serves them).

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
        if len(net.layers) < 2:
            raise ValueError("PlanningStep needs at least one hidden layer; use the model's predict for hidden=()")
        first, last = net.layers[0], net.layers[-1]
        e, t = model.ensemble_size, model.target_dim
        with torch.no_grad():
            pre, act = model.proc_obs_dim, model.action_dim
            s_obs, m_obs = _scale_shift(model.obs_normalizer)
            s_act, m_act = _scale_shift(model.action_normalizer)
            w = first.weight.detach()
            w_obs, w_act = w[:, :pre] / s_obs[:, None], w[:, pre : pre + act] / s_act[:, None]
            self._w_in = torch.cat([w_obs, w_act], 1)  # [E, pre + act, H]
            self._bias_in = first.bias.detach() - (m_obs @ w_obs + m_act @ w_act).unsqueeze(1)  # [E, 1, H]
            if model.context_dim:
                if context is None:
                    raise ValueError(f"this model takes a context of width {model.context_dim}; got context=None")
                if context.dim() < 3 or any(size != 1 for size in context.shape[2:-1]):
                    raise ValueError(f"context must be member-leading [E or 1, B, 1, ..., 1, ctx] (one per env and "
                                     f"member), got {tuple(context.shape)}")
                ctx = context.reshape(context.shape[0], -1, context.shape[-1])
                if ctx.shape[0] not in (1, e):
                    raise ValueError(f"context must be member-leading [E or 1, B, ..., ctx] with E={e}, "
                                     f"got {tuple(context.shape)}")
                self._bias_in = self._bias_in + torch.matmul(ctx, w[:, pre + act :])  # [E, B, H]
            s_t, m_t = _scale_shift(model.target_normalizer)
            w_l, b_l = last.weight.detach(), last.bias.detach()
            w_mean, b_mean = w_l[..., :t] * s_t, b_l[..., :t] * s_t + m_t
            probabilistic = model.probabilistic
            keep = _postproc_keep(model.task, model.obs_dim, w_l) if t == model.obs_dim else None
            self._rest = dict(
                hidden=tuple((layer.weight.detach(), layer.bias.detach()) for layer in net.layers[1:-1]),
                w_out=torch.cat([w_mean, w_l[..., t:]], -1) if probabilistic else w_mean,
                b_out=torch.cat([b_mean, b_l[..., t:]], -1) if probabilistic else b_mean,
                keep=keep,
                max_logvar=model.max_logvar.detach() if probabilistic else None,
                min_logvar=model.min_logvar.detach() if probabilistic else None,
                # noise in raw units: exp((logvar + 2 log s) / 2)
                log_scale=2.0 * s_t.log() if probabilistic else None,
            )
        self.spec = StepSpec(
            task=model.task, ensemble_size=e, target_dim=t, probabilistic=probabilistic, sample=bool(sample),
            activation=net._activation_ if net._activation_ is not None else net.activation,
        )
        self._params: StepParams | None = None
        self.params(self._bias_in.shape[1])  # B from the context (1: the same first layer for every env)

    def params(self, batch: int) -> "StepParams":
        """The step's tensors for ``batch`` envs (the first layer laid out per (member, env) once)."""
        if self._params is None or self._params.bias_in.shape[0] != self.spec.ensemble_size * batch:
            e, (_, i, h) = self.spec.ensemble_size, self._w_in.shape
            if self._bias_in.shape[1] not in (1, batch):
                raise ValueError(f"the context has {self._bias_in.shape[1]} envs but the input has {batch}")
            self._params = StepParams(
                w_in=self._w_in[:, None].expand(e, batch, i, h).reshape(e * batch, i, h),
                bias_in=self._bias_in.expand(e, batch, h).reshape(e * batch, 1, h),
                **self._rest,
            )
        return self._params

    def params_for(self, batch: int) -> "StepParams":
        """:meth:`params` for inputs with ``batch`` envs (without per-env contexts all rows share one matmul)."""
        return self.params(batch if self._bias_in.shape[1] > 1 else 1)

    def __call__(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        # no no_grad() wrapper (it costs more per call than a small step's elementwise work): the weights are
        # detached, and the planners call it under no_grad
        if obs.dim() != action.dim() or obs.dim() < 3:
            raise ValueError(f"obs and action must be [E|1, B, *rows, features] with the same number of dims, got "
                             f"{tuple(obs.shape)} and {tuple(action.shape)}")
        return folded_step(self.spec, self.params_for(max(obs.shape[1], action.shape[1])), obs, action)


class StepSpec(NamedTuple):
    """The static (non-tensor) part of a :class:`PlanningStep`."""

    task: object
    ensemble_size: int
    target_dim: int
    probabilistic: bool
    sample: bool
    activation: Callable[[torch.Tensor], torch.Tensor]


class StepParams(NamedTuple):
    """The tensors of a :class:`PlanningStep` (``w_in [E * B, in, H]``, ``bias_in [E * B, 1, H]``, ...)."""

    w_in: torch.Tensor
    bias_in: torch.Tensor
    hidden: tuple
    w_out: torch.Tensor
    b_out: torch.Tensor
    keep: torch.Tensor | None
    max_logvar: torch.Tensor | None
    min_logvar: torch.Tensor | None
    log_scale: torch.Tensor | None


def folded_step(spec: StepSpec, params: StepParams, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """One step of a :class:`PlanningStep` as a pure function of its spec and tensors (``torch.compile``-able).

    Args:
        spec, params: from a :class:`PlanningStep` (``step.spec``, ``step.params_for(B)``).
        obs: ``[E|1, B|1, *rows, obs_dim]``; action: ``[E|1, B|1, *rows, act_dim]``, the same number of dims
            (sizes of 1 and expanded views broadcast).

    Returns:
        ``[E, B, *rows, obs_dim]``.
    """
    e = spec.ensemble_size
    # obs and action have the same number of dims: broadcast by hand (cheaper than torch.broadcast_shapes here)
    shape = (e, *(max(i, j) for i, j in zip(obs.shape[1:-1], action.shape[1:-1])))
    x = torch.cat([spec.task.obs_preproc(obs).expand(*shape, -1), action.expand(*shape, -1)], -1)
    h = torch.baddbmm(params.bias_in, x.reshape(params.w_in.shape[0], -1, x.shape[-1]), params.w_in)
    h = h.reshape(e, -1, h.shape[-1])
    for weight, bias in params.hidden:
        h = torch.baddbmm(bias, spec.activation(h), weight)
    out = torch.baddbmm(params.b_out, spec.activation(h), params.w_out)
    out = out.reshape(*shape, out.shape[-1])
    if spec.probabilistic:
        t = spec.target_dim
        mean, raw_logvar = out[..., :t], out[..., t:]
        if spec.sample:
            logvar = params.max_logvar - F.softplus(params.max_logvar - raw_logvar)
            logvar = params.min_logvar + F.softplus(logvar - params.min_logvar)
            noise_std = torch.exp(0.5 * (logvar + params.log_scale))
            out = torch.addcmul(mean, torch.randn_like(mean), noise_std)
        else:
            out = mean
    if params.keep is not None:  # a select, not obs * keep: a non-finite obs in a dropped column stays dropped
        return torch.where(params.keep, obs + out, out)
    return spec.task.obs_postproc(obs, out)
