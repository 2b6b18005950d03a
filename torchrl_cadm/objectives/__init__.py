"""Losses: the CaDM composite loss (and, through it, the Vanilla DM / PE-TS / Stacked DM losses), GrBAL's MAML
loss and ReBAL's truncated-BPTT loss."""

from torchrl_cadm.objectives.cadm_loss import MODES, CaDMLoss
from torchrl_cadm.objectives.grbal_loss import GrBALLoss
from torchrl_cadm.objectives.rebal_loss import ReBALLoss

__all__ = ["MODES", "CaDMLoss", "GrBALLoss", "ReBALLoss"]
