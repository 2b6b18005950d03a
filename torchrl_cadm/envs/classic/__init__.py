"""Classic control: CartPole and Pendulum (:mod:`.sims` the simulators, :mod:`.tasks` the registered tasks)."""

from torchrl_cadm.envs.classic.sims import PENDULUM_RESET_MODES, RandomCartPoleEnv, RandomPendulumEnv
from torchrl_cadm.envs.classic.tasks import CartPoleTask, PendulumTask

__all__ = ["PENDULUM_RESET_MODES", "CartPoleTask", "PendulumTask", "RandomCartPoleEnv", "RandomPendulumEnv"]
