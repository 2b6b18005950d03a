"""A committed run re-run from its saved config reproduces its numbers, to the bit, over its first iterations.

The runs of ``benchmarks/results`` are the evidence behind the tables; re-running the start of one from the
``config`` in its results file must give the same evaluation returns, collection returns and losses (every field
the committed record holds, except wall times). Bitwise results depend on the CPU's vector instructions, so each
check runs only on a CPU of the model and vector extensions the run records, and is skipped elsewhere.
"""

import json
import math
from pathlib import Path

import pytest
from recipe_loader import train, train_ppo

from torchrl_cadm.metadata import cpu_info
from torchrl_cadm.training.config import upgrade_config

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
DATA = Path(__file__).resolve().parent / "data"
TIMING_KEYS = ("time_s", "update_s")


def committed_run(relpath: str) -> dict:
    """The committed results file ``benchmarks/results/<relpath>`` (or, for a ``reproduce/`` path, ``tests/data/``'s);
    skip unless this CPU is the one it was run on."""
    root = DATA if relpath.startswith("reproduce/") else RESULTS
    run = json.loads((root / relpath).read_text())
    recorded = {k: run["metadata"].get(k) for k in ("cpu_model", "cpu_vector_extensions")}
    here = {k: cpu_info()[k] for k in recorded}
    if here != recorded:
        pytest.skip(f"{relpath} was run on {recorded}; this CPU is {here}: bitwise results need the same CPU")
    return run


def rerun_config(run: dict, run_dir: Path) -> dict:
    """The run's saved config in today's keys (renamed, added ones filled in), in ``run_dir``, without progress
    bars."""
    cfg = upgrade_config(json.loads(json.dumps(run["config"])))
    return {**cfg, "run_dir": str(run_dir), "progress": False}


def recorded_fields(new, old):
    """``new`` restricted to the fields ``old`` holds (wall times left out), NaN written as ``"nan"`` so that equal
    NaNs compare equal; a field ``new`` lacks becomes ``"<missing>"``."""
    if isinstance(old, dict):
        if not isinstance(new, dict):
            return new
        return {k: recorded_fields(new.get(k, "<missing>"), v) for k, v in old.items() if k not in TIMING_KEYS}
    if isinstance(old, list) and isinstance(new, list):
        return [recorded_fields(n, o) for n, o in zip(new, old)] + new[len(old):]
    if isinstance(new, float) and math.isnan(new):
        return "nan"
    return new


def assert_prefix_equal(new: list, old: list, count: int) -> None:
    assert len(new) >= count, f"the re-run stopped after {len(new)} records, {count} expected"
    for i in range(count):
        assert recorded_fields(new[i], old[i]) == recorded_fields(old[i], old[i]), f"record {i} differs"


def rerun_until(train_fn, run: dict, run_dir: Path, stop) -> dict:
    """``train_fn`` on the run's config, interrupted after the first record for which ``stop(record)`` holds."""
    def hook(record):
        if stop(record):
            raise KeyboardInterrupt

    out = train_fn(rerun_config(run, run_dir), hooks=[hook], verbose=False)
    assert out["status"] == "interrupted"
    return out


@pytest.mark.parametrize("path, iterations", [
    ("table1_runs/vanilla_dm-cartpole-cpu-s0.json", 1),  # the forward model, one-step fit, random shooting
    ("table1_runs/cadm_vanilla-cartpole-cpu-s0.json", 1),  # the encoder, the backward model, per-env context
    # CEM with the CaDM context: every committed CEM run is a 1000-step MuJoCo one, too long to rerun here, so a
    # short Pendulum run made for this test (commit f32ed06: cpu preset, planner.type=cem, 50 candidates, 1
    # evaluation episode per corner, 1 iteration)
    ("reproduce/cadm_vanilla-pendulum-cem-s0.json", 1),
])
def test_model_based_run_reproduces_its_first_iterations(tmp_path, path, iterations):
    """A committed run, its first iterations: collection, fit and evaluation."""
    run = committed_run(path)
    out = rerun_until(train, run, tmp_path / "run", lambda record: record["iteration"] >= iterations - 1)
    assert_prefix_equal(out["iterations"], run["iterations"], iterations)


def test_ppo_run_reproduces_its_first_updates(tmp_path):
    """Vanilla PPO on Pendulum (1M frames, seed 0), the first 20000 frames: its 10 updates and 3 evaluations. The
    full ``collector.total_frames`` is kept, so the learning-rate and clip annealing is the committed run's."""
    run = committed_run("table2_runs/ppo-pendulum-f1000000-s0.json")
    out = rerun_until(train_ppo, run, tmp_path / "run", lambda record: record["frames"] >= 20_000)
    assert_prefix_equal(out["iterations"], run["iterations"], 3)
    assert_prefix_equal(out["train_curve"], run["train_curve"], 10)
