"""GrBAL model and loss on a synthetic hidden-parameter task (a linear system whose input gain is drawn per episode)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_cadm.envs.task import Task
from torchrl_cadm.modules.grbal import GrBALDynamics, GrBALHistoryPacker, reconstruct_transitions
from torchrl_cadm.objectives.grbal_loss import GrBALLoss



@pytest.fixture(autouse=True)
def _one_thread():
    """One intra-op thread in every test: closing a TorchRL batched env raises torch's thread count
    (``BatchedEnvBase.close``), and two threads on this shared 2-core box are many times slower."""
    torch.set_num_threads(1)
    yield

_A = torch.tensor([[0.95, 0.10], [-0.10, 0.95]])
_B = torch.tensor([0.5, 1.0])


class GainTask(Task):
    """``s' = A s + g B a`` with a per-episode gain ``g`` (hidden): only adaptation can tell its sign."""

    name = "gain"
    parameter_names = ("gain",)
    obs_dim = 2
    action_dim = 1
    episode_length = 64

    def make_base_env(self, device="cpu"):
        raise NotImplementedError("synthetic task: no simulator")

    def get_physics(self, base_env):
        return {}

    def set_physics(self, base_env, params):
        pass

    def reward(self, obs, action, next_obs):
        return -next_obs.pow(2).sum(-1)


def simulate(num_episodes: int, steps: int, seed: int):
    """Episodes of the gain task: ``obs [n, steps+1, 2]``, ``act [n, steps, 1]``, ``gain [n]``."""
    g = torch.Generator().manual_seed(seed)
    gain = (torch.rand(num_episodes, generator=g) * 1.5 + 0.5) * torch.where(
        torch.rand(num_episodes, generator=g) < 0.5, -1.0, 1.0
    )
    act = torch.rand(num_episodes, steps, 1, generator=g) * 2 - 1
    obs = [torch.randn(num_episodes, 2, generator=g)]
    for t in range(steps):
        obs.append(obs[-1] @ _A.T + gain[:, None] * _B * act[:, t])
    return torch.stack(obs, 1), act, gain


def segments(obs, act, start: int, history: int, future: int) -> TensorDict:
    """``[n, future]`` segments from step ``start`` with the ``history`` transitions before it (contract layout)."""
    n = obs.shape[0]
    lo = max(start - history, 0)
    delta = torch.zeros(n, history, 2)
    h_act = torch.zeros(n, history, 1)
    mask = torch.zeros(n, history, dtype=torch.bool)
    real = start - lo
    if real:
        delta[:, -real:] = obs[:, lo + 1 : start + 1] - obs[:, lo:start]
        h_act[:, -real:] = act[:, lo:start]
        mask[:, -real:] = True
    hist = TensorDict(
        {
            "observation_delta": delta[:, None].expand(n, future, history, 2),
            "action": h_act[:, None].expand(n, future, history, 1),
            "mask": mask[:, None].expand(n, future, history),
        },
        [n, future],
    )
    return TensorDict(
        {
            "observation": obs[:, start : start + future],
            "action": act[:, start : start + future],
            "next": {"observation": obs[:, start + 1 : start + future + 1]},
            "history": hist,
            "segment_mask": torch.ones(n, future, dtype=torch.bool),
        },
        [n, future],
    )


M = 8


def make_model(seed=0, **kw):
    torch.manual_seed(seed)
    kw = {"hidden": (32, 32), "inner_lr": 0.05, "adapt_batch": M, **kw}
    model = GrBALDynamics(GainTask(), **kw)
    obs, act, _ = simulate(64, 32, seed=123)
    model.fit_normalizers(obs[:, :-1], act, obs[:, 1:])
    return model


def meta_train(model, steps, first_order=False, seed=1, lr=3e-3):
    loss_fn = GrBALLoss(model, first_order=first_order)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    obs, act, _ = simulate(512, 3 * M, seed=seed)
    g = torch.Generator().manual_seed(seed)
    history = []
    for _ in range(steps):
        idx = torch.randint(0, obs.shape[0], (16,), generator=g)
        start = int(torch.randint(M, 2 * M + 1, (1,), generator=g))
        out = loss_fn(segments(obs[idx], act[idx], start, M, M))
        opt.zero_grad()
        out["loss_forward"].backward()
        opt.step()
        history.append(out.detach())
    return history


@pytest.fixture(scope="module")
def trained():
    model = make_model()
    meta_train(model, 250)
    return model


def test_reconstruct_transitions_matches_simulation():
    obs, act, _ = simulate(3, 12, seed=5)
    td = segments(obs, act, start=7, history=10, future=1)[:, 0]
    s, a, s1, mask = reconstruct_transitions(
        td["observation"], td["history", "observation_delta"], td["history", "action"], td["history", "mask"]
    )
    assert mask.sum(-1).tolist() == [7, 7, 7]
    torch.testing.assert_close(s[:, -7:], obs[:, 0:7])
    torch.testing.assert_close(s1[:, -7:], obs[:, 1:8])
    torch.testing.assert_close(a[:, -7:], act[:, 0:7])


def test_adaptation_lowers_error_on_the_next_transitions(trained):
    model = trained
    obs, act, _ = simulate(200, 3 * M, seed=99)  # unseen episodes
    out = GrBALLoss(model)(segments(obs, act, 2 * M, M, M))
    pre, post = out["pre_adaptation_mse"].item(), out["post_adaptation_mse"].item()
    assert post < 0.7 * pre, (pre, post)
    assert out["adapted_fraction"].item() == 1.0


def _reference_adapt(model, obs, act, nxt, mask):
    """Adapt each env with torch.func (vmap over envs of grad) through an nn.Sequential copy of theta*."""
    layers = []
    for i, (w, b) in enumerate(zip(model.weights, model.biases)):
        lin = nn.Linear(*w.shape[1:])
        lin.weight.data.copy_(w[0].T)
        lin.bias.data.copy_(b[0, 0])
        layers += [lin, nn.ReLU()] if i < len(model.weights) - 1 else [lin]
    net = nn.Sequential(*layers)
    params = {k: v.detach() for k, v in net.named_parameters()}

    def loss(p, o, a, n, m):
        pred = torch.func.functional_call(net, p, (model.normalized_input(o, a),))
        err = (pred - model.normalized_target(o, n)).pow(2).mean(-1)
        return (err * m).sum() / m.sum()

    grads = torch.func.vmap(torch.func.grad(loss), in_dims=(None, 0, 0, 0, 0))(params, obs, act, nxt, mask.float())
    return {k: params[k] - model.inner_lr * grads[k] for k in params}


def test_batched_adaptation_equals_each_env_alone():
    model = make_model(seed=3)
    obs, act, _ = simulate(5, M + 1, seed=7)
    s, a, s1 = obs[:, :M], act[:, :M], obs[:, 1 : M + 1]
    mask = torch.ones(5, M, dtype=torch.bool)
    batched = model.adapt(s, a, s1, mask)
    assert batched[0].shape == (5, 2 + 1, 32)
    for i in range(5):
        alone = model.adapt(s[i : i + 1], a[i : i + 1], s1[i : i + 1], mask[i : i + 1])
        for pb, pa in zip(batched, alone):
            torch.testing.assert_close(pb[i], pa[0], rtol=1e-5, atol=1e-6)
    ref = _reference_adapt(model, s, a, s1, mask)
    torch.testing.assert_close(batched[0], ref["0.weight"].transpose(-1, -2), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(batched[-1][:, 0], ref["4.bias"], rtol=1e-5, atol=1e-6)
    # and it moved away from theta*
    assert (batched[0] - model.weights[0]).abs().max() > 1e-4


def test_short_history_keeps_meta_weights():
    model = make_model(seed=4)
    obs, act, _ = simulate(2, M, seed=8)
    mask = torch.ones(2, M, dtype=torch.bool)
    mask[1, : M - 3] = False  # env 1 has only 3 real transitions < min_history
    adapted = model.adapt(obs[:, :M], act, obs[:, 1:], mask)
    assert (adapted[0][0] - model.weights[0][0]).abs().max() > 1e-4
    torch.testing.assert_close(adapted[0][1], model.weights[0][0].detach())


def test_second_and_first_order_gradients_differ_and_both_train():
    grads = {}
    for first_order in (False, True):
        model = make_model(seed=5)
        obs, act, _ = simulate(16, 2 * M, seed=9)
        out = GrBALLoss(model, first_order=first_order)(segments(obs, act, M, M, M))
        out["loss_forward"].backward()
        grads[first_order] = torch.cat([p.grad.flatten() for p in model.parameters()])
    diff = (grads[False] - grads[True]).norm() / grads[False].norm()
    assert diff > 1e-3, diff.item()
    for first_order in (False, True):
        model = make_model(seed=6)
        hist = meta_train(model, 120, first_order=first_order, seed=2)
        early = torch.stack([h["loss_forward"] for h in hist[:10]]).mean()
        late = torch.stack([h["loss_forward"] for h in hist[-10:]]).mean()
        assert late < 0.75 * early, (first_order, early.item(), late.item())


def _packed(model, obs, act, start):
    td = segments(obs, act, start, model.history_length, 1)[:, 0]
    return GrBALHistoryPacker(model)(td)["context"], td


def test_rollout_step_shapes_and_per_env_weights(trained):
    model = trained
    obs, act, _ = simulate(3, 2 * M, seed=11)
    ctx, td = _packed(model, obs, act, M + 2)
    b, n, p = 3, 4, 2
    rows = (1, b, n, p)
    state = model.init_rollout_state(ctx[None, :, None, None, :], rows)
    assert state[0].shape == (b, 3, 32)
    s = td["observation"][None, :, None, None, :].expand(*rows, 2)
    a = torch.rand(*rows, 1) * 2 - 1
    with torch.no_grad():
        nxt, state2 = model.rollout_step(s, a, ctx[None, :, None, None, :], state)
    assert nxt.shape == (*rows, 2) and state2 is state
    for i in range(b):  # env i's rows equal planning env i alone
        alone = model.predict(s[:, i : i + 1], a[:, i : i + 1], ctx[i : i + 1])
        torch.testing.assert_close(nxt[:, i : i + 1], alone, rtol=1e-5, atol=1e-6)
    meta = model.predict(s, a)  # theta*: differs from the adapted predictions
    assert (meta - nxt).abs().max() > 1e-4


def test_adaptation_is_cached_and_refreshed():
    model = make_model(seed=12)
    obs, act, _ = simulate(2, 2 * M, seed=13)
    ctx, _ = _packed(model, obs, act, M)
    first = model.init_rollout_state(ctx, (1, 2, 5, 1))
    assert model.init_rollout_state(ctx.clone(), (1, 2, 5, 1)) is first
    with torch.no_grad():
        model.weights[0].add_(0.01)
    assert model.init_rollout_state(ctx, (1, 2, 5, 1)) is not first


def test_tensordict_forward_and_keys(trained):
    model = trained
    obs, act, _ = simulate(4, 2 * M, seed=14)
    ctx, td = _packed(model, obs, act, M)
    td["context"] = ctx
    out = model(td.clone())
    torch.testing.assert_close(
        out["next", "observation"], model.predict(td["observation"][None, :, None], td["action"][None, :, None], ctx)[0, :, 0]
    )
    packer = GrBALHistoryPacker(model, context_key="z")
    assert packer(td.clone())["z"].shape == (4, model.context_dim)
    with pytest.raises(ValueError, match="history of length"):
        packer(segments(obs, act, M, M + 1, 1)[:, 0])


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="valid choices"):
        GrBALDynamics(GainTask(), activation="gelu")
    with pytest.raises(ValueError, match="history_length"):
        GrBALDynamics(GainTask(), adapt_batch=16, history_length=10)
    with pytest.raises(ValueError, match="segments"):
        GrBALLoss(make_model())(TensorDict({}, [4]))


def test_plans_in_a_real_env_with_the_package_planner():
    from tensordict.nn import TensorDictSequential

    from torchrl_cadm.envs import get_task, make_env
    from torchrl_cadm.planners import DynamicsModelEnv, RandomShootingPlanner

    task = get_task("pendulum")
    env = make_env(task, num_envs=2, seed=0, history_length=4)
    torch.manual_seed(0)
    model = GrBALDynamics(task, hidden=(16, 16), adapt_batch=4, inner_lr=0.1)
    planner = RandomShootingPlanner(DynamicsModelEnv(model, task), planning_horizon=3, num_candidates=16, seed=0)
    td = env.rollout(6, TensorDictSequential(GrBALHistoryPacker(model), planner))
    assert td["action"].shape == (2, 6, 1) and td["action"].abs().max() <= 2.0
    adapted = model._state_cache[2]  # the planner's last state: adapted on each env's 4 real transitions
    assert adapted[0].shape[0] == 2 and (adapted[0] - model.weights[0]).abs().amax((1, 2)).min() > 0
    expected = model.adapt_from_context(GrBALHistoryPacker(model)(td[:, -1].clone())["context"])
    torch.testing.assert_close(adapted[0], expected[0])


def test_loss_in_task_chunks_equals_one_pass():
    model = make_model(seed=15)
    obs, act, _ = simulate(20, 2 * M, seed=16)
    seg = segments(obs, act, M, M, M)
    seg["segment_mask"][3, 4:] = False
    one, chunked = GrBALLoss(model)(seg), GrBALLoss(model, task_chunk=6)(seg)
    for key in one.keys():
        torch.testing.assert_close(one[key], chunked[key])


def pendulum_buffer(history_length, segment_length):
    """Random-action Pendulum data (4 envs x 30 steps) in the package's replay buffer."""
    from torchrl_cadm.data import make_replay_buffer
    from torchrl_cadm.envs import make_env

    env = make_env("pendulum", num_envs=4, seed=0, history_length=history_length)
    torch.manual_seed(0)
    td = env.rollout(30, break_when_any_done=False)
    td["collector", "traj_ids"] = torch.arange(4)[:, None].expand(4, 30)
    threads = torch.get_num_threads()
    env.close()  # now, not at garbage collection: closing raises torch's thread count, restored here
    torch.set_num_threads(threads)
    rb = make_replay_buffer(1000, segment_length=segment_length, batch_size=8)
    rb.extend(td.reshape(-1))
    return rb


def test_fits_through_fit_model_and_evaluates_under_no_grad():
    from torchrl_cadm.envs import get_task
    from torchrl_cadm.training import fit_model

    rb = pendulum_buffer(history_length=4, segment_length=4)
    torch.manual_seed(0)
    model = GrBALDynamics(get_task("pendulum"), hidden=(16, 16), adapt_batch=4, inner_lr=0.1)
    loss = GrBALLoss(model)
    result = fit_model(loss, rb, epochs=2, batch_size=8, valid_fraction=0.25, seed=0)
    assert len(result.valid_loss) == 2 and all(v > 0 for v in result.valid_loss)
    assert model.target_normalizer.std.ne(1).all()  # refitted on the buffer
    seg = rb.sample()
    with torch.no_grad():
        quiet = loss(seg)
    loud = loss(seg)
    torch.testing.assert_close(quiet["loss_forward"], loud["loss_forward"].detach())
    assert quiet["post_adaptation_mse"] != quiet["pre_adaptation_mse"]
