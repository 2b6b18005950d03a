"""Segments never cross an episode, tails are masked, bootstrap batches differ per member."""

import pytest
import torch
from tensordict import TensorDict

from synthetic import damped_gain_data
from torchrl_cadm.data import (
    SegmentIndex,
    bootstrap_starts,
    episode_ids,
    gather_segments,
    make_replay_buffer,
)


def _interleaved(lengths, seed=0):
    """Frames of several episodes interleaved in storage (as from several envs), with traj ids and step counts."""
    gen = torch.Generator().manual_seed(seed)
    traj = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    step = torch.cat([torch.arange(n) for n in lengths])
    perm = torch.argsort(torch.rand(traj.numel(), generator=gen))
    # keep time order inside each episode: a stable sort by step count of a shuffled layout
    perm = perm[torch.sort(step[perm], stable=True).indices]
    return TensorDict({("collector", "traj_ids"): traj[perm], "step": step[perm]}, [traj.numel()])


def test_segments_never_cross_an_episode_and_mask_tails():
    lengths = [7, 3, 12, 1, 5]
    td = _interleaved(lengths)
    m = 4
    idx = SegmentIndex(episode_ids(td), segment_length=m)
    index, mask = idx.segments(torch.arange(len(td)))
    traj, step = td["collector", "traj_ids"], td["step"]
    assert (traj[index] == traj.unsqueeze(-1)).all()
    start_step = step.unsqueeze(-1)
    # valid steps are consecutive in time; invalid ones are exactly those past the episode's end
    length = torch.tensor(lengths)[traj].unsqueeze(-1)
    expected_valid = start_step + torch.arange(m) < length
    assert torch.equal(mask, expected_valid)
    assert torch.equal(step[index][mask], (start_step + torch.arange(m))[mask])
    # every frame starts exactly one segment; step 0 of every episode is a start with its first step valid
    assert idx.num_segments == len(td) and mask[:, 0].all()
    assert idx.num_episodes == len(lengths)


def test_episodes_from_done_flags():
    done = torch.tensor([0, 0, 1, 0, 1, 1, 0], dtype=torch.bool).unsqueeze(-1)
    td = TensorDict({("next", "done"): done}, [7])
    assert episode_ids(td).tolist() == [0, 0, 0, 1, 1, 2, 3]
    with pytest.raises(ValueError, match="traj_ids"):
        episode_ids(TensorDict({}, [3]))


def test_gather_reads_history_of_first_step_only():
    data = damped_gain_data([1.0, 2.0], episodes_per_gain=1, episode_length=6, history_length=3)
    idx = SegmentIndex(episode_ids(data), segment_length=4)
    start = torch.tensor([0, 4, 7])
    seg = gather_segments(data, *idx.segments(start))
    assert seg.shape == (3, 4)
    for j in range(4):
        assert torch.equal(seg["history", "observation_delta"][:, j], data["history", "observation_delta"][start])
    # the segment at step 4 of a 6-step episode keeps 2 valid steps; step 0 has an empty history
    assert seg["segment_mask"].tolist()[1] == [True, True, False, False]
    assert not seg["history", "mask"][0, 0].any() and seg["history", "mask"][2, 0].tolist() == [False, False, True]
    assert torch.equal(seg["observation"][0, 1:], seg["next", "observation"][0, :-1])


def test_history_layout_of_synthetic_data():
    data = damped_gain_data([1.0], episodes_per_gain=1, episode_length=8, history_length=3)
    delta = data["next", "observation"] - data["observation"]
    hist = data["history", "observation_delta"]
    assert torch.equal(hist[5, -1], delta[4]) and torch.equal(hist[5, 0], delta[2])  # newest last
    assert torch.equal(hist[1, :2], torch.zeros(2, 2)) and torch.equal(hist[1, 2], delta[0])
    assert data["history", "mask"].sum(-1).tolist() == [0, 1, 2, 3, 3, 3, 3, 3]


def test_replay_buffer_sampler_gives_segments():
    data = damped_gain_data([0.5, 1.0, 1.5], episodes_per_gain=2, episode_length=9)
    rb = make_replay_buffer(1000, segment_length=5, batch_size=64)
    rb.extend(data)
    torch.manual_seed(0)
    seg = rb.sample()
    assert seg.shape == (64, 5)
    traj = seg["collector", "traj_ids"]
    assert (traj == traj[:, :1]).all()
    assert not seg["segment_mask"].all() and seg["segment_mask"][:, 0].all()
    gain = seg["physics", "gain"]
    assert (gain == gain[:, :1]).all()
    # the index is rebuilt after extending with a new episode
    rb.extend(damped_gain_data([3.0], episodes_per_gain=1, episode_length=9, first_traj_id=6))
    assert rb.sampler.index(rb.storage).num_episodes == 7


def test_bootstrap_differs_per_member_and_split_by_episode():
    gen = torch.Generator().manual_seed(0)
    starts = torch.arange(200)
    boot = bootstrap_starts(starts, 5, gen)
    assert boot.shape == (5, 200)
    assert all(not torch.equal(boot[0], boot[e]) for e in range(1, 5))
    assert len(set(boot[0].tolist())) < 200  # with replacement
    assert torch.equal(bootstrap_starts(starts, 1)[0], starts)
    data = damped_gain_data([0.5, 1.0], episodes_per_gain=5, episode_length=20)
    idx = SegmentIndex(episode_ids(data), segment_length=4)
    train, valid = idx.split_by_episode(0.2, gen)
    assert train.numel() + valid.numel() == len(data) and valid.numel() == 2 * 20
    tr_eps = set(idx.episode_number(train).tolist())
    va_eps = set(idx.episode_number(valid).tolist())
    assert not tr_eps & va_eps and len(va_eps) == 2
    with pytest.raises(ValueError, match="valid_fraction"):
        idx.split_by_episode(1.0)
