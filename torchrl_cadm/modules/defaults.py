"""Reference defaults of the models (from the original code), as package data."""

from __future__ import annotations

#: per-layer L2 coefficients of the forward / backward dynamics hidden layers, and of the output head
DYNAMICS_HIDDEN_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5)
DYNAMICS_HEAD_DECAY = 1e-4
#: the context encoder's hidden layers; its output layer reuses the last hidden value
ENCODER_HIDDEN_DECAYS = (2.5e-5, 5e-5, 7.5e-5)
ENCODER_HEAD_DECAY = 7.5e-5


def layer_decays(hidden_decays: tuple[float, ...], head_decay: float, num_hidden: int) -> tuple[float, ...]:
    """Weight decays for ``num_hidden`` hidden layers and a head: the reference values, the last hidden
    value repeated when there are more layers than in the reference (truncated when fewer).

    Example:
        >>> layer_decays((1.0, 2.0), 9.0, 3)
        (1.0, 2.0, 2.0, 9.0)
    """
    hidden = tuple(hidden_decays[min(i, len(hidden_decays) - 1)] for i in range(num_hidden))
    return (*hidden, head_decay)
