"""GrBAL: an MLP dynamics model meta-trained to adapt with a gradient step (Nagabandi et al., ICLR 2019).

The model predicts the normalized state change from ``[norm(obs_preproc(s)), norm(a)]``. Adaptation
is one (or ``inner_steps``) plain SGD step(s) on the mean squared error over an env's most recent ``M``
real transitions, starting from the meta-learned weights ``theta*`` every time.

Per-env weights. All functional code works on a *task-leading* parameter list: each weight
``[T, in, out]`` and bias ``[T, 1, out]`` holds one set of weights per task (a meta-training segment
or a real env), and every layer is one ``torch.baddbmm`` over the ``T`` sets. The inner gradient of
``sum_T loss_T`` with respect to the ``T`` expanded copies of ``theta*`` is each task's own gradient, so
``B`` envs are adapted in one batched step (second-order MAML differentiates through the same step).

Planner hooks. :class:`GrBALHistoryPacker` (placed before the planner, like a context encoder) packs
the current observation and the env history into the ``"context"`` key, ``[B, ctx]``.
``init_rollout_state(context, batch_shape)`` unpacks it, rebuilds the last ``M`` transitions
(``s_{t-j} = s_t - sum`` of the later deltas) and returns the per-env adapted weights; ``rollout_step``
then runs each env's rows ``[1, B, *rows, obs_dim]`` through that env's weights.
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_cadm.modules._keys import KeyedModule
from torchrl_cadm.modules.normalizer import Normalizer

__all__ = ["GrBALDynamics", "GrBALHistoryPacker", "HistoryContextModule", "pack_history", "reconstruct_transitions", "ACTIVATIONS"]

ACTIVATIONS = {"relu": torch.relu, "tanh": torch.tanh, "swish": nn.functional.silu}


def _activation(name: str):
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; valid choices: {', '.join(ACTIVATIONS)}")
    return ACTIVATIONS[name]


def reconstruct_transitions(
    obs: torch.Tensor, delta: torch.Tensor, action: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rebuild the history's transitions ``(s_i, a_i, s_{i+1})`` from the current observation.

    The history holds ``delta_i = s_{i+1} - s_i`` for ``i = t-K .. t-1`` (oldest first); with
    ``s_t = obs``, ``s_{i+1} = s_t - sum_{j > i} delta_j`` and ``s_i = s_{i+1} - delta_i``.

    Args:
        obs: ``[*b, obs_dim]`` current observation ``s_t``.
        delta: ``[*b, K, obs_dim]`` history deltas.
        action: ``[*b, K, act_dim]`` history actions.
        mask: ``[*b, K]`` bool, the real slots (padding deltas are zeros).

    Returns:
        ``(states, actions, next_states, mask)`` with shapes ``[*b, K, *]``.

    Example:
        >>> s = torch.tensor([[3.0]]); d = torch.tensor([[[1.0], [2.0]]])
        >>> st, _, nx, _ = reconstruct_transitions(s, d, torch.zeros(1, 2, 1), torch.ones(1, 2, dtype=torch.bool))
        >>> st.flatten().tolist(), nx.flatten().tolist()
        ([0.0, 1.0], [1.0, 3.0])
    """
    delta = delta * mask.unsqueeze(-1).to(delta.dtype)
    later = delta.flip(-2).cumsum(-2).flip(-2) - delta  # sum of the deltas after slot i
    next_states = obs.unsqueeze(-2) - later
    return next_states - delta, action, next_states, mask


def pack_history(obs: torch.Tensor, delta: torch.Tensor, action: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``[*b, d + K*d + K*a + K]``: ``s_t``, the K deltas, the K actions and the mask (as 0/1), flattened.

    Example:
        >>> pack_history(torch.zeros(2, 3), torch.zeros(2, 4, 3), torch.zeros(2, 4, 1), torch.ones(2, 4)).shape
        torch.Size([2, 23])
    """
    parts = [obs, delta.flatten(-2), action.to(obs.dtype).flatten(-2), mask.to(obs.dtype)]
    return torch.cat(parts, -1)


def _check_history(delta: torch.Tensor, action: torch.Tensor, k: int, obs_dim: int, action_dim: int) -> None:
    if delta.shape[-2:] != (k, obs_dim) or action.shape[-2:] != (k, action_dim):
        raise ValueError(
            f"GrBAL expects a history of length K={k} ([..., {k}, {obs_dim}] deltas, [..., {k}, {action_dim}] "
            f"actions), got {tuple(delta.shape)} and {tuple(action.shape)}; make the env with history_length={k} "
            "or build the model with a matching history_length"
        )


class GrBALDynamics(KeyedModule):
    """Gradient-based adaptive MLP dynamics (GrBAL) with batched per-env adaptation.

    Args:
        task: the :class:`~torchrl_cadm.envs.task.Task` (``obs_dim``, ``action_dim``, ``discrete``,
            ``obs_preproc``, ``targ_proc``, ``obs_postproc``, ``proc_obs_dim``).
        hidden: hidden layer widths (reference: 3 x 512).
        activation: ``"relu"`` (reference), ``"tanh"`` or ``"swish"``.
        inner_lr: SGD step size of the adaptation (reference 1e-3).
        inner_steps: number of adaptation steps (reference 1).
        adapt_batch: ``M``, the number of most recent real transitions adapted on (reference 16).
        min_history: an env adapts only once it has at least this many real transitions in its
            history (default ``adapt_batch``, as the reference); before, it plans with ``theta*``.
        history_length: ``K`` of the env history packed into the context (must be ``>= min_history``;
            default ``adapt_batch``).

    Keyword Args:
        observation_key, action_key, next_observation_key, context_key: TensorDict keys of the forward.

    Example:
        >>> from torchrl_cadm.envs import get_task
        >>> model = GrBALDynamics(get_task("pendulum"), hidden=(32, 32), adapt_batch=4)
        >>> obs, act = torch.randn(2, 5, 3), torch.rand(2, 4, 1)   # 2 envs, 4 transitions each
        >>> params = model.adapt(obs[:, :-1], act, obs[:, 1:], torch.ones(2, 4, dtype=torch.bool))
        >>> [p.shape for p in params[:2]]                           # one set of weights per env
        [torch.Size([2, 4, 32]), torch.Size([2, 1, 32])]
        >>> rows = torch.zeros(1, 2, 10, 3)                        # [1, B, N, obs_dim]
        >>> model.rollout_step(rows, torch.zeros(1, 2, 10, 1), None, params)[0].shape
        torch.Size([1, 2, 10, 3])
    """

    ensemble_size = 1
    probabilistic = False

    def __init__(
        self,
        task,
        hidden: Sequence[int] = (512, 512, 512),
        activation: str = "relu",
        inner_lr: float = 1e-3,
        inner_steps: int = 1,
        adapt_batch: int = 16,
        min_history: int | None = None,
        history_length: int | None = None,
        *,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        next_observation_key: NestedKey = ("next", "observation"),
        context_key: NestedKey = "context",
    ):
        super().__init__()
        if inner_steps < 0 or adapt_batch < 1 or inner_lr < 0:
            raise ValueError(
                f"need inner_steps >= 0, adapt_batch >= 1, inner_lr >= 0; got {inner_steps}, {adapt_batch}, {inner_lr}"
            )
        self.task = task
        self.obs_dim, self.action_dim = int(task.obs_dim), int(task.action_dim)
        self.proc_obs_dim = int(task.proc_obs_dim)
        self.target_dim = int(task.targ_proc(torch.zeros(1, self.obs_dim), torch.zeros(1, self.obs_dim)).shape[-1])
        self.activation_name = activation
        self._act = _activation(activation)
        self.inner_lr, self.inner_steps = float(inner_lr), int(inner_steps)
        self.adapt_batch = int(adapt_batch)
        self.min_history = self.adapt_batch if min_history is None else int(min_history)
        self.history_length = self.adapt_batch if history_length is None else int(history_length)
        if self.history_length < self.min_history:
            raise ValueError(
                f"history_length ({self.history_length}) must be >= min_history ({self.min_history}): "
                "GrBAL rebuilds its adaptation data from the env history; make the env with a longer history"
            )
        self.context_dim = self.obs_dim + self.history_length * (self.obs_dim + self.action_dim + 1)
        self.obs_normalizer = Normalizer(self.proc_obs_dim)
        self.action_normalizer = Normalizer(self.action_dim, identity=bool(getattr(task, "discrete", False)))
        self.target_normalizer = Normalizer(self.target_dim)
        sizes = [self.proc_obs_dim + self.action_dim, *[int(h) for h in hidden], self.target_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            w = torch.empty(1, fan_in, fan_out)
            nn.init.xavier_uniform_(w[0].T)  # Xavier as the reference; bias zero
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(1, 1, fan_out)))
        self._state_cache = None
        self._init_keys(
            observation=observation_key, action=action_key, next_observation=next_observation_key, context=context_key
        )

    def _key_lists(self):
        k = self._keys
        return [k["observation"], k["action"], k["context"]], [k["next_observation"]]

    # ------------------------------------------------------------------ functional core
    def meta_params(self, num_tasks: int = 1) -> list[torch.Tensor]:
        """``theta*`` as a task-leading list ``[W_0, b_0, W_1, ...]`` expanded to ``num_tasks`` copies (views)."""
        out = []
        for w, b in zip(self.weights, self.biases):
            out += [w.expand(num_tasks, *w.shape[1:]), b.expand(num_tasks, *b.shape[1:])]
        return out

    def normalized_input(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``[norm(obs_preproc(obs)), norm(action)]``."""
        o = self.obs_normalizer.normalize(self.task.obs_preproc(obs))
        return torch.cat([o, self.action_normalizer.normalize(action)], -1)

    def normalized_target(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """``norm(targ_proc(obs, next_obs))``, the regression target."""
        return self.target_normalizer.normalize(self.task.targ_proc(obs, next_obs))

    def functional_output(self, params: Sequence[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        """The MLP with task-leading ``params`` on inputs ``x [T, *rows, in]`` -> ``[T, *rows, target_dim]``."""
        t, rows = x.shape[0], x.shape[1:-1]
        h = x.reshape(t, -1, x.shape[-1])
        last = len(params) // 2 - 1
        for i in range(last + 1):
            h = torch.baddbmm(params[2 * i + 1], h, params[2 * i])
            if i < last:
                h = self._act(h)
        return h.reshape(t, *rows, h.shape[-1])

    def task_losses(
        self,
        params: Sequence[torch.Tensor],
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per-task mean squared error in normalized-target space, ``[T]``.

        Args:
            params: task-leading parameter list.
            obs, action, next_obs: ``[T, R, *]`` transitions of each task.
            mask: ``[T, R]`` bool of the valid transitions (a task without any gives 0).
        """
        err = (self.functional_output(params, self.normalized_input(obs, action)) - self.normalized_target(obs, next_obs))
        err = err.pow(2).mean(-1)
        if mask is None:
            return err.mean(-1)
        m = mask.to(err.dtype)
        return (err * m).sum(-1) / m.sum(-1).clamp_min(1.0)

    def inner_update(
        self,
        params: Sequence[torch.Tensor],
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        mask: torch.Tensor,
        *,
        create_graph: bool = False,
        steps: int | None = None,
        lr: float | None = None,
    ) -> list[torch.Tensor]:
        """``steps`` SGD steps of each task on its own transitions, all tasks in one batched pass per step.

        Tasks with fewer than ``min_history`` valid transitions keep their parameters.

        Args:
            params: task-leading parameters (e.g. :meth:`meta_params` ``(T)``).
            obs, action, next_obs: ``[T, R, *]`` adaptation transitions.
            mask: ``[T, R]`` bool.
            create_graph: keep the graph of the step (second-order MAML).
            steps, lr: override ``inner_steps`` / ``inner_lr``.

        Returns:
            the adapted task-leading parameter list.
        """
        steps = self.inner_steps if steps is None else int(steps)
        lr = self.inner_lr if lr is None else float(lr)
        step = lr * (mask.sum(-1) >= self.min_history).to(obs.dtype)
        outside_graph = not torch.is_grad_enabled()
        with torch.enable_grad():
            if outside_graph:  # called under no_grad (evaluation): the copies are in no graph; use fresh leaves
                params = [p.detach().requires_grad_() for p in params]
            for _ in range(steps):
                loss = self.task_losses(params, obs, action, next_obs, mask).sum()
                grads = torch.autograd.grad(loss, params, create_graph=create_graph)
                params = [torch.addcmul(p, step.view(-1, *([1] * (p.dim() - 1))), g, value=-1.0)
                          for p, g in zip(params, grads)]
        return params

    @torch.no_grad()
    def adapt(
        self,
        history_obs: torch.Tensor,
        history_action: torch.Tensor,
        history_next_obs: torch.Tensor,
        mask: torch.Tensor,
    ) -> list[torch.Tensor]:
        """Adapted weights of each env from its past transitions, in one batched step from ``theta*``.

        Args:
            history_obs, history_action, history_next_obs: ``[B, R, *]`` past transitions of each env
                (the most recent ``adapt_batch`` are used).
            mask: ``[B, R]`` bool of the real transitions.

        Returns:
            task-leading parameter list (``[B, in, out]`` weights, ``[B, 1, out]`` biases), detached.
        """
        m = self.adapt_batch
        obs, act, nxt, mask = history_obs[:, -m:], history_action[:, -m:], history_next_obs[:, -m:], mask[:, -m:]
        with torch.enable_grad():  # the expanded copies of theta* must be in the graph to be differentiated
            params = self.inner_update(self.meta_params(obs.shape[0]), obs, act.to(obs.dtype), nxt, mask.bool())
        return [p.detach() for p in params]

    # ------------------------------------------------------------------ history context
    def pack_context(
        self, obs: torch.Tensor, delta: torch.Tensor, action: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """Pack ``s_t`` and the env history into one ``[*b, context_dim]`` vector (see :meth:`unpack_context`)."""
        _check_history(delta, action, self.history_length, self.obs_dim, self.action_dim)
        return pack_history(obs, delta, action, mask)

    def unpack_context(self, context: torch.Tensor):
        """Inverse of :meth:`pack_context`: ``(obs [*b, d], delta [*b, K, d], action [*b, K, a], mask [*b, K])``."""
        if context.shape[-1] != self.context_dim:
            raise ValueError(f"GrBAL context must have {self.context_dim} features, got {context.shape[-1]}")
        k, d, a = self.history_length, self.obs_dim, self.action_dim
        obs, delta, action, mask = context.split([d, k * d, k * a, k], -1)
        lead = context.shape[:-1]
        return obs, delta.reshape(*lead, k, d), action.reshape(*lead, k, a), mask > 0.5

    def adapt_from_context(self, context: torch.Tensor) -> list[torch.Tensor]:
        """Per-env adapted weights from packed contexts ``[B, context_dim]``."""
        obs, delta, action, mask = self.unpack_context(context)
        states, actions, next_states, mask = reconstruct_transitions(obs, delta, action, mask)
        return self.adapt(states, actions, next_states, mask)

    @staticmethod
    def _env_contexts(context: torch.Tensor) -> torch.Tensor:
        """``[B, ctx]`` from a planner context ``[B, ctx]``, ``[B, 1, ctx]`` or member-leading ``[1, B, 1.., ctx]``."""
        if context.dim() == 2:
            return context
        if context.dim() == 3 and context.shape[1] == 1:
            return context[:, 0]
        if context.shape[0] != 1:
            raise ValueError(f"GrBAL has one member; got a context of shape {tuple(context.shape)}")
        c = context[0]
        while c.dim() > 2:
            c = c[:, 0]
        return c

    # ------------------------------------------------------------------ planner API
    def init_rollout_state(self, context: torch.Tensor | None, batch_shape: Sequence[int]) -> list[torch.Tensor]:
        """Per-env adapted weights for imagined rows ``batch_shape = (1, B, ...)``.

        The adaptation is cached: calls with the same context and unchanged weights (e.g. the CEM
        iterations of one planning call) reuse it.

        Args:
            context: packed history contexts (``[B, ctx]`` or member-leading ``[1, B, 1, 1, ctx]``);
                ``None`` plans with ``theta*``.
            batch_shape: member-leading row shape, ``(1, B, N, P)`` in the planners.
        """
        if batch_shape[0] != 1:
            raise ValueError(f"GrBAL has one member; expected batch_shape (1, B, ...), got {tuple(batch_shape)}")
        if context is None:
            return [p.detach() for p in self.meta_params(1)]
        ctx = self._env_contexts(context)
        if len(batch_shape) > 1 and ctx.shape[0] != batch_shape[1]:
            raise ValueError(f"context has {ctx.shape[0]} envs, rows have {batch_shape[1]}")
        # the weights' storage and in-place version numbers change with every optimizer step, load or move
        versions = tuple((t.data_ptr(), t._version) for t in (*self.parameters(), *self.buffers()))
        cache = self._state_cache
        if (cache is not None and cache[0] == versions and cache[1].shape == ctx.shape
                and cache[1].device == ctx.device and torch.equal(cache[1], ctx)):
            return cache[2]
        state = self.adapt_from_context(ctx)
        self._state_cache = (versions, ctx.clone(), state)
        return state

    def rollout_step(self, obs, action, context, state):
        """``(next_obs, state)`` for rows ``[1, B, *rows, *]``; env ``b``'s rows use ``state``'s set ``b``.

        A state with a single set (``theta*``) is shared by every env.
        """
        return self._predict_with(state, obs, action), state

    def _predict_with(self, params, obs, action):
        if obs.shape[0] != 1:
            raise ValueError(f"GrBAL has one member; expected rows [1, *b, obs_dim], got {tuple(obs.shape)}")
        x = self.normalized_input(obs[0], action[0].expand(*obs.shape[1:-1], action.shape[-1]))
        if params[0].shape[0] == 1:
            x = x.unsqueeze(0)
        elif obs.dim() < 3 or obs.shape[1] != params[0].shape[0]:
            raise ValueError(f"rows must be [1, B, ..., obs_dim] with B={params[0].shape[0]} envs, got {tuple(obs.shape)}")
        pred = self.functional_output(params, x).reshape(*obs.shape[:-1], self.target_dim)
        return self.task.obs_postproc(obs, self.target_normalizer.denormalize(pred))

    def predict(self, obs, action, context=None, sample=True):
        """Next observation ``[1, *b, obs_dim]``: with ``theta*`` (``context=None``) or adapted from packed
        contexts ``[B, ctx]`` (rows ``[1, B, ...]``; the adaptation is cached as in :meth:`init_rollout_state`)."""
        batch = obs.shape[:-1]
        return self._predict_with(self.init_rollout_state(context, batch), obs, action)

    @torch.no_grad()
    def fit_normalizers(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, mask=None) -> None:
        """Fit the input and target normalizers on transitions ``[..., *]`` (optional ``mask [...]``)."""
        self.obs_normalizer.fit(self.task.obs_preproc(obs), mask)
        self.action_normalizer.fit(action, mask)
        self.target_normalizer.fit(self.task.targ_proc(obs, next_obs), mask)
        self._state_cache = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the predicted ``("next", "observation")`` for ``observation`` / ``action`` ``[*b, *]``,
        adapted from ``context`` (packed history) when present."""
        obs = tensordict.get(self.key("observation"))
        action = tensordict.get(self.key("action")).to(obs.dtype)
        context = tensordict.get(self.key("context"), None)
        lead = obs.shape[:-1]
        if context is not None:
            o, a, c = obs.reshape(1, -1, 1, self.obs_dim), action.reshape(1, -1, 1, self.action_dim), context
            out = self.predict(o, a, c.reshape(-1, self.context_dim))
        else:
            out = self.predict(obs.reshape(1, -1, self.obs_dim), action.reshape(1, -1, self.action_dim))
        tensordict.set(self.key("next_observation"), out.reshape(*lead, self.obs_dim))
        return tensordict


class HistoryContextModule(KeyedModule):
    """Base of the modules placed before a planner that read ``s_t`` and the env history and write ``"context"``.

    Subclasses implement ``_setup(model)`` (called before the keys are set) and ``forward``.

    Args:
        model: the dynamics model the context is for.

    Keyword Args:
        observation_key, delta_key, action_key, mask_key, context_key: TensorDict keys (defaults: the contract's).
    """

    def __init__(
        self,
        model,
        *,
        observation_key: NestedKey = "observation",
        delta_key: NestedKey = ("history", "observation_delta"),
        action_key: NestedKey = ("history", "action"),
        mask_key: NestedKey = ("history", "mask"),
        context_key: NestedKey = "context",
    ):
        super().__init__()
        self._setup(model)
        self._init_keys(
            observation=observation_key, delta=delta_key, action=action_key, mask=mask_key, context=context_key
        )

    def _setup(self, model) -> None:
        raise NotImplementedError


class GrBALHistoryPacker(HistoryContextModule):
    """Writes GrBAL's ``"context"``: the current observation and the env history packed into one vector.

    Place it before the planner (``TensorDictSequential(packer, planner)``), where a CaDM recipe puts
    its context encoder. It has no parameters: the adaptation itself runs in the model's
    ``init_rollout_state`` (so the replay buffer stores only this small vector).

    Args:
        model: the :class:`GrBALDynamics` whose layout to use.

    Keyword Args:
        observation_key, delta_key, action_key, mask_key, context_key: TensorDict keys.

    Example:
        >>> from torchrl_cadm.envs import get_task, make_env
        >>> model = GrBALDynamics(get_task("pendulum"), hidden=(32, 32), adapt_batch=4)
        >>> env = make_env("pendulum", num_envs=2, history_length=model.history_length)
        >>> GrBALHistoryPacker(model)(env.reset())["context"].shape   # [s_t, 4 deltas, 4 actions, 4 mask]
        torch.Size([2, 23])
    """

    def _setup(self, model: GrBALDynamics) -> None:
        self.history_length, self.obs_dim, self.action_dim = model.history_length, model.obs_dim, model.action_dim

    def _key_lists(self):
        k = self._keys
        return [k["observation"], k["delta"], k["action"], k["mask"]], [k["context"]]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        delta, action = tensordict.get(self.key("delta")), tensordict.get(self.key("action"))
        _check_history(delta, action, self.history_length, self.obs_dim, self.action_dim)
        packed = pack_history(tensordict.get(self.key("observation")), delta, action, tensordict.get(self.key("mask")))
        tensordict.set(self.key("context"), packed)
        return tensordict
