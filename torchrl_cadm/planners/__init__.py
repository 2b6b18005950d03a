"""Planners: batched CEM / iCEM, MPPI and random shooting on TorchRL's ``MPCPlannerBase``.

The hot path (:mod:`torchrl_cadm.planners.rollout`) works on plain member-leading tensors and calls
only ``world_model.predict`` (or the stateful hooks of :mod:`torchrl_cadm.planners.model_api`) and the
task's batched ``reward`` / ``done``. :class:`DynamicsModelEnv` gives the specs and lets TorchRL's own
tools run on the same model.
"""

from torchrl_cadm.planners.base import ShootingPlannerBase
from torchrl_cadm.planners.cem import CEMPlanner, ICEMPlanner
from torchrl_cadm.planners.model_env import DynamicsModelEnv, ModelStep
from torchrl_cadm.planners.mppi import MPPIPlanner
from torchrl_cadm.planners.random_shooting import RandomShootingPlanner
from torchrl_cadm.planners.rollout import imagined_returns, member_context

__all__ = [
    "CEMPlanner",
    "DynamicsModelEnv",
    "ICEMPlanner",
    "MPPIPlanner",
    "ModelStep",
    "RandomShootingPlanner",
    "ShootingPlannerBase",
    "imagined_returns",
    "member_context",
]
