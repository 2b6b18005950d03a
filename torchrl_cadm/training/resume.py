"""What a resumed run may change: the checks of ``resume=<run dir>`` and the config it continues with.

A resume continues the saved config of its run directory. Only the run kind's ``resumable`` keys (e.g.
``protocol.iterations``, ``progress``, ``logger``) may be given new values; any other value given explicitly must be
the run's, and a recipe resumes only its own method's runs.

Example:
    >>> recipe_of({"method": "cadm_vanilla", "protocol": {}})
    'recipes/cadm_vanilla.py'
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping

from torchrl_cadm.training import run_dir as rd
from torchrl_cadm.training.run_kind import RunKind


def _get(cfg: Mapping, dotted: str):
    value = cfg
    for key in dotted.split("."):
        value = value.get(key) if isinstance(value, Mapping) else None
    return value


def _set(cfg: dict, dotted: str, value) -> None:
    *groups, last = dotted.split(".")
    for key in groups:
        cfg = cfg[key]
    cfg[last] = value


def _plain(value):
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def explicit_keys(cfg: Mapping, prefix: str = "") -> set[str]:
    """The dotted keys of the values a (nested) config dict gives: what a Python caller set explicitly.

    Example:
        >>> sorted(explicit_keys({"resume": "runs/x", "protocol": {"iterations": 5}, "model": {}}))
        ['model', 'protocol.iterations', 'resume']
    """
    keys = set()
    for key, value in cfg.items():
        if isinstance(value, Mapping) and value:
            keys |= explicit_keys(value, f"{prefix}{key}.")
        else:
            keys.add(f"{prefix}{key}")
    return keys


def recipe_of(saved: Mapping) -> str:
    """The recipe script that runs (and resumes) a saved config: ``recipes/ppo.py`` for a PPO config (it has an
    ``env`` group), else ``recipes/<method>.py``."""
    return "recipes/ppo.py" if "env" in saved else f"recipes/{saved.get('method')}.py"


def check_resume(saved: Mapping, given: Mapping, explicit: set[str], kind: RunKind, *,
                 recipe_method: str | None = None) -> None:
    """Refuse a resume that cannot honour what it was given.

    Args:
        saved: the run directory's saved config.
        given: the config of the resume (``resume=<run dir>`` and whatever else).
        explicit: the dotted keys ``given`` sets explicitly (the command line's overrides, or the keys of a Python
            dict); only these are checked.
        kind: the kind of run resuming it (its ``resumable`` keys may change).
        recipe_method: the method of the model-based recipe resuming it (``None``: any of the kind's).

    Raises:
        ValueError: the run is another recipe's (naming the recipe that resumes it), or an explicit value other
            than ``resume``, the ``kind.resumable`` keys and ``run_dir`` equal to the run directory differs from
            the run's (also once resolved against the run's config: ``planner.type=auto`` is the ``rs`` it chose).

    Example:
        >>> from torchrl_cadm.training.harness import MODEL_BASED
        >>> check_resume({"method": "cadm_vanilla", "protocol": {}, "seed": 0}, {"resume": "runs/x", "seed": 3},
        ...              {"resume", "seed"}, MODEL_BASED)
        Traceback (most recent call last):
        ...
        ValueError: resume=runs/x cannot change seed (the run has 0, given 3); a resumed run may change only ...
    """
    where = given["resume"]
    recipe = recipe_of(saved)
    if not kind.owns(saved) or (recipe_method is not None and saved.get("method") != recipe_method):
        raise ValueError(f"{where} is a {saved.get('method')} run; resume it with {recipe}")
    changed = []
    for key in sorted(explicit):
        value = _plain(_get(given, key))
        if key == "resume" or key in kind.resumable or value is None:
            continue
        if key == "run_dir":
            if os.path.abspath(str(value)) != os.path.abspath(str(where)):
                changed.append((key, where, value))
            continue
        before = _plain(_get(saved, key))
        if value == before or _resolves_to(saved, key, value, kind) == before:
            continue
        changed.append((key, before, value))
    if changed:
        what = ", ".join(f"{key} (the run has {before!r}, given {value!r})" for key, before, value in changed)
        raise ValueError(f"resume={where} cannot change {what}; a resumed run may change only "
                         f"{', '.join(kind.resumable)}")


def _resolves_to(saved: Mapping, key: str, value, kind: RunKind):
    """What ``key`` becomes when the saved config, given ``value`` there, is resolved (``None`` if it cannot be)."""
    trial = copy.deepcopy(dict(saved))
    try:
        _set(trial, key, value)
        return _plain(_get(kind.resolve({**trial, "resume": None}), key))
    except (ValueError, KeyError, TypeError):
        return None


def _check_not_shorter(where, kind: RunKind, key: str, value) -> None:
    """A resume may make a run longer, not shorter than what it has already run."""
    results = rd.read_json(os.path.join(str(where), rd.RESULTS_NAME)) if key == kind.length_key else None
    if results is not None and isinstance(value, int) and value < kind.done(results):
        raise ValueError(f"resume={where} has run {kind.done(results)} already ({key}); {key}={value} would end it "
                         f"before that: give at least {kind.done(results)}")


def resume_config(cfg: Mapping, kind: RunKind, *, explicit: set[str] | None = None,
                  recipe_method: str | None = None) -> dict:
    """The saved config of the run ``cfg["resume"]``, with the ``kind.resumable`` values ``cfg`` gives, resolved.

    Args:
        cfg: the config of the resume.
        kind: the kind of run.
        explicit: the dotted keys ``cfg`` sets explicitly (default: every key of ``cfg``; see :func:`check_resume`).
        recipe_method: the method of the recipe resuming it.

    Raises:
        ValueError: when ``cfg["resume"]`` is not a run directory, or the resume cannot honour ``cfg``
            (:func:`check_resume`).
    """
    try:
        saved = rd.load_config(str(cfg["resume"]))
    except FileNotFoundError as err:
        raise ValueError(f"resume={cfg['resume']!r}: {err}") from None
    explicit = explicit_keys(cfg) if explicit is None else set(explicit)
    check_resume(saved, cfg, explicit, kind, recipe_method=recipe_method)
    for key in kind.resumable:  # only what was given: a command line's config holds every key, at its defaults
        value = _get(cfg, key)
        if value is not None and any(key == k or key.startswith(k + ".") for k in explicit):
            _check_not_shorter(cfg["resume"], kind, key, value)
            _set(saved, key, value)
    saved["resume"] = None
    saved["run_dir"] = os.path.abspath(str(cfg["resume"]))
    return kind.resolve(saved)
