"""``preset=paper`` fits every method with its original code's batches: samples per step and steps per epoch.

The expected counts are the original formulas, written out here from the reference code (not from ``fit.py``):

- CaDM (``younggyoseo/CaDM`` ``MLPEnsembleCEMDynamicsModel.fit`` of ``run_cadm_pets.py``): every (history,
  M future) row flattened into its valid one-step samples, batches of 256 samples:
  ``ceil(samples / 256)`` steps;
- Vanilla DM / PE-TS (``run_pets.py``): one sample per transition, batches of 32: ``ceil(N / 32)``;
- Stacked DM: not in the released code, fitted as CaDM (``mod-5`` in ``docs/fidelity.md``);
- GrBAL (``learning_to_adapt`` ``MetaMLPDynamicsModel.fit``): 10 random 2M windows per meta-step,
  ``max(int(N / (10 * 16 * 2)), 1)`` meta-steps;
- ReBAL (``RNNDynamicsModel.fit``): batches of 10 whole paths, one update each: ``ceil(paths / 10)``.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_cadm.envs import get_task
from torchrl_cadm.methods import get_method, method_names
from torchrl_cadm.training import (
    BATCH_UNITS,
    paper_departures,
    resolve_config,
    structural_departures,
)
from torchrl_cadm.training.fit import fit_model

TASK = "pendulum"
SMALL = {"model": {"hidden": [8], "encoder_hidden": [8]}}  # sizes only: the batching is the paper preset's
EPISODES, LENGTH = 20, 50  # 2 episodes held out (valid_fraction 0.1): 18 train episodes, 900 train frames
METHODS = ("vanilla_dm", "stacked_dm", "pets", "cadm_vanilla", "cadm_pets", "grbal", "rebal")


def flat_data(lengths, history_length, seed=0, encode_index=False):
    """A flat ``[N]`` buffer of pendulum-sized transitions (obs 3, action 1), episodes stored one after the other.

    With ``encode_index`` every frame's observation and history deltas hold its own storage index in feature 0.
    """
    g = torch.Generator().manual_seed(seed)
    n, k = sum(lengths), history_length
    obs = torch.randn(n, 3, generator=g)
    delta = 0.1 * torch.randn(n, k, 3, generator=g)
    if encode_index:
        index = torch.arange(n, dtype=torch.float32)
        obs[:, 0] = index
        delta[..., 0] = index[:, None]
    return TensorDict(
        {
            "observation": obs,
            "action": torch.rand(n, 1, generator=g) * 2 - 1,
            ("next", "observation"): obs + 0.1 * torch.randn(n, 3, generator=g),
            ("history", "observation_delta"): delta,
            ("history", "action"): torch.rand(n, k, 1, generator=g) * 2 - 1,
            ("history", "mask"): torch.ones(n, k, dtype=torch.bool),
            ("collector", "traj_ids"): torch.repeat_interleave(torch.arange(len(lengths)), torch.tensor(lengths)),
        },
        [n],
    )


class CountingAdam(torch.optim.Adam):
    def __init__(self, params, **kw):
        super().__init__(params, **kw)
        self.steps = 0

    def step(self, closure=None):
        self.steps += 1
        return super().step(closure)


def paper_parts(method: str, **over):
    """The paper preset's config (small layers) and the method's parts built from it."""
    cfg = resolve_config({"task": TASK, "method": method, "preset": "paper", **SMALL,
                          **({"options": {"hidden_size": 8}} if method == "rebal" else {}), **over})
    pure = resolve_config({"task": TASK, "method": method, "preset": "paper"})
    assert cfg["protocol"] == pure["protocol"] or "protocol" in over
    assert (cfg["model"]["history_length"], cfg["model"]["future_length"]) == (
        pure["model"]["history_length"], pure["model"]["future_length"])
    torch.manual_seed(0)
    spec = get_method(method)
    return cfg, spec.build(spec, get_task(TASK), cfg)


def fit_like_the_loop(cfg, parts, data, epochs=1):
    """``fit_model`` as ``loop.train`` calls it, counting optimizer steps and the train batches' shapes."""
    p, m = cfg["protocol"], cfg["model"]
    optimizer = CountingAdam(parts.loss.parameters(), lr=float(p["lr"]))
    shapes = []
    hook = parts.loss.register_forward_pre_hook(
        lambda module, args: shapes.append(tuple(args[0].batch_size)) if module.training else None)
    try:
        result = fit_model(parts.loss, data, epochs=epochs, batch_size=p["batch_size"], optimizer=optimizer,
                           valid_fraction=float(p["valid_fraction"]), segment_length=m["future_length"],
                           batch_unit=p["batch_unit"], seed=0)
    finally:
        hook.remove()
    assert len(shapes) == optimizer.steps == epochs * result.steps_per_epoch
    return result, optimizer.steps // epochs, shapes


def samples_of_episode(length: int, m: int) -> int:
    """The valid one-step samples of the rows of an episode: row t holds min(M, length - t)."""
    return sum(min(m, length - t) for t in range(length))


@pytest.mark.parametrize("method", METHODS)
def test_paper_preset_takes_the_original_steps_per_epoch_and_samples_per_step(method):
    cfg, parts = paper_parts(method)
    p, m = cfg["protocol"], cfg["model"]
    data = flat_data([LENGTH] * EPISODES, m["history_length"])
    result, steps, shapes = fit_like_the_loop(cfg, parts, data)
    train_episodes = EPISODES - 2
    assert result.num_train_segments == train_episodes * LENGTH  # 900 train frames
    n_train = train_episodes * LENGTH
    ens = cfg["model"]["ensemble_size"]
    lead = (ens,) if ens > 1 else ()
    if method in ("cadm_vanilla", "cadm_pets", "stacked_dm"):
        assert (p["batch_unit"], p["batch_size"], m["future_length"]) == ("sample", 256, 10)
        samples = train_episodes * samples_of_episode(LENGTH, 10)  # 18 * 455 = 8190
        assert steps == math.ceil(samples / 256) == 32
        assert shapes[:-1] == [(*lead, 256, 1)] * (steps - 1) and shapes[-1] == (*lead, samples - 256 * (steps - 1), 1)
    elif method in ("vanilla_dm", "pets"):
        assert (p["batch_unit"], p["batch_size"]) == ("sample", 32)
        assert steps == math.ceil(n_train / 32) == 29  # one sample per transition
        assert shapes[:-1] == [(*lead, 32, 1)] * (steps - 1) and shapes[-1] == (*lead, n_train - 32 * (steps - 1), 1)
    elif method == "grbal":
        assert (p["batch_unit"], p["batch_size"], m["future_length"], p["epochs"]) == ("window", 10, 16, 100)
        assert steps == max(int(n_train / (10 * 16 * 2)), 1) == 2  # floor, not ceil
        assert shapes == [(10, 16)] * steps  # 10 tasks of 2M = 32 transitions (16 from the history)
        assert result.num_train_units == train_episodes * (LENGTH - 2 * 16 + 1)  # full windows only
        assert result.num_valid_units == 2  # held out: the disjoint windows tiling each episode, [0, 32) here
    elif method == "rebal":
        assert (p["batch_unit"], p["batch_size"], p["epochs"], cfg["options"]["burn_in"]) == ("episode", 10, 50, 0)
        assert steps == math.ceil(train_episodes / 10) == 2  # one update per batch of 10 whole paths
        assert shapes == [(10, LENGTH), (8, LENGTH)]
        assert result.num_valid_units == 2
    assert result.steps_per_epoch == steps and result.batch_unit == p["batch_unit"]
    assert all(math.isfinite(v) for v in result.train_loss + result.valid_loss)


@pytest.mark.parametrize("method", ["cadm_vanilla", "vanilla_dm"])
def test_sample_counts_on_ragged_episodes(method):
    """Episodes shorter than M and tails: only the valid (t, j) are samples; one-step losses take j = 0 only."""
    cfg, parts = paper_parts(method)
    lengths = [3, 10, 17, 40]
    result = fit_model(parts.loss, flat_data(lengths, cfg["model"]["history_length"]), epochs=0, valid_fraction=0.0,
                       segment_length=10, batch_unit="sample", batch_size=256)
    expected = sum(samples_of_episode(n, 10) for n in lengths) if method == "cadm_vanilla" else sum(lengths)
    assert result.num_train_units == expected
    assert result.steps_per_epoch == math.ceil(expected / 256)


@pytest.mark.parametrize("method", ["cadm_vanilla", "cadm_pets"])
def test_every_sample_keeps_its_own_segments_context(method):
    """Samples of step t + j carry the history of t (the context of their row), and one epoch visits every
    valid (t, j) of the data once per member (E = 1) or a bootstrap of them (E = 5)."""
    cfg, parts = paper_parts(method)
    lengths, m = [4, 13, 25], 10
    data = flat_data(lengths, cfg["model"]["history_length"], encode_index=True)
    episode = data["collector", "traj_ids"]
    seen = []
    hook = parts.loss.register_forward_pre_hook(lambda mod, args: seen.append(args[0].clone()) if mod.training else None)
    try:
        fit_model(parts.loss, data, epochs=1, batch_size=32, valid_fraction=0.0, segment_length=m,
                  batch_unit="sample", seed=1)
    finally:
        hook.remove()
    batch = torch.cat([td.reshape(-1, 1) for td in seen])
    assert batch.shape[-1] == 1 and batch["segment_mask"].all()
    start = batch["history", "observation_delta"][:, 0, 0, 0].long()  # every slot holds the start's index
    step = batch["observation"][:, 0, 0].long()
    assert torch.equal(batch["history", "observation_delta"][:, 0, :, 0], start[:, None].float().expand(-1, 10))
    offset = step - start
    assert ((offset >= 0) & (offset < m)).all() and torch.equal(episode[step], episode[start])
    pairs = sorted(zip(start.tolist(), step.tolist()))
    expected = sorted((t, u) for t in range(len(data)) for u in range(t, t + m)
                      if u < len(data) and episode[u] == episode[t])
    if method == "cadm_vanilla":
        assert pairs == expected  # every sample once
    else:  # 5 bootstrap resamples of all samples
        assert len(pairs) == 5 * len(expected) and set(pairs) <= set(expected)


def test_one_step_losses_sample_step_zero_with_its_own_history():
    from torchrl_cadm.objectives import CaDMLoss

    cfg, parts = paper_parts("cadm_vanilla")
    loss = CaDMLoss(parts.loss.forward_model, parts.loss.context_encoder, mode="one_step")
    assert loss.sample_steps == "first" and parts.loss.sample_steps == "all"
    data = flat_data([6, 9], 10, encode_index=True)
    seen = []
    loss.register_forward_pre_hook(lambda mod, args: seen.append(args[0].clone()) if mod.training else None)
    fit_model(loss, data, epochs=1, batch_size=4, valid_fraction=0.0, segment_length=10, batch_unit="sample")
    batch = torch.cat(seen)
    assert batch.shape == (15, 1)
    assert torch.equal(batch["observation"][:, 0, 0], batch["history", "observation_delta"][:, 0, 0, 0])
    assert sorted(batch["observation"][:, 0, 0].long().tolist()) == list(range(15))


def test_cpu_and_tiny_presets_keep_segment_batches():
    for method in method_names():
        for preset in ("cpu", "tiny"):
            cfg = resolve_config({"task": TASK, "method": method, "preset": preset})
            assert cfg["protocol"]["batch_unit"] == "segment"
        paper_unit = resolve_config({"task": TASK, "method": method, "preset": "paper"})["protocol"]["batch_unit"]
        cpu = resolve_config({"task": TASK, "method": method, "preset": "cpu"})
        assert f"protocol.batch_unit=segment (paper: {paper_unit})" in paper_departures(cpu)
        assert paper_departures(resolve_config({"task": TASK, "method": method, "preset": "paper"})) == []


def test_segment_unit_is_one_pass_over_every_start():
    cfg, parts = paper_parts("cadm_vanilla", protocol={"batch_unit": "segment", "batch_size": 64})
    result, steps, shapes = fit_like_the_loop(cfg, parts, flat_data([LENGTH] * EPISODES, 10))
    assert steps == math.ceil(18 * LENGTH / 64) and shapes[0] == (64, 10)


def test_batch_unit_is_validated():
    with pytest.raises(ValueError, match="valid batch units: " + ", ".join(BATCH_UNITS)):
        resolve_config({"task": TASK, "method": "cadm_pets", "protocol": {"batch_unit": "row"}})
    with pytest.raises(ValueError, match="valid batch units for grbal: segment, window"):
        resolve_config({"task": TASK, "method": "grbal", "protocol": {"batch_unit": "sample"}})
    with pytest.raises(ValueError, match="valid batch units for cadm_vanilla: segment, sample"):
        resolve_config({"task": TASK, "method": "cadm_vanilla", "protocol": {"batch_unit": "episode"}})
    with pytest.raises(ValueError, match="2M = 32-step windows; the episodes of pendulum have 20 steps"):
        resolve_config({"task": TASK, "method": "grbal", "preset": "paper", "protocol": {"max_episode_steps": 20},
                        "model": {"history_length": 16}})
    with pytest.raises(ValueError, match=r"burn_in \(200\) must be smaller than the training episode"):
        resolve_config({"task": TASK, "method": "rebal", "preset": "paper", "options": {"burn_in": 200}})
    from torchrl_cadm.objectives import CaDMLoss

    cfg, parts = paper_parts("cadm_vanilla")
    rollout = CaDMLoss(parts.loss.forward_model, parts.loss.context_encoder, mode="multi_step")
    with pytest.raises(ValueError, match="sample_steps"):
        fit_model(rollout, flat_data([12], 10), epochs=1, batch_unit="sample")
    with pytest.raises(ValueError, match="valid batch units"):
        fit_model(rollout, flat_data([12], 10), epochs=1, batch_unit="rows")
    g_cfg, g_parts = paper_parts("grbal")
    with pytest.warns(UserWarning, match="at least 2 M = 32 steps"):  # e.g. early CartPole data: no update
        fit_model(g_parts.loss, flat_data([20, 25], 16), epochs=1, batch_unit="window", segment_length=16,
                  valid_fraction=0.0)


def test_structural_departures_are_documented_rows():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "fidelity.md").read_text()
    rows = set(re.findall(r"^\| ([a-z]+-\d+) \|", doc, flags=re.M))
    for method in method_names():
        departures = structural_departures(method)
        ids = [d.split(":")[0] for d in departures]
        assert {"data-1", "data-2", "data-4"} <= set(ids) and set(ids) <= rows, (method, set(ids) - rows)
    assert "loss-1" in [d.split(":")[0] for d in structural_departures("cadm_pets")]
    assert {"grbal-4", "data-5"} <= {d.split(":")[0] for d in structural_departures("grbal")}
    assert {"rebal-4", "data-6"} <= {d.split(":")[0] for d in structural_departures("rebal")}
