"""The ReBAL training objective: one-step prediction error along trajectory segments, truncated BPTT."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_cadm.modules.rebal import ReBALDynamics

__all__ = ["ReBALLoss"]


class ReBALLoss(LossModule):
    """Teacher-forced MSE of a :class:`~torchrl_cadm.modules.rebal.ReBALDynamics` along ``[B, T]`` segments.

    The LSTM runs over each segment in chunks of ``bptt_length`` steps; the state is carried from chunk
    to chunk but detached, so gradients flow back at most ``bptt_length`` steps (truncated BPTT, the
    reference uses 100). The loss is the masked mean over all steps of all chunks (one update per
    batch, as the reference's average over chunks).

    Segments should start at the episode's first step, where the test-time state is ``H_0 = 0``
    (``initial_state="zeros"``). For segments that start mid-episode, ``burn_in`` steps only warm the
    state up and are left out of the loss; ``initial_state="recorded"`` starts from the recurrent keys
    stored at step 0 instead (the tracker's state at collection time).

    Args:
        model: the ReBAL model.

    Keyword Args:
        bptt_length: truncation length (steps).
        burn_in: leading steps of each segment excluded from the loss.
        initial_state: ``"zeros"`` or ``"recorded"``.

    Input keys (configurable with :meth:`set_keys`): ``observation``, ``action``,
    ``("next", "observation")``, ``segment_mask`` (optional) and, for ``initial_state="recorded"``,
    ``("rebal", "h")`` / ``("rebal", "c")`` at step 0.

    Returns:
        a TensorDict with ``loss_forward`` (named like CaDMLoss's forward term, so that ``fit_model``
        reports it as the prediction loss) and the detached metrics ``first_step_mse`` / ``last_step_mse``
        (the error at the first / last valid step counted, a quick view of in-context adaptation).

    Example:
        >>> loss = ReBALLoss(model, bptt_length=100)  # doctest: +SKIP
        >>> loss(episodes)["loss_forward"].backward()   # episodes: [10, 200] steps  # doctest: +SKIP
    """

    INITIAL_STATES = ("zeros", "recorded")

    @dataclass
    class _AcceptedKeys:
        """Configurable keys of :class:`ReBALLoss`."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        next_observation: NestedKey = ("next", "observation")
        segment_mask: NestedKey = "segment_mask"
        hidden: NestedKey = ("rebal", "h")
        cell: NestedKey = ("rebal", "c")

    default_keys = _AcceptedKeys

    def __init__(
        self, model: ReBALDynamics, *, bptt_length: int = 100, burn_in: int = 0, initial_state: str = "zeros"
    ):
        super().__init__()
        if bptt_length < 1 or burn_in < 0:
            raise ValueError(f"need bptt_length >= 1 and burn_in >= 0, got {bptt_length}, {burn_in}")
        if initial_state not in self.INITIAL_STATES:
            raise ValueError(f"unknown initial_state {initial_state!r}; valid choices: {', '.join(self.INITIAL_STATES)}")
        self.model = model
        self.bptt_length, self.burn_in, self.initial_state = int(bptt_length), int(burn_in), initial_state

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        k = self.tensor_keys
        keys = [k.observation, k.action, k.next_observation, k.segment_mask]
        return keys + ([k.hidden, k.cell] if self.initial_state == "recorded" else [])

    @property
    def out_keys(self):
        return ["loss_forward", "first_step_mse", "last_step_mse"]

    def fit_normalizers(self, data: TensorDictBase) -> None:
        """Refit the model's normalizers on a flat ``[N]`` tensordict of transitions (all stored data)."""
        k = self.tensor_keys
        obs = data.get(k.observation)
        self.model.fit_normalizers(obs, data.get(k.action).to(obs.dtype), data.get(k.next_observation))

    def step_errors(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-step squared errors ``[B, T]`` (mean over target dims) and the mask of the steps counted."""
        if tensordict.batch_dims != 2:
            raise ValueError(f"ReBALLoss expects [B, T] segments, got batch size {tuple(tensordict.batch_size)}")
        k, model = self.tensor_keys, self.model
        obs, action = tensordict.get(k.observation), tensordict.get(k.action)
        target = model.normalized_target(obs, tensordict.get(k.next_observation))
        mask = tensordict.get(k.segment_mask, None)
        mask = torch.ones(obs.shape[:2], dtype=torch.bool, device=obs.device) if mask is None else mask.bool()
        mask = mask.clone()
        mask[:, : self.burn_in] = False
        state = None
        if self.initial_state == "recorded":
            state = (tensordict.get(k.hidden)[:, 0], tensordict.get(k.cell)[:, 0])
        errors = []
        for start in range(0, obs.shape[1], self.bptt_length):
            chunk = slice(start, start + self.bptt_length)
            if state is not None:
                state = (state[0].detach(), state[1].detach())
            pred, state = model.sequence_output(obs[:, chunk], action[:, chunk], state)
            errors.append((pred - target[:, chunk]).pow(2).mean(-1))
        return torch.cat(errors, 1), mask

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        err, mask = self.step_errors(tensordict)
        m = mask.to(err.dtype)
        loss = (err * m).sum() / m.sum().clamp_min(1.0)
        with torch.no_grad():
            steps = m.sum(0)
            per_step = (err * m).sum(0) / steps.clamp_min(1.0)
            counted = (steps > 0).nonzero().flatten()
            first = per_step[counted[0]] if counted.numel() else per_step.new_zeros(())
            last = per_step[counted[-1]] if counted.numel() else per_step.new_zeros(())
        return TensorDict(
            {"loss_forward": loss, "first_step_mse": first.detach(), "last_step_mse": last.detach()}, batch_size=[]
        )
