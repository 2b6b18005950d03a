"""The model-based meta-RL baselines of the paper's Table 1 as registered methods: ``grbal`` and ``rebal``.

Both are the methods of Nagabandi et al. (ICLR 2019), run in the same loop, protocol and evaluation as the
CaDM methods (:mod:`torchrl_cadm.methods.context_models`); only the model, the loss and the module in front of
the planner change:

- ``grbal``: :class:`~torchrl_cadm.modules.grbal.GrBALDynamics` meta-trained with
  :class:`~torchrl_cadm.objectives.grbal_loss.GrBALLoss` on ``[B, M]`` segments (the inner step on the
  ``M`` transitions before each segment, rebuilt from its stored history, so ``model.history_length >=
  model.future_length = M``, the adaptation batch). ``preset=paper`` fits as ``learning_to_adapt``:
  ``protocol.batch_unit="window"`` (10 random ``2M`` windows per meta-step, ``N / (2M * 10)`` meta-steps per
  epoch, 100 epochs). Policy: ``TensorDictSequential(GrBALHistoryPacker, planner)``; the planner adapts each
  env's weights from its last ``M`` real transitions every step.
- ``rebal``: :class:`~torchrl_cadm.modules.rebal.ReBALDynamics` (an LSTM) trained with
  :class:`~torchrl_cadm.objectives.rebal_loss.ReBALLoss`: with ``protocol.batch_unit="episode"``
  (``preset=paper``, as ``learning_to_adapt``) on batches of 10 whole episodes from a zero state, one update
  per batch, 50 epochs; with ``"segment"`` (``cpu``, ``tiny``) on ``[B, T]`` segments (``T =
  model.future_length``) that start anywhere in an episode, from a zero state, the first ``options.burn_in``
  steps only warming the state up. Policy: ``TensorDictSequential(ReBALStateTracker, planner)``; every env
  gets the tracker's recurrent-state primer.

Method-specific settings live in the ``options`` group (``python recipes/grbal.py options.inner_lr=0.01``);
:data:`GRBAL_OPTIONS` / :data:`REBAL_OPTIONS` list them with their checks; their values are in
``torchrl_cadm/conf/method/{grbal,rebal}.yaml`` and, per preset, ``conf/method_preset/`` (see ``docs/recipes.md``
for why each was chosen).

Example:
    >>> from torchrl_cadm.training import resolve_config
    >>> cfg = resolve_config({"task": "pendulum", "method": "grbal", "preset": "cpu"})
    >>> cfg["options"]["inner_lr"], cfg["model"]["history_length"], cfg["model"]["future_length"]
    (0.03, 16, 16)
    >>> resolve_config({"task": "pendulum", "method": "rebal", "options": {"burn_in": -1}})
    Traceback (most recent call last):
    ...
    ValueError: options.burn_in must be an integer >= 0, got -1
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
from tensordict.nn import TensorDictSequential

from torchrl_cadm.envs.task import episode_steps
from torchrl_cadm.methods.planning import build_planner
from torchrl_cadm.methods.registry import MethodParts, MethodSpec, register_method
from torchrl_cadm.modules.grbal import GrBALDynamics, GrBALHistoryPacker
from torchrl_cadm.modules.rebal import ReBALDynamics, ReBALStateTracker
from torchrl_cadm.objectives.grbal_loss import GrBALLoss
from torchrl_cadm.objectives.rebal_loss import ReBALLoss

__all__ = ["GRBAL_DEPARTURES", "GRBAL_OPTIONS", "REBAL_DEPARTURES", "REBAL_OPTIONS",
           "build_grbal", "build_rebal"]


def _int_at_least(minimum: int) -> Callable[[str, object], None]:
    def check(name: str, value) -> None:
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= minimum):
            raise ValueError(f"options.{name} must be an integer >= {minimum}, got {value!r}")

    return check


def _positive_float(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"options.{name} must be a number > 0, got {value!r}")


def _boolean(name: str, value) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"options.{name} must be true or false, got {value!r}")


def _one_of(*choices: str) -> Callable[[str, object], None]:
    def check(name: str, value) -> None:
        if value not in choices:
            raise ValueError(f"unknown options.{name} {value!r}; valid choices: {', '.join(choices)}")

    return check


#: GrBAL's options and their checks.
GRBAL_OPTIONS = {
    "inner_lr": _positive_float,  # SGD step size of the adaptation (meta-training and test time)
    "inner_steps": _int_at_least(1),  # SGD steps per adaptation
    "first_order": _boolean,  # first-order MAML (no gradient through the inner step)
    "activation": _one_of("relu", "tanh", "swish"),
}
#: ReBAL's options and their checks.
REBAL_OPTIONS = {
    "hidden_size": _int_at_least(1),  # LSTM units
    "bptt_length": _int_at_least(1),  # truncated-BPTT chunk (steps)
    "burn_in": _int_at_least(0),  # leading steps of each training segment left out of the loss
}

def _check_options(cfg: Mapping, checks: Mapping[str, Callable]) -> None:
    options = cfg["options"] or {}
    for name in options:
        if name not in checks:
            raise ValueError(f"unknown option options.{name} for method {cfg['method']!r}; valid options: "
                             f"{', '.join(sorted(checks))}")
    for name, check in checks.items():
        if name not in options:
            raise ValueError(f"method {cfg['method']!r} needs options.{name} (no preset value)")
        check(name, options[name])


def validate_grbal(cfg: Mapping) -> None:
    """Check ``grbal``'s options and that the env history holds the ``M`` adaptation transitions."""
    _check_options(cfg, GRBAL_OPTIONS)
    m = cfg["model"]
    if m["history_length"] < m["future_length"]:
        raise ValueError(f"grbal adapts on the M = model.future_length ({m['future_length']}) transitions rebuilt "
                         f"from the env history: model.history_length ({m['history_length']}) must be >= it")
    steps = episode_steps(cfg["task"], cfg["protocol"]["max_episode_steps"])
    if cfg["protocol"]["batch_unit"] == "window" and steps < 2 * m["future_length"]:
        raise ValueError(f"protocol.batch_unit 'window' draws 2M = {2 * m['future_length']}-step windows; the "
                         f"episodes of {cfg['task']} have {steps} steps (use batch_unit 'segment')")


def validate_rebal(cfg: Mapping) -> None:
    """Check ``rebal``'s options (``burn_in`` shorter than the training segment or episode)."""
    _check_options(cfg, REBAL_OPTIONS)
    burn_in = cfg["options"]["burn_in"]
    if cfg["protocol"]["batch_unit"] == "episode":
        length = episode_steps(cfg["task"], cfg["protocol"]["max_episode_steps"])
        what = f"episode ({cfg['task']}: {length} steps)"
    else:
        length, what = cfg["model"]["future_length"], f"segment model.future_length ({cfg['model']['future_length']})"
    if burn_in >= length:
        raise ValueError(f"options.burn_in ({burn_in}) must be smaller than the training {what}")


def _finish(modules: dict, loss, world_model, front, cfg: Mapping, task, **extra) -> MethodParts:
    """Move everything to the device; policy = ``TensorDictSequential(front, planner)``."""
    device = torch.device(cfg["device"])
    for module in (*modules.values(), loss, front):
        module.to(device)
    planner = build_planner(world_model, task, cfg["planner"], device=device)
    return MethodParts(modules=modules, loss=loss, world_model=world_model, encoder=front,
                       policy=TensorDictSequential(front, planner), **extra)


def build_grbal(spec: MethodSpec, task, cfg: Mapping) -> MethodParts:
    """GrBAL: meta-trained MLP + MAML loss; the history packer before the planner.

    Args:
        spec: the ``grbal`` spec.
        task: the task.
        cfg: a resolved config (``model.hidden``, ``model.history_length`` = K, ``model.future_length`` = M,
            ``options``).
    """
    m, o = cfg["model"], cfg["options"]
    model = GrBALDynamics(task, hidden=tuple(m["hidden"]), activation=o["activation"], inner_lr=float(o["inner_lr"]),
                          inner_steps=int(o["inner_steps"]), adapt_batch=m["future_length"],
                          history_length=m["history_length"])
    loss = GrBALLoss(model, first_order=bool(o["first_order"]))
    return _finish({"world_model": model}, loss, model, GrBALHistoryPacker(model), cfg, task)


def build_rebal(spec: MethodSpec, task, cfg: Mapping) -> MethodParts:
    """ReBAL: LSTM dynamics + truncated-BPTT loss; the state tracker before the planner and its primer on the envs.

    Args:
        spec: the ``rebal`` spec.
        task: the task.
        cfg: a resolved config (``model.future_length`` = training segment length, ``options``).
    """
    o = cfg["options"]
    model = ReBALDynamics(task, hidden_size=int(o["hidden_size"]))
    loss = ReBALLoss(model, bptt_length=int(o["bptt_length"]), burn_in=int(o["burn_in"]))
    tracker = ReBALStateTracker(model)
    # the tracker's state (its group, e.g. "rebal", and the "context" copy) is recomputed at test time and
    # the loss starts from zeros: the buffer does not keep it
    state = {(k,) if isinstance(k, str) else tuple(k[:1]) for k in (model.key("hidden"), model.key("cell"))}
    exclude = (*state, *(("next", *k) for k in state), "context")
    return _finish({"world_model": model}, loss, model, tracker, cfg, task,
                   env_transforms=lambda: [tracker.make_tensordict_primer()], exclude_keys=exclude)


#: What no config value of ``grbal`` expresses (see ``docs/fidelity.md``).
GRBAL_DEPARTURES = (
    "grbal-2: the inner step's M transitions are rebuilt from the history stored with the window's middle step "
    "(s_{t-j} = s_t minus the summed deltas), not read from the stored path: equal up to float rounding",
    "grbal-4: normalizers refit on all stored data at every fit (learning_to_adapt: on the newest batch only, "
    "older data kept normalized with the statistics of its own iteration)",
    "data-5: windows drawn uniformly over the full 2M windows of all train episodes, an episode's last transition "
    "included (learning_to_adapt: a random path, then an offset that never reaches the path's last transition; "
    "the same distribution for equal-length paths); the held-out loss averages the disjoint windows tiling each "
    "held-out episode (learning_to_adapt: N_valid / (2M * 10) random batches of 10 windows)",
)
#: What no config value of ``rebal`` expresses.
REBAL_DEPARTURES = (
    "rebal-4: normalizers refit on all stored data at every fit (learning_to_adapt: on the newest batch only)",
    "data-6: train paths reshuffled into new batches of 10 every epoch (learning_to_adapt's tf.data "
    "`batch(10).shuffle()` keeps the same groups of 10 consecutive paths and shuffles their order); episodes "
    "shorter than the longest are masked at the tail and the loss is the mean over every valid step of the batch "
    "(learning_to_adapt: the mean of per-chunk means, the same when all paths are as long, a multiple of 100 steps)",
)

register_method(MethodSpec("grbal", "GrBAL", build_grbal, validate=validate_grbal,
                           batch_units=("segment", "window"), fixed_departures=GRBAL_DEPARTURES))
register_method(MethodSpec("rebal", "ReBAL", build_rebal, validate=validate_rebal,
                           batch_units=("segment", "episode"), fixed_departures=REBAL_DEPARTURES))
