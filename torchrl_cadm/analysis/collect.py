"""Held-out episodes for the analysis tools: flat transitions with history, physics and one id per episode.

:func:`collect_transitions` runs ``num_episodes`` episodes of a regime (random actions unless a policy is
given) on :func:`~torchrl_cadm.envs.make_env` and returns them as one flat ``[N]`` tensordict in time order
inside each episode, with the keys the models and encoders read (``observation``, ``action``,
``("next", "observation")``, the ``("history", ...)`` keys), the episode's ``("physics", name)`` per step,
``step_count`` and a dense episode id under ``("collector", "traj_ids")`` (what
:func:`~torchrl_cadm.data.episode_ids` reads). An env whose episode ends early (e.g. CartPole falling) is reset
by the rollout and its next episode, with new physics, gets its own id.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase  # noqa: F401  (TensorDict: the doctests)

from torchrl_cadm.data.buffer import HISTORY_KEYS
from torchrl_cadm.data.segments import TRAJ_KEY

#: what :func:`collect_transitions` keeps of each step (besides physics, step count and episode id)
TRANSITION_KEYS = ("observation", "action", ("next", "observation"), ("next", "done"), *HISTORY_KEYS)


def _episode_ids_per_row(done: torch.Tensor, first: int) -> tuple[torch.Tensor, int]:
    """Ids of ``[R, T]`` steps: a new episode starts after every done step of a row; ids dense from ``first``."""
    rows, steps = done.shape
    counter = torch.cat([done.new_zeros(rows, 1, dtype=torch.long), done[:, :-1].long().cumsum(1)], dim=1)
    raw = torch.arange(rows).unsqueeze(1) * (steps + 1) + counter  # unique per (row, episode in row)
    _, dense = torch.unique(raw, return_inverse=True)
    return first + dense, first + int(dense.max()) + 1


def collect_transitions(
    task,
    regime="train",
    num_episodes: int = 10,
    *,
    steps: int | None = None,
    policy=None,
    num_envs: int | None = None,
    seed: int = 0,
    history_length: int = 10,
    first_episode: int = 0,
    device: str | torch.device = "cpu",
) -> TensorDictBase:
    """Run ``num_episodes`` episodes of ``regime`` and return their transitions, flat.

    Args:
        task: a task name or :class:`~torchrl_cadm.envs.Task`.
        regime: ``"train"``, ``"moderate"``, ``"extreme"`` or a list of corners (see ``make_env``).
        num_episodes: number of env rows (episodes that end early add a new episode in the same row).
        steps: steps per row (default: the task's episode length).
        policy: a TensorDict policy writing ``"action"`` (``None``: uniformly random actions). A ``reset()``
            method, if any, is called first.
        num_envs: envs stepped together (default ``min(num_episodes, 10)``); rows beyond ``num_episodes``
            of the last wave are dropped.
        seed: env seed (the physics draws follow from it) and seed of the random actions (drawn from torch's
            global generator inside a :func:`torch.random.fork_rng`, so the caller's random state is left as it was).
        history_length: K of the history the encoders read.
        first_episode: the first episode id.
        device: env device.

    Returns:
        a flat ``[N]`` tensordict (see the module docstring for its keys).

    Example:
        >>> data = collect_transitions("pendulum", "extreme", num_episodes=2, steps=5, history_length=3)
        >>> data.batch_size, data["collector", "traj_ids"].unique().tolist()
        (torch.Size([10]), [0, 1])
        >>> data["history", "observation_delta"].shape
        torch.Size([10, 3, 3])
    """
    from torchrl_cadm.envs import get_task, make_env

    task = get_task(task)
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    steps = int(task.episode_length if steps is None else steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    num_envs = min(num_episodes, 10) if num_envs is None else int(num_envs)
    env = make_env(task, regime, num_envs=num_envs, seed=seed, device=device, history_length=history_length)
    keys = [*TRANSITION_KEYS[:4], *(HISTORY_KEYS if history_length > 0 else ())]
    # random actions come from torch's global generator: seeded from ``seed`` here, restored afterwards
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        try:
            parts = _rollouts(env, policy, steps, num_episodes, keys, first_episode)
        finally:
            env.close()
    return torch.cat(parts)


def _rollouts(env, policy, steps: int, num_episodes: int, keys: list, first_episode: int) -> list:
    """Successive ``env.rollout`` waves until ``num_episodes`` rows; each flat, with dense episode ids."""
    parts, next_id, left = [], first_episode, num_episodes
    while left > 0:
        if policy is not None and hasattr(policy, "reset"):
            policy.reset()
        with torch.no_grad():  # a new rollout resets every env: new physics draws
            td = env.rollout(steps, policy, break_when_any_done=False)
        td = td[:left]
        out = td.select(*keys, "physics", "step_count", strict=False).cpu()
        out.set("action", out.get("action").float())
        ids, next_id = _episode_ids_per_row(td.get(("next", "done")).reshape(td.shape).cpu(), next_id)
        out.set(TRAJ_KEY, ids)
        parts.append(out.reshape(-1))
        left -= td.shape[0]
    return parts


def select_episodes(data: TensorDictBase, episodes, traj_key=TRAJ_KEY) -> TensorDictBase:
    """Rows of ``data`` whose episode id is in ``episodes`` (storage order kept).

    Example:
        >>> td = TensorDict({("collector", "traj_ids"): torch.tensor([0, 0, 1, 2])}, [4])
        >>> select_episodes(td, [0, 2]).batch_size
        torch.Size([3])
    """
    ids = data.get(traj_key).reshape(-1)
    return data[torch.isin(ids, torch.as_tensor(episodes, dtype=ids.dtype))]


__all__ = ["TRANSITION_KEYS", "collect_transitions", "select_episodes"]
