"""The paper's MuJoCo tasks (:mod:`.tasks`), their gymnasium simulators (:mod:`.sims`) and batched stepper
(:mod:`.steppers`)."""

from torchrl_cadm.envs.mujoco.sims import (
    CaDMAntEnv,
    CaDMHalfCheetahEnv,
    CaDMMujocoEnv,
    CaDMSlimHumanoidEnv,
    unwrap_mujoco_env,
)
from torchrl_cadm.envs.mujoco.steppers import MujocoBatchStepper
from torchrl_cadm.envs.mujoco.tasks import (
    AntTask,
    CrippledHalfCheetahTask,
    HalfCheetahTask,
    MassDampingTask,
    MujocoTask,
    SlimHumanoidTask,
    crippled_mask,
)

__all__ = [
    "AntTask",
    "CaDMAntEnv",
    "CaDMHalfCheetahEnv",
    "CaDMMujocoEnv",
    "CaDMSlimHumanoidEnv",
    "CrippledHalfCheetahTask",
    "HalfCheetahTask",
    "MassDampingTask",
    "MujocoBatchStepper",
    "MujocoTask",
    "SlimHumanoidTask",
    "crippled_mask",
    "unwrap_mujoco_env",
]
