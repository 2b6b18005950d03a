"""ReBAL: a recurrent (LSTM) dynamics model that adapts through its hidden state (Nagabandi et al., ICLR 2019).

The LSTM reads ``[norm(obs_preproc(s_t)), norm(a_t)]`` and a linear head predicts the normalized
``targ_proc(s_t, s_{t+1})``. Write ``H_t`` for the LSTM state after the real transitions
``0 .. t-1`` of the episode (``H_0 = 0``); it is all the model knows about the episode's dynamics.

Test time. :class:`ReBALStateTracker` runs one LSTM step per real env step on the newest real
transition ``(s_{t-1}, a_{t-1})`` (``s_{t-1} = s_t - delta``, from the history keys), carrying
``H_{t-1} -> H_t`` in the TorchRL-style recurrent keys ``("rebal", "h")`` / ``("rebal", "c")`` and
writing ``"context" = [h, c]`` for the planner. ``init_rollout_state`` expands each env's ``H_t`` over
its candidates and particles and ``rollout_step`` advances every imagined row by one LSTM step.
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn

from torchrl_cadm.modules._keys import KeyedModule
from torchrl_cadm.modules.grbal import HistoryContextModule
from torchrl_cadm.modules.normalizer import Normalizer

__all__ = ["ReBALDynamics", "ReBALStateTracker"]

LSTMState = tuple[torch.Tensor, torch.Tensor]


class ReBALDynamics(KeyedModule):
    """Recurrent-based adaptive dynamics (ReBAL): an LSTM over normalized (obs, action).

    Args:
        task: the :class:`~torchrl_cadm.envs.task.Task` (dims and pre/post-processing).
        hidden_size: LSTM units (reference 256).

    Keyword Args:
        observation_key, action_key, next_observation_key: TensorDict keys of the forward.
        hidden_key, cell_key: the recurrent state keys (default ``("rebal", "h")``, ``("rebal", "c")``).

    Attributes:
        context_dim: ``2 * hidden_size``, the packed ``[h, c]`` the planner passes as context.

    Example:
        >>> from torchrl_cadm.envs import get_task
        >>> model = ReBALDynamics(get_task("pendulum"), hidden_size=32)
        >>> pred, (h, c) = model.sequence_output(torch.zeros(4, 7, 3), torch.zeros(4, 7, 1))
        >>> pred.shape, h.shape
        (torch.Size([4, 7, 3]), torch.Size([4, 32]))
        >>> state = model.init_rollout_state(torch.cat([h, c], -1)[None, :, None, None], (1, 4, 10, 1))
        >>> model.rollout_step(torch.zeros(1, 4, 10, 1, 3), torch.zeros(1, 4, 10, 1, 1), None, state)[0].shape
        torch.Size([1, 4, 10, 1, 3])
    """

    ensemble_size = 1
    probabilistic = False

    def __init__(
        self,
        task,
        hidden_size: int = 256,
        *,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        next_observation_key: NestedKey = ("next", "observation"),
        hidden_key: NestedKey = ("rebal", "h"),
        cell_key: NestedKey = ("rebal", "c"),
    ):
        super().__init__()
        if hidden_size < 1:
            raise ValueError(f"hidden_size must be >= 1, got {hidden_size}")
        self.task = task
        self.obs_dim, self.action_dim = int(task.obs_dim), int(task.action_dim)
        self.proc_obs_dim = int(task.proc_obs_dim)
        self.target_dim = int(task.targ_proc(torch.zeros(1, self.obs_dim), torch.zeros(1, self.obs_dim)).shape[-1])
        self.hidden_size = int(hidden_size)
        self.context_dim = 2 * self.hidden_size
        self.obs_normalizer = Normalizer(self.proc_obs_dim)
        self.action_normalizer = Normalizer(self.action_dim, identity=bool(getattr(task, "discrete", False)))
        self.target_normalizer = Normalizer(self.target_dim)
        self.lstm = nn.LSTM(self.proc_obs_dim + self.action_dim, self.hidden_size, batch_first=True)
        self.head = nn.Linear(self.hidden_size, self.target_dim)
        self._init_keys(
            observation=observation_key, action=action_key, next_observation=next_observation_key,
            hidden=hidden_key, cell=cell_key,
        )

    def _key_lists(self):
        k = self._keys
        return [k["observation"], k["action"], k["hidden"], k["cell"]], [k["next_observation"]]

    # ------------------------------------------------------------------ core
    def normalized_input(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        o = self.obs_normalizer.normalize(self.task.obs_preproc(obs))
        return torch.cat([o, self.action_normalizer.normalize(action.to(o.dtype))], -1)

    def normalized_target(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return self.target_normalizer.normalize(self.task.targ_proc(obs, next_obs))

    def zero_state(self, batch_shape: Sequence[int], like: torch.Tensor | None = None) -> LSTMState:
        """``H_0 = 0``: ``(h, c)`` of shape ``[*batch_shape, hidden_size]``."""
        p = self.head.weight if like is None else like
        z = torch.zeros(*batch_shape, self.hidden_size, dtype=p.dtype, device=p.device)
        return z, z.clone()

    def sequence_output(
        self, obs: torch.Tensor, action: torch.Tensor, state: LSTMState | None = None
    ) -> tuple[torch.Tensor, LSTMState]:
        """Teacher-forced predictions along sequences (fused ``nn.LSTM``).

        Args:
            obs, action: ``[B, T, *]`` real observations and actions.
            state: ``(h, c)`` ``[B, hidden]`` before step 0 (default zeros).

        Returns:
            ``(pred [B, T, target_dim]`` in normalized-target space, ``(h, c)`` after the last step).
        """
        hc = None if state is None else (state[0].unsqueeze(0).contiguous(), state[1].unsqueeze(0).contiguous())
        out, (h, c) = self.lstm(self.normalized_input(obs, action), hc)
        return self.head(out), (h[0], c[0])

    def cell(self, x: torch.Tensor, state: LSTMState) -> LSTMState:
        """One LSTM step with the ``nn.LSTM`` weights on any leading shape: ``x [*b, in]``, state ``[*b, H]``."""
        h, c = state
        gates = x @ self.lstm.weight_ih_l0.T + h @ self.lstm.weight_hh_l0.T + (self.lstm.bias_ih_l0 + self.lstm.bias_hh_l0)
        i, f, g, o = gates.chunk(4, -1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        return torch.sigmoid(o) * torch.tanh(c), c

    def step(self, obs: torch.Tensor, action: torch.Tensor, state: LSTMState) -> tuple[torch.Tensor, LSTMState]:
        """``(next_obs, new_state)`` for one step of rows ``[*b, *]`` (raw units in and out)."""
        state = self.cell(self.normalized_input(obs, action), state)
        pred = self.target_normalizer.denormalize(self.head(state[0]))
        return self.task.obs_postproc(obs, pred), state

    def split_context(self, context: torch.Tensor) -> LSTMState:
        """``(h, c)`` from a packed context ``[..., 2 * hidden]``."""
        if context.shape[-1] != self.context_dim:
            raise ValueError(f"ReBAL context must have {self.context_dim} features ([h, c]), got {context.shape[-1]}")
        h, c = context.split(self.hidden_size, -1)
        return h, c

    # ------------------------------------------------------------------ planner API
    def init_rollout_state(self, context: torch.Tensor | None, batch_shape: Sequence[int]) -> LSTMState:
        """Each env's real ``H_t`` expanded over its imagined rows.

        Args:
            context: ``[h, c]`` per env, member-leading ``[1, B, 1, 1, 2H]`` (or anything broadcastable
                to ``[*batch_shape, 2H]``); ``None`` starts from zeros.
            batch_shape: the rows, ``(1, B, N, P)`` in the planners.
        """
        if batch_shape[0] != 1:
            raise ValueError(f"ReBAL has one member; expected batch_shape (1, B, ...), got {tuple(batch_shape)}")
        if context is None:
            return self.zero_state(batch_shape)
        h, c = self.split_context(context)
        return h.expand(*batch_shape, self.hidden_size), c.expand(*batch_shape, self.hidden_size)

    def rollout_step(self, obs, action, context, state: LSTMState):
        """``(next_obs, next_state)`` for rows ``[1, *b, *]``: one LSTM step of every imagined row."""
        return self.step(obs, action, state)

    def predict(self, obs, action, context=None, sample=True):
        """One step from the state packed in ``context`` (broadcastable to ``[*b, 2H]``; ``None``: zeros)."""
        state = self.zero_state(obs.shape[:-1], obs) if context is None else self.split_context(context)
        shape = obs.shape[:-1]
        state = tuple(s.expand(*shape, self.hidden_size) for s in state)
        return self.step(obs, action, state)[0]

    @torch.no_grad()
    def fit_normalizers(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, mask=None) -> None:
        """Fit the input and target normalizers on transitions ``[..., *]`` (optional ``mask [...]``)."""
        self.obs_normalizer.fit(self.task.obs_preproc(obs), mask)
        self.action_normalizer.fit(action, mask)
        self.target_normalizer.fit(self.task.targ_proc(obs, next_obs), mask)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``("next", "observation")`` predicted from ``observation``, ``action`` and the recurrent
        state keys (zeros where absent), e.g. after a :class:`ReBALStateTracker`."""
        obs = tensordict.get(self.key("observation"))
        h = tensordict.get(self.key("hidden"), None)
        c = tensordict.get(self.key("cell"), None)
        state = self.zero_state(obs.shape[:-1], obs) if h is None or c is None else (h, c)
        nxt, _ = self.step(obs, tensordict.get(self.key("action")), state)
        tensordict.set(self.key("next_observation"), nxt)
        return tensordict


class ReBALStateTracker(HistoryContextModule):
    """Carries ReBAL's hidden state along the real trajectory, one LSTM step per env step.

    At step ``t`` it reads ``H_{t-1}`` from the recurrent keys (zeros if absent) and the newest real
    transition from the history (``s_{t-1} = s_t - delta_{t-1}``, ``a_{t-1}``), and writes ``H_t`` to the
    recurrent keys, to ``("next", key)`` (so that ``step_mdp`` hands it to step ``t + 1``) and to
    ``"context"`` as ``[h, c]``. At the first step of an episode (newest history slot empty) ``H_t = 0``.
    Put it before the planner: ``TensorDictSequential(tracker, planner)``; add
    :meth:`make_tensordict_primer` to the env so that the keys exist from the first reset.

    Args:
        model: the :class:`ReBALDynamics` (shared, not copied).

    Keyword Args:
        observation_key, delta_key, action_key, mask_key, context_key: TensorDict keys; the recurrent
            keys are the model's ``hidden`` / ``cell`` keys.

    Example:
        >>> from torchrl_cadm.envs import get_task, make_env
        >>> tracker = ReBALStateTracker(ReBALDynamics(get_task("pendulum"), hidden_size=8))
        >>> env = make_env("pendulum", num_envs=2, history_length=1).append_transform(tracker.make_tensordict_primer())
        >>> from tensordict.nn import TensorDictSequential
        >>> from torchrl.envs.utils import RandomPolicy      # stands in for the planner
        >>> td = env.rollout(3, TensorDictSequential(tracker, RandomPolicy(env.action_spec)))
        >>> td["rebal", "h"].shape, td["context"].shape
        (torch.Size([2, 3, 8]), torch.Size([2, 3, 16]))
    """

    def _setup(self, model: ReBALDynamics) -> None:
        self.model = model

    def _key_lists(self):
        k, m = self._keys, self.model._keys
        recurrent = [m["hidden"], m["cell"]]
        ins = [k["observation"], k["delta"], k["action"], k["mask"], *recurrent]
        return ins, [*recurrent, *[unravel_key(("next", key)) for key in recurrent], k["context"]]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        model = self.model
        obs = tensordict.get(self.key("observation"))
        delta = tensordict.get(self.key("delta"))[..., -1, :]
        action = tensordict.get(self.key("action"))[..., -1, :]
        seen = tensordict.get(self.key("mask"))[..., -1:].to(obs.dtype)
        h = tensordict.get(model.key("hidden"), None)
        c = tensordict.get(model.key("cell"), None)
        if h is None or c is None:
            h, c = model.zero_state(obs.shape[:-1], obs)
        prev = obs - delta
        h, c = model.cell(model.normalized_input(prev, action), (h * seen, c * seen))
        h, c = h * seen, c * seen  # the first step of an episode: H_0 = 0
        for name, value in (("hidden", h), ("cell", c)):
            key = model.key(name)
            tensordict.set(key, value)
            tensordict.set(unravel_key(("next", key)), value)
        tensordict.set(self.key("context"), torch.cat([h, c], -1))
        return tensordict

    def make_tensordict_primer(self):
        """A :class:`~torchrl.envs.TensorDictPrimer` that adds zero recurrent keys at every reset."""
        from torchrl.data import Composite, Unbounded
        from torchrl.envs import TensorDictPrimer

        spec = Unbounded(shape=(self.model.hidden_size,))
        keys = [self.model.key("hidden"), self.model.key("cell")]
        return TensorDictPrimer(Composite({key: spec.clone() for key in keys}), default_value=0.0, expand_specs=True)
