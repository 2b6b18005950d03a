"""The last K transitions ``(s_{i+1} - s_i, a_i)`` of every env, as an observation of the env."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform


class TransitionHistory(Transform):
    """Keep the last ``history_length`` transitions of each env, right-aligned and zero-filled.

    At step ``t`` the root tensordict holds the transitions ``t-K .. t-1`` (oldest first, slot ``K-1`` the
    newest); ``("next", history_key)`` holds ``t-K+1 .. t``. Empty slots are zeros with mask ``False``;
    a reset clears the history (only of the envs being reset: TorchRL keeps the others' entries).
    The transform is stateless: the new history is computed from the history, observation and action of
    the input tensordict, so a policy reads it at run time and a replay buffer stores it with each step.
    It works on any batch size; put it on top of a batched env so one tensor op serves every env.

    Args:
        history_length: K, the number of transitions kept (>= 1).
        obs_dim: size of the observation vector.
        action_dim: size of the stored action (the one-hot width for discrete actions; integer
            category actions are one-hot encoded to this width).
        observation_key: key of the observation. Defaults to ``"observation"``.
        action_key: key of the action. Defaults to ``"action"``.
        history_key: root key of the entries ``"observation_delta"`` ``[*B, K, obs_dim]``,
            ``"action"`` ``[*B, K, action_dim]`` (float32) and ``"mask"`` ``[*B, K]`` (bool).
            Defaults to ``"history"``.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), TransitionHistory(3, obs_dim=3, action_dim=1))
        >>> td = env.rollout(5)
        >>> td["next", "history", "mask"][1]
        tensor([False,  True,  True])
    """

    def __init__(self, history_length: int, obs_dim: int, action_dim: int, *, observation_key="observation",
                 action_key="action", history_key="history"):
        if not isinstance(history_length, int) or history_length < 1:
            raise ValueError(f"history_length must be a positive int, got {history_length!r}")
        self.history_length = history_length
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.observation_key = observation_key
        self.action_key = action_key
        self.delta_key = (history_key, "observation_delta")
        self.hist_action_key = (history_key, "action")
        self.mask_key = (history_key, "mask")
        self.history_key = history_key
        super().__init__(in_keys=[observation_key, action_key],
                         out_keys=[self.delta_key, self.hist_action_key, self.mask_key])

    # ------------------------------------------------------------------ helpers
    def _empty(self, batch, device):
        k = self.history_length
        return (
            torch.zeros(*batch, k, self.obs_dim, device=device),
            torch.zeros(*batch, k, self.action_dim, device=device),
            torch.zeros(*batch, k, dtype=torch.bool, device=device),
        )

    def _action_features(self, action: torch.Tensor, batch) -> torch.Tensor:
        if action.is_floating_point() or action.shape[len(batch):] == (self.action_dim,):
            return action.to(torch.float32).reshape(*batch, self.action_dim)
        # integer categories -> one-hot
        index = action.reshape(torch.Size(batch)).long()
        return torch.nn.functional.one_hot(index, self.action_dim).to(torch.float32)

    # ------------------------------------------------------------------ hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        delta, action, mask = self._empty(tensordict_reset.batch_size, tensordict_reset.device)
        tensordict_reset.set(self.delta_key, delta)
        tensordict_reset.set(self.hist_action_key, action)
        tensordict_reset.set(self.mask_key, mask)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch = next_tensordict.batch_size
        obs = tensordict.get(self.observation_key)
        next_obs = next_tensordict.get(self.observation_key)
        delta = tensordict.get(self.delta_key, None)
        if delta is None:
            delta, hist_action, mask = self._empty(batch, next_tensordict.device)
        else:
            hist_action = tensordict.get(self.hist_action_key)
            mask = tensordict.get(self.mask_key)
        new_delta = (next_obs - obs).to(torch.float32).unsqueeze(-2)
        new_action = self._action_features(tensordict.get(self.action_key), batch).unsqueeze(-2)
        new_mask = torch.ones(*batch, 1, dtype=torch.bool, device=mask.device)
        next_tensordict.set(self.delta_key, torch.cat([delta[..., 1:, :], new_delta], dim=-2))
        next_tensordict.set(self.hist_action_key, torch.cat([hist_action[..., 1:, :], new_action], dim=-2))
        next_tensordict.set(self.mask_key, torch.cat([mask[..., 1:], new_mask], dim=-1))
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # used outside env.step (e.g. on stored data): nothing to do without the previous step
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        device = observation_spec.device
        k = self.history_length
        observation_spec[self.history_key] = Composite(
            observation_delta=Unbounded(shape=(*batch, k, self.obs_dim), dtype=torch.float32, device=device),
            action=Unbounded(shape=(*batch, k, self.action_dim), dtype=torch.float32, device=device),
            mask=Categorical(2, shape=(*batch, k), dtype=torch.bool, device=device),
            shape=batch,
            device=device,
        )
        return observation_spec

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(history_length={self.history_length}, obs_dim={self.obs_dim}, "
                f"action_dim={self.action_dim})")
