"""The recipe configuration: its schema, the presets, and validation that fails before any work.

A recipe config is a nested dict (what hydra gives after ``OmegaConf.to_container``) with top-level keys
``task``, ``method``, ``seed``, ``device``, ``preset``, ``resume``, ``run_dir``, ``logger``, ``progress`` and
the groups ``protocol``, ``model`` and ``planner``. A ``None`` inside a group means "take the preset's value";
:func:`resolve_config` fills those in layers (preset, then the method's own defaults, then what the user set)
and :func:`validate_config` checks every value, raising a :class:`ValueError` that names the valid choices.

Presets:
    - ``paper``: the paper's protocol exactly (20 iterations of 10 episodes, iteration 0 with random actions,
      5 epochs per iteration, Adam 1e-3, horizon 30, random shooting with 1000 candidates for the
      classic tasks and CEM with 200 for MuJoCo, 10 evaluation episodes per corner after every iteration),
      with each method's model fitting as in its original code (``protocol.batch_unit``, ``batch_size``: 256
      one-step samples for CaDM and Stacked DM, 32 for Vanilla DM / PE-TS, GrBAL's and ReBAL's
      ``learning_to_adapt`` schedules; see :func:`structural_departures` for what no value can express).
    - ``cpu``: a scaled-down protocol that fits a 2-core CPU in minutes (smaller networks, fewer candidates,
      episodes and iterations, more epochs over the small data).
    - ``tiny``: seconds; for tests and smoke runs only.

Example:
    >>> cfg = resolve_config({"task": "pendulum", "method": "vanilla_dm", "preset": "tiny"})
    >>> cfg["planner"]["type"]
    'rs'
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping
from typing import Any

import torch

from torchrl_cadm.methods import get_method

PRESETS = ("paper", "cpu", "tiny")
LOGGERS = ("csv", "tensorboard", "wandb", "none")
PLANNER_TYPES = ("auto", "rs", "cem")
CLASSIC_TASKS = ("cartpole", "pendulum")

#: Every key a recipe config may hold; ``None`` in a group means "from the preset".
DEFAULTS: dict[str, Any] = {
    "task": "pendulum",
    "method": "cadm_pets",
    "seed": 0,
    "device": "cpu",
    "preset": "cpu",
    "resume": None,
    "run_dir": None,
    "logger": "csv",
    "progress": True,
    "threads": 1,  # torch.set_num_threads (None: torch's default); 1 is fastest for these sizes on a busy CPU
    "protocol": {
        "iterations": None,  # including iteration 0 (random actions)
        "episodes_per_iteration": None,
        "num_envs": None,  # collection envs stepped together
        "random_first_iteration": None,
        "epochs": None,
        "batch_size": None,  # units (batch_unit) per member per step
        "batch_unit": None,  # segment | sample | window | episode (torchrl_cadm.training.fit.BATCH_UNITS)
        "lr": None,
        "valid_fraction": None,
        "eval_episodes_per_corner": None,
        "eval_every": None,
        "eval_regimes": None,
        "eval_seed": None,  # fixed evaluation seed (the same episodes after every iteration)
        "max_episode_steps": None,  # None: the task's episode length
        "fit_precision": None,  # fp32 | bf16 | tf32 (torchrl_cadm.precision)
    },
    "model": {
        "hidden": None,
        "encoder_hidden": None,
        "context_dim": None,
        "history_length": None,  # K
        "future_length": None,  # M
        "beta": None,
        "ensemble_size": None,
        "probabilistic": None,
    },
    "planner": {
        "type": None,  # auto | rs | cem
        "candidates": None,
        "horizon": None,
        "particles": None,
        "elites": None,
        "cem_iterations": None,
        "compile": None,  # torch.compile the imagined trajectory (speed only)
        "alpha": None,
        "precision": None,  # fp32 | bf16 | tf32 (torchrl_cadm.precision)
    },
    # free-form, method-specific settings (e.g. GrBAL's inner learning rate); each method checks its own
    "options": {},
}

_PAPER = {
    "protocol": {
        "iterations": 20,
        "episodes_per_iteration": 10,
        "num_envs": 10,
        "random_first_iteration": True,
        "epochs": 5,
        "batch_size": 256,
        "batch_unit": "sample",  # the original's fit: one-step samples; GrBAL / ReBAL override it
        "lr": 1e-3,
        "valid_fraction": 0.1,
        "eval_episodes_per_corner": 10,
        "eval_every": 1,
        "eval_regimes": ["train", "moderate", "extreme"],
        "eval_seed": 12345,
        "max_episode_steps": None,
        "fit_precision": "fp32",
    },
    "model": {
        "hidden": [200, 200, 200, 200],
        "encoder_hidden": [256, 128, 64],
        "context_dim": 10,
        "history_length": 10,
        "future_length": 10,
        "beta": 0.5,
    },
    "planner": {"type": "auto", "horizon": 30, "elites": 50, "cem_iterations": 5, "alpha": 0.1, "compile": False,
                "precision": "fp32"},
}

# What ``cpu`` and ``tiny`` change relative to ``paper`` (everything else is the paper's value).
_SCALED = {
    "cpu": {
        "protocol": {
            "iterations": 6,
            "episodes_per_iteration": 4,
            "num_envs": 4,
            "epochs": 40,
            "batch_size": 64,
            "batch_unit": "segment",
            "eval_episodes_per_corner": 5,
        },
        "model": {"hidden": [64, 64, 64], "encoder_hidden": [64, 32]},
        "planner": {"candidates": 100, "horizon": 15, "elites": 20, "cem_iterations": 3, "particles_per_member": 1},
    },
    "tiny": {
        "protocol": {
            "iterations": 2,
            "episodes_per_iteration": 1,
            "num_envs": 1,
            "epochs": 1,
            "batch_size": 16,
            "batch_unit": "segment",
            "eval_episodes_per_corner": 1,
            "eval_regimes": ["train", "moderate"],
            "max_episode_steps": 20,
        },
        "model": {"hidden": [16, 16], "encoder_hidden": [16], "context_dim": 4, "history_length": 3,
                  "future_length": 3},
        "planner": {"candidates": 8, "horizon": 3, "elites": 4, "cem_iterations": 2, "particles_per_member": 1},
    },
}


# ``cpu`` on the MuJoCo / dm_control tasks (1000-step episodes), on top of ``_SCALED["cpu"]``: sized for one run
# (Vanilla DM, Vanilla + CaDM, oracle) in about 40 minutes of one core of the slow AVX2 machines (measured on
# HalfCheetah: 12-21 min, two runs side by side; see docs/recipes.md). It
# keeps what the paper's claim rests on (the 4x200 model, the 256-128-64 encoder, K = M = 10, beta = 0.5, the
# parameter sets, whole 1000-step episodes) and scales the data (5 iterations x 2 episodes), the fit, the planner
# (the ``cpu`` CEM: 100 candidates, horizon 15, 3 iterations) and the evaluation (1 episode per corner, after
# iterations 0, 2 and 4).
_SCALED_LONG_EPISODES = {
    "cpu": {
        "protocol": {"iterations": 5, "episodes_per_iteration": 2, "num_envs": 2, "epochs": 20,
                     "eval_episodes_per_corner": 1, "eval_every": 2},
        "model": {"hidden": _PAPER["model"]["hidden"], "encoder_hidden": _PAPER["model"]["encoder_hidden"]},
    },
}


def merge_config(base: dict, update: Mapping, *, skip_none: bool) -> dict:
    out = copy.deepcopy(base)
    for key, value in update.items():
        if skip_none and value is None:
            continue
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = merge_config(out[key], value, skip_none=skip_none)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _check_keys(cfg: Mapping, schema: Mapping, where: str = "") -> None:
    for key, value in cfg.items():
        if key not in schema:
            valid = ", ".join(sorted(schema))
            raise ValueError(f"unknown config key {where + str(key)!r}; valid keys{' in ' + where[:-1] if where else ''}: "
                             f"{valid}")
        if isinstance(schema[key], dict):
            if not schema[key]:  # free-form group
                if value is not None and not isinstance(value, Mapping):
                    raise ValueError(f"config key {where + key!r} must be a group (a mapping), got {value!r}")
                continue
            if not isinstance(value, Mapping):
                raise ValueError(f"config key {where + key!r} must be a group with keys {', '.join(schema[key])}")
            _check_keys(value, schema[key], where + key + ".")


def preset_values(preset: str, task: str, method: str) -> dict:
    """The values ``preset`` gives ``method`` on ``task`` (before the user's overrides).

    Args:
        preset: one of :data:`PRESETS`.
        task: a registered task name (decides random shooting vs CEM in the ``paper`` preset).
        method: a registered method name (its ensemble size, probabilistic flag and particles).
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    spec = get_method(method)
    values = merge_config(_PAPER, {"model": {"ensemble_size": spec.ensemble_size, "probabilistic": spec.probabilistic}},
                    skip_none=False)
    classic = task in CLASSIC_TASKS
    per_member = _paper_particles_per_member(spec)
    values["planner"].update(type="rs" if classic else "cem", candidates=1000 if classic else 200)
    if preset != "paper":
        scaled = copy.deepcopy(_SCALED[preset])
        per_member = scaled["planner"].pop("particles_per_member")
        values = merge_config(values, scaled, skip_none=False)
        if not classic and preset in _SCALED_LONG_EPISODES:
            values = merge_config(values, _SCALED_LONG_EPISODES[preset], skip_none=False)
    values["planner"]["particles"] = spec.ensemble_size * per_member if spec.probabilistic else 1
    values = merge_config(values, spec.config_defaults.get(preset, {}), skip_none=False)
    return values


def _paper_particles_per_member(spec) -> int:  # 20 particles over 5 members in the paper
    return 20 // spec.ensemble_size if spec.probabilistic else 1


def resolve_config(cfg: Mapping | None = None) -> dict:
    """Fill every ``None`` of ``cfg`` from its preset and method; check the keys and values.

    Args:
        cfg: a (possibly partial) recipe config; missing keys take :data:`DEFAULTS`.

    Returns:
        a complete, validated config (a new dict).

    Raises:
        ValueError: on an unknown key or a bad value, naming the valid choices.
    """
    cfg = dict(cfg or {})
    cfg.pop("hydra", None)
    _check_keys(cfg, DEFAULTS)
    user = merge_config(DEFAULTS, cfg, skip_none=False)
    for key, choices in (("preset", PRESETS), ("logger", LOGGERS)):
        if user[key] not in choices:
            raise ValueError(f"unknown {key} {user[key]!r}; valid {key}s: {', '.join(choices)}")
    _check_task_and_method(user["task"], user["method"])
    resolved = merge_config(user, preset_values(user["preset"], user["task"], user["method"]), skip_none=False)
    resolved = merge_config(resolved, {g: user[g] for g in ("protocol", "model", "planner", "options")}, skip_none=True)
    if resolved["planner"]["type"] == "auto":
        resolved["planner"]["type"] = "rs" if user["task"] in CLASSIC_TASKS else "cem"
    validate_config(resolved)
    return resolved


def _check_task_and_method(task: str, method: str) -> None:
    import torchrl_cadm.envs  # noqa: F401  (registers the tasks)
    from torchrl_cadm.envs.task import get_task
    get_task(task)
    get_method(method)


def _require(cond: bool, message: str) -> None:
    if not cond:
        raise ValueError(message)


def _positive_int(cfg: Mapping, group: str, key: str, minimum: int = 1) -> None:
    value = cfg[group][key]
    _require(isinstance(value, int) and not isinstance(value, bool) and value >= minimum,
             f"{group}.{key} must be an integer >= {minimum}, got {value!r}")


def validate_config(cfg: Mapping) -> None:
    """Check a resolved config; raise :class:`ValueError` naming the bad value and the valid choices.

    Every check runs before any env, model or file is made, so a bad value costs nothing.
    """
    from torchrl_cadm.envs import REGIMES
    from torchrl_cadm.envs.task import get_task

    task = get_task(cfg["task"])
    _require(isinstance(cfg["seed"], int) and cfg["seed"] >= 0, f"seed must be an integer >= 0, got {cfg['seed']!r}")
    check_device(cfg["device"])
    p, m, pl = cfg["protocol"], cfg["model"], cfg["planner"]
    for key in ("iterations", "episodes_per_iteration", "num_envs", "epochs", "batch_size", "eval_every"):
        _positive_int(cfg, "protocol", key)
    _positive_int(cfg, "protocol", "eval_episodes_per_corner", minimum=0)
    _positive_int(cfg, "protocol", "eval_seed", minimum=0)
    _require(p["num_envs"] <= p["episodes_per_iteration"],
             f"protocol.num_envs ({p['num_envs']}) must not exceed protocol.episodes_per_iteration "
             f"({p['episodes_per_iteration']})")
    _require(float(p["lr"]) > 0, f"protocol.lr must be > 0, got {p['lr']!r}")
    from torchrl_cadm.training.fit import BATCH_UNITS
    spec = get_method(cfg["method"])
    _require(p["batch_unit"] in BATCH_UNITS, f"unknown protocol.batch_unit {p['batch_unit']!r}; valid batch units: "
                                             f"{', '.join(BATCH_UNITS)}")
    _require(p["batch_unit"] in spec.batch_units, f"protocol.batch_unit {p['batch_unit']!r} does not fit method "
             f"{spec.name!r}; valid batch units for {spec.name}: {', '.join(spec.batch_units)}")
    _require(0.0 <= float(p["valid_fraction"]) < 1.0, f"protocol.valid_fraction must be in [0, 1), got "
             f"{p['valid_fraction']!r}")
    regimes = p["eval_regimes"]
    _require(isinstance(regimes, (list, tuple)) and all(r in REGIMES for r in regimes) and len(set(regimes)) == len(
        regimes), f"protocol.eval_regimes must be distinct regimes among {', '.join(REGIMES)}; got {regimes!r}")
    for key in ("history_length", "future_length", "context_dim", "ensemble_size"):
        _positive_int(cfg, "model", key)
    for key in ("hidden", "encoder_hidden"):
        _require(isinstance(m[key], (list, tuple)) and len(m[key]) > 0 and all(
            isinstance(h, int) and h > 0 for h in m[key]), f"model.{key} must be a non-empty list of positive "
                                                           f"integers, got {m[key]!r}")
    _require(float(m["beta"]) >= 0, f"model.beta must be >= 0, got {m['beta']!r}")
    if p["max_episode_steps"] is not None:
        _positive_int(cfg, "protocol", "max_episode_steps")
        _require(p["max_episode_steps"] <= task.episode_length, f"protocol.max_episode_steps "
                 f"({p['max_episode_steps']}) exceeds the episode length of {task.name} ({task.episode_length})")
    length = episode_length(cfg)
    for key in ("history_length", "future_length"):
        _require(m[key] <= length, f"model.{key} ({m[key]}) is larger than the episode of {task.name} "
                                   f"({length} steps)")
    _require(pl["type"] in PLANNER_TYPES, f"unknown planner.type {pl['type']!r}; valid types: "
                                          f"{', '.join(PLANNER_TYPES)}")
    _require(not (pl["type"] == "cem" and task.discrete), f"planner.type 'cem' needs continuous actions; "
                                                         f"{task.name} is discrete: use 'rs'")
    for key in ("candidates", "horizon", "particles", "cem_iterations"):
        _positive_int(cfg, "planner", key)
    _positive_int(cfg, "planner", "elites")
    _require(pl["particles"] % m["ensemble_size"] == 0, f"planner.particles ({pl['particles']}) must be a "
             f"multiple of model.ensemble_size ({m['ensemble_size']})")
    _require(pl["elites"] <= pl["candidates"], f"planner.elites ({pl['elites']}) must not exceed planner.candidates "
                                               f"({pl['candidates']})")
    _require(0.0 <= float(pl["alpha"]) < 1.0, f"planner.alpha must be in [0, 1), got {pl['alpha']!r}")
    _require(isinstance(pl["compile"], bool), f"planner.compile must be true or false, got {pl['compile']!r}")
    from torchrl_cadm.precision import check_precision

    for group, key in (("planner", "precision"), ("protocol", "fit_precision")):
        try:
            check_precision(cfg[group][key], cfg["device"])
        except ValueError as err:
            raise ValueError(f"{group}.{key}: {err}") from None
    _require(cfg["threads"] is None or (isinstance(cfg["threads"], int) and cfg["threads"] >= 1),
             f"threads must be null or an integer >= 1, got {cfg['threads']!r}")
    if cfg["logger"] in ("tensorboard", "wandb"):
        import importlib.util

        _require(importlib.util.find_spec(cfg["logger"]) is not None,
                 f"logger {cfg['logger']!r} is not installed (pip install {cfg['logger']}); valid loggers here: csv, "
                 f"none")
    if cfg["resume"] is not None:
        _require(os.path.isdir(str(cfg["resume"])), f"resume={cfg['resume']!r} is not a run directory")
    if spec.validate is not None:
        spec.validate(cfg)


def episode_length(cfg: Mapping) -> int:
    """The episode length of a resolved config: ``protocol.max_episode_steps`` or the task's own."""
    from torchrl_cadm.envs.task import episode_steps

    return episode_steps(cfg["task"], cfg["protocol"]["max_episode_steps"])


def check_device(device: str) -> None:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device {device!r} is not a torch device; valid examples: cpu, cuda, cuda:0") from err
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for but CUDA is not available here; use device=cpu")


def paper_departures(cfg: Mapping) -> list[str]:
    """The ``group.key`` values of ``cfg`` that differ from the ``paper`` preset (for the run's output).

    Example:
        >>> paper_departures(resolve_config({"task": "pendulum", "method": "vanilla_dm", "preset": "paper"}))
        []
    """
    paper = merge_config(dict(cfg), preset_values("paper", cfg["task"], cfg["method"]), skip_none=False)
    if paper["planner"]["type"] == "auto":
        paper["planner"]["type"] = "rs" if cfg["task"] in CLASSIC_TASKS else "cem"
    out = []
    for group in ("protocol", "model", "planner", "options"):
        for key, value in (cfg.get(group) or {}).items():
            ref = (paper.get(group) or {}).get(key)
            if group == "planner" and key in ("elites", "cem_iterations", "alpha") and cfg["planner"]["type"] == "rs":
                continue  # unused by random shooting
            if group == "planner" and key == "compile":
                continue  # speed only: the same planner
            if _norm(value) != _norm(ref):
                out.append(f"{group}.{key}={value} (paper: {'the task default' if ref is None else ref})")
    return out


#: Differences of every method's model fitting from its original code that no config value expresses
#: (``"<docs/fidelity.md id>: <what differs>"``); each method adds its own (``MethodSpec.fixed_departures``).
COMMON_FIT_DEPARTURES = (
    "data-1: held out: 10% of whole episodes, redrawn over the whole buffer at every fit (CaDM / PETS code: 10% of "
    "rows / transitions, at most 5000, redrawn at every fit; learning_to_adapt: 10% of each new batch's paths, "
    "kept across iterations)",
    "data-2: no early stopping: every one of protocol.epochs runs (the originals stop when a rolling average of "
    "the held-out loss rises; inert for CaDM, and learning_to_adapt also stops at the last epoch)",
    "data-4: every stored step is a transition, the last step of each episode included (the originals pair "
    "consecutive stored observations, so the last step of every path, for CartPole the failing one, is never a "
    "target)",
)


def structural_departures(method: str) -> list[str]:
    """What differs between ``preset=paper`` and ``method``'s original code that no config value can express.

    :func:`paper_departures` lists a config's values that differ from the ``paper`` preset (``[]`` for the
    preset itself); this lists the fixed, structural differences of the model fitting that remain even then
    (shared ones, then the method's own :attr:`~torchrl_cadm.methods.MethodSpec.fixed_departures`),
    each prefixed by its row id in ``docs/fidelity.md``. The other deliberate departures (envs, planners,
    models) are rows of ``docs/fidelity.md`` too and hold for every preset.

    Example:
        >>> [d.split(":")[0] for d in structural_departures("cadm_vanilla")]
        ['data-1', 'data-2', 'data-4', 'loss-1']
    """
    return [*COMMON_FIT_DEPARTURES, *get_method(method).fixed_departures]


def _norm(value):
    return list(value) if isinstance(value, tuple) else value
