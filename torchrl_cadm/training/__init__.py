"""Training: collection, model fitting, evaluation, the run harness of the recipes, checkpoints, run directories.

Example:
    >>> from torchrl_cadm.training import resolve_config
    >>> resolve_config({"task": "cartpole", "method": "cadm_vanilla", "preset": "tiny"})["planner"]["type"]
    'rs'
"""

from torchrl_cadm.training.checkpoint import UnsafeCheckpointError, load_checkpoint, load_model_state, save_checkpoint
from torchrl_cadm.training.config import (
    PRESETS,
    paper_departures,
    resolve_config,
    structural_departures,
    validate_config,
)
from torchrl_cadm.training.evaluate import evaluate, make_eval_env, run_episodes
from torchrl_cadm.training.fit import BATCH_UNITS, FitResult, fit_model
from torchrl_cadm.training.collection import collect
from torchrl_cadm.training.report import format_table, summarize_run

__all__ = [
    "BATCH_UNITS",
    "FitResult",
    "UnsafeCheckpointError",
    "PRESETS",
    "collect",
    "evaluate",
    "fit_model",
    "format_table",
    "load_checkpoint",
    "load_model_state",
    "make_eval_env",
    "paper_departures",
    "resolve_config",
    "run_episodes",
    "save_checkpoint",
    "structural_departures",
    "summarize_run",
    "validate_config",
]
