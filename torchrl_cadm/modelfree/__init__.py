"""Model-free methods: PPO with the policy conditioned on nothing, the stacked history, a frozen CaDM context, or a
PEARL-style probabilistic context (``docs/modelfree.md``)."""

from torchrl_cadm.modelfree.conditioning import (
    CONDITIONINGS,
    CaDMContextInput,
    ObservationInput,
    PolicyInput,
    ProbabilisticContextInput,
    StackedHistoryInput,
)
from torchrl_cadm.modelfree.build import build_ppo, encoder_run, load_cadm_encoder, make_conditioning
from torchrl_cadm.modelfree.normalization import RewardScaler, RunningNormalizer
from torchrl_cadm.modelfree.policies import make_actor, make_critic, make_ppo_modules

__all__ = [
    "CONDITIONINGS",
    "CaDMContextInput",
    "ObservationInput",
    "PolicyInput",
    "ProbabilisticContextInput",
    "RewardScaler",
    "RunningNormalizer",
    "StackedHistoryInput",
    "build_ppo",
    "encoder_run",
    "load_cadm_encoder",
    "make_actor",
    "make_conditioning",
    "make_critic",
    "make_ppo_modules",
]
