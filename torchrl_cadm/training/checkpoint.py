"""Atomic, safe-to-open checkpoints of a training run: models, normalizers, optimizer, replay buffer, RNG states.

A checkpoint is one ``torch.save`` file written to a temporary file in the same directory and moved into
place with :func:`os.replace`, so a run killed at any moment leaves either the previous checkpoint or the
new one, never a truncated file. Normalizers are buffers of the models, so they travel in the models'
``state_dict``. The replay buffer is stored as its content (a nested dict of tensors) and re-extended on load.

Run directories travel between people, and a pickle can run code when it is opened. So a checkpoint holds only
what ``torch.load(..., weights_only=True)`` accepts (tensors, dicts, lists, tuples, strings, numbers, ``None``):
:func:`save_checkpoint` refuses anything else, naming where it is, and :func:`load_checkpoint` reads with
``weights_only=True`` and refuses a file that needs more (:class:`UnsafeCheckpointError`), without a fallback.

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
import pickle
import random
from collections import OrderedDict
from collections.abc import Mapping

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_cadm.training.run_dir import temp_file

CHECKPOINT_NAME = "checkpoint.pt"

_SCALARS = (str, int, float, bool, type(None))  # exact types: a subclass (an enum, np.float64) pickles as itself
_TORCH = (torch.Tensor, torch.nn.Parameter, torch.Size, torch.dtype, torch.device)


class UnsafeCheckpointError(ValueError):
    """A checkpoint file holds objects that only a full (code-running) unpickler can rebuild."""


class CorruptCheckpointError(ValueError):
    """A checkpoint file cannot be read: truncated, overwritten or not a checkpoint at all."""


def safe_state(obj, where: str = "state"):
    """``obj`` as the plain containers and tensors the ``weights_only`` loader accepts.

    NumPy scalars become Python numbers; mappings become dicts (a ``state_dict``'s ``OrderedDict`` stays one, with
    its version ``_metadata``); lists and tuples are walked.

    Raises:
        TypeError: naming the entry (e.g. ``state['extra']['history'][3]``) that is of any other type.
    """
    if type(obj) in _SCALARS or type(obj) in _TORCH:
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        items = {k: safe_state(v, f"{where}[{k!r}]") for k, v in obj.items()}
        if isinstance(obj, OrderedDict):
            items = OrderedDict(items)
            if hasattr(obj, "_metadata"):
                items._metadata = safe_state(obj._metadata, f"{where}._metadata")
        return items
    if isinstance(obj, (list, tuple)):
        items = [safe_state(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        return items if isinstance(obj, list) else tuple(items)
    raise TypeError(f"{where} is a {type(obj).__module__}.{type(obj).__qualname__}: a checkpoint holds only tensors, "
                    f"dicts, lists, tuples, strings, numbers and None, so that opening it cannot run code")


def save_checkpoint(path: str | os.PathLike, state: Mapping) -> None:
    """Write ``state`` to ``path`` atomically (temporary file in the same directory, then ``os.replace``).

    Args:
        path: destination file.
        state: tensors in plain containers (see :func:`safe_state`); anything else raises ``TypeError`` and
            leaves the previous checkpoint in place.
    """
    state = safe_state(dict(state))
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = temp_file(directory, suffix=".pt")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu", *,
                    mmap: bool = False) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint`, with the ``weights_only`` (no code) unpickler.

    Args:
        path: the checkpoint file.
        map_location: where its tensors go.
        mmap: map the file instead of reading it, so that tensors nobody touches (a replay buffer) stay on disk.

    Raises:
        FileNotFoundError: naming the path when there is no checkpoint.
        UnsafeCheckpointError: naming the path when the file holds anything but tensors and plain containers
            (not written by this package; opening it with a full unpickler could run code).
        CorruptCheckpointError: naming the path when the file cannot be read as a checkpoint (e.g. truncated).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path!r}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as err:
        if "WeightsUnpickler error" not in str(err):  # not a refused object: the pickle stream itself is broken
            raise _corrupt(path, err) from None
        reason = str(err).split("WeightsUnpickler error:")[-1].strip().split(". ")[0]
        raise UnsafeCheckpointError(
            f"refusing to open {path!r}: it holds objects other than tensors and plain containers ({reason}). "
            f"torchrl_cadm never writes such checkpoints, and unpickling one can run arbitrary code; it was not "
            f"loaded") from None
    except (RuntimeError, EOFError, OSError, ValueError) as err:
        raise _corrupt(path, err) from None


def _corrupt(path: str, err: BaseException) -> CorruptCheckpointError:
    first = (str(err).strip().splitlines() or [type(err).__name__])[0].split(". ")[0]
    return CorruptCheckpointError(f"cannot read {path!r}: not a complete checkpoint ({first}, "
                                  f"{os.path.getsize(path)} bytes); it was not loaded, and the run directory was left "
                                  "as it is")


def load_model_state(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Only the weights of a checkpoint: ``{"models": {name: state_dict}, "iteration": int}``.

    For code that uses a trained model (an encoder, the analysis), not the run's optimizer, buffer or RNGs: those
    stay unread on disk (the file is memory-mapped) and are dropped.

    Raises:
        FileNotFoundError, UnsafeCheckpointError: as :func:`load_checkpoint`.
        ValueError: the file has no ``models`` entry.
    """
    state = load_checkpoint(path, map_location, mmap=True)
    if not isinstance(state, Mapping) or "models" not in state:
        raise ValueError(f"{os.fspath(path)!r} is not a torchrl_cadm checkpoint (it has no 'models' entry)")
    return {"models": state["models"], "iteration": int(state.get("iteration", -1))}


def rng_state() -> dict:
    """The global RNG states (python ``random``, numpy, torch CPU and CUDA) as tensors and plain values."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    numpy_state = {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                   "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}
    state = {"python": random.getstate(), "numpy": numpy_state, "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping) -> None:
    """Restore the states saved by :func:`rng_state`."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def buffer_state(buffer) -> dict:
    """The content of a replay buffer as a nested dict of tensors (``None`` when empty) plus its length."""
    n = len(buffer)
    return {"length": n, "data": buffer[:].clone().to_dict() if n else None}


def load_buffer_state(buffer, state: Mapping) -> None:
    """Refill an *empty* replay buffer with the content saved by :func:`buffer_state`."""
    if len(buffer):
        raise ValueError(f"load_buffer_state needs an empty buffer, this one holds {len(buffer)} frames")
    if state["data"] is not None:
        buffer.extend(TensorDict(state["data"], batch_size=[state["length"]]))


def training_state(*, iteration: int, modules: Mapping[str, nn.Module], optimizer: torch.optim.Optimizer,
                   buffer=None, extra: Mapping | None = None) -> dict:
    """Everything needed to continue a run after ``iteration`` (pass to :func:`save_checkpoint`).

    Args:
        iteration: the last completed iteration.
        modules: named models (their normalizers are buffers, hence in their ``state_dict``).
        optimizer: the model optimizer.
        buffer: the replay buffer (``None``: a run without one, as PPO; the state has no ``"buffer"`` entry).
        extra: anything else to keep (results so far, counters).
    """
    state = {"iteration": iteration, "models": {name: m.state_dict() for name, m in modules.items()},
             "optimizer": optimizer.state_dict()}
    if buffer is not None:
        state["buffer"] = buffer_state(buffer)
    state.update(rng=rng_state(), extra=dict(extra or {}))
    return state


def restore_training_state(state: Mapping, *, modules: Mapping[str, nn.Module], optimizer: torch.optim.Optimizer,
                           buffer=None) -> dict:
    """Load what :func:`training_state` saved into fresh modules / optimizer / empty buffer; set the RNGs.

    ``buffer=None``: a run without a replay buffer (its checkpoint's ``"buffer"`` entry, if any, is not read).

    Returns:
        ``{"iteration": ..., "extra": ...}``.
    """
    missing = sorted(set(modules) - set(state["models"]))
    if missing:
        raise ValueError(f"checkpoint has no weights for {missing}; it holds {sorted(state['models'])}")
    for name, module in modules.items():
        module.load_state_dict(state["models"][name])
    optimizer.load_state_dict(state["optimizer"])
    if buffer is not None:
        load_buffer_state(buffer, state["buffer"])
    set_rng_state(state["rng"])
    return {"iteration": state["iteration"], "extra": state.get("extra", {})}
