"""Run metadata shared by every benchmark's results file.

Example:
    >>> import sys, time
    >>> start = time.time()
    >>> meta = run_metadata(sys.argv, start)
    >>> sorted(meta)[:3]
    ['command', 'cpu_count', 'date']
"""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import subprocess
import time

import torch


def _git_commit() -> str:
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10, check=True
        )
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_metadata(argv: list[str], start_time: float) -> dict:
    """Describe a benchmark run: the exact command, git commit, date, machine and wall time.

    Args:
        argv: the command line (usually ``sys.argv``); recorded as ``python <argv...>``.
        start_time: ``time.time()`` taken when the run started; wall time is measured up to this call.

    Returns:
        a JSON-serializable dict with keys ``command``, ``git_commit``, ``date`` (UTC, ISO 8601),
        ``platform``, ``cpu_count``, ``torch_version``, ``python_version`` and ``wall_time_s``.
    """
    return {
        "command": "python " + " ".join(shlex.quote(a) for a in argv),
        "git_commit": _git_commit(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "torch_version": torch.__version__,
        "python_version": platform.python_version(),
        "wall_time_s": round(time.time() - start_time, 3),
    }
