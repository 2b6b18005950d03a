"""Helpers shared by the simulator task tests (MuJoCo and dm_control)."""

import torch


def final_observation(task, env, params, actions: torch.Tensor, seed: int) -> torch.Tensor:
    """Set ``params`` on ``env``, reset it with ``seed``, step ``actions``; return the last observation."""
    task.set_physics(env, params)
    env.set_seed(seed)
    td = env.reset()
    for action in actions:
        td = env.step(td.set("action", action))["next"]
    return td["observation"]


def checked_make_env(name: str, regime: str):
    """``make_env(name, regime, num_envs=1, seed=0)`` after it passed ``check_env_specs``."""
    import warnings

    from torchrl.envs.utils import check_env_specs

    from torchrl_cadm.envs import make_env

    env = make_env(name, regime=regime, num_envs=1, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        check_env_specs(env)
    return env
