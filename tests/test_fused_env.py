"""``backend="fused"`` (:class:`FusedTaskEnv`) against ``backend="serial"``: same specs, same data, same seeds."""

import warnings

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from torchrl_cadm.envs import FusedTaskEnv, get_task, make_env, task_names
from torchrl_cadm.envs.mujoco.sims import unwrap_mujoco_env

from test_envs_core import _BlowUpTask  # pendulum whose state turns NaN on step 3 when the mass is >= 1e6

GYM_TASKS = ["cartpole", "pendulum", "halfcheetah", "crippled_halfcheetah", "ant", "slim_humanoid"]
DMC_TASKS = [name for name in task_names() if name.startswith("dmc_")]


def short_task(name: str, episode_length: int):
    """The task ``name`` with a short episode (an unregistered subclass: make_env passes the object)."""
    cls = type(get_task(name))
    return type(f"Short{cls.__name__}", (cls,), {"episode_length": episode_length})()


def random_actions(task, steps: int, num_envs: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    if task.discrete:
        return torch.nn.functional.one_hot(torch.randint(task.action_dim, (steps, num_envs), generator=gen),
                                           task.action_dim)
    return torch.rand(steps, num_envs, task.action_dim, generator=gen) * 2 - 1


def drive(env, actions, partial_reset_at=None, mask=None):
    """Step ``actions`` with ``step_and_maybe_reset``; optionally a partial reset; return (data, roots)."""
    root = env.reset()
    data, roots = [], []
    for t, action in enumerate(actions):
        if t == partial_reset_at:
            root = env.reset(root.set("_reset", mask.clone()))
        root.set("action", action)
        out, root = env.step_and_maybe_reset(root)
        data.append(out.clone())
        roots.append(root.clone())
    return torch.stack(data, 1), torch.stack(roots, 1)


def assert_same(a, b):
    keys_a, keys_b = set(a.keys(True, True)), set(b.keys(True, True))
    assert keys_a == keys_b, keys_a ^ keys_b
    for key in keys_a:
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        assert torch.equal(x, y), key


def both(task, **kwargs):
    return (make_env(task, backend="serial", **kwargs), make_env(task, backend="fused", **kwargs))


@pytest.mark.parametrize("name", GYM_TASKS)
def test_fused_equals_serial(name):
    """Several short episodes with truncation, a partial reset and staggered auto-resets: identical data."""
    task = short_task(name, 6)
    serial, fused = both(task, regime="train", num_envs=3, seed=5, history_length=4)
    for key in ("full_observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec",
                "full_state_spec"):
        assert getattr(serial, key) == getattr(fused, key), key
    actions = random_actions(task, 22, 3)
    mask = torch.tensor([[True], [False], [True]])
    data_s, roots_s = drive(serial, actions, partial_reset_at=3, mask=mask)
    data_f, roots_f = drive(fused, actions, partial_reset_at=3, mask=mask)
    assert_same(data_s, data_f)
    assert_same(roots_s, roots_f)
    done = data_f["next", "done"].squeeze(-1)
    assert done.sum() >= 6 and not torch.equal(done[0], done[1])  # several episodes, staggered
    assert data_f["next", "truncated"].any()
    assert data_f["is_init"][:, 1:].any()  # auto-resets happened mid-stream
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        check_env_specs(fused)


@pytest.mark.parametrize("name", DMC_TASKS)
def test_fused_dmc_equals_serial(name):
    """dm_control tasks: the suite envs stepped directly give the serial data, also when the suite's own time
    limit (a LAST step with discount 1: truncation) comes before the step counter's."""
    task = short_task(name, 6)
    serial, fused = both(task, regime="moderate", num_envs=2, seed=5, history_length=3)
    for key in ("full_observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec"):
        assert getattr(serial, key) == getattr(fused, key), key
    for handle in [*(worker.base_env for worker in serial.base_env._envs), *fused.handles]:
        handle._env._step_limit = 4  # the suite env's own episode limit
    actions = random_actions(task, 12, 2)
    mask = torch.tensor([[False], [True]])
    data_s, roots_s = drive(serial, actions, partial_reset_at=2, mask=mask)
    data_f, roots_f = drive(fused, actions, partial_reset_at=2, mask=mask)
    assert_same(data_s, data_f)
    assert_same(roots_s, roots_f)
    assert data_f["next", "truncated"][0, 3].item() and data_f["next", "step_count"][0, 3].item() == 4


def test_cartpole_terminations_match():
    task = get_task("cartpole")
    serial, fused = both(task, regime="extreme", num_envs=4, seed=1, history_length=2)
    actions = random_actions(task, 60, 4, seed=3)
    data_s, _ = drive(serial, actions)
    data_f, _ = drive(fused, actions)
    assert data_f["next", "terminated"].sum() >= 4
    assert_same(data_s, data_f)


def test_rollout_and_seed_chain_match():
    serial, fused = both("pendulum", regime="moderate", num_envs=2, seed=None, history_length=0)
    assert serial.set_seed(11) == fused.set_seed(11)
    torch.manual_seed(0)
    a = serial.rollout(12, break_when_any_done=True)
    torch.manual_seed(0)
    b = fused.rollout(12, break_when_any_done=True)
    assert "history" not in b.keys()
    assert_same(a, b)


def test_partial_reset_keeps_the_other_envs():
    env = make_env("pendulum", "extreme", num_envs=3, seed=0, backend="fused", history_length=3)
    draws = [[], [], []]
    td = env.reset()
    for i in range(3):
        draws[i].append(float(td["physics", "mass"][i]))
    for _ in range(4):
        td = env.rand_step(td)["next"]
    before = td.clone()
    td = env.reset(td.set("_reset", torch.tensor([[False], [True], [False]])))
    keep = torch.tensor([0, 2])
    assert_same(td[keep].exclude("is_init"), before[keep].exclude("is_init"))
    assert not td["is_init"][keep].any() and td["is_init"][1].all()
    assert td["step_count"][1].item() == 0 and not td["history", "mask"][1].any()
    assert torch.equal(td["history", "observation_delta"][1], torch.zeros(3, 3))
    # env 1's second draw is the second draw of its own seeded generator
    ref = make_env("pendulum", "extreme", num_envs=3, seed=0, backend="serial", history_length=3)
    ref_td = ref.reset()
    ref_td = ref.reset(ref_td.set("_reset", torch.tensor([[False], [True], [False]])))
    assert td["physics", "mass"][1] == ref_td["physics", "mass"][1]


# ---------------------------------------------------------------------- instability guard
def test_guard_matches_serial_and_spares_the_other_envs():
    regime = [{"mass": [1e6], "length": [1.0]}, {"mass": [1.0], "length": [1.0]}]
    serial, fused = both(_BlowUpTask(), regime=regime, num_envs=4, seed=2, history_length=2)
    actions = random_actions(get_task("pendulum"), 8, 4)
    with pytest.warns(RuntimeWarning, match="unstable"):
        data_s, _ = drive(serial, actions)
    with pytest.warns(RuntimeWarning, match="unstable"):
        data_f, _ = drive(fused, actions)
    assert_same(data_s, data_f)
    heavy = data_f["physics", "mass"][:, 0] >= 1e6
    assert heavy.any() and (~heavy).any()
    truncated = data_f["next", "truncated"].squeeze(-1)
    assert truncated[heavy, 2].all() and not truncated[~heavy].any()
    assert fused.num_unstable == int(truncated.sum())
    assert all(torch.isfinite(v).all() for v in data_f.values(True, True) if v.is_floating_point())


def test_guard_on_a_blown_up_mujoco_sim():
    env = make_env("halfcheetah", "extreme", num_envs=2, seed=0, backend="fused", history_length=2)
    td = env.reset()
    unwrap_mujoco_env(env.handles[1]).data.qvel[:] = 1e12
    with pytest.warns(RuntimeWarning, match="1 of 2 envs"):
        out = env.step(td.set("action", torch.zeros(2, 6)))
    assert out["next", "truncated"].squeeze(-1).tolist() == [False, True]
    assert torch.equal(out["next", "observation"][1], td["observation"][1])
    assert out["next", "reward"][1].item() == 0.0 and torch.isfinite(out["next", "observation"]).all()


@pytest.mark.parametrize("name", DMC_TASKS)
def test_guard_on_a_blown_up_dmc_sim_matches_serial(name):
    """A dm_control simulator blown up mid-episode: no PhysicsError, truncated with a warning, as serial."""
    serial, fused = both(name, regime="extreme", num_envs=2, seed=0, history_length=2)
    outs = []
    for env, handles in ((serial, [w.base_env for w in serial.base_env._envs]), (fused, fused.handles)):
        td = env.reset()
        handles[1].physics.data.qvel[:] = 1e12
        with pytest.warns(RuntimeWarning, match="unstable"):
            outs.append(env.step(td.set("action", torch.zeros(2, 6)))["next"])
        assert handles[1].physics._warnings_cause_exception  # dm_control's own setting (raise) is restored
    assert_same(*outs)
    assert outs[1]["truncated"].squeeze(-1).tolist() == [False, True]


# ---------------------------------------------------------------------- collectors, errors
def test_collector_gives_the_serial_data():
    task = short_task("halfcheetah", 7)
    weights = torch.randn(task.obs_dim, task.action_dim, generator=torch.Generator().manual_seed(0))
    policy = TensorDictModule(lambda obs: torch.tanh(obs @ weights), in_keys=["observation"], out_keys=["action"])
    batches = {}
    for backend in ("serial", "fused"):
        env = make_env(task, num_envs=2, seed=4, backend=backend, history_length=3)
        collector = Collector(env, policy, frames_per_batch=20, total_frames=40)
        batches[backend] = torch.cat([batch.clone() for batch in collector], 1)
        collector.shutdown()
    assert batches["fused"].shape == (2, 20)
    assert_same(batches["serial"], batches["fused"])
    assert batches["fused"]["next", "truncated"].any()


def test_max_steps_sets_the_truncation_limit():
    env = make_env("pendulum", num_envs=2, seed=0, backend="fused", history_length=0)
    assert env.max_steps == get_task("pendulum").episode_length
    env.max_steps = 3
    td = env.rollout(3, break_when_any_done=False)
    assert td["next", "truncated"].squeeze(-1).tolist() == [[False, False, True]] * 2


def test_backend_errors():
    with pytest.raises(ValueError, match="valid backends: serial, parallel, fused"):
        make_env("pendulum", backend="threads")
    with pytest.raises(ValueError, match="contradicts"):
        make_env("pendulum", parallel=True, backend="fused")
    with pytest.raises(ValueError, match="num_envs"):
        FusedTaskEnv("pendulum", num_envs=0)
    with pytest.raises(ValueError, match="history_length"):
        FusedTaskEnv("pendulum", history_length=-1)
    no_sim = type("NoSimPendulum", (type(get_task("pendulum")),), {"gym_id": None})()
    with pytest.raises(ValueError, match="backend 'serial' or 'parallel'"):
        make_env(no_sim, backend="fused")
    assert make_env(no_sim, num_envs=1, history_length=0).__class__.__name__ == "TransformedEnv"  # serial default


# ---------------------------------------------------------------------- default backend, pinned corners
def test_fused_is_the_default_backend_where_supported():
    from torchrl.envs import TransformedEnv

    from torchrl_cadm.envs import default_backend

    for name in GYM_TASKS + DMC_TASKS:
        assert default_backend(name) == "fused"
    assert isinstance(make_env("pendulum", num_envs=2, history_length=1), FusedTaskEnv)
    assert isinstance(make_env("pendulum", num_envs=2, history_length=1, backend="serial"), TransformedEnv)


def test_corners_per_env_equals_a_serial_env_of_pinned_corners():
    """make_eval_env's layout: env i draws only from its own corner, as SerialEnv(make_single_env(task, [c_i]))."""
    from torchrl.envs import Compose, InitTracker, SerialEnv, StepCounter, TransformedEnv

    from torchrl_cadm.envs import TransitionHistory, make_single_env, regime_corners
    from torchrl_cadm.training.evaluate import make_eval_env

    task = short_task("cartpole", 5)
    corners = regime_corners(task, "moderate") + regime_corners(task, "extreme")
    fused = FusedTaskEnv(task, "moderate", 4, history_length=2, corners_per_env=[[c] for c in corners])
    serial = TransformedEnv(
        SerialEnv(4, [lambda c=c: make_single_env(task, [c]) for c in corners]),
        Compose(TransitionHistory(2, task.obs_dim, task.action_dim), StepCounter(max_steps=5), InitTracker()))
    assert fused.set_seed(3) == serial.set_seed(3)
    actions = random_actions(task, 16, 4)
    data_s, roots_s = drive(serial, actions)
    data_f, roots_f = drive(fused, actions)
    assert_same(data_s, data_f)
    assert_same(roots_s, roots_f)
    forces = data_f["physics", "force"]
    for i, corner in enumerate(corners):
        assert set(forces[i].tolist()) <= set(corner["force"])
    env, layout = make_eval_env(get_task("pendulum"), ["moderate", "extreme"], 2, history_length=3)
    assert isinstance(env, FusedTaskEnv) and env.batch_size == (len(layout),) == (8,)
    with pytest.raises(ValueError, match="one regime per env"):
        FusedTaskEnv("pendulum", num_envs=2, corners_per_env=["train"])


# ---------------------------------------------------------------------- hot-path caches keep behaviour
def test_physics_written_in_place_is_emitted_again_true():
    env = make_env("pendulum", "extreme", num_envs=2, seed=0, history_length=0)
    td = env.reset()
    truth = td["physics", "mass"].clone()
    td["physics", "mass"].zero_()  # someone writes into the emitted tensor
    out, _ = env.step_and_maybe_reset(td.set("action", torch.zeros(2, 1)))
    assert torch.equal(out["next", "physics", "mass"], truth)


def test_user_edited_inputs_are_read_not_the_cached_arrays():
    """The history and step count come from the input tensordict even when it holds new tensors or edits."""
    serial, fused = both("pendulum", regime="train", num_envs=2, seed=1, history_length=3)
    outs = []
    for env in (serial, fused):
        td = env.reset()
        td.set("action", torch.ones(2, 1))
        _, td = env.step_and_maybe_reset(td)
        td["observation"][0] += 1.0  # edited in place
        td.set("step_count", td["step_count"] + 5)  # replaced
        td.set(("history", "observation_delta"), td["history", "observation_delta"] * 2)
        outs.append(env.step(td.set("action", torch.zeros(2, 1)))["next"])
    assert_same(*outs)


def test_auto_reset_of_extra_root_entries_matches_torchrl():
    """Entries the env does not write (policy outputs, nested too) are zeroed for the reset envs at a partial
    auto-reset and kept at a full one, as TorchRL's maybe_reset does."""
    task = short_task("pendulum", 3)
    serial, fused = both(task, regime="train", num_envs=3, seed=0, history_length=1)
    roots = []
    for env in (serial, fused):
        td = env.reset()
        _, td = env.step_and_maybe_reset(td.set("action", torch.zeros(3, 1)))
        td = env.reset(td.set("_reset", torch.tensor([[True], [False], [True]])))  # staggered episodes
        out = []
        for t in range(7):
            td.set("action", torch.full((3, 1), 0.5))
            td.set(("policy", "state"), torch.full((3, 2), float(t + 1)))
            _, td = env.step_and_maybe_reset(td)
            out.append(td.clone())
        roots.append(torch.stack(out, 1))
    assert_same(*roots)
    zeroed = (roots[1]["policy", "state"] == 0).all(-1)
    assert zeroed.any() and not zeroed.all()


def test_each_family_gets_its_batched_stepper():
    from test_envs_core import _WarningTask

    from torchrl_cadm.envs.mujoco.steppers import MujocoBatchStepper
    from torchrl_cadm.envs.steppers import BatchedSimStepper, LoopStepper

    kinds = {name: type(FusedTaskEnv(name, num_envs=2, history_length=0)._stepper).__name__ for name in GYM_TASKS}
    assert {kinds[n] for n in ("halfcheetah", "crippled_halfcheetah", "ant", "slim_humanoid")} == {
        MujocoBatchStepper.__name__}
    assert kinds["cartpole"] == kinds["pendulum"] == BatchedSimStepper.__name__
    nominal = [{"mass": [1.0], "length": [1.0]}]
    assert isinstance(FusedTaskEnv(_BlowUpTask(), nominal)._stepper, LoopStepper)  # its simulator overrides step
    warned = FusedTaskEnv(_WarningTask(), nominal, history_length=0)  # the task overrides unstable
    td = warned.reset()
    flags = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            out, td = warned.step_and_maybe_reset(td.set("action", torch.zeros(1, 1)))
            flags.append(bool(out["next", "truncated"]))
    assert flags == [False, True, False]
    assert [str(w.message) for w in caught if "unstable" in str(w.message)]


def test_outputs_are_plain_cpu_tensordicts():
    """The hot path's tensordict construction gives what TensorDict(...) would: device on every node."""
    from tensordict import TensorDict

    env = make_env("pendulum", num_envs=2, seed=0, history_length=2)
    td = env.reset()
    out, root = env.step_and_maybe_reset(td.set("action", torch.zeros(2, 1)))
    for data in (td, out["next"], root):
        assert type(data) is TensorDict and data.device == torch.device("cpu")
        assert data["history"].device == data["physics"].device == torch.device("cpu")
        assert data["history"].batch_size == data.batch_size == (2,)
    assert torch.equal(root.to_tensordict()["observation"], out["next", "observation"])
