"""torchrl_cadm: Context-aware Dynamics Models (CaDM) and their baselines as TorchRL components.

Importing the package registers the gymnasium ids ``torchrl_cadm/<Task>-v0``, so that
``gymnasium.make("torchrl_cadm/Pendulum-v0")`` works after ``import torchrl_cadm``. The ids are a static table
(:data:`GYMNASIUM_IDS`) whose entry point gymnasium imports at ``make`` time: importing the package stays cheap
(no torch, no simulators), and ``tests/test_envs_core.py`` checks the table against what
:func:`torchrl_cadm.envs.register_gymnasium_envs` registers from the tasks.
"""

__version__ = "0.1.0"

#: gymnasium id -> (task name, episode length) of every task built on a gymnasium env.
GYMNASIUM_IDS = {
    "torchrl_cadm/Ant-v0": ("ant", 1000),
    "torchrl_cadm/CartPole-v0": ("cartpole", 200),
    "torchrl_cadm/CrippledHalfCheetah-v0": ("crippled_halfcheetah", 1000),
    "torchrl_cadm/HalfCheetah-v0": ("halfcheetah", 1000),
    "torchrl_cadm/Pendulum-v0": ("pendulum", 200),
    "torchrl_cadm/SlimHumanoid-v0": ("slim_humanoid", 1000),
}
GYMNASIUM_ENTRY_POINT = "torchrl_cadm.envs.registration:make_gymnasium_env"


def _register_gymnasium_ids() -> None:
    import gymnasium

    for env_id, (task, episode_length) in GYMNASIUM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point=GYMNASIUM_ENTRY_POINT,
                kwargs={"task": task},
                max_episode_steps=episode_length,
                disable_env_checker=True,
            )


_register_gymnasium_ids()
