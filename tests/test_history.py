"""TransitionHistory: exact contents (differences, actions, zero fill, mask), reset, partial resets, storage."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import GymEnv, TransformedEnv

from torchrl_cadm.envs import TransitionHistory, make_env


def _expected_history(obs, next_obs, action, t, k):
    """History at step t built by hand: transitions t-k .. t-1, right-aligned, zeros before the start."""
    delta = torch.zeros(k, obs.shape[-1])
    act = torch.zeros(k, action.shape[-1])
    mask = torch.zeros(k, dtype=torch.bool)
    for slot in range(k):
        i = t - k + slot
        if i >= 0:
            delta[slot] = next_obs[i] - obs[i]
            act[slot] = action[i].float()
            mask[slot] = True
    return delta, act, mask


@pytest.mark.parametrize("name", ["pendulum", "cartpole"])
def test_history_contents_exact(name):
    k = 4
    env = make_env(name, num_envs=2, seed=1, history_length=k)
    torch.manual_seed(0)
    td = env.rollout(7, break_when_any_done=True)
    steps = td.batch_size[1]
    assert steps >= 3
    for b in range(2):
        obs, nxt, act = td["observation"][b], td["next", "observation"][b], td["action"][b]
        for t in range(steps):
            for root, tt in ((td, t), (td["next"], t + 1)):
                delta, a, mask = _expected_history(obs, nxt, act, tt, k)
                assert torch.equal(root["history", "observation_delta"][b, t], delta), (b, t)
                assert torch.equal(root["history", "action"][b, t], a), (b, t)
                assert torch.equal(root["history", "mask"][b, t], mask), (b, t)


def test_reset_clears_and_shapes():
    env = make_env("pendulum", num_envs=3, seed=0, history_length=5)
    td = env.rollout(8)
    assert td["history", "observation_delta"].shape == (3, 8, 5, 3)
    assert td["history", "action"].shape == (3, 8, 5, 1)
    assert td["history", "mask"].dtype == torch.bool
    assert td["next", "history", "mask"][:, -1].all()
    reset = env.reset()
    assert not reset["history", "mask"].any()
    assert (reset["history", "observation_delta"] == 0).all() and (reset["history", "action"] == 0).all()


def test_partial_resets_in_a_collector_keep_each_env_history():
    """Random CartPole episodes end at different times; every step's history must still be exact."""
    k = 3
    env = make_env("cartpole", num_envs=3, seed=2, history_length=k)
    collector = Collector(env, policy=None, frames_per_batch=240, total_frames=240)
    data = next(iter(collector))
    collector.shutdown()
    assert data["next", "done"].sum() >= 3  # several episodes ended mid-batch
    for b in range(3):
        d = data[b]
        starts = d["is_init"].squeeze(-1).nonzero().squeeze(-1).tolist()
        for s, e in zip(starts, starts[1:] + [d.shape[0]]):
            ep = d[s:e]
            for t in range(ep.shape[0]):
                delta, a, mask = _expected_history(ep["observation"], ep["next", "observation"], ep["action"], t, k)
                assert torch.equal(ep["history", "observation_delta"][t], delta)
                assert torch.equal(ep["history", "action"][t], a)
                assert torch.equal(ep["history", "mask"][t], mask)
        # the root history of step t+1 is the "next" history of step t inside an episode
        same_ep = ~d["next", "done"].squeeze(-1)[:-1]
        assert torch.equal(d["history", "observation_delta"][1:][same_ep],
                           d["next", "history", "observation_delta"][:-1][same_ep])


def test_categorical_actions_are_one_hot():
    env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True),
                         TransitionHistory(2, obs_dim=4, action_dim=2))
    td = env.rollout(4)
    hist = td["next", "history", "action"]
    assert hist.shape == (4, 2, 2)
    assert torch.equal(hist[:, -1], torch.nn.functional.one_hot(td["action"], 2).float())


def test_history_is_stored_with_each_step_in_a_replay_buffer():
    env = make_env("pendulum", num_envs=2, seed=0, history_length=3)
    td = env.rollout(6)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=5)
    rb.extend(td.reshape(-1))
    sample = rb.sample()
    assert sample["history", "observation_delta"].shape == (5, 3, 3)
    idx = sample["index"]
    flat = td.reshape(-1)
    assert torch.equal(sample["history", "observation_delta"], flat["history", "observation_delta"][idx])


def test_missing_history_in_input_starts_from_zeros():
    t = TransitionHistory(2, obs_dim=1, action_dim=1)
    td = TensorDict(observation=torch.zeros(1), action=torch.ones(1))
    nxt = t._step(td, TensorDict(observation=torch.full((1,), 2.0)))
    assert torch.equal(nxt["history", "observation_delta"], torch.tensor([[0.0], [2.0]]))
    assert torch.equal(nxt["history", "mask"], torch.tensor([False, True]))


@pytest.mark.parametrize("bad", [0, -2, 1.5])
def test_bad_history_length(bad):
    with pytest.raises(ValueError, match="history_length"):
        TransitionHistory(bad, obs_dim=3, action_dim=1)
