"""Run metadata recorded in every results file: command, git commit, date, machine, wall time."""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import subprocess
import time
from collections.abc import Mapping, Sequence

import torch


def _git(*args: str) -> str | None:
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        out = subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


_VECTOR_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def cpu_info() -> dict:
    """The CPU model and which of its vector extensions matter for matmul speed (AVX2 / AVX-512 / AMX).

    Machines of one kind differ up to 10x in fp32 matmul throughput (and 25x more in bf16 without AMX), so
    every results file records this. Read from ``/proc/cpuinfo`` (Linux); ``None`` entries elsewhere.

    Example:
        >>> sorted(cpu_info())
        ['cpu_model', 'cpu_vector_extensions']
    """
    model, flags = None, None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and model is None:
                    model = value.strip()
                elif key == "flags" and flags is None:
                    flags = set(value.split())
                if model is not None and flags is not None:
                    break
    except OSError:
        pass
    if model is None:
        model = platform.processor() or None
    return {"cpu_model": model,
            "cpu_vector_extensions": None if flags is None else [f for f in _VECTOR_FLAGS if f in flags]}


def provenance() -> dict:
    """``{"commit", "git_dirty"}`` of the package's checkout now (what a run records when it starts)."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"commit": _git("rev-parse", "HEAD") or "unknown", "git_dirty": None if status is None else bool(status)}


def command_line(argv: Sequence[str]) -> str:
    """``argv`` as the shell command that reruns it: ``python <argv...>``, each word quoted where needed.

    Example:
        >>> command_line(["recipes/pets.py", "task=cartpole", "run_dir=my runs/a"])
        "python recipes/pets.py task=cartpole 'run_dir=my runs/a'"
    """
    return "python " + " ".join(shlex.quote(a) for a in argv)


def run_metadata(argv: Sequence[str], start_time: float, origin: Mapping | None = None) -> dict:
    """Describe a run: the exact command, git commit (and whether the tree had changes), date, machine, wall time.

    Args:
        argv: the command line (usually ``sys.argv``); recorded as ``python <argv...>``.
        start_time: ``time.time()`` taken when the run started; wall time is measured up to this call.
        origin: the :func:`provenance` recorded when the run first started (``None``: now). A run resumed from
            another commit or tree keeps its first ``commit`` / ``git_dirty`` and gets a ``resumed_at`` entry
            with the current ones, so a results file never hides that two versions of the code made it.

    Returns:
        a JSON-serializable dict with keys ``command``, ``commit``, ``git_dirty``, ``date`` (UTC, ISO 8601),
        ``platform``, ``cpu_count``, ``cpu_model``, ``cpu_vector_extensions`` (see :func:`cpu_info`), ``gpu`` (the
        name of CUDA device 0, ``None`` without CUDA), ``torch_version``, ``torch_threads``, ``python_version`` and
        ``wall_time_s``.

    Example:
        >>> import sys, time
        >>> sorted(run_metadata(sys.argv, time.time()))[:3]
        ['command', 'commit', 'cpu_count']
    """
    now = provenance()
    meta = {
        "command": command_line(argv),
        "commit": now["commit"],
        "git_dirty": now["git_dirty"],
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        **cpu_info(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "torch_version": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python_version": platform.python_version(),
        "wall_time_s": round(time.time() - start_time, 3),
    }
    if origin is not None and (origin["commit"], origin["git_dirty"]) != (now["commit"], now["git_dirty"]):
        meta.update(commit=origin["commit"], git_dirty=origin["git_dirty"], resumed_at=now)
    return meta
