"""dm_control suite tasks (:mod:`.tasks`), their simulator (:mod:`.sims`) and steppers (:mod:`.steppers`, imported
by the fused backend when it steps them: it loads dm_control's suite)."""

from torchrl_cadm.envs.dmc.sims import FlatDMControlEnv
from torchrl_cadm.envs.dmc.tasks import DMCCheetahRunTask, DMCTask, DMCWalkerWalkTask

__all__ = ["DMCCheetahRunTask", "DMCTask", "DMCWalkerWalkTask", "FlatDMControlEnv"]
