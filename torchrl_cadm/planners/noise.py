"""Noise for sampling action sequences: truncated normal and colored (power-law) noise.

Both return standard (unit-variance before truncation) noise of a given shape; the planner
scales and shifts it. Everything takes an optional ``torch.Generator`` for reproducibility.
"""

from __future__ import annotations

import math

import torch

__all__ = ["truncated_normal", "colored_noise"]


def truncated_normal(
    shape, bound: float = 2.0, *, generator=None, device=None, dtype=torch.float32, out=None
) -> torch.Tensor:
    """Standard normal samples truncated to ``[-bound, bound]`` (inverse-CDF method, exact).

    Args:
        shape: output shape.
        bound: truncation in standard deviations (2.0 as in the reference CEM).
        generator: optional RNG.
        device / dtype: of the output.
        out: optional pre-allocated output of ``shape``.

    Example:
        >>> z = truncated_normal((1000,), generator=torch.Generator().manual_seed(0))
        >>> bool(z.abs().max() <= 2.0)
        True
    """
    lo = 0.5 * (1.0 + math.erf(-bound / math.sqrt(2.0)))
    u = torch.empty(shape, device=device, dtype=dtype) if out is None else out
    # z = sqrt(2) erfinv(2u - 1) with u uniform on [lo, 1 - lo]: draw 2u - 1 directly (fewer passes)
    u.uniform_(2.0 * lo - 1.0, 1.0 - 2.0 * lo, generator=generator)
    return u.erfinv_().mul_(math.sqrt(2.0)).clamp_(-bound, bound)


def colored_noise(
    shape, beta: float, *, time_dim: int = -2, generator=None, device=None, dtype=torch.float32
) -> torch.Tensor:
    """Gaussian noise with power spectrum ``~ 1 / f**beta`` along ``time_dim``, unit variance.

    ``beta = 0`` is white noise; larger ``beta`` gives smoother (more correlated) sequences,
    as used by iCEM. Built by shaping white noise in the frequency domain (the lowest
    frequency bin's scale is used for the constant bin) and normalising by the exact
    per-step standard deviation of that linear map.

    Args:
        shape: output shape.
        beta: spectral exponent (``>= 0``).
        time_dim: the dimension along which the noise is correlated.
        generator: optional RNG.
        device / dtype: of the output.

    Example:
        >>> x = colored_noise((4000, 30, 1), beta=2.0, generator=torch.Generator().manual_seed(0))
        >>> round(x.std().item(), 1)
        1.0
    """
    if beta < 0:
        raise ValueError(f"beta must be >= 0, got {beta}")
    shape = list(shape)
    time_dim = time_dim % len(shape)
    h = shape[time_dim]
    freq_shape = shape[:time_dim] + shape[time_dim + 1 :] + [h // 2 + 1]
    freqs = torch.fft.rfftfreq(h, device=device, dtype=torch.float64)
    freqs[0] = freqs[1] if h > 1 else 1.0
    scale = freqs.pow(-beta / 2.0)
    # each complex bin has unit expected power; the constant (and Nyquist, h even) bins are real
    weight = torch.full_like(scale, 2.0)
    weight[0] = 1.0
    if h % 2 == 0 and h > 1:
        weight[-1] = 1.0
    std = (scale.pow(2) * weight).sum().div(h).sqrt()
    real = torch.randn(freq_shape, generator=generator, device=device, dtype=dtype)
    imag = torch.randn(freq_shape, generator=generator, device=device, dtype=dtype)
    real_bins = weight == 1.0
    real = torch.where(real_bins.to(dtype=torch.bool), real, real * math.sqrt(0.5))
    imag = torch.where(real_bins, torch.zeros_like(imag), imag * math.sqrt(0.5))
    spectrum = torch.complex(real, imag) * (scale / std).to(dtype)
    x = torch.fft.irfft(spectrum, n=h, norm="ortho")
    return x.movedim(-1, time_dim)
