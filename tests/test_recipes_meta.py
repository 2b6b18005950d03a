"""The GrBAL and ReBAL recipes: tiny runs end to end, exact resume, their presets and options, the env wiring
(GrBAL's long history, ReBAL's recurrent-state primer) and all seven Table 1 rows."""

import json
from pathlib import Path

import pytest
import torch
from recipe_loader import record_builds, train
from test_recipes import _fake_run, _load_table1, eval_means, tiny

from torchrl_cadm.envs import get_task, make_env
from torchrl_cadm.methods import get_method
from torchrl_cadm.training import paper_departures, resolve_config
from torchrl_cadm.training.collection import append_transforms, collect

ROOT = Path(__file__).resolve().parents[1]
META = ("grbal", "rebal")


def parts_for(method, task="pendulum", **over):
    cfg = resolve_config({"task": task, "method": method, "preset": "tiny", **over})
    spec = get_method(method)
    return cfg, spec.build(spec, get_task(task), cfg)


@pytest.mark.parametrize("task", ["pendulum", "cartpole"])
@pytest.mark.parametrize("method", META)
def test_tiny_run_end_to_end(tmp_path, method, task):
    out = train(tiny(tmp_path, method=method, task=task), verbose=False)
    assert out["status"] == "complete" and out["method_label"] == {"grbal": "GrBAL", "rebal": "ReBAL"}[method]
    assert [h["random_actions"] for h in out["iterations"]] == [True, False]
    on_disk = json.loads((tmp_path / "run" / "results.json").read_text())
    assert on_disk["summary"] == out["summary"] and (tmp_path / "run" / "learning_curve.png").exists()
    fit = out["iterations"][-1]["fit"]
    assert all(map(torch.isfinite, torch.tensor(fit["train_loss"])))
    # tiny's 2 episodes are too few to hold one out (at most 10 % of the episodes are): all go to training
    assert fit["num_valid_episodes"] == 0 and all(map(torch.isnan, torch.tensor(fit["valid_loss"])))
    extra = {"grbal": "train/post_adaptation_mse", "rebal": "train/last_step_mse"}[method]
    assert extra in fit["metrics"]  # the method's own loss ran inside fit_model


@pytest.mark.parametrize("method", META)
def test_interrupted_run_resumes_exactly(tmp_path, method):
    full = train(tiny(tmp_path, "full", method=method, protocol={"iterations": 3}), verbose=False)

    def interrupt(record):
        if record["iteration"] == 0:
            raise KeyboardInterrupt

    cut = train(tiny(tmp_path, "cut", method=method, protocol={"iterations": 3}), hooks=[interrupt], verbose=False)
    assert cut["status"] == "interrupted" and len(cut["iterations"]) == 1
    resumed = train({"resume": str(tmp_path / "cut"), "progress": False}, verbose=False)
    assert resumed["method"] == method and [h["iteration"] for h in resumed["iterations"]] == [0, 1, 2]
    assert eval_means(resumed) == eval_means(full)
    assert [h["fit"]["train_loss"] for h in resumed["iterations"]] == [h["fit"]["train_loss"] for h in
                                                                       full["iterations"]]


@pytest.mark.parametrize("method, over, message", [
    ("grbal", {"options": {"inner_lr": 0}}, "options.inner_lr must be a number > 0, got 0"),
    ("grbal", {"options": {"inner_lr": "big"}}, "options.inner_lr must be a number > 0"),
    ("grbal", {"options": {"inner_steps": 0}}, "options.inner_steps must be an integer >= 1"),
    ("grbal", {"options": {"first_order": "yes"}}, "options.first_order must be true or false"),
    ("grbal", {"options": {"activation": "gelu"}}, "valid choices: relu, tanh, swish"),
    ("grbal", {"options": {"inner_lrr": 0.1}}, "valid options: activation, first_order, inner_lr, inner_steps"),
    ("grbal", {"model": {"history_length": 2, "future_length": 3}}, "model.history_length (2) must be >= it"),
    ("rebal", {"options": {"hidden_size": 0}}, "options.hidden_size must be an integer >= 1"),
    ("rebal", {"options": {"bptt_length": 2.5}}, "options.bptt_length must be an integer >= 1"),
    ("rebal", {"options": {"burn_in": 3}}, "options.burn_in (3) must be smaller than the training segment"),
    ("rebal", {"options": {"inner_lr": 0.1}}, "valid options: bptt_length, burn_in, hidden_size"),
])
def test_bad_options_fail_before_any_work(tmp_path, method, over, message, monkeypatch):
    made = record_builds(monkeypatch, method)
    with pytest.raises(ValueError) as err:
        train(tiny(tmp_path, method=method, **over), verbose=False)
    assert message in str(err.value)
    assert not (tmp_path / "run").exists() and made == []  # no run directory, env or model


def test_paper_presets_are_the_reference_settings():
    g = resolve_config({"task": "halfcheetah", "method": "grbal", "preset": "paper"})
    assert g["model"]["hidden"] == [512, 512, 512] and g["model"]["history_length"] == g["model"]["future_length"] == 16
    assert g["options"] == {"inner_lr": 1e-3, "inner_steps": 1, "first_order": False, "activation": "relu"}
    assert g["protocol"]["batch_size"] == 10 and g["protocol"]["iterations"] == 20
    r = resolve_config({"task": "pendulum", "method": "rebal", "preset": "paper"})
    assert r["options"]["hidden_size"] == 256 and r["options"]["bptt_length"] == 100 and r["protocol"]["lr"] == 0.01
    for cfg in (g, r):  # random shooting 500 x horizon 10 (learning_to_adapt), also on MuJoCo
        assert (cfg["planner"]["type"], cfg["planner"]["num_candidates"], cfg["planner"]["horizon"]) == ("rs", 500, 10)
        assert paper_departures(cfg) == []
    cpu = resolve_config({"task": "pendulum", "method": "grbal", "options": {"inner_steps": 2}})
    assert cpu["options"]["inner_lr"] == 0.03 and cpu["options"]["inner_steps"] == 2  # preset, then the user
    assert "options.inner_lr=0.03 (paper: 0.001)" in paper_departures(cpu)


def test_hydra_configs_compose_with_preset_options():
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        tiny = {}
        for method in META:
            cfg = OmegaConf.to_container(compose(config_name=method, overrides=["preset=tiny"]), resolve=True)
            cfg.pop("hydra", None)
            assert cfg == resolve_config({"method": method, "preset": "tiny"})
            tiny[method] = cfg["options"]
        assert tiny["grbal"] == {"inner_lr": 0.03, "inner_steps": 1, "first_order": False, "activation": "relu"}
        assert tiny["rebal"] == {"hidden_size": 16, "bptt_length": 100, "burn_in": 1}
        cfg = OmegaConf.to_container(compose(config_name="grbal", overrides=["options.inner_lr=0.5"]), resolve=True)
        assert resolve_config(cfg)["options"]["inner_lr"] == 0.5
    for method in META:
        assert (ROOT / "recipes" / f"{method}.py").exists()


def test_grbal_policy_adapts_from_the_env_history():
    cfg, parts = parts_for("grbal")
    k = cfg["model"]["history_length"]
    env = make_env("pendulum", num_envs=2, seed=0, history_length=k)
    td = env.rollout(k + 2, parts.policy)  # the packer writes the history into "context" before planning
    model = parts.world_model
    context = td["context"]
    assert context.shape == (2, k + 2, model.context_dim)
    meta = [p.detach() for p in model.meta_params(2)]
    early = model.init_rollout_state(context[:, 1], (1, 2, 4, 1))  # one real transition: plan with theta*
    late = model.init_rollout_state(context[:, -1], (1, 2, 4, 1))  # a full history: adapted weights per env
    assert all(torch.equal(a, m) for a, m in zip(early, meta))
    assert not torch.allclose(late[0], meta[0]) and not torch.allclose(late[0][0], late[0][1])


def test_rebal_envs_carry_the_tracker_state_and_the_buffer_does_not_store_it():
    cfg, parts = parts_for("rebal")
    env = make_env("pendulum", num_envs=2, seed=0, history_length=cfg["model"]["history_length"])
    env = append_transforms(env, parts.env_transforms)
    td = env.rollout(4, parts.policy)
    h = td["rebal", "h"]
    assert h.shape == (2, 4, cfg["options"]["hidden_size"])
    assert torch.equal(h[:, 0], torch.zeros_like(h[:, 0])) and (h[:, 1:].abs().sum(-1) > 0).all()
    assert torch.equal(td["next", "rebal", "h"], h)  # H_t goes to step t + 1, which advances it to H_{t+1}
    data, returns = collect(env, parts.policy, 2, seed=1, exclude_keys=parts.exclude_keys)
    assert returns.numel() == 2 and "rebal" not in data.keys() and ("next", "rebal") not in data.keys(True)
    assert "context" not in data.keys()


def test_table1_lists_all_seven_rows(tmp_path):
    table1 = _load_table1()
    _fake_run(tmp_path / "g.json", "grbal", "GrBAL", 0, [-300, -200], [-800, -600])
    table1.main([str(tmp_path), "--out", str(tmp_path / "t1")])
    md = (tmp_path / "t1.md").read_text()
    for label in table1.ROW_ORDER:
        assert f"| {label} |" in md
    assert "| GrBAL | -200.0 (n=1) [-726.8 +- 322.6]" in md
    assert "| ReBAL | not run [-460.4 +- 74.5]" in md
    assert [get_method(m).label for m in table1.TABLE1_METHODS] == list(table1.ROW_ORDER)
