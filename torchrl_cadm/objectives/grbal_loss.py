"""The GrBAL meta-training objective (MAML on consecutive transitions of one episode)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_cadm.modules.grbal import GrBALDynamics, reconstruct_transitions

__all__ = ["GrBALLoss"]


class GrBALLoss(LossModule):
    """MAML loss of a :class:`~torchrl_cadm.modules.grbal.GrBALDynamics` model.

    Each segment of the batch is one task (the batch size is the meta-batch, reference 10). The
    ``M`` transitions *before* the segment, rebuilt from the history stored with its first step,
    drive the inner SGD step(s); the loss of the adapted weights on the segment's own ``M`` steps is
    the objective, differentiated through the inner step (second order) unless ``first_order``.
    This is the reference's ``2M`` window ``[t-M, t+M)``, read from the same segments as the CaDM loss.

    Args:
        model: the GrBAL model.

    Keyword Args:
        first_order: drop the second-order term (first-order MAML).
        inner_steps, inner_lr: override the model's adaptation settings during meta-training.
        task_chunk: tasks adapted per batched pass (memory is ``task_chunk`` x the model's weights);
            larger batches, e.g. a validation set, are processed chunk by chunk.

    Input keys (``[B, M]`` segments; configurable with :meth:`set_keys`): ``observation``, ``action``,
    ``("next", "observation")``, ``segment_mask`` and, at step 0, the history keys
    ``("history", "observation_delta" | "action" | "mask")`` (``K >= min_history`` slots).

    Returns:
        a TensorDict with ``loss_forward`` (the post-adaptation MSE, the training objective; named like
        CaDMLoss's forward term so that ``fit_model`` reports it as the prediction loss) and the
        detached metrics ``pre_adaptation_mse`` (``theta*`` on the same steps), ``post_adaptation_mse``
        and ``adapted_fraction`` (tasks with enough history to adapt).

    Example:
        >>> loss = GrBALLoss(model)  # doctest: +SKIP
        >>> out = loss(segments)     # segments: [10, 16] steps with a history of 16  # doctest: +SKIP
        >>> out["loss_forward"].backward()  # doctest: +SKIP
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys of :class:`GrBALLoss`."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        next_observation: NestedKey = ("next", "observation")
        history_delta: NestedKey = ("history", "observation_delta")
        history_action: NestedKey = ("history", "action")
        history_mask: NestedKey = ("history", "mask")
        segment_mask: NestedKey = "segment_mask"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        model: GrBALDynamics,
        *,
        first_order: bool = False,
        inner_steps: int | None = None,
        inner_lr: float | None = None,
        task_chunk: int = 64,
    ):
        super().__init__()
        if task_chunk < 1:
            raise ValueError(f"task_chunk must be >= 1, got {task_chunk}")
        self.task_chunk = int(task_chunk)
        self.model = model
        self.first_order = bool(first_order)
        self.inner_steps = inner_steps
        self.inner_lr = inner_lr

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.observation, k.action, k.next_observation, k.history_delta, k.history_action, k.history_mask,
                k.segment_mask]

    @property
    def out_keys(self):
        return ["loss_forward", "pre_adaptation_mse", "post_adaptation_mse", "adapted_fraction"]

    def fit_normalizers(self, data: TensorDictBase) -> None:
        """Refit the model's normalizers on a flat ``[N]`` tensordict of transitions (all stored data)."""
        k = self.tensor_keys
        obs = data.get(k.observation)
        self.model.fit_normalizers(obs, data.get(k.action).to(obs.dtype), data.get(k.next_observation))

    def adaptation_data(self, tensordict: TensorDictBase):
        """The inner-step transitions ``[B, M, *]`` and their mask, rebuilt from the history at step 0."""
        k = self.tensor_keys
        first = tensordict[:, 0]
        obs = first.get(k.observation)
        states, actions, next_states, mask = reconstruct_transitions(
            obs, first.get(k.history_delta), first.get(k.history_action).to(obs.dtype), first.get(k.history_mask)
        )
        m = self.model.adapt_batch
        return states[:, -m:], actions[:, -m:], next_states[:, -m:], mask[:, -m:].bool()

    def task_terms(self, tensordict: TensorDictBase):
        """Per-task ``(post, pre, valid, adapted)`` ``[B]`` for ``[B, M]`` segments: the adapted and the
        meta weights' MSE on the segment, whether it has valid steps, whether it adapted."""
        k = self.tensor_keys
        model = self.model
        obs = tensordict.get(k.observation)
        action = tensordict.get(k.action).to(obs.dtype)
        next_obs = tensordict.get(k.next_observation)
        seg_mask = tensordict.get(k.segment_mask, None)
        seg_mask = torch.ones(obs.shape[:2], dtype=torch.bool, device=obs.device) if seg_mask is None else seg_mask.bool()
        inner = self.adaptation_data(tensordict)
        meta = model.meta_params(obs.shape[0])
        # without create_graph the inner gradients are constants: first-order MAML
        adapted = model.inner_update(
            meta, *inner, create_graph=not self.first_order, steps=self.inner_steps, lr=self.inner_lr
        )
        post = model.task_losses(adapted, obs, action, next_obs, seg_mask)
        with torch.no_grad():
            pre = model.task_losses(meta, obs, action, next_obs, seg_mask)
        adapted_flag = inner[3].sum(-1) >= model.min_history
        return post, pre, seg_mask.any(-1).to(obs.dtype), adapted_flag.to(obs.dtype)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims != 2:
            raise ValueError(f"GrBALLoss expects [B, M] segments, got batch size {tuple(tensordict.batch_size)}")
        # per-task weights cost B x (number of weights): large batches (validation) go in chunks
        chunks = [self.task_terms(tensordict[i : i + self.task_chunk])
                  for i in range(0, tensordict.shape[0], self.task_chunk)]
        post, pre, valid, adapted = (torch.cat(parts) for parts in zip(*chunks))
        count = valid.sum().clamp_min(1.0)
        loss = (post * valid).sum() / count
        return TensorDict(
            {
                "loss_forward": loss,
                "pre_adaptation_mse": ((pre * valid).sum() / count).detach(),
                "post_adaptation_mse": loss.detach(),
                "adapted_fraction": adapted.mean(),
            },
            batch_size=[],
        )
