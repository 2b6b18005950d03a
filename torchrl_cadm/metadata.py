"""Run metadata recorded in every results file: command, git commit, date, machine, wall time."""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import subprocess
import time
from collections.abc import Sequence

import torch


def _git(*args: str) -> str | None:
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        out = subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def run_metadata(argv: Sequence[str], start_time: float) -> dict:
    """Describe a run: the exact command, git commit (and whether the tree had changes), date, machine, wall time.

    Args:
        argv: the command line (usually ``sys.argv``); recorded as ``python <argv...>``.
        start_time: ``time.time()`` taken when the run started; wall time is measured up to this call.

    Returns:
        a JSON-serializable dict with keys ``command``, ``commit``, ``git_dirty``, ``date`` (UTC, ISO 8601),
        ``platform``, ``cpu_count``, ``torch_version``, ``torch_threads``, ``python_version`` and ``wall_time_s``.

    Example:
        >>> import sys, time
        >>> sorted(run_metadata(sys.argv, time.time()))[:3]
        ['command', 'commit', 'cpu_count']
    """
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "command": "python " + " ".join(shlex.quote(a) for a in argv),
        "commit": commit or "unknown",
        "git_dirty": None if status is None else bool(status),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "torch_version": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python_version": platform.python_version(),
        "wall_time_s": round(time.time() - start_time, 3),
    }
