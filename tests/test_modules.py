"""Tests of torchrl_cadm.modules: ensemble layers, normalizers, history encoders, forward / backward dynamics."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_cadm.envs.task import Task
from torchrl_cadm.modules import (
    BackwardModel,
    CaDMWorldModel,
    ContextEncoder,
    EnsembleLinear,
    EnsembleMLP,
    Normalizer,
    StackedHistoryEncoder,
)


class ToyTask(Task):
    """HalfCheetah-like processing on a 4-d state: preproc [o0, sin o1, cos o1, o2, o3], target [s'0, s'1:-s1:]."""

    name = "toy"
    parameter_names = ("gain",)
    obs_dim = 4
    action_dim = 2
    episode_length = 10

    def make_base_env(self, device="cpu"):
        raise NotImplementedError

    def get_physics(self, base_env):
        raise NotImplementedError

    def set_physics(self, base_env, params):
        raise NotImplementedError

    def reward(self, obs, action, next_obs):
        return obs[..., 0]

    def obs_preproc(self, obs):
        return torch.cat([obs[..., :1], obs[..., 1:2].sin(), obs[..., 1:2].cos(), obs[..., 2:]], dim=-1)

    def targ_proc(self, obs, next_obs):
        return torch.cat([next_obs[..., :1], next_obs[..., 1:] - obs[..., 1:]], dim=-1)

    def obs_postproc(self, obs, pred):
        return torch.cat([pred[..., :1], obs[..., 1:] + pred[..., 1:]], dim=-1)


TASK = ToyTask()


@pytest.fixture(autouse=True)
def _seed_and_one_thread():
    """Seeded, and one thread: these small nets are ~20x faster single-threaded on the shared 2-core box."""
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def member_mlp(mlp: EnsembleMLP, e: int) -> nn.Sequential:
    """Member ``e`` of an EnsembleMLP as a plain nn.Linear / SiLU stack with copied weights."""
    layers = []
    for i, layer in enumerate(mlp.layers):
        lin = nn.Linear(layer.in_features, layer.out_features)
        with torch.no_grad():
            lin.weight.copy_(layer.weight[e].T)
            lin.bias.copy_(layer.bias[e, 0])
        layers.append(lin)
        if i < len(mlp.layers) - 1:
            layers.append(nn.SiLU())
    return nn.Sequential(*layers)


# ---------------------------------------------------------------------------------------------- ensemble
def test_batched_ensemble_equals_member_loop_forward_and_gradients():
    mlp = EnsembleMLP(7, 3, hidden=(16, 16), ensemble_size=4, weight_decays=None)
    x = torch.randn(4, 2, 5, 7)
    out = mlp(x)
    assert out.shape == (4, 2, 5, 3)
    out.pow(2).sum().backward()
    for e in range(4):
        ref = member_mlp(mlp, e)
        ref_out = ref(x[e])
        torch.testing.assert_close(out[e], ref_out, rtol=1e-5, atol=1e-5)
        ref_out.pow(2).sum().backward()
        for i, layer in enumerate(mlp.layers):
            lin = ref[2 * i]
            torch.testing.assert_close(layer.weight.grad[e], lin.weight.grad.T, rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(layer.bias.grad[e, 0], lin.bias.grad, rtol=1e-4, atol=1e-5)


def test_shared_input_equals_expanded_input():
    mlp = EnsembleMLP(6, 2, hidden=(8,), ensemble_size=3)
    x = torch.randn(1, 10, 6)
    torch.testing.assert_close(mlp(x), mlp(x.expand(3, 10, 6)))


@pytest.mark.parametrize("activation", ["swish", "relu", "tanh"])
def test_no_grad_inplace_activation_path_matches_autograd_path(activation):
    mlp = EnsembleMLP((3, 2), 4, hidden=(8, 8), activation=activation, ensemble_size=2)
    obs, ctx = torch.randn(2, 5, 3), torch.randn(2, 1, 2)
    with torch.no_grad():
        fast = mlp(obs, ctx)
    torch.testing.assert_close(fast, mlp(obs, ctx))


def test_split_input_first_layer_equals_concatenated_input():
    split = EnsembleMLP((5, 2, 3), 4, hidden=(12, 12), ensemble_size=3)
    whole = EnsembleMLP(10, 4, hidden=(12, 12), ensemble_size=3)
    whole.load_state_dict(split.state_dict())
    obs, act = torch.randn(3, 2, 6, 7, 5), torch.randn(3, 2, 6, 7, 2)
    ctx = torch.randn(3, 2, 1, 1, 3)  # fixed per env: broadcast over candidates and steps
    full = torch.cat([obs, act, ctx.expand(3, 2, 6, 7, 3)], dim=-1)
    obs.requires_grad_(True)
    ctx.requires_grad_(True)
    out = split(obs, act, ctx)
    torch.testing.assert_close(out, whole(full), rtol=1e-5, atol=1e-5)
    # a context with fewer dims has its batch dims read as a prefix
    torch.testing.assert_close(split(obs, act, ctx[:, :, 0]), out, rtol=1e-5, atol=1e-5)
    # gradients: weights, and the broadcast context gets the sum over the rows it was broadcast to
    full = torch.cat([obs, act, ctx.expand(3, 2, 6, 7, 3)], dim=-1)
    out.square().sum().backward()
    grads = [p.grad.clone() for p in split.parameters()]
    g_obs, g_ctx = obs.grad.clone(), ctx.grad.clone()
    obs.grad = ctx.grad = None
    whole(full).square().sum().backward()
    for g, p in zip(grads, whole.parameters()):
        torch.testing.assert_close(g, p.grad, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(g_obs, obs.grad, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(g_ctx, ctx.grad, rtol=1e-4, atol=1e-4)
    # parts whose shapes cannot be merged (no part has the full shape) still broadcast correctly
    a, b = torch.randn(3, 4, 1, 5), torch.randn(3, 1, 6, 2)
    ref = whole(torch.cat([a.expand(3, 4, 6, 5), b.expand(3, 4, 6, 2), torch.zeros(3, 4, 6, 3)], -1))
    torch.testing.assert_close(split(a, b, torch.zeros(3, 1, 1, 3)), ref, rtol=1e-5, atol=1e-5)


def test_init_truncated_normal_and_zero_bias():
    layer = EnsembleLinear(400, 300, ensemble_size=2)
    std = 1 / (2 * math.sqrt(400))
    assert layer.weight.abs().max() <= 2 * std + 1e-7
    # a normal truncated at 2 std has std 0.8796 * std
    assert abs(layer.weight.std().item() / std - 0.8796) < 0.02
    assert torch.all(layer.bias == 0)
    assert layer.weight.shape == (2, 400, 300) and layer.bias.shape == (2, 1, 300)


def test_weight_decay_equals_formula():
    wds = (1e-3, 2e-3, 3e-3)
    mlp = EnsembleMLP(4, 2, hidden=(5, 6), ensemble_size=3, weight_decays=wds)
    expected = sum(w * (layer.weight**2).sum() / 2 for w, layer in zip(wds, mlp.layers))
    torch.testing.assert_close(mlp.weight_decay_loss(), expected)
    assert mlp.weight_decay_loss().requires_grad


def test_bad_arguments_raise_value_errors():
    with pytest.raises(ValueError, match="swish"):
        EnsembleMLP(3, 2, hidden=(4,), activation="gelu-ish")
    with pytest.raises(ValueError, match="one value per layer"):
        EnsembleMLP(3, 2, hidden=(4,), weight_decays=(1.0,))
    layer = EnsembleLinear(3, 2, ensemble_size=4)
    with pytest.raises(ValueError, match="E=4"):
        layer(torch.randn(2, 5, 3))
    with pytest.raises(ValueError, match="input part"):
        EnsembleLinear((3, 1), 2)(torch.randn(1, 5, 3))


# ---------------------------------------------------------------------------------------------- normalizer
def test_normalizer_fit_round_trip_mask_and_constant_features():
    norm = Normalizer(3)
    x = torch.randn(50, 4, 3) * torch.tensor([2.0, 0.5, 0.0]) + torch.tensor([1.0, -3.0, 7.0])
    norm.fit(x)
    y = norm.normalize(x)
    torch.testing.assert_close(y[..., :2].reshape(-1, 2).mean(0), torch.zeros(2), atol=1e-5, rtol=0)
    torch.testing.assert_close(y[..., :2].reshape(-1, 2).std(0, unbiased=False), torch.ones(2), atol=1e-4, rtol=0)
    assert norm.std[2] == 1.0  # constant feature keeps std 1 (no 1e10 blow-up)
    torch.testing.assert_close(norm.denormalize(y), x, atol=1e-5, rtol=1e-5)
    mask = torch.zeros(50, 4, dtype=torch.bool)
    mask[:, 0] = True
    norm.fit(x, mask)
    torch.testing.assert_close(norm.mean, x[:, 0].mean(0))
    ident = Normalizer(3, identity=True)
    ident.fit(x)
    assert torch.equal(ident.normalize(x), x) and torch.equal(ident.denormalize(x), x)
    with pytest.raises(ValueError, match="\\[..., 3\\]"):
        norm.fit(torch.zeros(5, 2))


# ---------------------------------------------------------------------------------------------- encoders
def _history(batch=(6,), k=5):
    return torch.randn(*batch, k, TASK.obs_dim), torch.randn(*batch, k, TASK.action_dim)


def test_context_encoder_keys_and_shapes_through_tensordict():
    delta, act = _history()
    td = TensorDict({("history", "observation_delta"): delta, ("history", "action"): act}, [6])
    single = ContextEncoder(TASK.obs_dim, TASK.action_dim, 5)
    assert single(td.clone())["context"].shape == (6, 10)
    enc = ContextEncoder(TASK.obs_dim, TASK.action_dim, 5, context_dim=7, ensemble_size=3)
    out = enc(td.clone())
    assert out["context"].shape == (6, 3, 7)
    torch.testing.assert_close(out["context"].movedim(1, 0), enc.encode(delta, act))
    enc.set_keys(context=("agent", "z"), action="past_actions")
    assert enc.in_keys == [("history", "observation_delta"), "past_actions", ("history", "mask")]
    assert enc.out_keys == [("agent", "z")]
    td2 = TensorDict({("history", "observation_delta"): delta, "past_actions": act}, [6])
    assert enc(td2)["agent", "z"].shape == (6, 3, 7)
    ctor = ContextEncoder(TASK.obs_dim, TASK.action_dim, 5, delta_key="d", action_key="a", context_key="c")
    assert ctor(TensorDict({"d": delta, "a": act}, [6]))["c"].shape == (6, 10)
    with pytest.raises(ValueError, match="valid names"):
        enc.set_keys(bogus="x")
    with pytest.raises(ValueError, match="expected history"):
        enc.encode(delta[..., :3, :], act)


def test_context_encoder_members_leading_routes_rows_to_their_member():
    enc = ContextEncoder(TASK.obs_dim, TASK.action_dim, 5, ensemble_size=3)
    delta, act = _history(batch=(3, 4))  # per-member bootstrap batches [E, B, K, .]
    z = enc.encode(delta, act, members_leading=True)
    assert z.shape == (3, 4, 10)
    for e in range(3):
        torch.testing.assert_close(z[e], enc.encode(delta[e], act[e])[e])


def test_stacked_history_layout_and_normalization():
    enc = StackedHistoryEncoder(TASK.obs_dim, TASK.action_dim, 5, ensemble_size=2)
    delta, act = _history(batch=(30,))
    delta = delta * 3 + 1
    enc.fit_normalizers(delta, act)
    z = enc.encode(delta, act)
    assert z.shape == (2, 30, 5 * (TASK.obs_dim + TASK.action_dim)) and enc.context_dim == z.shape[-1]
    d = (delta - delta.reshape(-1, 4).mean(0)) / delta.reshape(-1, 4).std(0, unbiased=False)
    a = (act - act.reshape(-1, 2).mean(0)) / act.reshape(-1, 2).std(0, unbiased=False)
    expected = torch.cat([d.flatten(-2), a.flatten(-2)], dim=-1)  # K deltas oldest first, then K actions
    torch.testing.assert_close(z[1], expected, atol=1e-4, rtol=1e-4)
    assert list(enc.parameters()) == []


def test_encoder_shares_model_action_normalizer():
    model = CaDMWorldModel(TASK, context_dim=10)
    enc = ContextEncoder(TASK.obs_dim, TASK.action_dim, 5, action_normalizer=model.action_normalizer)
    obs, act = torch.randn(40, 4), torch.randn(40, 2) * 5 + 2
    model.fit_normalizers(obs, act, obs + 0.1)
    enc.fit_normalizers(*_history(batch=(40,)))  # must not refit the shared action normalizer
    torch.testing.assert_close(enc.action_normalizer.mean, act.mean(0))
    assert enc.delta_normalizer.identity  # raw deltas by default, as the original
    late = StackedHistoryEncoder(TASK.obs_dim, TASK.action_dim, 5)
    late.share_action_normalizer(model.action_normalizer)
    late.fit_normalizers(*_history(batch=(40,)))
    assert late.action_normalizer is model.action_normalizer
    torch.testing.assert_close(late.action_normalizer.mean, act.mean(0))


# ---------------------------------------------------------------------------------------------- dynamics
def _batch(e=3, b=(8,)):
    return torch.randn(e, *b, TASK.obs_dim), torch.randn(e, *b, TASK.action_dim)


def _fitted(model, n=64):
    obs, act = torch.randn(n, 4) * 2, torch.randn(n, 2)
    model.fit_normalizers(obs, act, obs + torch.randn(n, 4) * 0.3)
    return model


def test_predict_with_broadcast_context_equals_full_context():
    model = _fitted(CaDMWorldModel(TASK, context_dim=10, ensemble_size=3, hidden=(32, 32)))
    obs, act = _batch(b=(2, 5, 4))  # [E, B envs, N candidates, P particles]
    ctx = torch.randn(3, 2, 1, 1, 10)
    small = model.predict(obs, act, ctx, sample=False)
    full = model.predict(obs, act, ctx.expand(3, 2, 5, 4, 10).contiguous(), sample=False)
    assert small.shape == (3, 2, 5, 4, TASK.obs_dim)
    torch.testing.assert_close(small, full, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="context of width 10"):
        model.predict(obs, act)


def test_prediction_inverts_the_normalized_target():
    """A network that outputs exactly the normalized target must give back the true other state."""
    for cls in (CaDMWorldModel, BackwardModel):
        model = _fitted(cls(TASK, hidden=(8,)))
        obs, nxt = torch.randn(1, 6, 4), torch.randn(1, 6, 4)
        target = model.normalized_target(obs, nxt)
        model.normalized_output = lambda *a, **k: (target, None)
        state, wanted = (nxt, obs) if cls is BackwardModel else (obs, nxt)
        torch.testing.assert_close(model.predict(state, torch.zeros(1, 6, 2)), wanted, atol=1e-5, rtol=1e-5)


def test_fit_normalizers_statistics_and_backward_sharing():
    fwd = CaDMWorldModel(TASK, hidden=(8,))
    back = BackwardModel.from_forward(fwd)
    assert back.obs_normalizer is fwd.obs_normalizer and back.net.layers[0].in_sizes == fwd.net.layers[0].in_sizes
    obs, act = torch.randn(100, 4) * 3, torch.randn(100, 2)
    nxt = obs + torch.randn(100, 4)
    fwd.fit_normalizers(obs, act, nxt)
    shared_mean = fwd.obs_normalizer.mean.clone()
    back.fit_normalizers(obs, act, nxt)
    torch.testing.assert_close(fwd.obs_normalizer.mean, shared_mean)  # owner's statistics (of s_t) kept
    torch.testing.assert_close(fwd.obs_normalizer.mean, TASK.obs_preproc(obs).mean(0))
    torch.testing.assert_close(fwd.target_normalizer.mean, TASK.targ_proc(obs, nxt).mean(0))
    torch.testing.assert_close(back.target_normalizer.mean, TASK.targ_proc(nxt, obs).mean(0))
    own = BackwardModel(TASK, hidden=(8,))
    own.fit_normalizers(obs, act, nxt)
    torch.testing.assert_close(own.obs_normalizer.mean, TASK.obs_preproc(nxt).mean(0))


def test_probabilistic_logvar_stays_within_trainable_bounds():
    model = CaDMWorldModel(TASK, ensemble_size=2, probabilistic=True, hidden=(16,))
    with torch.no_grad():
        for layer in model.net.layers:
            layer.weight.mul_(200.0)  # huge raw outputs
    obs, act = _batch(e=2, b=(500,))
    _, logvar = model.normalized_output(obs * 10, act * 10)
    # the soft upper bound is exceeded by at most softplus(min - max) = 2.8e-5 (PETS' double softplus)
    assert logvar.max() <= 0.5 + 1e-4 and logvar.min() >= -10.0 - 1e-5
    assert logvar.max() > 0.4 and logvar.min() < -9.9  # both bounds are reached, so both are active
    assert {n for n, p in model.named_parameters() if "logvar" in n} == {"max_logvar", "min_logvar"}
    assert abs(model.logvar_bound_loss().item() - 0.01 * (4 * 0.5 + 4 * 10.0)) < 1e-6


def test_sampling_uses_each_members_own_variance():
    model = _fitted(CaDMWorldModel(TASK, ensemble_size=3, probabilistic=True, hidden=(8,)))
    obs, act = _batch(e=3, b=(2000,))
    mean = torch.randn(3, 2000, 4) * 0.1
    logvar = torch.log(torch.tensor([0.01, 1.0, 4.0])).view(3, 1, 1).expand(3, 2000, 4)
    model.normalized_output = lambda *a, **k: (mean, logvar)
    sampled = model.predict(obs, act)
    noise = model.target_normalizer.normalize(TASK.targ_proc(obs, sampled)) - mean
    for e, var in enumerate((0.01, 1.0, 4.0)):
        assert abs(noise[e].var().item() / var - 1) < 0.1
    torch.testing.assert_close(
        model.predict(obs, act, sample=False), TASK.obs_postproc(obs, model.target_normalizer.denormalize(mean))
    )


def test_deterministic_predict_is_the_mean_and_has_no_logvar():
    model = _fitted(CaDMWorldModel(TASK, ensemble_size=2, hidden=(8,)))
    obs, act = _batch(e=2)
    mean, logvar = model.normalized_output(obs, act)
    assert logvar is None and mean.shape == (2, 8, 4)
    torch.testing.assert_close(model.predict(obs, act), model.predict(obs, act, sample=False))


def test_world_model_tensordict_forward_routes_member_contexts():
    model = _fitted(CaDMWorldModel(TASK, context_dim=10, ensemble_size=3, hidden=(16,)))
    obs, act = torch.randn(5, 4), torch.randn(5, 2)
    ctx = torch.randn(5, 3, 10)  # [B, E, ctx] as a ContextEncoder with 3 members writes it
    td = TensorDict({"observation": obs, "action": act, "context": ctx}, [5])
    per_member = torch.stack([model.predict(obs[None], act[None], ctx[None, :, e], sample=False)[e] for e in range(3)])
    torch.testing.assert_close(model(td.clone())["next", "observation"], per_member.mean(0))
    model.member = 2
    torch.testing.assert_close(model(td.clone())["next", "observation"], per_member[2])
    model.set_keys(prediction="pred")
    assert "pred" in model(td.clone()).keys()
    assert model.in_keys == ["observation", "action", "context"]


def test_backward_loss_gradient_reaches_the_encoder():
    enc = ContextEncoder(TASK.obs_dim, TASK.action_dim, 5, ensemble_size=2)
    back = BackwardModel(TASK, context_dim=10, ensemble_size=2, hidden=(16,))
    z = enc.encode(*_history(batch=(2, 7)), members_leading=True)
    obs, act = _batch(e=2, b=(7,))
    mean, _ = back.normalized_output(obs, act, z)
    (mean - back.normalized_target(obs, obs + 1)).pow(2).mean().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.parameters())


def test_default_weight_decays_follow_the_reference():
    model = CaDMWorldModel(TASK)
    assert model.net.weight_decays == (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
    enc = ContextEncoder(4, 2, 10)
    assert enc.net.weight_decays == (2.5e-5, 5e-5, 7.5e-5, 7.5e-5)
    assert [layer.out_features for layer in enc.net.layers] == [256, 128, 64, 10]
    assert enc.net.layers[0].in_features == 10 * (4 + 2)


def test_discrete_task_keeps_one_hot_actions_unnormalized():
    class DiscreteToy(ToyTask):
        discrete = True

    model = CaDMWorldModel(DiscreteToy(), hidden=(8,))
    act = torch.nn.functional.one_hot(torch.randint(0, 2, (50,)), 2).float()
    model.fit_normalizers(torch.randn(50, 4), act, torch.randn(50, 4))
    assert torch.equal(model.action_normalizer.normalize(act), act)


def _gain_data(n, gen):
    """s' depends on an unobserved gain g, given to the model as a 1-d context."""
    obs, act = torch.randn(n, 4, generator=gen), torch.randn(n, 2, generator=gen)
    gain = torch.rand(n, 1, generator=gen) * 1.5 + 0.5
    nxt = obs + 0.3 * gain * torch.cat([act, act], -1)
    nxt[:, :1] = gain * act[:, :1]
    return obs, act, gain, nxt


def test_context_model_learns_a_hidden_gain_that_vanilla_cannot():
    gen = torch.Generator().manual_seed(1)
    train, test = _gain_data(256, gen), _gain_data(256, gen)
    errors = {}
    for context_dim in (0, 1):
        model = CaDMWorldModel(TASK, context_dim=context_dim, hidden=(32, 32), weight_decays=None)
        obs, act, gain, nxt = (x[None] for x in train)
        model.fit_normalizers(obs, act, nxt)
        opt = torch.optim.Adam(model.parameters(), lr=5e-3)
        for _ in range(150):
            opt.zero_grad()
            mean, _ = model.normalized_output(obs, act, gain)
            (mean - model.normalized_target(obs, nxt)).pow(2).mean().backward()
            opt.step()
        t_obs, t_act, t_gain, t_nxt = (x[None] for x in test)
        with torch.no_grad():
            mean, _ = model.normalized_output(t_obs, t_act, t_gain)
            errors[context_dim] = (mean - model.normalized_target(t_obs, t_nxt)).pow(2).mean().item()
    assert errors[1] < 0.03 and errors[1] < errors[0] / 3, errors
