"""Run metadata for the benchmarks' results files (the package's :func:`torchrl_cadm.metadata.run_metadata`)."""

from torchrl_cadm.metadata import run_metadata

__all__ = ["run_metadata"]
