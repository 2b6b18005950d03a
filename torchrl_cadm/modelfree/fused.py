"""The PPO hot path on plain tensors: the same arithmetic as TorchRL's actor and ``ClipPPOLoss``, without the
per-call TensorDict work.

A PPO run on Pendulum spends its time in the actor's forward during collection (three nested TensorDict modules
per step, each writing its outputs back through ``TensorDict.from_any``) and in ``ClipPPOLoss.forward`` during the
update (a cloned tensordict, the actor's and the critic's TensorDict pipelines, an output tensordict). Both compute a
handful of small matmuls. The two classes here keep TorchRL's interfaces (a TensorDict policy for the
``Collector``, a ``LossModule`` returning ``loss_*`` entries) and run the same operations in the same order on plain
tensors, so that for the same parameters, data and random state they give bit-equal actions, log-probabilities,
losses and gradients (``tests/test_fused_ppo.py`` checks each conditioning against the TorchRL modules;
``tests/test_reproduce.py`` checks a committed Table 2 run update for update):

- :class:`FusedActor`: the collection policy. It reads the policy input from the method's conditioning module,
  runs the actor's network, builds the same distribution and draws with the same ``sample_and_log_prob`` call
  TorchRL's ``ProbabilisticActor`` makes; under a deterministic interaction type it hands over to that actor.
- :class:`FusedClipPPOLoss`: ``ClipPPOLoss`` whose forward is the clipped surrogate, the entropy bonus and the
  clipped value loss computed from the networks directly (TorchRL's own helpers for the advantage normalization,
  the entropy estimate, the value clipping and the reduction).
- :func:`minibatch_indices`: the minibatches TorchRL's ``SamplerWithoutReplacement`` would draw from a replay buffer
  holding the batch, drawn from the same random stream, without the buffer.

Both read the actor and critic :func:`~torchrl_cadm.modelfree.policies.make_ppo_modules` builds (the conditioning
module, then one network each).
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, TensorDictSequential
from tensordict.nn.probabilistic import interaction_type
from torchrl.modules.distributions.utils import sample_and_log_prob
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.utils import _clip_value_loss, distance_loss

from torchrl_cadm.modelfree.conditioning import PolicyInput


def _split_actor(actor) -> tuple:
    """``(conditioning, network, probabilistic module)`` of a :func:`make_ppo_modules` actor."""
    try:
        body, prob = actor.module[0], actor.module[-1]
        conditioning, net = body.module[0], body.module[-1]
    except (AttributeError, IndexError, TypeError):
        conditioning = None
    if (conditioning is None or not isinstance(conditioning, PolicyInput) or len(body.module) != 2
            or not hasattr(prob, "distribution_class")):
        raise TypeError("expected a make_ppo_modules actor: ProbabilisticActor(TensorDictSequential(<PolicyInput>, "
                        f"TensorDictModule(<network>)), ...), got {type(actor).__name__}")
    return conditioning, net, prob


def _split_critic(critic) -> tuple:
    """``(conditioning, network)`` of a :func:`make_ppo_modules` critic."""
    modules = getattr(critic, "module", None)
    if (not isinstance(critic, TensorDictSequential) or len(modules) != 2 or not isinstance(modules[0], PolicyInput)
            or len(getattr(modules[1], "out_keys", ())) != 1):
        raise TypeError("expected a make_ppo_modules critic: TensorDictSequential(<PolicyInput>, "
                        f"ValueOperator(<network>)), got {type(critic).__name__}")
    return modules[0], modules[1]


class _ActorPieces:
    """The actor's conditioning, network and distribution, called on plain tensors."""

    def __init__(self, actor):
        self.conditioning, net, prob = _split_actor(actor)
        self.network = net.module
        self.param_keys = list(net.out_keys)
        self.dist_keys = [k[-1] if isinstance(k, tuple) else k for k in prob.dist_keys]
        self.dist_class, self.dist_kwargs = prob.distribution_class, dict(prob.distribution_kwargs)
        self.input_key = self.conditioning.key("policy_input")

    def params(self, x: torch.Tensor) -> tuple:
        out = self.network(x)
        return out if isinstance(out, tuple) else (out,)

    def dist(self, params: tuple):
        return self.dist_class(**dict(zip(self.dist_keys, params)), **self.dist_kwargs)


class FusedActor(TensorDictModuleBase):
    """The collection policy of a :func:`~torchrl_cadm.modelfree.policies.make_ppo_modules` actor, on plain tensors.

    Writes what the actor writes (the policy input, the distribution parameters, the action and its
    log-probability) with the same values: under the random interaction type (collection) the sample and its
    log-probability come from the same ``sample_and_log_prob`` call on the same distribution; under any other
    interaction type (and outside any ``set_exploration_type`` block, where the actor's default applies: a
    deterministic one for ``ProbabilisticActor``) the call is the actor's own.

    Args:
        actor: the actor (its conditioning module, network and distribution are shared, not copied).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_cadm.envs import get_task
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_cadm.modelfree import make_conditioning, make_ppo_modules
        >>> task = get_task("pendulum")
        >>> actor = make_ppo_modules(task, make_conditioning("ppo", task))[0]
        >>> td = TensorDict({"observation": torch.randn(5, 3)}, [5])
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     _ = torch.manual_seed(0); a = actor(td.clone())
        ...     _ = torch.manual_seed(0); b = FusedActor(actor)(td.clone())
        >>> sorted(b.keys()), bool((a["action"] == b["action"]).all())
        (['action', 'action_log_prob', 'loc', 'observation', 'policy_input', 'scale'], True)
    """

    def __init__(self, actor):
        super().__init__()
        self.actor = actor
        self._pieces = _ActorPieces(actor)
        prob = actor.module[-1]
        self.action_key, self.log_prob_key = prob.out_keys[0], prob.log_prob_key
        self._default_interaction = prob.default_interaction_type  # outside any set_exploration_type block
        self.in_keys, self.out_keys = list(actor.in_keys), list(actor.out_keys)

    @property
    def spec(self):
        """The actor's output spec (a collector reads it instead of calling the policy once to find its outputs)."""
        return self.actor.spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if (interaction_type() or self._default_interaction) is not InteractionType.RANDOM:
            return self.actor(tensordict)
        p = self._pieces
        x = p.conditioning.features(tensordict)
        params = p.params(x)
        dist = p.dist(params)
        action, log_prob = sample_and_log_prob(dist, torch.Size(), reparameterize=dist.has_rsample)
        tensordict.set(p.input_key, x)
        for key, value in zip(p.param_keys, params):
            tensordict.set(key, value)
        tensordict.set(self.action_key, action)
        tensordict.set(self.log_prob_key, log_prob)
        return tensordict


class FusedClipPPOLoss(ClipPPOLoss):
    """``ClipPPOLoss`` over a :func:`~torchrl_cadm.modelfree.policies.make_ppo_modules` actor and critic, computed on
    plain tensors.

    Same constructor and keys as :class:`~torchrl.objectives.ClipPPOLoss` (``clip_epsilon`` and ``clip_value``
    buffers annealed in place as before); :meth:`terms` gives the loss terms and logged values as a dict of tensors
    (what the PPO loop reads), :meth:`forward` the same as a TensorDict. The terms equal ``ClipPPOLoss``'s
    (``loss_objective``, ``loss_entropy``, ``loss_critic`` in that order, ``entropy``, ``kl_approx``,
    ``clip_fraction``, ``value_clip_fraction``, ``explained_variance``); its importance-sampling diagnostics
    (``ESS``, ``max_ratio``, ``mean_ratio``) are not computed. Options the fused path does not implement (a target
    actor, separate losses, advantage scaling, an importance-ratio cap, per-head entropy coefficients) are refused.

    Example:
        >>> from torchrl_cadm.envs import get_task
        >>> from torchrl_cadm.modelfree import make_conditioning, make_ppo_modules
        >>> task = get_task("pendulum")
        >>> import torch
        >>> from tensordict import TensorDict
        >>> loss = FusedClipPPOLoss(*make_ppo_modules(task, make_conditioning("ppo", task)), clip_value=True)
        >>> batch = TensorDict({"observation": torch.randn(4, 3), "action": torch.rand(4, 1) - 0.5,
        ...                     "action_log_prob": torch.zeros(4), "advantage": torch.randn(4, 1),
        ...                     "value_target": torch.randn(4, 1), "state_value": torch.zeros(4, 1)}, [4])
        >>> [k for k in loss.terms(batch) if k.startswith("loss_")]
        ['loss_objective', 'loss_entropy', 'loss_critic']
    """

    def __init__(self, actor_network, critic_network, **kwargs):
        super().__init__(actor_network, critic_network, **kwargs)
        unsupported = {"a target actor (clip_value / delay_actor)": self.delay_actor,
                       "separate_losses": self.separate_losses, "advantage_norm": self.advantage_norm is not None,
                       "max_importance_ratio": self.max_importance_ratio is not None,
                       "per-head entropy coefficients": self._entropy_coeff_map is not None}
        refused = [name for name, on in unsupported.items() if on]
        if refused:
            raise ValueError(f"FusedClipPPOLoss does not implement {', '.join(refused)}; use ClipPPOLoss")
        self._actor = _ActorPieces(actor_network)
        self._critic_conditioning, critic_head = _split_critic(critic_network)
        self._critic_network = critic_head.module

    def terms(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """The loss terms (``loss_*``, with their graphs) and the logged values of a minibatch ``[B]``."""
        keys, a = self.tensor_keys, self._actor
        advantage = tensordict.get(keys.advantage)
        advantage = self._maybe_normalize_advantage(advantage, tensordict, update_norm=False)
        prev_log_prob = tensordict.get(keys.sample_log_prob)
        if prev_log_prob.requires_grad:
            raise RuntimeError(f"tensordict stored {keys.sample_log_prob} requires grad.")
        dist = a.dist(a.params(a.conditioning.features(tensordict)))
        log_prob = dist.log_prob(tensordict.get(keys.action))
        log_weight = (log_prob - prev_log_prob).unsqueeze(-1)
        kl_approx = (prev_log_prob - log_prob).unsqueeze(-1)
        gain1 = log_weight.exp() * advantage
        log_weight_clip = log_weight.clamp(*self._clip_bounds)
        clip_fraction = (log_weight_clip != log_weight).to(log_weight.dtype).mean()
        gain2 = log_weight_clip.exp() * advantage
        gain = torch.stack([gain1, gain2], -1).min(dim=-1).values
        out = {"loss_objective": -gain, "clip_fraction": clip_fraction, "kl_approx": kl_approx.detach().mean()}
        if self.entropy_bonus:
            entropy = self._get_entropy(dist, adv_shape=advantage.shape[:-1])
            out["entropy"] = entropy.detach().mean()
            out["loss_entropy"] = self._weighted_loss_entropy(entropy)
        if self._has_critic:
            out.update(self._critic_terms(tensordict))
        return {name: self._reduce_loss(v, tensordict).squeeze(-1) if name.startswith("loss_") else v
                for name, v in out.items()}

    def _critic_terms(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        keys = self.tensor_keys
        target_return = tensordict.get(keys.value_target)
        state_value = self._critic_network(self._critic_conditioning.features(tensordict))
        loss_value = distance_loss(target_return, state_value, loss_function=self.loss_critic_type)
        out = {}
        if self.clip_value:
            loss_value, out["value_clip_fraction"] = _clip_value_loss(
                tensordict.get(keys.value), state_value, self.clip_value, target_return, loss_value,
                self.loss_critic_type)
        if self.log_explained_variance:
            with torch.no_grad():
                tgt, pred = target_return.detach(), state_value.detach()
                resid = torch.var(tgt - pred, correction=0, dim=0)
                total = torch.var(tgt, correction=0, dim=0)
                out["explained_variance"] = 1.0 - resid / (total + torch.finfo(tgt.dtype).eps)
        out["loss_critic"] = self.critic_coeff * loss_value
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return TensorDict(self.terms(tensordict))


def minibatch_indices(n: int, size: int, count: int) -> Iterator[torch.Tensor]:
    """``count`` minibatches of ``size`` indices (the last of a pass may be shorter) over ``n`` rows without
    replacement, as a ``TensorDictReplayBuffer`` with ``SamplerWithoutReplacement()`` holding ``n`` rows draws them
    after ``empty()`` and ``extend``: a ``torch.randperm(n)`` from the global generator at the first draw, consumed
    from the front, and a new one drawn as soon as a draw empties it (so the random stream advances exactly as
    with the buffer).

    Example:
        >>> _ = torch.manual_seed(0)
        >>> [len(i) for i in minibatch_indices(10, 4, 4)]
        [4, 4, 2, 4]
    """
    perm = torch.randperm(n)
    for _ in range(count):
        index, perm = perm[:size], perm[size:]
        if perm.numel() == 0:
            perm = torch.randperm(n)
        yield index
