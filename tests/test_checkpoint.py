"""Checkpoints: atomic writes, and a full round trip of models, optimizer, replay buffer and RNG states."""

import os
import random

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_cadm.data import make_replay_buffer
from torchrl_cadm.training.checkpoint import (
    load_checkpoint,
    restore_training_state,
    save_checkpoint,
    training_state,
)


def test_failed_write_keeps_previous_checkpoint_and_leaves_no_temp_file(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"iteration": 1})

    def half_write(obj, f):  # the process dies in the middle of writing
        f.write(b"PK\x03\x04 half a file")
        raise RuntimeError("killed mid-write")

    monkeypatch.setattr(torch, "save", half_write)
    with pytest.raises(RuntimeError, match="mid-write"):
        save_checkpoint(path, {"iteration": 2})
    monkeypatch.undo()
    assert load_checkpoint(path)["iteration"] == 1
    assert os.listdir(tmp_path) == ["checkpoint.pt"]


class _Opaque:
    pass


def test_save_refuses_what_the_safe_loader_could_not_read_and_names_the_entry(tmp_path):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"iteration": 1})
    with pytest.raises(TypeError, match=r"state\['extra'\]\['history'\]\[1\] is a .*_Opaque"):
        save_checkpoint(path, {"iteration": 2, "extra": {"history": [{"a": 1.0}, _Opaque()]}})
    assert load_checkpoint(path)["iteration"] == 1  # nothing written
    save_checkpoint(path, {"iteration": 3, "extra": {"ret": np.float64(2.5), "n": np.int64(4)}})
    extra = load_checkpoint(path)["extra"]
    assert extra == {"ret": 2.5, "n": 4} and type(extra["ret"]) is float and type(extra["n"]) is int


def test_missing_checkpoint_names_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        load_checkpoint(tmp_path / "nope.pt")


def _frames(n, offset=0.0):
    return TensorDict({"observation": torch.arange(n, dtype=torch.float32).unsqueeze(-1) + offset,
                       ("collector", "traj_ids"): torch.arange(n) // 5}, [n])


def _setup(seed):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))  # has buffers (running stats)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    rb = make_replay_buffer(100, segment_length=2, batch_size=4)
    return net, opt, rb


def _train_step(net, opt):
    loss = net(torch.randn(8, 3)).pow(2).mean()
    opt.zero_grad()
    loss.backward()
    opt.step()


def test_round_trip_restores_everything(tmp_path):
    net, opt, rb = _setup(0)
    _train_step(net, opt)
    rb.extend(_frames(12))
    random.seed(5)
    np.random.seed(5)
    save_checkpoint(tmp_path / "c.pt", training_state(iteration=4, modules={"net": net}, optimizer=opt, buffer=rb,
                                                      extra={"history": [1, 2]}))
    expected_next = (random.random(), np.random.rand(), torch.rand(1))
    _train_step(net, opt)
    expected_weights = [p.detach().clone() for p in net.parameters()]

    net2, opt2, rb2 = _setup(1)  # different init
    restored = restore_training_state(load_checkpoint(tmp_path / "c.pt"), modules={"net": net2}, optimizer=opt2,
                                      buffer=rb2)
    assert restored == {"iteration": 4, "extra": {"history": [1, 2]}}
    assert (random.random(), np.random.rand(), torch.rand(1)) == expected_next
    assert len(rb2) == 12 and torch.equal(rb2[:]["observation"], rb[:]["observation"])
    _train_step(net2, opt2)  # same RNG, same Adam state -> same next weights
    for a, b in zip(net2.parameters(), expected_weights):
        assert torch.equal(a, b)


def test_buffers_are_restored(tmp_path):
    net, opt, rb = _setup(0)
    net.train()
    net(torch.randn(8, 3))
    save_checkpoint(tmp_path / "c.pt", training_state(iteration=0, modules={"net": net}, optimizer=opt, buffer=rb))
    net2, opt2, rb2 = _setup(0)
    restore_training_state(load_checkpoint(tmp_path / "c.pt"), modules={"net": net2}, optimizer=opt2, buffer=rb2)
    assert torch.equal(net2[1].running_mean, net[1].running_mean)
    assert len(rb2) == 0


def test_restore_rejects_missing_models_and_full_buffers(tmp_path):
    net, opt, rb = _setup(0)
    rb.extend(_frames(5))
    state = training_state(iteration=0, modules={"net": net}, optimizer=opt, buffer=rb)
    with pytest.raises(ValueError, match=r"no weights for \['encoder'\]"):
        restore_training_state(state, modules={"net": net, "encoder": torch.nn.Linear(1, 1)}, optimizer=opt,
                               buffer=make_replay_buffer(10))
    with pytest.raises(ValueError, match="needs an empty buffer"):
        restore_training_state(state, modules={"net": net}, optimizer=opt, buffer=rb)


def test_atomic_writes_give_the_files_the_permissions_of_a_plain_open(tmp_path):
    """A run directory moves between people: its checkpoint and JSON files are as readable as any file written there
    (``tempfile.mkstemp`` alone would make them owner-only)."""
    import os

    from torchrl_cadm.training.checkpoint import save_checkpoint
    from torchrl_cadm.training.run_dir import write_json

    umask = os.umask(0o022)
    try:
        save_checkpoint(tmp_path / "c.pt", {"x": torch.zeros(1)})
        write_json(str(tmp_path / "r.json"), {"a": 1})
        with open(tmp_path / "plain", "w"):
            pass
    finally:
        os.umask(umask)
    modes = {name: (tmp_path / name).stat().st_mode & 0o777 for name in ("c.pt", "r.json", "plain")}
    assert modes == {"c.pt": 0o644, "r.json": 0o644, "plain": 0o644}
