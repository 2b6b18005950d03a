"""Opening a run directory someone else made must not run their code.

Each test plants a checkpoint whose pickle runs code when a full unpickler opens it (it writes a marker file), and
shows that every way the package opens a run directory (``resume=`` of both loops, ``context.cadm_run_dir=``, the
analysis CLI) refuses it, naming the file, and that the marker is never written. The last step of each test opens
the same file with ``weights_only=False`` and sees the marker appear, so the planted file is a real exploit.
"""

import os
import subprocess
import sys

import pytest
import torch
from recipe_loader import train_ppo

from torchrl_cadm.analysis.__main__ import main as analysis_main
from torchrl_cadm.envs import get_task
from torchrl_cadm.training import checkpoint as ckpt
from torchrl_cadm.training import run_dir as rd
from torchrl_cadm.training.cli import run_config
from torchrl_cadm.training.config import resolve_config
from torchrl_cadm.methods import get_method

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class _WritesMarker:
    """Unpickles into a call that writes ``path``: what a hostile checkpoint would do, harmlessly."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return exec, (f"open({self.path!r}, 'w').write('code ran')",)


def _plant(run_dir, marker):
    """Rewrite ``run_dir``'s checkpoint with the same content plus an object that runs code when unpickled."""
    path = os.path.join(run_dir, ckpt.CHECKPOINT_NAME)
    state = torch.load(path, weights_only=True)
    state.setdefault("extra", {})["note"] = _WritesMarker(marker)
    torch.save(state, path)  # plain torch.save: save_checkpoint refuses such objects
    return path


def _assert_real_exploit(path, marker):
    assert not os.path.exists(marker)
    torch.load(path, weights_only=False)
    assert os.path.exists(marker), "the planted checkpoint should run code under a full unpickler"


@pytest.fixture
def cadm_run(tmp_path):
    """A ``cadm_vanilla`` run directory (config + checkpoint of the untrained models) with a planted checkpoint."""
    cfg = resolve_config({"task": "pendulum", "method": "cadm_vanilla", "preset": "tiny",
                          "run_dir": str(tmp_path / "cadm"), "progress": False})
    spec = get_method("cadm_vanilla")
    parts = spec.build(spec, get_task("pendulum"), cfg)
    path = rd.make_run_dir(cfg)
    rd.save_config(path, cfg)
    ckpt.save_checkpoint(os.path.join(path, ckpt.CHECKPOINT_NAME),
                         {"iteration": 0, "models": {k: m.state_dict() for k, m in parts.modules.items()}})
    marker = tmp_path / "marker"
    return path, _plant(path, marker), marker


def test_model_based_resume_refuses_the_file(cadm_run):
    run, planted, marker = cadm_run
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "recipes", "cadm_vanilla.py"), f"resume={run}",
                           "progress=false"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert f"refusing to open {planted!r}" in proc.stderr
    _assert_real_exploit(planted, marker)


def test_ppo_cadm_encoder_and_analysis_cli_refuse_the_file(cadm_run, tmp_path, capsys):
    run, planted, marker = cadm_run
    with pytest.raises(SystemExit) as exit_info:
        run_config({"method": "ppo_cadm", "context": {"cadm_run_dir": run}, "run_dir": str(tmp_path / "ppo"),
                    "progress": False, "logger": "none"}, train_ppo)
    assert exit_info.value.code == 2
    assert f"refusing to open {planted!r}" in capsys.readouterr().err
    assert analysis_main([run]) == 2
    assert f"refusing to open {planted!r}" in capsys.readouterr().err
    _assert_real_exploit(planted, marker)


def test_ppo_resume_refuses_the_file(tmp_path, capsys):
    cfg = {"method": "ppo", "env": {"task": "pendulum", "num_envs": 2, "max_episode_steps": 50},
           "collector": {"frames_per_batch": 100, "total_frames": 100}, "optim": {"epochs": 1, "minibatches": 1},
           "networks": {"hidden": [8]}, "eval": {"episodes_per_corner": 0}, "run_dir": str(tmp_path / "ppo"),
           "progress": False, "logger": "none"}
    assert train_ppo(cfg, verbose=False)["status"] == "complete"
    marker = tmp_path / "marker"
    planted = _plant(tmp_path / "ppo", marker)
    with pytest.raises(SystemExit) as exit_info:
        run_config({"resume": str(tmp_path / "ppo"), "progress": False}, train_ppo)
    assert exit_info.value.code == 2
    assert f"refusing to open {planted!r}" in capsys.readouterr().err
    _assert_real_exploit(planted, marker)


def test_weights_only_paths_skip_the_rest_of_the_checkpoint(tmp_path):
    """The encoder / analysis loader returns the models and the iteration, nothing of the optimizer, buffer or RNGs."""
    path = tmp_path / ckpt.CHECKPOINT_NAME
    ckpt.save_checkpoint(path, {"iteration": 4, "models": {"net": torch.nn.Linear(2, 2).state_dict()},
                                "optimizer": {"state": {}}, "rng": ckpt.rng_state(), "buffer": {"length": 0}})
    state = ckpt.load_model_state(path)
    assert set(state) == {"models", "iteration"} and state["iteration"] == 4
    ckpt.save_checkpoint(path, {"iteration": 1})
    with pytest.raises(ValueError, match="not a torchrl_cadm checkpoint"):
        ckpt.load_model_state(path)
