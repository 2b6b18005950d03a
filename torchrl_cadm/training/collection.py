"""Collecting whole episodes from a batched env with a TorchRL ``Collector``, and the env helpers of the recipes.

:func:`collect` gives each of the ``num_envs`` envs its own quota of episodes and keeps each env's first episodes
whole; :func:`renumber_trajectories` makes the collector's trajectory ids unique across calls (a replay buffer keeps
the episodes of every iteration apart); :func:`set_episode_length` truncates a ``make_env``-style env;
:func:`append_transforms` appends a method's own transforms (ReBAL's recurrent-state primer); :func:`prepare_env`
does both for a recipe's env.

Example:
    >>> from torchrl_cadm.envs import make_env
    >>> env = make_env("pendulum", num_envs=2, seed=0, history_length=2)
    >>> set_episode_length(env, 5)
    >>> data, returns = collect(env, None, num_episodes=3, seed=0)
    >>> data.batch_size, returns.shape
    (torch.Size([15]), torch.Size([3]))
    >>> data, next_id = renumber_trajectories(data, 10)
    >>> sorted(set(data.get(TRAJ_KEY).tolist())), next_id
    ([10, 11, 12], 13)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

TRAJ_KEY = ("collector", "traj_ids")
# entries of a collected step the buffer does not need (the history of the next step, its physics)
_DROP_KEYS = (("next", "history"), ("next", "physics"))


def episodes_per_env(num_episodes: int, num_envs: int) -> list[int]:
    """How many episodes each of ``num_envs`` envs contributes to ``num_episodes`` (the first envs take the rest)."""
    if num_episodes < 1 or num_envs < 1:
        raise ValueError(f"need num_episodes >= 1 and num_envs >= 1, got {num_episodes}, {num_envs}")
    base, extra = divmod(num_episodes, num_envs)
    return [base + (i < extra) for i in range(num_envs)]


def collect(env, policy, num_episodes: int, seed: int, exclude_keys: Sequence = (),
            max_steps: int | None = None) -> tuple:
    """``num_episodes`` complete episodes from the ``[num_envs]`` batched ``env`` with a TorchRL ``Collector``
    (``policy=None``: random actions).

    Env ``i`` contributes its own first ``episodes_per_env(num_episodes, num_envs)[i]`` episodes, each kept to
    its end; steps an env takes past its quota are dropped. Which episodes are kept does not depend on how long
    they or other envs' episodes last, so ``returns`` is an unbiased sample of the policy's episode returns (a
    collector's ``trajs_per_batch`` keeps the first episodes to *finish*, which over-samples short ones).

    Args:
        env: a batched env whose episodes end (``("next", "done")``) within ``max_steps``.
        policy: the collection policy, or ``None`` for random actions.
        num_episodes: episodes in all.
        seed: the env seed (every call starts fresh episodes).
        exclude_keys: dropped from the returned steps (besides the next step's history and physics).
        max_steps: the longest episode (default: the env's ``StepCounter`` / ``FusedTaskEnv`` limit); it sets the
            collector's polling granularity only.

    Returns:
        ``(data, returns)``: the flat ``[frames]`` tensordict of steps (env by env, in time order) and the
        ``[num_episodes]`` returns in the same order.
    """
    from torchrl.collectors import Collector

    num_envs = env.batch_size.numel()
    if env.batch_dims != 1:
        raise ValueError(f"collect needs a [num_envs] batched env, got batch size {tuple(env.batch_size)}")
    quota = torch.tensor(episodes_per_env(num_episodes, num_envs))
    env.set_seed(seed)
    chunk = min(50, int(max_steps) if max_steps is not None else _episode_length(env))
    # a new collector resets the env: every call starts fresh episodes; do not set reset_at_each_iter
    collector = Collector(env, policy, frames_per_batch=num_envs * chunk, total_frames=-1)
    batches, finished = [], torch.zeros(num_envs, dtype=torch.long)
    try:
        for batch in collector:  # [num_envs, chunk]
            batches.append(batch.exclude(*_DROP_KEYS, *exclude_keys))
            finished += batch.get(("next", "done")).reshape(num_envs, -1).sum(-1).cpu()
            if bool((finished >= quota).all()):
                break
    finally:
        collector.shutdown(close_env=False)
    data = torch.cat(batches, dim=1)  # [num_envs, T]
    done = data.get(("next", "done")).reshape(num_envs, -1).long().cpu()
    # keep step t of env i while fewer than quota[i] of its episodes ended before t
    ended_before = done.cumsum(-1) - done
    keep = ended_before < quota.unsqueeze(-1)
    data = data[keep.to(data.device)]  # flat, env by env, time order within each env
    ids = data.get(TRAJ_KEY).reshape(-1).cpu()
    reward = data.get(("next", "reward")).reshape(-1).double().cpu()
    uniq, inv = torch.unique_consecutive(ids, return_inverse=True)
    returns = torch.zeros(uniq.numel(), dtype=torch.float64).index_add_(0, inv, reward)
    # one dtype across iterations: random one-hot actions come as int64, the planner's as float
    data.set("action", data.get("action").float())
    return data, returns


def episode_physics(data, physics_key: str = "physics") -> list[dict]:
    """The physics of each episode of a :func:`collect` result, in its order: ``[{parameter: value}]``.

    Values are read at each episode's first step (an episode keeps its physics) and rounded to 6 digits; a
    parameter with more than one entry (e.g. a per-actuator mask) gives a list. ``[]`` when ``data`` holds no
    ``physics_key`` entries (an env without physics randomization).

    Example:
        >>> from torchrl_cadm.envs import make_env
        >>> env = make_env("pendulum", num_envs=2, seed=0, history_length=2)
        >>> set_episode_length(env, 5)
        >>> data, _ = collect(env, None, num_episodes=2, seed=0)
        >>> [sorted(p) for p in episode_physics(data)]
        [['length', 'mass'], ['length', 'mass']]
    """
    if physics_key not in data.keys():
        return []
    ids = data.get(TRAJ_KEY).reshape(-1).cpu()
    first = torch.ones_like(ids, dtype=torch.bool)
    first[1:] = ids[1:] != ids[:-1]
    physics = data.get(physics_key)[first.to(data.device)]
    out = []
    for i in range(int(first.sum())):
        row = {}
        for name, value in physics[i].items():
            flat = [round(float(v), 6) for v in value.reshape(-1).tolist()]
            row[name] = flat[0] if len(flat) == 1 else flat
        out.append(row)
    return out


def _step_counter(env):
    """What holds the truncation limit ``max_steps`` of a ``make_env``-style env: a ``FusedTaskEnv`` (possibly
    under appended transforms) or the ``StepCounter`` of a ``TransformedEnv``."""
    from torchrl.envs import Compose, StepCounter, TransformedEnv

    from torchrl_cadm.envs import FusedTaskEnv

    current = env
    while True:
        if isinstance(current, FusedTaskEnv):
            return current
        if not isinstance(current, TransformedEnv):
            break
        transforms = current.transform
        for t in transforms if isinstance(transforms, Compose) else [transforms]:
            if isinstance(t, StepCounter):
                return t
        current = current.base_env
    raise ValueError(f"{env} has no StepCounter transform and is not a FusedTaskEnv")


def set_episode_length(env, steps: int) -> None:
    """Truncate the episodes of a ``make_env``-style env at ``steps`` (its ``StepCounter``'s or ``FusedTaskEnv``'s
    ``max_steps``)."""
    _step_counter(env).max_steps = int(steps)


def _episode_length(env) -> int:
    return int(_step_counter(env).max_steps)


def renumber_trajectories(data, first_id: int) -> tuple:
    """Shift the collector's trajectory ids of ``data`` so that they start at ``first_id``.

    Returns:
        ``(data, next_id)``: the same tensordict with its ids moved, and the first id free for the next call.
    """
    ids = data.get(TRAJ_KEY)
    data.set(TRAJ_KEY, ids + first_id)
    return data, first_id + int(ids.max()) + 1


def prepare_env(env, steps: int, make_transforms: Callable[[], list] | None = None):
    """A ``make_env``-style env truncated to ``steps`` per episode, with a method's own transforms appended (see
    :func:`append_transforms`); return the env to use."""
    set_episode_length(env, steps)
    return append_transforms(env, make_transforms)


def append_transforms(env, make_transforms: Callable[[], list] | None):
    """Append fresh transforms from ``make_transforms()`` (``None``: none) to ``env``; return the env to use.

    On a ``TransformedEnv`` ``append_transform`` appends in place; on any other env (e.g. the fused backend's
    ``FusedTaskEnv``) it returns a new ``TransformedEnv``, hence the returned env.
    """
    for transform in (make_transforms() if make_transforms is not None else ()):
        env = env.append_transform(transform)
    return env
