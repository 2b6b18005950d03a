"""Running mean / std of policy inputs, updated from each collected batch and frozen between updates.

Example:
    >>> norm = RunningNormalizer(2)
    >>> norm.update(torch.tensor([[0.0, 10.0], [2.0, 30.0]]))
    >>> norm.update(torch.tensor([[4.0, 20.0]]))
    >>> norm.mean, norm.count
    (tensor([ 2., 20.]), tensor(3.))
    >>> norm(torch.tensor([[2.0, 20.0]]))
    tensor([[0., 0.]])
"""

from __future__ import annotations

import torch
from torch import nn


class RunningNormalizer(nn.Module):
    """Feature-wise ``clamp((x - mean) / (std + eps), -clip, clip)`` with statistics over every row ever seen.

    The statistics are exact (count, mean and sum of squared deviations merged batch by batch, Chan et al.), kept as
    buffers (checkpointed with the policy), and change only when :meth:`update` is called: the PPO loop calls it
    once per collected batch, before the advantages are computed, so the policy is a fixed function during the
    epochs over that batch. Before the first update it is the identity.

    Args:
        dim: number of features (the last dimension).
        clip: bound of the normalized values (10, as baselines' ``VecNormalize``).
        eps: added to the std.
        enabled: ``False`` makes :meth:`update` a no-op (the identity normalizer).
    """

    def __init__(self, dim: int, clip: float = 10.0, eps: float = 1e-8, enabled: bool = True):
        super().__init__()
        self.dim, self.clip, self.eps, self.enabled = int(dim), float(clip), float(eps), bool(enabled)
        self.register_buffer("count", torch.zeros(()))
        self.register_buffer("mean", torch.zeros(self.dim))
        self.register_buffer("m2", torch.zeros(self.dim))

    @property
    def std(self) -> torch.Tensor:
        """The population std of the rows seen (1 before any update)."""
        if self.count < 1:
            return torch.ones_like(self.mean)
        return (self.m2 / self.count).sqrt()

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merge the rows of ``x [..., dim]`` into the statistics."""
        if x.shape[-1] != self.dim:
            raise ValueError(f"expected data [..., {self.dim}], got {tuple(x.shape)}")
        if not self.enabled:
            return
        rows = x.reshape(-1, self.dim).to(self.mean.dtype)
        n = rows.shape[0]
        if n == 0:
            return
        mean_b = rows.mean(0)
        m2_b = ((rows - mean_b) ** 2).sum(0)
        total = self.count + n
        delta = mean_b - self.mean
        self.mean.add_(delta * n / total)
        self.m2.add_(m2_b + delta**2 * self.count * n / total)
        self.count.fill_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.count < 1:
            return x
        return ((x - self.mean) / (self.std + self.eps)).clamp(-self.clip, self.clip)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, clip={self.clip}, enabled={self.enabled}"
