"""Run metadata for the benchmarks' results files (the package's :func:`torchrl_cadm.metadata.run_metadata`)."""

import json
import os
import sys
from pathlib import Path

from torchrl_cadm.metadata import run_metadata

__all__ = ["finish", "run_metadata"]


def finish(out: dict, argv: list[str] | None, start: float, origin: dict, path: str | None) -> dict:
    """Add the load average at the end and the run's metadata (command, commit and tree at ``origin``, machine,
    wall time since ``start``) to ``out``; write it as JSON to ``path`` (``None``: not written); return it."""
    out["load_average_at_end"] = os.getloadavg()
    out["meta"] = run_metadata(sys.argv if argv is None else [sys.argv[0], *argv], start, origin)
    if path:
        Path(path).write_text(json.dumps(out, indent=1) + "\n")
    return out
