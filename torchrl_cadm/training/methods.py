"""Method registry: a method name chooses the encoder, dynamics model, loss and planner of a recipe.

Every recipe runs the same loop (:func:`torchrl_cadm.training.loop.train`); what differs is a
:class:`MethodSpec` registered here under its name. A spec builds :class:`MethodParts` for a task and a
resolved config: the named modules (checkpointed and optimized together), the loss module given to
``fit_model``, the world model the planner drives, and the policy (context encoder, then planner).

Methods shipped: ``vanilla_dm``, ``stacked_dm``, ``pets``, ``cadm_vanilla``, ``cadm_pets`` and the ``oracle_dm`` bound here, ``grbal`` and
``rebal`` in :mod:`torchrl_cadm.training.methods_meta`. Other methods register their own ``build`` with
:func:`register_method`; a build may return any loss module with ``loss_*`` outputs and any model the planners
accept (see ``planners/model_api.py``).

Example:
    >>> sorted(method_names())[:2]
    ['cadm_pets', 'cadm_vanilla']
    >>> get_method("pets").label
    'PE-TS'
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import torch
from torch import nn


@dataclass
class MethodParts:
    """What a method contributes to a run.

    Attributes:
        modules: named modules holding every trained parameter and normalizer (checkpointed, moved to
            the device, their parameters optimized).
        loss: the loss module ``fit_model`` minimizes (returns ``loss_*`` entries).
        world_model: the dynamics model the planner drives.
        encoder: a TensorDict module writing ``"context"`` from the history, or ``None``.
        policy: the TensorDict policy for collectors and evaluation (encoder, then planner).
        env_transforms: ``None`` or a callable returning fresh transforms to append to every env the loop
            makes (collection and evaluation), e.g. ReBAL's recurrent-state primer.
        exclude_keys: keys of collected steps the replay buffer does not store (e.g. a recurrent state).
    """

    modules: dict[str, nn.Module]
    loss: nn.Module
    world_model: nn.Module
    encoder: nn.Module | None
    policy: nn.Module
    env_transforms: Callable[[], list] | None = None
    exclude_keys: tuple = ()


@dataclass(frozen=True)
class MethodSpec:
    """A registered method.

    Args:
        name: registry name (also the recipe script's name).
        label: the row name in the paper's Table 1.
        build: ``build(spec, task, cfg) -> MethodParts``.
        ensemble_size: default number of ensemble members.
        probabilistic: default probabilistic (Gaussian NLL) members.
        encoder: ``"context"`` (CaDM), ``"stacked"`` (Stacked DM), ``"oracle"`` (the true physics,
            :class:`~torchrl_cadm.modules.PhysicsContext`) or ``None``.
        backward: whether the loss has CaDM's backward terms.
        config_defaults: per-preset config overrides of this method (``{preset: {group: {key: value}}}``).
        validate: ``None`` or ``validate(cfg)``, called on the resolved config before any work; raises a
            :class:`ValueError` naming the bad value (e.g. an unknown ``options`` key).
        batch_units: the ``protocol.batch_unit`` values its loss supports (see
            :data:`torchrl_cadm.training.fit.BATCH_UNITS`).
        fixed_departures: the method's own differences from its original code that no config value can
            express (``"<docs/fidelity.md id>: <what differs>"``), returned by
            :func:`~torchrl_cadm.training.config.structural_departures` after the shared ones.
    """

    name: str
    label: str
    build: Callable[["MethodSpec", object, Mapping], MethodParts]
    ensemble_size: int = 1
    probabilistic: bool = False
    encoder: str | None = None
    backward: bool = False
    config_defaults: Mapping = field(default_factory=dict)
    validate: Callable[[Mapping], None] | None = None
    batch_units: tuple[str, ...] = ("segment", "sample")
    fixed_departures: tuple[str, ...] = ()


_METHODS: dict[str, MethodSpec] = {}


def register_method(spec: MethodSpec) -> MethodSpec:
    """Add ``spec`` to the registry under ``spec.name`` (replacing one of the same name)."""
    _METHODS[spec.name] = spec
    return spec


def method_names() -> list[str]:
    """Names of the registered methods, sorted."""
    return sorted(_METHODS)


def get_method(name: str) -> MethodSpec:
    """The :class:`MethodSpec` called ``name``; a :class:`ValueError` listing the valid names otherwise."""
    if name not in _METHODS:
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(method_names())}")
    return _METHODS[name]


def build_planner(world_model: nn.Module, task, planner_cfg: Mapping, *, per_member_context: bool = False,
                  device: str | torch.device = "cpu") -> nn.Module:
    """The planner of ``planner_cfg`` (``type`` ``"rs"`` or ``"cem"``) over ``world_model`` and ``task``.

    Args:
        world_model: a model with the planners' plain-tensor API.
        task: the :class:`~torchrl_cadm.envs.Task` (reward / done functions, action bounds).
        planner_cfg: the resolved ``planner`` group of a recipe config.
        per_member_context: the context holds one vector per ensemble member (``[E, ctx]``).
        device: the planner's device.
    """
    from torchrl_cadm.planners import DynamicsModelEnv

    env = DynamicsModelEnv(world_model, task, per_member_context=per_member_context, device=device)
    common = dict(planning_horizon=planner_cfg["horizon"], num_candidates=planner_cfg["candidates"],
                  num_particles=planner_cfg["particles"], compile=bool(planner_cfg.get("compile", False)),
                  precision=planner_cfg.get("precision") or "fp32")
    if planner_cfg["type"] == "rs":
        from torchrl_cadm.planners import RandomShootingPlanner

        return RandomShootingPlanner(env, **common)
    if planner_cfg["type"] == "cem":
        from torchrl_cadm.planners import CEMPlanner

        return CEMPlanner(env, optim_steps=planner_cfg["cem_iterations"], top_k=planner_cfg["elites"],
                          alpha=planner_cfg["alpha"], **common)
    raise ValueError(f"unknown planner type {planner_cfg['type']!r}; valid types: rs, cem")


def make_policy(encoder: nn.Module | None, planner: nn.Module) -> nn.Module:
    """``TensorDictSequential(encoder, planner)``, or the planner alone for context-free methods."""
    if encoder is None:
        return planner
    from tensordict.nn import TensorDictSequential

    return TensorDictSequential(encoder, planner)


def build_context_model(spec: MethodSpec, task, cfg: Mapping) -> MethodParts:
    """Vanilla DM, Stacked DM, PE-TS and their CaDM versions: encoder + forward (+ backward) model.

    Args:
        spec: the method (its ``encoder`` and ``backward`` choose the pieces).
        task: the task.
        cfg: a resolved recipe config (``model`` and ``planner`` groups).
    """
    from torchrl_cadm.modules import BackwardModel, CaDMWorldModel, ContextEncoder, PhysicsContext, StackedHistoryEncoder
    from torchrl_cadm.objectives import CaDMLoss

    m = cfg["model"]
    ens, k = m["ensemble_size"], m["history_length"]
    encoder = None
    if spec.encoder == "context":
        encoder = ContextEncoder(task.obs_dim, task.action_dim, k, context_dim=m["context_dim"],
                                 hidden=tuple(m["encoder_hidden"]), ensemble_size=ens)
    elif spec.encoder == "stacked":
        encoder = StackedHistoryEncoder(task.obs_dim, task.action_dim, k, ensemble_size=ens)
    elif spec.encoder == "oracle":
        encoder = PhysicsContext(task)
    ctx_dim = int(getattr(encoder, "context_dim", 0)) if encoder is not None else 0
    hidden = tuple(m["hidden"])
    world = CaDMWorldModel(task, context_dim=ctx_dim, ensemble_size=ens, probabilistic=m["probabilistic"],
                           hidden=hidden)
    if hasattr(encoder, "share_action_normalizer"):  # one set of action statistics for model and encoder (mod-3)
        encoder.share_action_normalizer(world.action_normalizer)
    modules: dict[str, nn.Module] = {"world_model": world}
    backward = None
    if spec.backward:
        backward = BackwardModel.from_forward(world)  # shares the input normalizers, as the original
        modules["backward_model"] = backward
    if encoder is not None:
        modules["encoder"] = encoder
    if spec.backward:
        mode = "future_backward"
    elif encoder is not None:
        mode = "future"
    else:
        mode = "one_step"
    loss = CaDMLoss(world, context_encoder=encoder, backward_model=backward, beta=float(m["beta"]), mode=mode)
    device = torch.device(cfg["device"])
    for module in (*modules.values(), loss):
        module.to(device)
    per_member = encoder is not None and int(getattr(encoder, "ensemble_size", 1)) > 1  # [B, E, ctx] contexts
    planner = build_planner(world, task, cfg["planner"], per_member_context=per_member, device=device)
    return MethodParts(modules=modules, loss=loss, world_model=world, encoder=encoder,
                       policy=make_policy(encoder, planner))


# The original code's model fitting (younggyoseo/CaDM): run_pets.py fits Vanilla DM / PE-TS on one sample per
# transition in batches of 32; run_cadm_pets.py fits CaDM on the M one-step samples of every (history, future) row
# in batches of 256 samples (the shared ``paper`` preset: batch_unit "sample", batch_size 256).
_BASELINE_PAPER = {"paper": {"protocol": {"batch_size": 32}}}
_ROW_ZERO = ("loss-1: the first step of every episode (empty history) is trained on; the original's row builder "
             "masked row 0 of every path (the `-0 == 0` bug)")
_STACKED = ("mod-5: Stacked DM is not in the released code (only an unused `use_stacking` flag of CaDM's graph "
            "builder), so its fitting is assumed to be CaDM's `fit`: 256 one-step samples, the M steps of each row "
            "with that row's stacked history")

for _spec in (
    MethodSpec("vanilla_dm", "Vanilla DM", build_context_model, config_defaults=_BASELINE_PAPER),
    MethodSpec("stacked_dm", "Stacked DM", build_context_model, encoder="stacked",
               fixed_departures=(_STACKED, _ROW_ZERO)),
    MethodSpec("pets", "PE-TS", build_context_model, ensemble_size=5, probabilistic=True,
               config_defaults=_BASELINE_PAPER),
    MethodSpec("cadm_vanilla", "Vanilla + CaDM", build_context_model, encoder="context", backward=True,
               fixed_departures=(_ROW_ZERO,)),
    MethodSpec("cadm_pets", "PE-TS + CaDM", build_context_model, ensemble_size=5, probabilistic=True,
               encoder="context", backward=True, fixed_departures=(_ROW_ZERO,)),
    # ours, not the paper's: Vanilla DM given the true, normalized physics; an upper bound for any learned context
    MethodSpec("oracle_dm", "Oracle DM (ours)", build_context_model, encoder="oracle",
               fixed_departures=("rec-11: not a method of the paper or of the original code (the oracle bound)",)),
):
    register_method(_spec)

from torchrl_cadm.training import methods_meta  # noqa: E402,F401  (registers grbal, rebal)
