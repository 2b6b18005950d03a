"""Gymnasium MuJoCo environments with the paper's observations and rewards (see :mod:`.gym_envs`)."""

from torchrl_cadm.envs.mujoco.gym_envs import (
    CaDMAntEnv,
    CaDMHalfCheetahEnv,
    CaDMSlimHumanoidEnv,
    unwrap_mujoco_env,
)

__all__ = ["CaDMAntEnv", "CaDMHalfCheetahEnv", "CaDMSlimHumanoidEnv", "unwrap_mujoco_env"]
