"""PPO actor and critic: 2 x 64 tanh MLPs (the paper's) reading one flat policy-input key.

The actor is a TorchRL :class:`~torchrl.modules.ProbabilisticActor`:

- continuous actions, ``distribution="tanh_normal"`` (the default): a :class:`~torchrl.modules.TanhNormal`
  squashed into the action bounds, with a state-independent learned log-std (initialized at 0, as the original's
  ``logstd`` variable); the executed action is the distribution's sample, so its log-probability is exact;
- continuous actions, ``distribution="normal"``: the original's unsquashed diagonal Gaussian
  (:class:`~torchrl.modules.IndependentNormal`, the same log-std), whose samples the env clips into the bounds
  (:func:`clips_actions`: the data keeps the sample, the simulator and the history get the clipped action; see
  ``docs/fidelity.md``, ``mf-1``). Its log-probability has no inverse tanh and its entropy a closed form, so the
  update is cheaper;
- discrete actions (``task.discrete``, e.g. CartPole): a :class:`~torchrl.modules.OneHotCategorical` over the
  logits (the env's one-hot action).

Weights: orthogonal init with gain ``sqrt(2)`` for the hidden layers, 0.01 for the policy head and 1 for the value
head, zero biases (the original's baselines initialization).

:func:`make_ppo_modules` puts the method's conditioning module (see :mod:`torchrl_cadm.modelfree.conditioning`)
in front of both heads, so the actor and the critic each read the env's tensordict directly.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_cadm.envs import get_task
    >>> from torchrl_cadm.modelfree import make_conditioning
    >>> task = get_task("pendulum")
    >>> actor, critic = make_ppo_modules(task, make_conditioning("ppo", task))
    >>> td = actor(TensorDict({"observation": torch.randn(5, 3)}, [5]))
    >>> td["action"].shape, bool(td["action"].abs().max() <= 1), critic(td)["state_value"].shape
    (torch.Size([5, 1]), True, torch.Size([5, 1]))
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP, IndependentNormal, OneHotCategorical, ProbabilisticActor, TanhNormal, ValueOperator

#: the continuous action distributions of the PPO actor (``networks.distribution``)
DISTRIBUTIONS = ("tanh_normal", "normal")



def _mlp(in_dim: int, out_dim: int, hidden: Sequence[int], head_gain: float) -> MLP:
    net = MLP(in_features=in_dim, out_features=out_dim, num_cells=list(hidden), activation_class=nn.Tanh)
    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    for i, layer in enumerate(linears):
        nn.init.orthogonal_(layer.weight, gain=head_gain if i == len(linears) - 1 else math.sqrt(2))
        nn.init.zeros_(layer.bias)
    return net


def _check_distribution(distribution: str) -> None:
    if distribution not in DISTRIBUTIONS:
        raise ValueError(f"unknown action distribution {distribution!r}; valid choices: {', '.join(DISTRIBUTIONS)}")


def _bounds(task) -> tuple[torch.Tensor, torch.Tensor]:
    """The task's action bounds, one per action dimension (a task may give one scalar for all of them)."""
    low = torch.broadcast_to(torch.as_tensor(task.action_low, dtype=torch.float32), (task.action_dim,)).clone()
    high = torch.broadcast_to(torch.as_tensor(task.action_high, dtype=torch.float32), (task.action_dim,)).clone()
    return low, high


def make_actor(task, in_dim: int, *, hidden: Sequence[int] = (64, 64), in_key: NestedKey = "policy_input",
               action_key: NestedKey = "action", conditioning: nn.Module | None = None,
               distribution: str = "tanh_normal") -> ProbabilisticActor:
    """The PPO actor over ``in_key`` (``[*B, in_dim]``): TanhNormal or Normal (continuous), OneHotCategorical
    (discrete).

    Args:
        task: the task (``discrete``, ``action_dim``, ``action_low`` / ``action_high``).
        in_dim: width of the policy input.
        hidden: hidden widths (the paper's (64, 64)).
        in_key: the policy-input key.
        action_key: where the action is written (its log-probability goes to ``action_log_prob``).
        conditioning: an optional TensorDict module run first (it writes ``in_key``).
        distribution: ``"tanh_normal"`` or ``"normal"`` (continuous actions; a discrete task's actor is always
            categorical). A ``"normal"`` actor's samples leave the bounds: see :func:`clips_actions`.

    Raises:
        ValueError: for an unknown ``distribution``.
    """
    _check_distribution(distribution)
    if task.discrete:
        net = TensorDictModule(_mlp(in_dim, task.action_dim, hidden, 0.01), in_keys=[in_key], out_keys=["logits"])
        dist_keys, dist_cls, dist_kwargs = ["logits"], OneHotCategorical, {}
    else:
        body = nn.Sequential(_mlp(in_dim, task.action_dim, hidden, 0.01),
                             AddStateIndependentNormalScale(task.action_dim))
        net = TensorDictModule(body, in_keys=[in_key], out_keys=["loc", "scale"])
        dist_keys = ["loc", "scale"]
        if distribution == "normal":
            dist_cls, dist_kwargs = IndependentNormal, {"tanh_loc": False}
        else:
            low, high = _bounds(task)
            dist_cls, dist_kwargs = TanhNormal, {"low": low, "high": high, "tanh_loc": False}
    if conditioning is not None:
        net = TensorDictSequential(conditioning, net)
    return ProbabilisticActor(net, in_keys=dist_keys, out_keys=[action_key], distribution_class=dist_cls,
                              distribution_kwargs=dist_kwargs, return_log_prob=True)


def make_critic(in_dim: int, *, hidden: Sequence[int] = (64, 64), in_key: NestedKey = "policy_input",
                value_key: NestedKey = "state_value") -> ValueOperator:
    """The PPO value network over ``in_key``, writing ``value_key``."""
    return ValueOperator(_mlp(in_dim, 1, hidden, 1.0), in_keys=[in_key], out_keys=[value_key])


def clips_actions(task, distribution: str) -> bool:
    """Whether a ``distribution`` actor's env must clip the actions into the bounds before the simulator runs them
    (``make_env(..., clip_actions=True)``): a ``"normal"`` actor on a continuous task, whose samples leave the
    bounds; the collected data keeps the actor's sample, whose log-probability the loss reads.

    Example:
        >>> from torchrl_cadm.envs import get_task
        >>> clips_actions(get_task("pendulum"), "normal"), clips_actions(get_task("cartpole"), "normal")
        (True, False)
    """
    _check_distribution(distribution)
    return distribution == "normal" and not task.discrete


def make_ppo_modules(task, conditioning, *, hidden: Sequence[int] = (64, 64), distribution: str = "tanh_normal") -> tuple:
    """``(actor, critic)``, each ``conditioning`` (one shared module) then its head, reading the env's tensordict.

    Args:
        task: the task.
        conditioning: a :class:`~torchrl_cadm.modelfree.conditioning.PolicyInput` (writes the policy input).
        hidden: hidden widths of both heads.
        distribution: the actor's continuous action distribution (see :func:`make_actor`).
    """
    key = conditioning.key("policy_input")
    actor = make_actor(task, conditioning.input_dim, hidden=hidden, in_key=key, conditioning=conditioning,
                       distribution=distribution)
    critic = TensorDictSequential(conditioning, make_critic(conditioning.input_dim, hidden=hidden, in_key=key))
    return actor, critic
