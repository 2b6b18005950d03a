"""Reduced precision (``planner.precision``, ``protocol.fit_precision``): bf16 really runs, stays close to fp32,
keeps weights / states / returns in fp32, and bad values get errors that name the valid ones."""

import warnings

import pytest
import torch
from tensordict import TensorDict

import torchrl_cadm.precision as precision_mod
from torchrl_cadm.envs import get_task
from torchrl_cadm.modules import BackwardModel, CaDMWorldModel, ContextEncoder
from torchrl_cadm.objectives import CaDMLoss
from torchrl_cadm.planners import CEMPlanner, DynamicsModelEnv
from torchrl_cadm.planners.rollout import member_context
from torchrl_cadm.precision import check_precision, precision_context
from torchrl_cadm.training import fit_model, paper_departures, resolve_config
from torchrl_cadm.methods import build_planner

from synthetic import DampedGainTask, damped_gain_data


@pytest.fixture(autouse=True)
def _quiet_slow_bf16(monkeypatch):
    """These tests run on any CPU: the slow-bf16 warning is tested on its own below."""
    monkeypatch.setattr(precision_mod, "fast_bf16", lambda device: True)


def _planner(precision, ensemble_size=1):
    torch.manual_seed(0)
    task = get_task("pendulum")
    model = CaDMWorldModel(task, context_dim=4, ensemble_size=ensemble_size, hidden=(64, 64)).eval()
    env = DynamicsModelEnv(model, task)
    return CEMPlanner(env, planning_horizon=8, optim_steps=2, num_candidates=64, top_k=8, seed=0,
                      precision=precision)


def test_bf16_planning_runs_in_bf16_and_stays_close_to_fp32():
    fp32, bf16 = _planner("fp32"), _planner("bf16")
    gen = torch.Generator().manual_seed(1)
    obs, actions = torch.randn(3, 3, generator=gen), torch.rand(3, 64, 8, 1, generator=gen) * 4 - 2
    ctx = member_context(torch.randn(3, 4, generator=gen), 1, 3)
    ref = fp32.returns(obs, actions, ctx)
    with precision_context("bf16", "cpu"):
        low = bf16.returns(obs, actions, ctx)
    assert ref.dtype == low.dtype == torch.float32  # returns accumulate in fp32
    diff = (low - ref).abs() / ref.std(dim=1, keepdim=True)
    assert diff.max() > 0  # the matmuls did run in bf16 (fp32 would give the same numbers bit for bit)
    assert diff.median() < 1e-2 and (low.argmax(1) == ref.argmax(1)).float().mean() >= 2 / 3
    td = TensorDict({"observation": obs, "context": torch.randn(3, 4, generator=gen)}, [3])
    action = bf16(td)["action"]
    assert action.dtype == torch.float32 and torch.isfinite(action).all()
    assert all(p.dtype == torch.float32 for p in bf16.model.parameters())


def test_bf16_fit_trains_with_fp32_weights_and_differs_from_fp32():
    task = DampedGainTask()
    data = damped_gain_data([0.5, 1.0, 2.0], episodes_per_gain=2, episode_length=12, history_length=4, seed=3)

    def fit(precision):
        torch.manual_seed(0)
        enc = ContextEncoder(2, 1, 4, context_dim=3, hidden=(16,))
        fwd = CaDMWorldModel(task, context_dim=3, hidden=(16, 16))
        loss = CaDMLoss(fwd, enc, BackwardModel.from_forward(fwd))
        result = fit_model(loss, data, epochs=4, batch_size=16, valid_fraction=0.2, segment_length=3, seed=0,
                           lr=3e-3, precision=precision)
        return result, loss

    (r32, l32), (r16, l16) = fit("fp32"), fit("bf16")
    assert r16.train_loss[-1] < r16.train_loss[0]  # it learns
    assert all(p.dtype == torch.float32 for p in l16.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(l16.parameters(), l32.parameters()))  # bf16 did run
    assert abs(r16.valid_loss[-1] - r32.valid_loss[-1]) < 0.1 * abs(r32.valid_loss[0] - r32.valid_loss[-1]) + 1e-3


def test_bad_precisions_name_the_valid_ones():
    with pytest.raises(ValueError, match="valid precisions: fp32, tf32, bf16"):
        check_precision("half", "cpu")
    with pytest.raises(ValueError, match="on cpu use one of: fp32, bf16"):
        check_precision("tf32", "cpu")
    with pytest.raises(ValueError, match=r"planner\.precision: unknown precision 'fp16'"):
        resolve_config({"task": "pendulum", "method": "vanilla_dm", "preset": "tiny", "planner": {"precision": "fp16"}})
    with pytest.raises(ValueError, match=r"protocol\.fit_precision: precision 'tf32' is a CUDA matmul mode"):
        resolve_config({"task": "pendulum", "method": "vanilla_dm", "preset": "tiny",
                        "protocol": {"fit_precision": "tf32"}})


def test_reduced_precision_is_a_paper_departure_and_reaches_the_planner():
    cfg = resolve_config({"task": "pendulum", "method": "vanilla_dm", "preset": "paper",
                          "planner": {"precision": "bf16"}, "protocol": {"fit_precision": "bf16"}})
    assert sorted(paper_departures(cfg)) == ["planner.precision=bf16 (paper: fp32)",
                                             "protocol.fit_precision=bf16 (paper: fp32)"]
    model = CaDMWorldModel(get_task("pendulum"), hidden=(8,))
    assert build_planner(model, get_task("pendulum"), cfg["planner"]).precision == "bf16"
    paper = resolve_config({"task": "pendulum", "method": "vanilla_dm", "preset": "paper"})
    assert paper["planner"]["precision"] == paper["protocol"]["fit_precision"] == "fp32"


def test_bf16_warns_once_on_cpus_without_native_bf16(monkeypatch):
    monkeypatch.undo()  # the real fast_bf16, over a faked CPU
    precision_mod._warn_slow_bf16.cache_clear()
    monkeypatch.setattr(precision_mod, "cpu_info", lambda: {"cpu_vector_extensions": ["avx2"]})
    with pytest.warns(UserWarning, match="without AMX or AVX-512 BF16"):
        check_precision("bf16", "cpu")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_precision("bf16", "cpu")  # once per process
        monkeypatch.setattr(precision_mod, "cpu_info", lambda: {"cpu_vector_extensions": ["avx2", "amx_bf16"]})
        precision_mod._warn_slow_bf16.cache_clear()
        check_precision("bf16", "cpu")  # AMX: no warning
        check_precision("fp32", "cpu")
    precision_mod._warn_slow_bf16.cache_clear()


def test_precision_effect_evaluates_truncated_episodes_on_request(tmp_path):
    from bench_loader import load_benchmark

    from recipe_loader import train

    run_dir = tmp_path / "run"
    train({"task": "pendulum", "method": "cadm_vanilla", "preset": "tiny", "progress": False, "threads": 1,
           "logger": "none", "run_dir": str(run_dir), "protocol": {"iterations": 1}}, verbose=False)
    effect = load_benchmark("precision_effect")
    whole = effect.main([str(run_dir), "--precisions", "fp32"])["runs"][0]
    short = effect.main([str(run_dir), "--precisions", "fp32", "--max-steps", "7"])["runs"][0]
    again = effect.main([str(run_dir), "--precisions", "fp32", "--max-steps", "7"])["runs"][0]
    assert short["episode_steps"] == 7 and whole["episode_steps"] > 7
    assert "run_recorded_returns" in whole and "run_recorded_returns" not in short  # whole episodes only
    assert short["returns"] == again["returns"]  # the same draws: a paired comparison
    for regime, value in short["returns"]["fp32"].items():  # rewards are <= 0: fewer steps, a smaller cost
        assert value > whole["returns"]["fp32"][regime], regime
    with pytest.raises(SystemExit):
        effect.main([str(run_dir), "--max-steps", "0"])
