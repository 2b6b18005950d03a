"""Batched ensemble layers: every member's weights stacked, one batched matmul per layer.

Tensors are member-leading, ``[E, *batch, features]``. A leading size of 1 is shared by all
members (broadcast). The first layer may take its input in *parts* (split input): each part is
multiplied by its own rows of the weight at the part's own batch shape and the results are added
with broadcasting. This lets a context that is fixed per env (shape ``[E, B, 1, 1, ctx]``) be
multiplied once per env instead of once per candidate and time step.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn

#: activations that also have an in-place form, used when no gradient is recorded (planning)
_INPLACE = {F.silu: lambda x: F.silu(x, inplace=True), F.relu: F.relu_, F.elu: F.elu_}

_ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "swish": F.silu,
    "silu": F.silu,
    "relu": F.relu,
    "tanh": torch.tanh,
    "elu": F.elu,
    "identity": lambda x: x,
}


def get_activation(activation: str | Callable[[torch.Tensor], torch.Tensor] | type[nn.Module]):
    """Return an activation function from a name, a callable or an ``nn.Module`` class.

    Args:
        activation: one of ``"swish"`` (= ``"silu"``), ``"relu"``, ``"tanh"``, ``"elu"``,
            ``"identity"``; an ``nn.Module`` subclass (instantiated without arguments); or a callable.

    Example:
        >>> get_activation("swish")(torch.zeros(2))
        tensor([0., 0.])
    """
    if isinstance(activation, str):
        key = activation.lower()
        if key not in _ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; valid: {', '.join(_ACTIVATIONS)}")
        return _ACTIVATIONS[key]
    if isinstance(activation, type) and issubclass(activation, nn.Module):
        return activation()
    if callable(activation):
        return activation
    raise ValueError(f"activation must be a name ({', '.join(_ACTIVATIONS)}), an nn.Module class or a callable")


def _as_sizes(in_features: int | Sequence[int]) -> tuple[int, ...]:
    sizes = (int(in_features),) if isinstance(in_features, int) else tuple(int(s) for s in in_features)
    if not sizes or any(s < 0 for s in sizes) or sum(sizes) == 0:
        raise ValueError(f"in_features must be a positive int or a sequence of non-negative ints, got {in_features!r}")
    return sizes


def _pad_batch_dims(x: torch.Tensor, ndim: int) -> torch.Tensor:
    """Append singleton batch dims before the feature dim so that ``x`` has ``ndim`` dims: a part's batch
    dims are a prefix of the full batch (``[E, B, ctx]`` is read as ``[E, B, 1, ..., 1, ctx]``)."""
    missing = ndim - x.dim()
    if missing <= 0:
        return x
    return x.reshape(*x.shape[:-1], *([1] * missing), x.shape[-1])


class EnsembleLinear(nn.Module):
    """``E`` independent affine layers computed with one batched matmul.

    Weight ``[E, in, out]`` (truncated normal, std ``1/(2 sqrt(in))``, cut at 2 std), bias ``[E, 1, out]``
    (zeros). With ``in_features`` a sequence the layer takes one input per part (split input) and
    returns the sum of the parts' products, broadcast over their batch shapes, plus the bias. A part with
    fewer dims than the others has its batch dims read as a prefix (``[E, B, ctx]`` as ``[E, B, 1, 1, ctx]``).

    Args:
        in_features: input width, or the widths of the input parts (their sum is the layer's ``in``).
        out_features: output width.
        ensemble_size: number of members ``E``.

    Example:
        >>> layer = EnsembleLinear((3, 2), 4, ensemble_size=5)
        >>> obs, ctx = torch.randn(5, 7, 9, 3), torch.randn(5, 7, 1, 2)
        >>> layer(obs, ctx).shape
        torch.Size([5, 7, 9, 4])
    """

    def __init__(self, in_features: int | Sequence[int], out_features: int, ensemble_size: int = 1):
        super().__init__()
        if ensemble_size < 1:
            raise ValueError(f"ensemble_size must be >= 1, got {ensemble_size}")
        self.in_sizes = _as_sizes(in_features)
        self.in_features = sum(self.in_sizes)
        self.out_features = int(out_features)
        self.ensemble_size = int(ensemble_size)
        self.weight = nn.Parameter(torch.empty(self.ensemble_size, self.in_features, self.out_features))
        self.bias = nn.Parameter(torch.zeros(self.ensemble_size, 1, self.out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        std = 1.0 / (2.0 * math.sqrt(self.in_features))
        nn.init.trunc_normal_(self.weight, std=std, a=-2 * std, b=2 * std)
        nn.init.zeros_(self.bias)

    def _check(self, x: torch.Tensor, width: int) -> None:
        if x.dim() < 2 or x.shape[-1] != width or x.shape[0] not in (1, self.ensemble_size):
            raise ValueError(
                f"expected an input [E or 1, *batch, {width}] with E={self.ensemble_size}, got {tuple(x.shape)}"
            )

    def _part(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        """``x [E|1, *b, i] @ weight [E, i, o] (+ bias)`` as one (batched) matmul, at ``x``'s own batch shape."""
        lead, batch = x.shape[0], x.shape[1:-1]
        flat = x.reshape(lead, -1, x.shape[-1])
        if lead == self.ensemble_size:
            out = torch.bmm(flat, weight) if bias is None else torch.baddbmm(bias, flat, weight)
        else:  # one input shared by all members: a single matmul against the stacked weights
            out = torch.matmul(flat, weight)
            if bias is not None:
                out = out + bias
        return out.reshape(self.ensemble_size, *batch, self.out_features)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if len(inputs) != len(self.in_sizes):
            raise ValueError(f"expected {len(self.in_sizes)} input part(s) of widths {self.in_sizes}, got {len(inputs)}")
        if len(inputs) == 1:
            self._check(inputs[0], self.in_features)
            return self._part(inputs[0], self.weight, self.bias)
        # consecutive parts of the same shape are concatenated and share one matmul (their weight rows are adjacent)
        ndim = max(x.dim() for x in inputs)
        groups: list[tuple[list[torch.Tensor], int, int]] = []
        start = 0
        for x, size in zip(inputs, self.in_sizes):
            if size == 0:
                continue
            self._check(x, size)
            x = _pad_batch_dims(x, ndim)
            if groups and groups[-1][0][0].shape[:-1] == x.shape[:-1]:
                groups[-1] = (groups[-1][0] + [x], groups[-1][1], start + size)
            else:
                groups.append(([x], start, start + size))
            start += size
        parts = [(torch.cat(xs, -1) if len(xs) > 1 else xs[0], self.weight[:, a:b]) for xs, a, b in groups]
        batch = torch.broadcast_shapes(*(x.shape[1:-1] for x, _ in parts))
        # the full-size part first (bias fused), then the smaller ones added in place (no full-size temporaries)
        main = next((i for i, (x, _) in enumerate(parts) if x.shape[1:-1] == batch), None)
        if main is None:
            out = sum(self._part(x, w, None) for x, w in parts)
            return out + self.bias.reshape(self.ensemble_size, *([1] * (ndim - 2)), self.out_features)
        out = self._part(*parts[main], self.bias)
        for i, (x, w) in enumerate(parts):
            if i != main:
                out.add_(self._part(x, w, None))
        return out

    def extra_repr(self) -> str:
        return f"in_features={self.in_sizes}, out_features={self.out_features}, ensemble_size={self.ensemble_size}"


class EnsembleMLP(nn.Module):
    """An ensemble of MLPs built from :class:`EnsembleLinear` layers (one batched matmul per layer).

    Args:
        in_features: input width, or the widths of the first layer's input parts (split input,
            see :class:`EnsembleLinear`); ``forward`` then takes one tensor per part.
        out_features: output width (no activation on the last layer).
        hidden: hidden layer widths.
        activation: hidden activation (name, ``nn.Module`` class or callable); default Swish.
        ensemble_size: number of members ``E``.
        weight_decays: one L2 coefficient per layer (``len(hidden) + 1``), or ``None`` for no decay.
            :meth:`weight_decay_loss` returns ``sum_l wd_l * ||W_l||^2 / 2`` (biases not decayed).

    Example:
        >>> mlp = EnsembleMLP(34, 18, hidden=(200,) * 4, ensemble_size=5,
        ...                   weight_decays=(2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4))
        >>> mlp(torch.randn(5, 256, 34)).shape
        torch.Size([5, 256, 18])
    """

    def __init__(
        self,
        in_features: int | Sequence[int],
        out_features: int,
        hidden: Sequence[int] = (200, 200, 200, 200),
        activation="swish",
        ensemble_size: int = 1,
        weight_decays: Sequence[float] | None = None,
    ):
        super().__init__()
        hidden = tuple(int(h) for h in hidden)
        widths = (*hidden, int(out_features))
        if weight_decays is None:
            weight_decays = (0.0,) * len(widths)
        weight_decays = tuple(float(w) for w in weight_decays)
        if len(weight_decays) != len(widths):
            raise ValueError(
                f"weight_decays needs one value per layer ({len(widths)} for hidden={hidden}), got {len(weight_decays)}"
            )
        self.ensemble_size = int(ensemble_size)
        self.weight_decays = weight_decays
        self.activation = get_activation(activation)
        self._activation_ = _INPLACE.get(self.activation)
        fan_in = [in_features, *hidden]
        self.layers = nn.ModuleList(
            EnsembleLinear(fi, fo, self.ensemble_size) for fi, fo in zip(fan_in, widths)
        )

    @property
    def in_sizes(self) -> tuple[int, ...]:
        return self.layers[0].in_sizes

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        h = self.layers[0](*inputs)
        batch = h.shape[1:-1]
        h = h.reshape(self.ensemble_size, -1, h.shape[-1])  # flatten once; later layers are plain baddbmm
        # without autograd the activation runs in place on the fresh layer output (no extra full-size tensor)
        act = self._activation_ if self._activation_ is not None and not h.requires_grad else self.activation
        for i, layer in enumerate(self.layers):  # plain iteration: slicing a ModuleList builds a new one per call
            if i:
                h = layer(act(h))
        return h.reshape(self.ensemble_size, *batch, h.shape[-1])

    def weight_decay_loss(self) -> torch.Tensor:
        """``sum_l wd_l * ||W_l||^2 / 2`` over all members (the original's ``wd * tf.nn.l2_loss(W)``)."""
        terms = [wd * layer.weight.pow(2).sum() / 2 for wd, layer in zip(self.weight_decays, self.layers) if wd]
        if not terms:
            return self.layers[0].weight.new_zeros(())
        return torch.stack(terms).sum()
