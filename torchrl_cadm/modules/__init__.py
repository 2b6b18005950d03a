"""Models: batched ensemble MLPs, normalizers, history encoders and the forward / backward dynamics."""

from torchrl_cadm.modules.context import ContextEncoder, StackedHistoryEncoder
from torchrl_cadm.modules.dynamics import BackwardModel, CaDMWorldModel
from torchrl_cadm.modules.ensemble import EnsembleLinear, EnsembleMLP, get_activation
from torchrl_cadm.modules.normalizer import Normalizer

__all__ = [
    "BackwardModel",
    "CaDMWorldModel",
    "ContextEncoder",
    "EnsembleLinear",
    "EnsembleMLP",
    "Normalizer",
    "StackedHistoryEncoder",
    "get_activation",
]
