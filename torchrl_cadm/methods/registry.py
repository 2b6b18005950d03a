"""The method registry: a name chooses the encoder, dynamics model, loss and planner of a run.

A :class:`MethodSpec` builds :class:`MethodParts` for a task and a resolved config: the named modules
(checkpointed and optimized together), the loss module given to ``fit_model``, the world model the planner
drives, and the policy (context encoder, then planner). Other methods register their own ``build`` with
:func:`register_method`; a build may return any loss module with ``loss_*`` outputs and any model the planners
accept (see ``planners/model_api.py``).

Example:
    >>> from torchrl_cadm.methods import get_method, method_names
    >>> sorted(method_names())[:2]
    ['cadm_pets', 'cadm_vanilla']
    >>> get_method("pets").label
    'PE-TS'
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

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
        env_transforms: ``None`` or a callable returning fresh transforms to append to every env the recipe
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
        encoder: ``"context"`` (CaDM), ``"stacked"`` (Stacked DM), ``"oracle"`` (the true physics,
            :class:`~torchrl_cadm.modules.PhysicsContext`) or ``None``.
        backward: whether the loss has CaDM's backward terms.
        config_defaults: per-preset config values of a method registered from outside the package
            (``{preset: {group: {key: value}}}``, applied after the shared layers); the shipped methods keep theirs in
            ``torchrl_cadm/conf/method/`` and ``conf/method_preset/``.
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
