"""How data is collected, split and encoded: no length bias, no large held-out share, no padding in the context.

Each test here failed on the code before commit ``7c121bb``, which fixed these defects of the data pipeline.
"""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_cadm.data import SegmentIndex
from torchrl_cadm.envs import get_task, make_env
from torchrl_cadm.modules import ContextEncoder, StackedHistoryEncoder
from torchrl_cadm.training import resolve_config
from torchrl_cadm.training.collection import collect, episodes_per_env, set_episode_length
from torchrl_cadm.methods import get_method


class _EnvIndexController(nn.Module):
    """CartPole actions that depend on the env's row: row 0 always pushes left (falls in ~10 steps), row 1
    balances the pole (lasts long), row 2 always pushes right."""

    def forward(self, obs):
        balance = (obs[..., 2] + 0.5 * obs[..., 3] > 0).long()
        rows = torch.arange(obs.shape[0])
        push = torch.where(rows == 0, torch.zeros_like(balance), torch.where(rows == 1, balance,
                                                                              torch.ones_like(balance)))
        return nn.functional.one_hot(push, 2)


def _cartpole(num_envs=3, steps=60):
    env = make_env(get_task("cartpole"), "train", num_envs=num_envs, seed=0)
    set_episode_length(env, steps)
    return env


def _episodes_of_a_per_env_loop(env, policy, quota, seed, steps):
    """Reference: step the batched env (auto-reset) long enough, then keep each env's own first episodes."""
    env.set_seed(seed)
    roll = env.rollout(steps * max(quota) + 1, policy, break_when_any_done=False)  # [B, T]
    episodes = []
    for i, n in enumerate(quota):
        done = roll.get(("next", "done"))[i].reshape(-1)
        ends = torch.nonzero(done).squeeze(-1)[:n]
        begin = 0
        for end in ends.tolist():
            episodes.append(roll[i, begin : end + 1])
            begin = end + 1
    return episodes


def test_collect_keeps_each_envs_own_episodes_whatever_their_length():
    steps, seed = 60, 7
    policy = TensorDictModule(_EnvIndexController(), in_keys=["observation"], out_keys=["action"])
    quota = episodes_per_env(6, 3)
    expected = _episodes_of_a_per_env_loop(_cartpole(steps=steps), policy, quota, seed, steps)
    lengths = [e.shape[0] for e in expected]
    assert min(lengths[2:4]) > 2 * max(lengths[:2] + lengths[4:])  # the balancing env's episodes are the long ones

    data, returns = collect(_cartpole(steps=steps), policy, 6, seed=seed)
    ids = data.get(("collector", "traj_ids"))
    got = [data.get("observation")[ids == i] for i in torch.unique_consecutive(ids)]
    assert len(got) == 6 and returns.shape == (6,)
    for g, e in zip(got, expected):
        assert torch.equal(g, e.get("observation"))
    assert returns.tolist() == [float(e.get(("next", "reward")).sum()) for e in expected]


def test_collect_with_random_actions_returns_complete_episodes():
    data, returns = collect(_cartpole(num_envs=2, steps=30), None, 3, seed=1)
    done = data.get(("next", "done")).reshape(-1)
    assert int(done.sum()) == 3 and bool(done[-1])
    assert float(returns.sum()) == pytest.approx(float(data.get(("next", "reward")).sum()))
    assert episodes_per_env(3, 2) == [2, 1]
    with pytest.raises(ValueError, match="num_episodes"):
        episodes_per_env(0, 2)


def test_split_never_holds_out_more_than_the_fraction():
    two = SegmentIndex(torch.tensor([0] * 28 + [1] * 28), segment_length=5)
    train, valid = two.split_by_episode(0.1)
    assert train.numel() == 56 and valid.numel() == 0  # today's cpu preset at iteration 0: nothing held out
    for episodes in (3, 9, 10, 25, 40):
        idx = SegmentIndex(torch.arange(episodes).repeat_interleave(4), segment_length=2)
        train, valid = idx.split_by_episode(0.1, torch.Generator().manual_seed(0))
        assert valid.numel() == 4 * (episodes // 10)
        assert valid.numel() <= 0.1 * (train.numel() + valid.numel())


def test_fit_records_what_was_held_out():
    from tests.synthetic import DampedGainTask, damped_gain_data
    from torchrl_cadm.modules import CaDMWorldModel
    from torchrl_cadm.objectives import CaDMLoss
    from torchrl_cadm.training import fit_model

    data = damped_gain_data([0.5, 1.0], episodes_per_gain=10, episode_length=10)  # 20 episodes
    loss = CaDMLoss(CaDMWorldModel(DampedGainTask(), hidden=(8,)), mode="one_step")
    result = fit_model(loss, data, epochs=1, batch_size=32, valid_fraction=0.1, segment_length=3, seed=0)
    assert (result.num_train_episodes, result.num_valid_episodes) == (18, 2)
    assert result.as_dict()["num_valid_segments"] == 20


@pytest.mark.parametrize("method", ["cadm_vanilla", "cadm_pets", "stacked_dm"])
@pytest.mark.parametrize("task", ["cartpole", "pendulum"])
def test_recipe_encoders_share_the_world_models_action_normalizer(method, task):
    spec = get_method(method)
    cfg = resolve_config({"task": task, "method": method, "preset": "tiny"})
    parts = spec.build(spec, get_task(task), cfg)
    assert parts.encoder.action_normalizer is parts.world_model.action_normalizer
    # what the recipe fits: random actions of the task, fitted through the loss
    k = cfg["model"]["history_length"]
    n, t = 64, get_task(task)
    if t.discrete:
        action = nn.functional.one_hot(torch.randint(0, t.action_dim, (n,)), t.action_dim).float()
    else:
        action = torch.rand(n, t.action_dim) * 2 - 1
    data = TensorDict({"observation": torch.randn(n, t.obs_dim), "action": action,
                       ("next", "observation"): torch.randn(n, t.obs_dim),
                       ("history", "observation_delta"): torch.randn(n, k, t.obs_dim),
                       ("history", "action"): action.unsqueeze(1).expand(n, k, -1).clone(),
                       ("history", "mask"): torch.ones(n, k, dtype=torch.bool)}, [n])
    parts.loss.fit_normalizers(data)
    history_norm = parts.encoder.action_normalizer.normalize(data.get(("history", "action")))
    model_norm = parts.world_model.action_normalizer.normalize(action)
    assert torch.equal(history_norm[:, -1], model_norm)
    if t.discrete:  # one-hot actions are not z-scored by the model, so not by its encoder either
        assert torch.equal(history_norm, data.get(("history", "action")))


@pytest.mark.parametrize("encoder_cls", [ContextEncoder, StackedHistoryEncoder])
def test_padding_slots_contribute_nothing_to_the_context(encoder_cls):
    torch.manual_seed(0)
    k, obs_dim, act_dim, n = 5, 3, 2, 6
    enc = encoder_cls(obs_dim, act_dim, k)
    enc.fit_normalizers(torch.randn(100, k, obs_dim), torch.randn(100, k, act_dim) + 2.0)
    mask = torch.arange(k).expand(n, k) >= torch.arange(n).clamp(max=k).unsqueeze(-1)  # row i: i padding slots
    delta, action = torch.randn(n, k, obs_dim), torch.randn(n, k, act_dim)
    pad = ~mask.unsqueeze(-1)
    zeros = (delta.masked_fill(pad, 0.0), action.masked_fill(pad, 0.0))
    junk = (delta.masked_fill(pad, 7.0), action.masked_fill(pad, -3.0))
    z_zero = enc.encode(*zeros, mask=mask)
    z_junk = enc.encode(*junk, mask=mask)
    assert torch.allclose(z_zero, z_junk)
    # through the TensorDict forward, which reads ("history", "mask")
    td = TensorDict({("history", "observation_delta"): junk[0], ("history", "action"): junk[1],
                     ("history", "mask"): mask}, [n])
    assert torch.allclose(enc(td)["context"], z_zero[0])
    # real slots still matter, and without a mask every slot counts as real
    assert not torch.allclose(z_zero[0, 0], enc.encode(delta + 1.0, action, mask=mask)[0, 0])
    assert not torch.allclose(enc.encode(*junk)[0, 1:], z_zero[0, 1:])


def test_the_loss_leaves_padding_out_of_the_context():
    from tests.synthetic import DampedGainTask, damped_gain_data
    from torchrl_cadm.modules import BackwardModel, CaDMWorldModel
    from torchrl_cadm.objectives import CaDMLoss

    torch.manual_seed(0)
    task = DampedGainTask()
    enc = ContextEncoder(task.obs_dim, task.action_dim, 5, context_dim=4, hidden=(8,))
    world = CaDMWorldModel(task, context_dim=4, hidden=(8,))
    loss = CaDMLoss(world, context_encoder=enc, backward_model=BackwardModel.from_forward(world))
    data = damped_gain_data([0.5], episodes_per_gain=2, episode_length=10)
    loss.fit_normalizers(data)
    seg = data[:8].unsqueeze(-1)
    junk = seg.clone()
    pad = ~junk.get(("history", "mask")).unsqueeze(-1)
    junk.set(("history", "observation_delta"), junk.get(("history", "observation_delta")).masked_fill(pad, 5.0))
    junk.set(("history", "action"), junk.get(("history", "action")).masked_fill(pad, -5.0))
    assert bool(pad.any())
    assert torch.allclose(loss(seg)["loss_forward"], loss(junk)["loss_forward"])


def test_physics_context_normalizes_over_the_train_range_and_drives_the_planner_policy():
    from torchrl_cadm.modules import PhysicsContext

    task = get_task("crippled_halfcheetah")
    oracle = PhysicsContext(task)
    assert oracle.context_dim == 6 and oracle.in_keys == [("physics", "crippled")]
    mask = torch.zeros(2, 6)
    mask[0, 1] = 1.0
    z = oracle(TensorDict({("physics", "crippled"): mask}, [2]))["context"]
    # actuators 0-3 are crippled in training (0/1 -> -1/1); 4 and 5 never are (constant: half-width 1)
    assert torch.equal(z[0], torch.tensor([-1.0, 1.0, -1.0, -1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="misses parameter"):
        PhysicsContext(get_task("pendulum"), ranges={"mass": (0.5, 1.5)})
    # through what the recipe builds: the policy's context is each env's own normalized physics
    spec = get_method("oracle_dm")
    cfg = resolve_config({"task": "pendulum", "method": "oracle_dm", "preset": "tiny"})
    parts = spec.build(spec, get_task("pendulum"), cfg)
    env = make_env(get_task("pendulum"), "extreme", num_envs=3, seed=0)
    td = parts.encoder(env.reset())
    phys = torch.stack([td["physics", "mass"], td["physics", "length"]], -1)
    assert torch.allclose(td["context"], (phys - 1.0) / 0.25)  # train range [0.75, 1.25] for both
    assert bool((td["context"].abs() > 1).any())  # the extreme regime lies outside the training range
    assert parts.policy(td)["action"].shape == (3, 1)


def test_a_run_resumed_from_another_tree_keeps_its_first_commit_and_is_not_clean(tmp_path):
    import time as _time

    from torchrl_cadm.metadata import provenance, run_metadata

    now = provenance()
    first = {"commit": "0" * 40, "git_dirty": False}
    meta = run_metadata(["x"], _time.time(), first)
    assert meta["commit"] == first["commit"] and meta["resumed_at"] == now
    assert "resumed_at" not in run_metadata(["x"], _time.time(), now)
    import sys

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1] / "benchmarks"))
    from _sections import run_provenance

    assert run_provenance({"metadata": meta}) == (first["commit"], True)
    assert run_provenance({"metadata": {"commit": "c", "git_dirty": False}}) == ("c", False)


def test_window_batches_without_a_full_window_skip_the_update_with_a_warning():
    from tests.synthetic import DampedGainTask, damped_gain_data
    from torchrl_cadm.modules import CaDMWorldModel
    from torchrl_cadm.objectives import CaDMLoss
    from torchrl_cadm.training import fit_model

    data = damped_gain_data([1.0], episodes_per_gain=3, episode_length=5)  # 5 < 2 M = 8
    loss = CaDMLoss(CaDMWorldModel(DampedGainTask(), hidden=(8,)), mode="future")
    before = [p.clone() for p in loss.parameters()]
    with pytest.warns(UserWarning, match="no update this fit"):
        result = fit_model(loss, data, epochs=2, batch_size=2, segment_length=4, batch_unit="window", seed=0)
    assert result.steps_per_epoch == 0 and all(map(torch.isnan, torch.tensor(result.train_loss)))
    assert all(torch.equal(a, b) for a, b in zip(before, loss.parameters()))
