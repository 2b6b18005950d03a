"""The package's parameter sets must equal the reference file, number by number."""

import json
from pathlib import Path

import pytest

from torchrl_cadm.envs import REGIMES, TASK_PRESETS

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "cadm2020.json"


@pytest.mark.skipif(not REFERENCE.exists(), reason="shared/reference is not beside the checkout")
def test_presets_match_reference():
    ref = json.loads(REFERENCE.read_text())["tasks"]
    assert set(ref) == set(TASK_PRESETS)
    for name, task in ref.items():
        assert TASK_PRESETS[name]["episode_length"] == task["episode_length"], name
        assert TASK_PRESETS[name]["regimes"] == task["regimes"], name


def test_every_task_has_every_regime():
    for name, task in TASK_PRESETS.items():
        assert tuple(task["regimes"]) == REGIMES, name
        for regime, corners in task["regimes"].items():
            assert corners, (name, regime)
            for corner in corners:
                assert all(len(values) > 0 for values in corner.values()), (name, regime)
