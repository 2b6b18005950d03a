"""Per-feature input/target normalization with statistics fitted on data."""

from __future__ import annotations

import torch
from torch import nn


class Normalizer(nn.Module):
    """Feature-wise ``(x - mean) / (std + eps)`` with ``mean`` and ``std`` stored as buffers.

    Until :meth:`fit` is called the normalizer is the identity (mean 0, std 1). Features whose fitted std
    is below ``min_std`` (constant in the data) keep std 1, so that a tiny deviation at test time is not
    blown up by ``1 / eps``.

    Args:
        dim: number of features (the last dimension).
        identity: if ``True``, :meth:`fit` does nothing and the module stays the identity (one-hot actions).
        eps: added to the std in :meth:`normalize` / :meth:`denormalize` (the original's ``1e-10``).
        min_std: fitted stds below this are replaced by 1.

    Example:
        >>> norm = Normalizer(2)
        >>> x = torch.tensor([[0.0, 10.0], [2.0, 30.0]])
        >>> norm.fit(x)
        >>> norm.normalize(x)
        tensor([[-1., -1.],
                [ 1.,  1.]])
        >>> torch.allclose(norm.denormalize(norm.normalize(x)), x)
        True
    """

    def __init__(self, dim: int, identity: bool = False, eps: float = 1e-10, min_std: float = 1e-6):
        super().__init__()
        self.dim = int(dim)
        self.identity = bool(identity)
        self.eps = float(eps)
        self.min_std = float(min_std)
        self.register_buffer("mean", torch.zeros(self.dim))
        self.register_buffer("std", torch.ones(self.dim))

    @torch.no_grad()
    def fit(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Fit mean and (population) std over every leading dimension of ``x [..., dim]``.

        Args:
            x: data, last dimension ``dim``.
            mask: optional bool tensor of shape ``x.shape[:-1]``; only rows where it is ``True`` count.
        """
        if x.shape[-1] != self.dim:
            raise ValueError(f"expected data [..., {self.dim}], got {tuple(x.shape)}")
        if self.identity:
            return
        rows = x.reshape(-1, self.dim)
        if mask is not None:
            rows = rows[mask.reshape(-1).to(torch.bool)]
        if rows.shape[0] == 0:
            raise ValueError("cannot fit a Normalizer on zero rows")
        rows = rows.to(self.mean.dtype)
        std = rows.std(0, unbiased=False)
        self.mean.copy_(rows.mean(0))
        self.std.copy_(torch.where(std < self.min_std, torch.ones_like(std), std))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        if self.identity:
            return x
        return (x - self.mean) / (self.std + self.eps)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        if self.identity:
            return x
        return x * (self.std + self.eps) + self.mean

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalize(x)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, identity={self.identity}"
