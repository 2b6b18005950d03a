"""Losses: the CaDM composite loss (and, through it, the Vanilla DM / PE-TS / Stacked DM losses)."""

from torchrl_cadm.objectives.cadm_loss import MODES, CaDMLoss

__all__ = ["MODES", "CaDMLoss"]
