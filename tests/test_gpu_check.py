"""The prepared GPU script (benchmarks/gpu_check.sh) runs end to end at toy sizes on the CPU, so it still works when a
session finally gets a GPU for its 10 minutes."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("timeout") is None, reason="needs bash and timeout")
def test_gpu_check_script_runs_every_step_at_toy_sizes(tmp_path):
    env = dict(os.environ, DEVICE="cpu", QUICK="1", OUT=str(tmp_path), WHEELS="none", PYTHON=sys.executable)
    proc = subprocess.run(["bash", "benchmarks/gpu_check.sh"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=280)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    device, *lines = (tmp_path / "steps.txt").read_text().splitlines()
    assert device.startswith("torch ") and device.endswith("no CUDA device")
    steps = dict(line.split(" ", 1) for line in lines)
    assert set(steps) == {"planner_speed", "planner_compile", "model_speed", "paper_run"}
    assert all(v.startswith("rc=0 ") for v in steps.values()), steps
    for name in ("planner_speed", "planner_compile"):
        planner = json.loads((tmp_path / f"{name}_cpu.json").read_text())
        assert planner["meta"]["gpu"] is None and planner["results"]
    assert "compiled_ms_per_plan" in planner["results"][0]
    model = json.loads((tmp_path / "model_speed_cpu.json").read_text())
    assert model["meta"]["device"] == "cpu" and model["cases"]
    run = json.loads((tmp_path / "paper_run_results.json").read_text())
    assert run["task"] == "halfcheetah" and run["method"] == "cadm_pets"
    assert [it["iteration"] for it in run["iterations"]] == [0, 1, 2]
    assert all(it["time_s"]["iteration"] > 0 for it in run["iterations"])
    assert all(it["eval"] is None for it in run["iterations"])  # no evaluation: collection and fit only
    assert len(list(tmp_path.iterdir())) == 6 and "== paper_run: exit 0" in (tmp_path / "log.txt").read_text()
