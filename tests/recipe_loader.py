"""Run the recipe scripts of ``recipes/`` from the tests (they are scripts, not a package).

``train(cfg)`` runs the model-based recipe of ``cfg["method"]`` (for ``resume=<run dir>``: of the saved run's
method), ``train_ppo(cfg)`` the PPO recipe, each through the recipe's own ``main(cfg, ...)``: the tests exercise
what ``python recipes/<method>.py`` runs.
"""

import importlib.util
from pathlib import Path

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
#: the recipe a config without a method runs (the default method of the config)
DEFAULT_METHOD = "cadm_pets"
_LOADED = {}


def load_recipe(name: str):
    """The module ``recipes/<name>.py`` (loaded once)."""
    if name not in _LOADED:
        spec = importlib.util.spec_from_file_location(f"recipe_{name}", RECIPES / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        _LOADED[name] = module
    return _LOADED[name]


def recipe_for(cfg) -> str:
    """The model-based recipe that runs ``cfg``: its method's, the saved run's for a resume, or the default
    (which then refuses what is not its own)."""
    method = cfg.get("method")
    if cfg.get("resume") and not method:
        from torchrl_cadm.training.run_dir import load_config

        try:
            method = load_config(str(cfg["resume"])).get("method")
        except FileNotFoundError:
            method = None
    return method if method and method != "ppo" and (RECIPES / f"{method}.py").is_file() else DEFAULT_METHOD


def train(cfg=None, **kwargs) -> dict:
    """``recipes/<method>.py``'s ``main(cfg, **kwargs)`` (see :func:`recipe_for`)."""
    cfg = dict(cfg or {})
    return load_recipe(recipe_for(cfg)).main(cfg, **kwargs)


def train_ppo(cfg=None, **kwargs) -> dict:
    """``recipes/ppo.py``'s ``main(cfg, **kwargs)``."""
    return load_recipe("ppo").main(cfg, **kwargs)


def record_builds(monkeypatch, method: str) -> list:
    """Make ``recipes/<method>.py``'s ``build`` and ``make_env`` record their calls (and still work); returns the
    list they append to: a check that fails before any work leaves it empty."""
    recipe = load_recipe(method)
    made = []
    for name in ("build", "make_env"):
        real = getattr(recipe, name)

        def recorded(*args, _real=real, _name=name, **kwargs):
            made.append(_name)
            return _real(*args, **kwargs)

        monkeypatch.setattr(recipe, name, recorded)
    return made
