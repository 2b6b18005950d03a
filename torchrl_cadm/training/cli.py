"""The command-line entry shared by every recipe script (``recipes/<method>.py``): hydra in, :func:`train` out.

Each recipe is a few lines: ``main = hydra_main("cadm_pets", __file__)``. The config is
``recipes/config/<method>.yaml`` (which includes ``common.yaml``); every key can be overridden on the
command line (``task=cartpole seed=3 preset=paper planner.candidates=500``), hydra multirun works
(``-m seed=0,1,2``). A bad value stops the run before any work with a one-line message (exit code 2);
Ctrl-C stops it after saving (exit code 130).

Example:
    >>> main = hydra_main("vanilla_dm", "recipes/vanilla_dm.py")   # doctest: +SKIP
    >>> main()                                                       # doctest: +SKIP
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

EXIT_BAD_CONFIG = 2
EXIT_INTERRUPTED = 130


def run_config(cfg, train_fn: Callable[[dict], dict] | None = None) -> dict:
    """Run a training loop on a hydra / OmegaConf / dict config; exit cleanly on errors.

    Args:
        cfg: the config.
        train_fn: the loop, taking the config as a plain dict and returning a summary with a ``"status"``
            (default: the model-based :func:`~torchrl_cadm.training.loop.train`).

    Raises:
        SystemExit: code 2 on a bad config value (message on stderr), 130 after Ctrl-C.
    """
    from omegaconf import DictConfig, OmegaConf

    if train_fn is None:
        from torchrl_cadm.training.loop import train as train_fn

    if isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    try:
        out = train_fn(cfg)
    except ValueError as err:
        print(f"[torchrl_cadm] config error: {err}", file=sys.stderr, flush=True)
        raise SystemExit(EXIT_BAD_CONFIG) from None
    if out["status"] == "interrupted":
        raise SystemExit(EXIT_INTERRUPTED)
    return out


def hydra_main(config_name: str, script_file: str,
               train_fn: Callable[[dict], dict] | None = None) -> Callable[[], None]:
    """A ``main()`` for a recipe script reading ``<script dir>/config/<config_name>.yaml`` with hydra.

    Args:
        config_name: the config (the method's name).
        script_file: the recipe's ``__file__`` (locates ``config/``).
        train_fn: the training loop (see :func:`run_config`; default: the model-based loop).
    """
    import hydra

    config_path = os.path.join(os.path.dirname(os.path.abspath(script_file)), "config")

    @hydra.main(config_path=config_path, config_name=config_name, version_base="1.3")
    def main(cfg) -> None:
        run_config(cfg, train_fn)

    return main
