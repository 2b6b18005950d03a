"""Atomic checkpoints of a training run: models, normalizers, optimizer, replay buffer, RNG states, iteration.

A checkpoint is one ``torch.save`` file written to a temporary file in the same directory and moved into
place with :func:`os.replace`, so a run killed at any moment leaves either the previous checkpoint or the
new one, never a truncated file. Normalizers are buffers of the models, so they travel in the models'
``state_dict``. The replay buffer is stored as its content (a flat tensordict) and re-extended on load.

Example:
    >>> import tempfile, torch
    >>> net = torch.nn.Linear(2, 2)
    >>> path = os.path.join(tempfile.mkdtemp(), "checkpoint.pt")
    >>> save_checkpoint(path, {"iteration": 3, "models": {"net": net.state_dict()}})
    >>> load_checkpoint(path)["iteration"]
    3
"""

from __future__ import annotations

import os
import random
import tempfile
from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

CHECKPOINT_NAME = "checkpoint.pt"


def save_checkpoint(path: str | os.PathLike, state: Mapping) -> None:
    """Write ``state`` to ``path`` atomically (temporary file in the same directory, then ``os.replace``).

    Args:
        path: destination file.
        state: anything ``torch.save`` can write.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".pt", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(dict(state), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises:
        FileNotFoundError: naming the path when there is no checkpoint.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path!r}")
    return torch.load(path, map_location=map_location, weights_only=False)


def rng_state() -> dict:
    """The global RNG states (python ``random``, numpy, torch CPU and CUDA)."""
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping) -> None:
    """Restore the states saved by :func:`rng_state`."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def buffer_state(buffer) -> dict:
    """The content of a replay buffer as a flat tensordict (``None`` when empty) plus its length."""
    n = len(buffer)
    return {"length": n, "data": buffer[:].clone() if n else None}


def load_buffer_state(buffer, state: Mapping) -> None:
    """Refill an *empty* replay buffer with the content saved by :func:`buffer_state`."""
    if len(buffer):
        raise ValueError(f"load_buffer_state needs an empty buffer, this one holds {len(buffer)} frames")
    if state["data"] is not None:
        buffer.extend(state["data"])


def training_state(*, iteration: int, modules: Mapping[str, nn.Module], optimizer: torch.optim.Optimizer,
                   buffer, extra: Mapping | None = None) -> dict:
    """Everything needed to continue a run after ``iteration`` (pass to :func:`save_checkpoint`).

    Args:
        iteration: the last completed iteration.
        modules: named models (their normalizers are buffers, hence in their ``state_dict``).
        optimizer: the model optimizer.
        buffer: the replay buffer.
        extra: anything else to keep (results so far, counters).
    """
    return {
        "iteration": iteration,
        "models": {name: m.state_dict() for name, m in modules.items()},
        "optimizer": optimizer.state_dict(),
        "buffer": buffer_state(buffer),
        "rng": rng_state(),
        "extra": dict(extra or {}),
    }


def restore_training_state(state: Mapping, *, modules: Mapping[str, nn.Module], optimizer: torch.optim.Optimizer,
                           buffer) -> dict:
    """Load what :func:`training_state` saved into fresh modules / optimizer / empty buffer; set the RNGs.

    Returns:
        ``{"iteration": ..., "extra": ...}``.
    """
    missing = sorted(set(modules) - set(state["models"]))
    if missing:
        raise ValueError(f"checkpoint has no weights for {missing}; it holds {sorted(state['models'])}")
    for name, module in modules.items():
        module.load_state_dict(state["models"][name])
    optimizer.load_state_dict(state["optimizer"])
    load_buffer_state(buffer, state["buffer"])
    set_rng_state(state["rng"])
    return {"iteration": state["iteration"], "extra": state.get("extra", {})}
