"""``CaDMLoss``: the context-aware dynamics loss L = L_forward + beta * L_backward over M future steps.

The input is a batch of segments (see :mod:`torchrl_cadm.data`): ``[B, M]`` consecutive steps of one
episode each, or ``[E, B, M]`` for ensembles (one bootstrap batch per member), with the history keys
and a ``"segment_mask"`` validity entry. The context ``z = g(history at step 0)`` is computed once per
segment and shared by all M forward terms and all M backward terms (so the backward gradient reaches
the encoder), as in the paper's Eq. (2).

Modes:

* ``"one_step"``: forward term of step 0 only (the paper's ablation (a)).
* ``"future"``: forward terms of the M steps, each a *one-step* prediction from the real state
  ``s_{t+j}`` with the shared context (ablation (b)); this is what the original code trains.
* ``"future_backward"`` (default): ``"future"`` plus the M one-step backward terms, weighted by ``beta``
  (ablation (c), CaDM).
* ``"multi_step"``: the forward model is rolled out for M steps from ``s_t``, its mean prediction fed
  back as the next input (gradients flow through the rollout), each step scored against the real
  ``s_{t+j+1}``; backward terms as in ``"future_backward"`` when a backward model is given. The original
  code has no such mode; the paper's Figure 2(c) can be read either way.

Terms (per member ``e``, masked mean over valid ``(b, j)`` and over state dims, then summed over
members as in the original): MSE of normalized targets for deterministic models, PETS Gaussian NLL
``(mu - y)^2 exp(-logvar) + logvar`` for probabilistic ones, plus
``loss_logvar_bounds = 0.01 * (sum max_logvar - sum min_logvar)``. ``loss_weight_decay`` sums the
per-layer L2 terms of the forward model, the encoder and the backward model.

Batches of one-step samples ``[B, 1]`` (or ``[E, B, 1]``), each gathered at step ``t + j`` of a segment with
the history of its start ``t`` (``fit_model(batch_unit="sample")``, the original code's ``fit``), make the masked
mean the original's per-sample mean; :attr:`CaDMLoss.sample_steps` says which steps of a segment a mode scores.

Without an encoder this is the Vanilla DM / PE-TS loss; with a ``StackedHistoryEncoder`` it is
Stacked DM.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

MODES = ("one_step", "future", "future_backward", "multi_step")


def _masked_member_mean(per_step: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``per_step [E, B, M]`` -> ``[E]``: mean over the valid ``(b, j)`` of each member.

    Invalid steps are selected out (not multiplied by 0), so even a non-finite value there adds nothing.
    """
    mask = mask.expand_as(per_step)
    total = torch.where(mask, per_step, torch.zeros_like(per_step)).flatten(1).sum(-1)
    return total / mask.flatten(1).sum(-1).clamp_min(1).to(per_step.dtype)


def _per_step_error(mean: torch.Tensor, logvar: torch.Tensor | None, target: torch.Tensor, nll: bool):
    """Per-step loss ``[E, B, M]`` (mean over state dims) and the per-step squared error (for metrics)."""
    sq = (mean - target).pow(2)
    if nll:
        per = (sq * torch.exp(-logvar) + logvar).mean(-1)
    else:
        per = sq.mean(-1)
    return per, sq.mean(-1)


def _feed_back(model: nn.Module, state, mean, action, context) -> torch.Tensor:
    """Next raw state from a normalized mean prediction (differentiable), for the multi-step rollout."""
    normalizer = getattr(model, "target_normalizer", None)
    if normalizer is None:
        return model.predict(state, action, context, sample=False)
    return model.task.obs_postproc(state, normalizer.denormalize(mean))


class CaDMLoss(LossModule):
    """Context-aware dynamics loss (forward + ``beta`` * backward over M future steps).

    Args:
        forward_model: a ``CaDMWorldModel`` (``normalized_output``, ``normalized_target``,
            ``weight_decay_loss``, ``ensemble_size``, ``probabilistic``).
        context_encoder: a ``ContextEncoder`` / ``StackedHistoryEncoder`` (``encode``), a ``PhysicsContext`` (the
            oracle: ``reads_history = False``, ``encode_tensordict`` on its own ``in_keys``), or ``None``
            for models without context (Vanilla DM, PE-TS).
        backward_model: a ``BackwardModel`` (same API as the forward model, predicting ``s_t`` from
            ``s_{t+1}``), or ``None``.

    Keyword Args:
        beta: weight of the backward term (0.5 in the paper).
        mode: one of ``"one_step"``, ``"future"``, ``"future_backward"`` (default), ``"multi_step"``
            (see the module docstring). A backward model is ignored in ``"one_step"`` / ``"future"``.
        logvar_bound_coef: coefficient of the log-variance bound regularizer (0.01, as in PETS).

    Input keys (configurable with :meth:`set_keys`): ``observation``, ``action``,
    ``next_observation`` (``("next", "observation")``), ``history_observation_delta``,
    ``history_action``, ``history_mask`` (the real history slots: padding is left out of the context and of the
    normalizer fit; absent means every slot is real), ``segment_mask``. A missing ``segment_mask`` means all steps are valid.

    Output: a TensorDict with ``loss_forward``, ``loss_backward``, ``loss_weight_decay``,
    ``loss_logvar_bounds`` and detached metrics ``mse_forward``, ``mse_backward`` (normalized-target
    MSE averaged over members) and ``num_valid``.

    Example:
        >>> from tensordict import TensorDict
        >>> from torchrl_cadm.envs import get_task
        >>> from torchrl_cadm.modules import BackwardModel, CaDMWorldModel, ContextEncoder
        >>> task = get_task("pendulum")
        >>> fwd = CaDMWorldModel(task, context_dim=10)
        >>> enc = ContextEncoder(task.obs_dim, task.action_dim, history_length=10, action_normalizer=fwd.action_normalizer)
        >>> loss = CaDMLoss(fwd, enc, BackwardModel.from_forward(fwd), beta=0.5)
        >>> B, M, K = 4, 10, 10
        >>> seg = TensorDict({"observation": torch.randn(B, M, 3), "action": torch.rand(B, M, 1) * 2 - 1,
        ...     ("next", "observation"): torch.randn(B, M, 3), ("history", "observation_delta"): torch.zeros(B, M, K, 3),
        ...     ("history", "action"): torch.zeros(B, M, K, 1), "segment_mask": torch.ones(B, M, dtype=torch.bool)}, [B, M])
        >>> out = loss(seg)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_backward', 'loss_forward', 'loss_logvar_bounds', 'loss_weight_decay']
        >>> sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by :class:`CaDMLoss` (change them with ``set_keys``)."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        next_observation: NestedKey = ("next", "observation")
        history_observation_delta: NestedKey = ("history", "observation_delta")
        history_action: NestedKey = ("history", "action")
        history_mask: NestedKey = ("history", "mask")
        segment_mask: NestedKey = "segment_mask"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        forward_model: nn.Module,
        context_encoder: nn.Module | None = None,
        backward_model: nn.Module | None = None,
        *,
        beta: float = 0.5,
        mode: str = "future_backward",
        logvar_bound_coef: float = 0.01,
    ):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; valid modes: {', '.join(MODES)}")
        if beta < 0:
            raise ValueError(f"beta must be >= 0, got {beta}")
        self.forward_model = forward_model
        self.context_encoder = context_encoder
        self.backward_model = backward_model
        self.beta = float(beta)
        self.mode = mode
        self.logvar_bound_coef = float(logvar_bound_coef)
        self.ensemble_size = int(getattr(forward_model, "ensemble_size", 1))
        self._set_in_keys()

    # ------------------------------------------------------------------ keys
    @property
    def uses_backward(self) -> bool:
        """Whether the backward terms are computed (a backward model and a mode that uses it)."""
        return self.backward_model is not None and self.mode in ("future_backward", "multi_step")

    @property
    def sample_steps(self) -> str | None:
        """Which steps of a segment are independent one-step samples (for ``fit_model(batch_unit="sample")``).

        ``"first"`` in ``"one_step"`` mode (step 0 only), ``"all"`` in ``"future"`` / ``"future_backward"``
        (every valid step, each with the context of the segment's start), ``None`` in ``"multi_step"``
        (a rollout over the segment: its steps cannot be separated).
        """
        return {"one_step": "first", "future": "all", "future_backward": "all"}.get(self.mode)

    def _set_in_keys(self) -> None:
        keys = [self.tensor_keys.observation, self.tensor_keys.action, self.tensor_keys.next_observation]
        if self.context_encoder is not None and not self._reads_history:
            keys += list(self.context_encoder.in_keys)  # e.g. the oracle's physics entries
        elif self.context_encoder is not None:
            keys += [self.tensor_keys.history_observation_delta, self.tensor_keys.history_action,
                     self.tensor_keys.history_mask]
        self.in_keys = keys + [self.tensor_keys.segment_mask]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()

    # ------------------------------------------------------------------ helpers
    def _as_members(self, x: torch.Tensor, batch_dims: int) -> torch.Tensor:
        """``[B, M, ...]`` -> ``[1, B, M, ...]`` (shared by all members); ``[E, B, M, ...]`` unchanged."""
        return x.unsqueeze(0) if batch_dims == 2 else x

    def _batch(self, td: TensorDictBase):
        if td.batch_dims == 1:  # plain transitions: segments of length 1
            td = td.unsqueeze(-1)
        if td.batch_dims not in (2, 3):
            raise ValueError(f"expected a [B, M] or [E, B, M] batch of segments, got batch size {tuple(td.batch_size)}")
        if td.batch_dims == 3 and td.shape[0] != self.ensemble_size:
            raise ValueError(
                f"a [E, B, M] batch needs E == ensemble_size == {self.ensemble_size}, got {tuple(td.batch_size)}"
            )
        k = self.tensor_keys
        nd = td.batch_dims
        obs = self._as_members(td.get(k.observation), nd)
        action = self._as_members(td.get(k.action), nd).to(obs.dtype)
        next_obs = self._as_members(td.get(k.next_observation), nd)
        if k.segment_mask in td.keys(True, True):
            mask = self._as_members(td.get(k.segment_mask), nd).bool()
        else:
            mask = torch.ones(obs.shape[:-1], dtype=torch.bool, device=obs.device)
        context = None
        if self.context_encoder is not None and not self._reads_history:
            z = self._as_members(self.context_encoder.encode_tensordict(td[..., 0]), nd)  # [E or 1, B, ctx]
            context = z.expand(self.ensemble_size, *z.shape[1:]).unsqueeze(-2)
        elif self.context_encoder is not None:
            delta = self._as_members(td.get(k.history_observation_delta)[..., 0, :, :], nd)
            hist_action = self._as_members(td.get(k.history_action)[..., 0, :, :], nd).to(delta.dtype)
            hist_mask = td.get(k.history_mask, None)
            if hist_mask is not None:
                hist_mask = self._as_members(hist_mask[..., 0, :], nd).bool()
            context = self.encode(delta, hist_action, hist_mask).unsqueeze(-2)  # [E, B, 1, ctx]: shared over M
        return obs, action, next_obs, mask, context

    @property
    def _reads_history(self) -> bool:
        return bool(getattr(self.context_encoder, "reads_history", True))

    def encode(self, delta: torch.Tensor, action: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Context ``[E, B, ctx]`` from member-leading histories ``[E or 1, B, K, *]`` (``mask``: ``[E or 1, B, K]``
        real slots, or ``None``)."""
        z = self.context_encoder.encode(delta, action, members_leading=True, mask=mask)
        if z.shape[0] != self.ensemble_size and z.shape[0] == 1:
            z = z.expand(self.ensemble_size, *z.shape[1:])
        return z

    @staticmethod
    def _nll(model: nn.Module) -> bool:
        return bool(getattr(model, "probabilistic", False))

    def _forward_terms(self, obs, action, next_obs, mask, context):
        model = self.forward_model
        nll = self._nll(model)
        if self.mode == "one_step":
            obs, action, next_obs, mask = obs[..., :1, :], action[..., :1, :], next_obs[..., :1, :], mask[..., :1]
        if self.mode != "multi_step":
            mean, logvar = model.normalized_output(obs, action, context)
            target = model.normalized_target(obs, next_obs)
            return _per_step_error(mean, logvar, target, nll) + (mask,)
        # multi-step: feed the mean prediction back for M steps
        steps = obs.shape[-2]
        current = obs[..., 0, :].expand(*mask.shape[:-1], obs.shape[-1])
        ctx = None if context is None else context[..., 0, :]
        per, sq = [], []
        for j in range(steps):
            mean, logvar = model.normalized_output(current, action[..., j, :], ctx)
            target = model.normalized_target(current, next_obs[..., j, :])
            p, s = _per_step_error(mean, logvar, target, nll)
            per.append(p)
            sq.append(s)
            if j + 1 < steps:
                current = _feed_back(model, current, mean, action[..., j, :], ctx)
        return torch.stack(per, -1), torch.stack(sq, -1), mask

    def _backward_terms(self, obs, action, next_obs, mask, context):
        model = self.backward_model
        mean, logvar = model.normalized_output(next_obs, action, context)
        target = model.normalized_target(obs, next_obs)  # time order; the model knows its direction
        per, sq = _per_step_error(mean, logvar, target, self._nll(model))
        return per, sq, mask

    def weight_decay_loss(self) -> torch.Tensor:
        """Sum of the per-layer L2 terms of the forward model, the encoder and the backward model."""
        total = self.forward_model.weight_decay_loss()
        for module in (self.context_encoder, self.backward_model if self.uses_backward else None):
            if module is not None and hasattr(module, "weight_decay_loss"):
                total = total + module.weight_decay_loss()
        return total

    def logvar_bounds_loss(self) -> torch.Tensor:
        """``coef * (sum max_logvar - sum min_logvar)`` for a probabilistic forward model, else 0."""
        return self.forward_model.logvar_bound_loss(self.logvar_bound_coef)

    # ------------------------------------------------------------------ forward
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, action, next_obs, mask, context = self._batch(tensordict)
        per, sq, fmask = self._forward_terms(obs, action, next_obs, mask, context)
        loss_forward = _masked_member_mean(per, fmask).sum()
        mse_forward = _masked_member_mean(sq, fmask).mean()
        if self.uses_backward:
            bper, bsq, bmask = self._backward_terms(obs, action, next_obs, mask, context)
            loss_backward = self.beta * _masked_member_mean(bper, bmask).sum()
            mse_backward = _masked_member_mean(bsq, bmask).mean()
        else:
            loss_backward = loss_forward.new_zeros(())
            mse_backward = loss_forward.new_zeros(())
        out = TensorDict(
            {
                "loss_forward": loss_forward,
                "loss_backward": loss_backward,
                "loss_weight_decay": self.weight_decay_loss(),
                "loss_logvar_bounds": self.logvar_bounds_loss(),
                "mse_forward": mse_forward.detach(),
                "mse_backward": mse_backward.detach(),
                "num_valid": fmask.expand(per.shape).sum().detach(),
            },
            batch_size=[],
        )
        return out

    # ------------------------------------------------------------------ data statistics
    @torch.no_grad()
    def fit_normalizers(self, data: TensorDictBase) -> None:
        """Refit every normalizer on a flat ``[N]`` tensordict of transitions (all stored data).

        Fits the forward and backward models on ``(s, a, s')`` (time order) and the encoder
        (if it has ``fit_normalizers``) on the history keys.
        """
        k = self.tensor_keys
        obs, action, next_obs = data.get(k.observation), data.get(k.action), data.get(k.next_observation)
        action = action.to(obs.dtype)
        self.forward_model.fit_normalizers(obs, action, next_obs)
        if self.backward_model is not None:
            self.backward_model.fit_normalizers(obs, action, next_obs)  # time order
        if self.context_encoder is not None and hasattr(self.context_encoder, "fit_normalizers"):
            delta = data.get(k.history_observation_delta)
            hist_action = data.get(k.history_action).to(delta.dtype)
            mask_key = k.history_mask
            hmask = data.get(mask_key) if mask_key in data.keys(True, True) else None
            self.context_encoder.fit_normalizers(delta, hist_action, hmask)
