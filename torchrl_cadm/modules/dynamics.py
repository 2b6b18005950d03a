"""Forward and backward dynamics models: f(s'|s,a,z) (:class:`CaDMWorldModel`) and b(s|s',a,z) (:class:`BackwardModel`).

Both are an :class:`~torchrl_cadm.modules.ensemble.EnsembleMLP` over the input parts
``[norm(obs_preproc(s_in)), norm(a), z]`` (the context raw, as in the original), predicting a normalized
target (the task's ``targ_proc``). The first layer is split by input part, so a context broadcast as
``[E, B, 1, 1, ctx]`` is multiplied once per env rather than once per candidate and step.

Tensor API (member-leading; a leading size of 1 is shared by all members): raw units in and out.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_cadm.envs.task import Task, get_task
from torchrl_cadm.modules._keys import KeyedModule
from torchrl_cadm.modules.defaults import DYNAMICS_HEAD_DECAY, DYNAMICS_HIDDEN_DECAYS, layer_decays
from torchrl_cadm.modules.ensemble import EnsembleMLP
from torchrl_cadm.modules.normalizer import Normalizer
from torchrl_cadm.modules.planning_step import PlanningStep


class _EnsembleDynamics(KeyedModule):
    """Shared core of the forward and backward models; subclasses say which state is input and which is target."""

    #: whether the model's input state is ``s_{t+1}`` (backward model) instead of ``s_t``
    _backward: bool = False

    def __init__(
        self,
        task: Task | str,
        context_dim: int = 0,
        ensemble_size: int = 1,
        probabilistic: bool = False,
        hidden: Sequence[int] = (200, 200, 200, 200),
        activation="swish",
        weight_decays: Sequence[float] | None = None,
        max_logvar: float = 0.5,
        min_logvar: float = -10.0,
        obs_normalizer: Normalizer | None = None,
        action_normalizer: Normalizer | None = None,
        *,
        in_state_key: NestedKey,
        out_state_key: NestedKey,
        action_key: NestedKey = "action",
        context_key: NestedKey = "context",
        member: int | None = None,
    ):
        super().__init__()
        self.task = get_task(task)
        if context_dim < 0 or ensemble_size < 1:
            raise ValueError(f"need context_dim >= 0 and ensemble_size >= 1, got {context_dim}, {ensemble_size}")
        self.context_dim, self.ensemble_size = int(context_dim), int(ensemble_size)
        self.probabilistic = bool(probabilistic)
        self.obs_dim, self.action_dim = self.task.obs_dim, self.task.action_dim
        self.proc_obs_dim = self.task.proc_obs_dim
        zeros = torch.zeros(1, self.obs_dim)
        self.target_dim = self._raw_target(zeros, zeros).shape[-1]
        # normalizers: shared ones (passed in) are fitted by their owner
        self._owned_normalizers = {"obs_normalizer": obs_normalizer is None, "action_normalizer": action_normalizer is None}
        for name, given, dim, identity in (
            ("obs_normalizer", obs_normalizer, self.proc_obs_dim, False),
            ("action_normalizer", action_normalizer, self.action_dim, self.task.discrete),
        ):
            if given is not None and given.dim != dim:
                raise ValueError(f"{name} has dim {given.dim}, expected {dim}")
            setattr(self, name, Normalizer(dim, identity=identity) if given is None else given)
        self.target_normalizer = Normalizer(self.target_dim)
        hidden = tuple(hidden)
        if weight_decays is None:
            weight_decays = layer_decays(DYNAMICS_HIDDEN_DECAYS, DYNAMICS_HEAD_DECAY, len(hidden))
        in_parts = (self.proc_obs_dim, self.action_dim) + ((self.context_dim,) if self.context_dim else ())
        out = self.target_dim * (2 if self.probabilistic else 1)
        self.net = EnsembleMLP(in_parts, out, hidden, activation, self.ensemble_size, weight_decays)
        if self.probabilistic:
            self.max_logvar = nn.Parameter(torch.full((self.target_dim,), float(max_logvar)))
            self.min_logvar = nn.Parameter(torch.full((self.target_dim,), float(min_logvar)))
        self.member = member
        self._init_keys(state=in_state_key, action=action_key, context=context_key, prediction=out_state_key)

    # ------------------------------------------------------------------ keys
    def _key_lists(self):
        ins = [self._keys["state"], self._keys["action"]] + ([self._keys["context"]] if self.context_dim else [])
        return ins, [self._keys["prediction"]]

    # ------------------------------------------------------------------ direction
    def _raw_target(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        if self._backward:
            return self.task.targ_proc(next_obs, obs)
        return self.task.targ_proc(obs, next_obs)

    # ------------------------------------------------------------------ core
    def normalized_output(
        self, state: torch.Tensor, action: torch.Tensor, context: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Network output in normalized-target space.

        Args:
            state: input state ``[E|1, *b, obs_dim]`` (``s_t`` for the forward model, ``s_{t+1}`` for the backward).
            action: ``[E|1, *b, act_dim]``.
            context: ``[E|1, *cb, context_dim]`` broadcastable to ``[E, *b, context_dim]`` (with fewer dims, its batch
                dims are read as a prefix of ``*b``: ``[E, B, ctx]`` as ``[E, B, 1, ..., 1, ctx]``); ignored by a model without context.

        Returns:
            ``(mean, logvar)``, each ``[E, *b, target_dim]``; ``logvar`` is ``None`` for deterministic models and
            bounded by the trainable ``max_logvar`` / ``min_logvar`` (softplus, as in PETS) otherwise.
        """
        parts = [self.obs_normalizer.normalize(self.task.obs_preproc(state)), self.action_normalizer.normalize(action)]
        if self.context_dim:
            if context is None:
                raise ValueError(f"this model takes a context of width {self.context_dim}; got context=None")
            parts.append(context)
        out = self.net(*parts)
        if not self.probabilistic:
            return out, None
        mean, raw_logvar = out.split(self.target_dim, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - raw_logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def predict(
        self, state: torch.Tensor, action: torch.Tensor, context: torch.Tensor | None = None, sample: bool = True
    ) -> torch.Tensor:
        """Predict the other state in raw units, ``[E, *b, obs_dim]``.

        Probabilistic members sample ``mean + N(0, 1) * exp(logvar / 2)`` in normalized-target space when
        ``sample`` (each member with its own variance); deterministic members (or ``sample=False``) return the mean.
        Arguments as in :meth:`normalized_output`.
        """
        mean, logvar = self.normalized_output(state, action, context)
        if self.probabilistic and sample:
            mean = mean + torch.randn_like(mean) * torch.exp(0.5 * logvar)
        return self.task.obs_postproc(state, self.target_normalizer.denormalize(mean))

    def planning_step(self, context: torch.Tensor | None = None, sample: bool = True) -> PlanningStep | None:
        """``predict`` for a context held fixed over many calls (one MPC plan), with the normalizers, the
        context term and the constant shifts folded into the first and last layers once (see
        :class:`~torchrl_cadm.modules.planning_step.PlanningStep`). Rebuild it after the model changes.

        Args:
            context: member-leading ``[E|1, B, 1, ..., 1, ctx]`` (one per env, and per member), or ``None``.
            sample: sample probabilistic members (``False``: their mean).

        Returns:
            the :class:`~torchrl_cadm.modules.planning_step.PlanningStep`, or ``None`` for a model without a hidden
            layer (the planners then call :meth:`predict`).
        """
        if len(self.net.layers) < 2:  # no hidden layer: nothing worth folding, the planners use predict
            return None
        return PlanningStep(self, context, sample=sample)

    def normalized_target(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """The normalized training target of the transition ``(obs -> next_obs)`` (arguments in time order)."""
        return self.target_normalizer.normalize(self._raw_target(obs, next_obs))

    @torch.no_grad()
    def fit_normalizers(
        self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, mask: torch.Tensor | None = None
    ) -> None:
        """Fit the input / target statistics on transitions (time order; any leading shape).

        Normalizers shared from another model (constructor arguments) are left to their owner.

        Args:
            obs, action, next_obs: ``[..., dim]`` raw transitions.
            mask: optional ``[...]`` bool, the valid rows.
        """
        state = next_obs if self._backward else obs
        if self._owned_normalizers["obs_normalizer"]:
            self.obs_normalizer.fit(self.task.obs_preproc(state), mask)
        if self._owned_normalizers["action_normalizer"]:
            self.action_normalizer.fit(action, mask)
        self.target_normalizer.fit(self._raw_target(obs, next_obs), mask)

    def weight_decay_loss(self) -> torch.Tensor:
        """``sum_l wd_l ||W_l||^2 / 2`` over the network (all members)."""
        return self.net.weight_decay_loss()

    def logvar_bound_loss(self, coef: float = 0.01) -> torch.Tensor:
        """PETS' ``coef * (sum max_logvar - sum min_logvar)`` (zero for deterministic models)."""
        if not self.probabilistic:
            return self.net.layers[0].weight.new_zeros(())
        return coef * (self.max_logvar.sum() - self.min_logvar.sum())

    # ------------------------------------------------------------------ TensorDict forward
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the predicted state (mean of the chosen ``member``, or the ensemble mean if ``member is None``).

        The input state and action are ``[*B, dim]``; the context ``[*B, ctx]`` (shared by all members) or
        ``[*B, E, ctx]`` (one per member, as written by a :class:`ContextEncoder` with ``ensemble_size > 1``).
        """
        state = tensordict.get(self._keys["state"])
        action = tensordict.get(self._keys["action"])
        context = None
        if self.context_dim:
            context = tensordict.get(self._keys["context"])
            if self.ensemble_size > 1 and context.dim() == state.dim() + 1:
                context = context.movedim(-2, 0)
            else:
                context = context.unsqueeze(0)
        pred = self.predict(state.unsqueeze(0), action.unsqueeze(0), context, sample=False)
        if self.member is None:
            pred = pred.mean(0)
        else:
            if not 0 <= self.member < self.ensemble_size:
                raise ValueError(f"member must be None or in [0, {self.ensemble_size}), got {self.member}")
            pred = pred[self.member]
        tensordict.set(self._keys["prediction"], pred)
        return tensordict


class CaDMWorldModel(_EnsembleDynamics):
    """Forward dynamics f(s_{t+1} | s_t, a_t, z): Vanilla DM, PE-TS, Stacked DM and their +CaDM versions.

    Vanilla DM is ``context_dim=0``; PE-TS is ``ensemble_size=5, probabilistic=True``; +CaDM adds a
    :class:`~torchrl_cadm.modules.context.ContextEncoder` (``context_dim=10``) and a :class:`BackwardModel`;
    Stacked DM takes a :class:`~torchrl_cadm.modules.context.StackedHistoryEncoder`'s output as its context.

    Args:
        task: a :class:`~torchrl_cadm.envs.task.Task` or its registry name (dims and pre/post-processing).
        context_dim: width of the context input (0: no context).
        ensemble_size: number of members ``E`` (all in one batched matmul per layer).
        probabilistic: Gaussian members with a bounded learned log-variance (PE); else deterministic (MSE).
        hidden: hidden widths (4 x 200).
        activation: hidden activation (Swish).
        weight_decays: per layer; default the reference (2.5e-5, 5e-5, 7.5e-5, 7.5e-5) + 1e-4 for the head.
        max_logvar, min_logvar: initial values of the trainable log-variance bounds (0.5, -10).
        obs_normalizer, action_normalizer: normalizers to share (default: own, fitted by :meth:`fit_normalizers`).
        observation_key, action_key, context_key, next_observation_key: tensordict keys (``set_keys(state=...,
            action=..., context=..., prediction=...)`` changes them later).
        member: which member the TensorDict forward reports (``None``: the ensemble mean).

    Example:
        >>> model = CaDMWorldModel("pendulum", context_dim=10, ensemble_size=5, probabilistic=True)
        >>> obs, act = torch.randn(5, 32, 3), torch.randn(5, 32, 1)
        >>> model.fit_normalizers(obs, act, obs + 0.1 * torch.randn(5, 32, 3))
        >>> model.predict(obs, act, torch.randn(5, 1, 10)).shape  # one context per member, broadcast over rows
        torch.Size([5, 32, 3])
        >>> mean, logvar = model.normalized_output(obs, act, torch.randn(5, 1, 10))
        >>> bool((logvar <= 0.5 + 1e-4).all() and (logvar >= -10).all())
        True
    """

    def __init__(
        self,
        task: Task | str,
        context_dim: int = 0,
        ensemble_size: int = 1,
        probabilistic: bool = False,
        hidden: Sequence[int] = (200, 200, 200, 200),
        activation="swish",
        weight_decays: Sequence[float] | None = None,
        max_logvar: float = 0.5,
        min_logvar: float = -10.0,
        obs_normalizer: Normalizer | None = None,
        action_normalizer: Normalizer | None = None,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        context_key: NestedKey = "context",
        next_observation_key: NestedKey = ("next", "observation"),
        member: int | None = None,
    ):
        super().__init__(
            task, context_dim, ensemble_size, probabilistic, hidden, activation, weight_decays, max_logvar,
            min_logvar, obs_normalizer, action_normalizer, in_state_key=observation_key,
            out_state_key=next_observation_key, action_key=action_key, context_key=context_key, member=member,
        )  # fmt: skip


class BackwardModel(_EnsembleDynamics):
    """Backward dynamics b(s_t | s_{t+1}, a_t, z), deterministic, for CaDM's backward loss (training only).

    Same tensor API as :class:`CaDMWorldModel` with the roles of the states swapped: ``predict(next_obs, action,
    context) -> obs`` and ``normalized_output(next_obs, action, context)``; ``normalized_target(obs, next_obs)``
    and ``fit_normalizers(obs, action, next_obs)`` keep time order. The target is ``targ_proc(s_{t+1}, s_t)``
    with its own normalizer. :meth:`from_forward` shares the forward model's input normalizers (as the original).

    Args:
        task, context_dim, ensemble_size, hidden, activation, weight_decays, obs_normalizer, action_normalizer,
        member: as in :class:`CaDMWorldModel`.
        next_observation_key: input state key; observation_key: output key (default
            ``("backward", "observation")`` so the real observation is not overwritten); action_key, context_key.

    Example:
        >>> fwd = CaDMWorldModel("pendulum", context_dim=10)
        >>> back = BackwardModel.from_forward(fwd)
        >>> back.obs_normalizer is fwd.obs_normalizer
        True
        >>> back.predict(torch.randn(1, 8, 3), torch.randn(1, 8, 1), torch.randn(1, 8, 10)).shape
        torch.Size([1, 8, 3])
    """

    _backward = True

    def __init__(
        self,
        task: Task | str,
        context_dim: int = 0,
        ensemble_size: int = 1,
        hidden: Sequence[int] = (200, 200, 200, 200),
        activation="swish",
        weight_decays: Sequence[float] | None = None,
        obs_normalizer: Normalizer | None = None,
        action_normalizer: Normalizer | None = None,
        next_observation_key: NestedKey = ("next", "observation"),
        action_key: NestedKey = "action",
        context_key: NestedKey = "context",
        observation_key: NestedKey = ("backward", "observation"),
        member: int | None = None,
    ):
        super().__init__(
            task, context_dim, ensemble_size, False, hidden, activation, weight_decays,
            obs_normalizer=obs_normalizer, action_normalizer=action_normalizer, in_state_key=next_observation_key,
            out_state_key=observation_key, action_key=action_key, context_key=context_key, member=member,
        )  # fmt: skip

    @classmethod
    def from_forward(cls, forward_model: CaDMWorldModel, share_normalizers: bool = True, **kwargs) -> "BackwardModel":
        """A backward model matching ``forward_model`` (task, context, members, hidden sizes, activation), sharing
        its observation / action normalizers unless ``share_normalizers=False``. ``kwargs`` override."""
        hidden = tuple(layer.out_features for layer in forward_model.net.layers[:-1])
        base = dict(
            task=forward_model.task,
            context_dim=forward_model.context_dim,
            ensemble_size=forward_model.ensemble_size,
            hidden=hidden,
            activation=forward_model.net.activation,
        )
        if share_normalizers:
            base.update(obs_normalizer=forward_model.obs_normalizer, action_normalizer=forward_model.action_normalizer)
        base.update(kwargs)
        return cls(**base)
