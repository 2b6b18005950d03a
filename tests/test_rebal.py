"""ReBAL model, state tracker and loss on the synthetic hidden-gain task of ``test_grbal``."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TensorDictPrimer

from test_grbal import GainTask, segments, simulate
from torchrl_cadm.modules.rebal import ReBALDynamics, ReBALStateTracker
from torchrl_cadm.objectives.rebal_loss import ReBALLoss



@pytest.fixture(autouse=True)
def _one_thread():
    """One intra-op thread in every test: closing a TorchRL batched env raises torch's thread count
    (``BatchedEnvBase.close``), and two threads on this shared 2-core box are many times slower."""
    torch.set_num_threads(1)
    yield

T = 24
HIDDEN = 32


def episodes(obs, act) -> TensorDict:
    """Whole episodes ``[n, T]`` from their first step."""
    n, steps = act.shape[:2]
    return TensorDict(
        {"observation": obs[:, :-1], "action": act, "next": {"observation": obs[:, 1:]},
         "segment_mask": torch.ones(n, steps, dtype=torch.bool)},
        [n, steps],
    )


def make_model(seed=0):
    torch.manual_seed(seed)
    model = ReBALDynamics(GainTask(), hidden_size=HIDDEN)
    obs, act, _ = simulate(64, T, seed=321)
    model.fit_normalizers(obs[:, :-1], act, obs[:, 1:])
    return model


@pytest.fixture(scope="module")
def trained():
    model = make_model()
    loss_fn = ReBALLoss(model, bptt_length=12)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)  # the reference's learning rate
    obs, act, _ = simulate(512, T, seed=3)
    g = torch.Generator().manual_seed(0)
    for _ in range(250):
        idx = torch.randint(0, 512, (32,), generator=g)
        out = loss_fn(episodes(obs[idx], act[idx]))
        opt.zero_grad()
        out["loss_forward"].backward()
        opt.step()
    return model


def test_manual_cell_equals_fused_lstm():
    model = make_model(seed=1)
    obs, act, _ = simulate(3, 6, seed=4)
    pred, (h, c) = model.sequence_output(obs[:, :-1], act)
    state = model.zero_state((3,))
    for t in range(6):
        nxt, state = model.step(obs[:, t], act[:, t], state)
        expected = model.task.obs_postproc(obs[:, t], model.target_normalizer.denormalize(pred[:, t]))
        torch.testing.assert_close(nxt, expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(state[0], h, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(state[1], c, rtol=1e-5, atol=1e-6)


def test_error_falls_as_it_sees_more_of_the_trajectory(trained):
    obs, act, _ = simulate(300, T, seed=77)  # unseen episodes
    with torch.no_grad():
        err, _ = ReBALLoss(trained).step_errors(episodes(obs, act))
    per_step = err.mean(0)
    early, late = per_step[:2].mean(), per_step[T // 2 :].mean()
    assert late < 0.5 * early, per_step.tolist()


def test_tracker_carries_the_state_along_the_real_trajectory(trained):
    model = trained
    obs, act, _ = simulate(4, 10, seed=5)
    tracker = ReBALStateTracker(model)
    td = None
    for t in range(8):
        step = segments(obs, act, t, history=3, future=1)[:, 0].exclude("next", "segment_mask")
        if td is not None:  # what step_mdp hands over from the previous step
            step["rebal"] = td["next", "rebal"]
        td = tracker(step)
        if t == 0:
            assert td["rebal", "h"].abs().max() == 0  # H_0 = 0
        else:
            _, (h, c) = model.sequence_output(obs[:, :t], act[:, :t])
            torch.testing.assert_close(td["rebal", "h"], h, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(td["context"], torch.cat([h, c], -1), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(td["next", "rebal", "c"], td["rebal", "c"])
    # a reset (empty history) clears a stale state
    fresh = segments(obs, act, 0, history=3, future=1)[:, 0].exclude("next", "segment_mask")
    fresh["rebal"] = td["rebal"]
    assert tracker(fresh)["rebal", "h"].abs().max() == 0


def test_rollout_copies_each_env_state_into_its_candidates(trained):
    model = trained
    b, n, p = 3, 5, 2
    rows = (1, b, n, p)
    obs, act, _ = simulate(b, 12, seed=6)
    _, state = model.sequence_output(obs[:, :8], act[:, :8])
    context = torch.cat(state, -1)[None, :, None, None, :]  # the planner's member-leading layout
    st = model.init_rollout_state(context, rows)
    assert st[0].shape == (*rows, HIDDEN)
    s = obs[:, 8][None, :, None, None].expand(*rows, 2)
    actions = torch.rand(2, *rows, 1) * 2 - 1
    actions[:, :, :, 0] = act[:, 8:10].transpose(0, 1)[:, None, :, None]  # candidate 0 replays the real actions
    with torch.no_grad():
        for t in range(2):
            s, st = model.rollout_step(s, actions[t], context, st)
    assert s.shape == (*rows, 2) and st[1].shape == (*rows, HIDDEN)
    # candidate 0 of env i equals continuing env i's own trajectory in imagination
    ref_state = state
    ref = obs[:, 8]
    with torch.no_grad():
        for t in range(2):
            ref, ref_state = model.step(ref, act[:, 8 + t], ref_state)
    torch.testing.assert_close(s[0, :, 0, 0], ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(s[0, :, 0, 0], s[0, :, 0, 1])  # deterministic particles agree


def test_truncated_bptt_same_loss_different_gradients():
    obs, act, _ = simulate(8, T, seed=8)
    data = episodes(obs, act)
    grads, losses = [], []
    for bptt in (T, 4):
        model = make_model(seed=2)
        out = ReBALLoss(model, bptt_length=bptt)(data)
        out["loss_forward"].backward()
        losses.append(out["loss_forward"].detach())
        grads.append(model.lstm.weight_hh_l0.grad.clone())
    torch.testing.assert_close(losses[0], losses[1])
    assert (grads[0] - grads[1]).norm() > 1e-3 * grads[0].norm()


def test_burn_in_and_recorded_state():
    model = make_model(seed=3)
    obs, act, _ = simulate(4, T, seed=9)
    data = episodes(obs, act)
    full = ReBALLoss(model).step_errors(data)[0]
    err, mask = ReBALLoss(model, burn_in=5).step_errors(data)
    assert not mask[:, :5].any() and mask[:, 5:].all()
    torch.testing.assert_close(err, full)
    _, (h, c) = model.sequence_output(obs[:, :6], act[:, :6])
    tail = data[:, 6:].clone()
    tail["rebal"] = TensorDict({"h": h[:, None].expand(4, T - 6, HIDDEN), "c": c[:, None].expand(4, T - 6, HIDDEN)},
                               [4, T - 6])
    recorded = ReBALLoss(model, initial_state="recorded").step_errors(tail)[0]
    torch.testing.assert_close(recorded, full[:, 6:], rtol=1e-5, atol=1e-6)


def test_forward_primer_and_bad_arguments(trained):
    model = trained
    tracker = ReBALStateTracker(model)
    primer = tracker.make_tensordict_primer()
    assert isinstance(primer, TensorDictPrimer)
    assert set(primer.primers.keys(True, True)) == {("rebal", "h"), ("rebal", "c")}
    obs, act, _ = simulate(2, 4, seed=10)
    td = TensorDict({"observation": obs[:, 0], "action": act[:, 0]}, [2])
    out = model(td.clone())["next", "observation"]
    torch.testing.assert_close(out, model.predict(obs[:, 0], act[:, 0]))
    with pytest.raises(ValueError, match="valid choices"):
        ReBALLoss(model, initial_state="last")
    with pytest.raises(ValueError, match="features"):
        model.init_rollout_state(torch.zeros(1, 2, 1, 1, 5), (1, 2, 3, 1))
    with pytest.raises(ValueError, match="segments"):
        ReBALLoss(model)(td)


def _pendulum_policy(history_length, seed):
    """A small ReBAL model on Pendulum: ``(model, env with the primer, TensorDictSequential(tracker, planner))``."""
    from tensordict.nn import TensorDictSequential

    from torchrl_cadm.envs import get_task, make_env
    from torchrl_cadm.planners import DynamicsModelEnv, RandomShootingPlanner

    task = get_task("pendulum")
    torch.manual_seed(seed)
    model = ReBALDynamics(task, hidden_size=8)
    tracker = ReBALStateTracker(model)
    env = make_env(task, num_envs=2, seed=0, history_length=history_length)
    env = env.append_transform(tracker.make_tensordict_primer())
    planner = RandomShootingPlanner(DynamicsModelEnv(model, task), planning_horizon=2, num_candidates=8, seed=0)
    return model, env, TensorDictSequential(tracker, planner)


def test_tracker_in_a_real_env_rollout_with_the_package_planner():
    model, env, policy = _pendulum_policy(history_length=2, seed=0)
    td = env.rollout(5, policy)
    with torch.no_grad():
        _, (h, c) = model.sequence_output(td["observation"][:, :4], td["action"][:, :4])
    torch.testing.assert_close(td["rebal", "h"][:, 4], h, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(td["context"][:, 4], torch.cat([h, c], -1), rtol=1e-5, atol=1e-6)
    assert td["rebal", "h"][:, 0].abs().max() == 0


def test_state_survives_a_torchrl_collector_across_batches():
    from torchrl.collectors import Collector

    model, env, policy = _pendulum_policy(history_length=1, seed=1)
    collector = Collector(env, policy, frames_per_batch=8, total_frames=16)
    batches = [b.clone() for b in collector]
    collector.shutdown()
    traj = torch.cat(batches, 1)  # [2, 8]: one episode per env, split over two batches
    with torch.no_grad():
        _, (h, _) = model.sequence_output(traj["observation"][:, :6], traj["action"][:, :6])
    torch.testing.assert_close(traj["rebal", "h"][:, 6], h, rtol=1e-5, atol=1e-6)


def test_fits_through_fit_model_with_burn_in():
    from test_grbal import pendulum_buffer

    from torchrl_cadm.envs import get_task
    from torchrl_cadm.training import fit_model

    rb = pendulum_buffer(history_length=1, segment_length=10)
    torch.manual_seed(0)
    model = ReBALDynamics(get_task("pendulum"), hidden_size=8)
    result = fit_model(ReBALLoss(model, burn_in=2), rb, epochs=2, batch_size=8, valid_fraction=0.25, seed=0)
    assert len(result.train_loss) == 2 and result.train_loss[1] < result.train_loss[0]
    assert model.target_normalizer.std.ne(1).all()
