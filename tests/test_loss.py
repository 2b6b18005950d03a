"""CaDMLoss: gradient routing, modes, masks, ensembles, keys; fit_model's bookkeeping."""

import math

import pytest
import torch

from synthetic import DampedGainTask, damped_gain_data
from torchrl_cadm.data import SegmentIndex, episode_ids, gather_segments
from torchrl_cadm.modules import BackwardModel, CaDMWorldModel, ContextEncoder, StackedHistoryEncoder
from torchrl_cadm.objectives import CaDMLoss
from torchrl_cadm.training.fit import fit_model

K, M, CTX = 4, 3, 3
TASK = DampedGainTask()


def _models(ensemble_size=1, probabilistic=False, seed=0):
    torch.manual_seed(seed)
    enc = ContextEncoder(2, 1, K, context_dim=CTX, hidden=(16,), ensemble_size=ensemble_size)
    fwd = CaDMWorldModel(TASK, context_dim=CTX, hidden=(16, 16), ensemble_size=ensemble_size, probabilistic=probabilistic)
    return enc, fwd, BackwardModel.from_forward(fwd)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny models: one thread is much faster than two on a shared, loaded CPU."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def data():
    return damped_gain_data([0.5, 1.0, 2.0], episodes_per_gain=2, episode_length=12, history_length=K, seed=3)


def _segments(data, starts, m=M):
    idx = SegmentIndex(episode_ids(data), m)
    return gather_segments(data, *idx.segments(torch.as_tensor(starts)))


def _loss(*models, fitted_on=None, **kw):
    loss = CaDMLoss(*models, **kw)
    if fitted_on is not None:
        loss.fit_normalizers(fitted_on)
    return loss


def _grad_norms(module, value):
    module.zero_grad(set_to_none=True)
    value.backward(retain_graph=True)
    return {n: (0.0 if p.grad is None else p.grad.abs().sum().item()) for n, p in module.named_parameters()}


def test_backward_term_reaches_the_encoder_but_not_the_forward_model(data):
    enc, fwd, bwd = _models()
    loss = _loss(fwd, enc, bwd, fitted_on=data)
    out = loss(_segments(data, torch.arange(0, 60, 5)))
    grads = _grad_norms(loss, out["loss_backward"])
    assert all(v > 0 for n, v in grads.items() if n.startswith("context_encoder."))
    assert all(v > 0 for n, v in grads.items() if n.startswith("backward_model."))
    assert all(v == 0 for n, v in grads.items() if n.startswith("forward_model."))
    # beta scales the backward term only
    out2 = _loss(fwd, enc, bwd, beta=1.0)(_segments(data, torch.arange(0, 60, 5)))
    assert torch.allclose(out2["loss_backward"], 2 * out["loss_backward"])
    assert torch.allclose(out2["loss_forward"], out["loss_forward"])


def test_modes_use_the_steps_they_say(data):
    enc, fwd, bwd = _models()
    seg = _segments(data, torch.tensor([0, 13, 30]))
    assert seg["segment_mask"].all()
    perturbed = seg.clone()
    perturbed["next", "observation"][:, 1:] += 5.0  # later steps only
    outs = {}
    for mode in ("one_step", "future", "future_backward", "multi_step"):
        loss = _loss(fwd, enc, bwd, mode=mode, fitted_on=data)
        outs[mode] = (loss(seg), loss(perturbed))
    one, one_p = outs["one_step"]
    assert torch.equal(one["loss_forward"], one_p["loss_forward"]) and one["num_valid"] == 3
    fut, fut_p = outs["future"]
    assert fut_p["loss_forward"] > fut["loss_forward"] and fut["num_valid"] == 9
    assert fut["loss_backward"] == 0 and outs["future_backward"][0]["loss_backward"] > 0
    assert torch.equal(outs["future_backward"][0]["loss_forward"], fut["loss_forward"])
    # future = mean of the three one-step terms; one_step = the first of them
    per_step = [_loss(fwd, enc, mode="future")(seg[:, j : j + 1])["loss_forward"] for j in range(M)]
    assert torch.allclose(fut["loss_forward"], torch.stack(per_step).mean(), atol=1e-6)
    assert torch.allclose(one["loss_forward"], per_step[0])
    # multi-step: same first step, different later steps (fed-back predictions); M=1 equals future
    multi = outs["multi_step"][0]
    assert not torch.allclose(multi["loss_forward"], fut["loss_forward"])
    m1 = _loss(fwd, enc, bwd, mode="multi_step")(seg[:, :1])
    assert torch.allclose(m1["loss_forward"], per_step[0])


def test_multi_step_feeds_predictions_back(data):
    enc, fwd, _ = _models()
    loss = _loss(fwd, enc, mode="multi_step", fitted_on=data)
    seg = _segments(data, torch.tensor([2, 20]))
    # the second step's input is the model's prediction, so the real observation at step 1 is not read
    changed = seg.clone()
    changed["observation"][:, 1:] += 3.0
    assert torch.equal(loss(seg)["loss_forward"], loss(changed)["loss_forward"])
    fut = _loss(fwd, enc, mode="future")
    assert not torch.equal(fut(seg)["loss_forward"], fut(changed)["loss_forward"])


def test_masked_steps_add_nothing_and_step_zero_is_trained(data):
    enc, fwd, bwd = _models()
    loss = _loss(fwd, enc, bwd, fitted_on=data)
    # the segment at step 10 of a 12-step episode: steps 0, 1 valid, step 2 past the end
    seg = _segments(data, torch.tensor([10, 0]))
    assert seg["segment_mask"].tolist() == [[True, True, False], [True, True, True]]
    base = loss(seg)
    g_base = _grad_norms(loss, base["loss_forward"] + base["loss_backward"])
    junk = seg.clone()
    junk["next", "observation"][0, 2] = 1e6
    junk["observation"][0, 2] = -1e6
    out = loss(junk)
    assert torch.equal(out["loss_forward"], base["loss_forward"])
    assert torch.equal(out["loss_backward"], base["loss_backward"])
    assert _grad_norms(loss, out["loss_forward"] + out["loss_backward"]) == g_base
    assert base["num_valid"] == 5
    # a batch holding only the first segment of an episode (empty history) gives a non-zero gradient
    first = _segments(data, torch.tensor([0]))
    assert not first["history", "mask"][0, 0].any()
    grads = _grad_norms(loss, loss(first)["loss_forward"])
    assert all(v > 0 for n, v in grads.items() if n.startswith("forward_model.net"))


def test_nll_and_logvar_bounds_for_probabilistic_members(data):
    enc, fwd, bwd = _models(ensemble_size=2, probabilistic=True)
    loss = _loss(fwd, enc, bwd, fitted_on=data)
    seg = _segments(data, torch.tensor([[1, 5], [14, 30]]))  # [E=2, B=2, M]
    out = loss(seg)
    obs, act, nxt = (seg.get(k) for k in ("observation", "action", ("next", "observation")))
    z = enc.encode(seg["history", "observation_delta"][:, :, 0], seg["history", "action"][:, :, 0], members_leading=True,
                   mask=seg["history", "mask"][:, :, 0])
    mean, logvar = fwd.normalized_output(obs, act, z.unsqueeze(-2))
    target = fwd.normalized_target(obs, nxt)
    expected = ((mean - target).pow(2) * torch.exp(-logvar) + logvar).mean(-1).flatten(1).mean(-1).sum()
    assert torch.allclose(out["loss_forward"], expected, atol=1e-5)
    bounds = 0.01 * (fwd.max_logvar.sum() - fwd.min_logvar.sum())
    assert torch.allclose(out["loss_logvar_bounds"], bounds)
    expected_wd = fwd.weight_decay_loss() + enc.weight_decay_loss() + bwd.weight_decay_loss()
    assert torch.allclose(out["loss_weight_decay"], expected_wd)


def _member(model, e, cls, **kw):
    """A one-member copy of member ``e`` of ``model``."""
    single = cls(TASK, context_dim=model.context_dim if hasattr(model, "context_dim") else CTX, **kw)
    state = {}
    for name, value in model.state_dict().items():
        state[name] = value[e : e + 1] if name.startswith("net.layers") else value
    single.load_state_dict(state)
    return single


def test_batched_ensemble_equals_per_member_loop(data):
    enc, fwd, bwd = _models(ensemble_size=3, probabilistic=True)
    loss = _loss(fwd, enc, bwd, fitted_on=data)
    starts = torch.tensor([[0, 7, 33], [2, 2, 50], [11, 40, 60]])
    seg = _segments(data, starts)
    out = loss(seg)
    total = {"loss_forward": 0.0, "loss_backward": 0.0}
    for e in range(3):
        enc_e = ContextEncoder(2, 1, K, context_dim=CTX, hidden=(16,))
        enc_e.load_state_dict({n: (v[e : e + 1] if n.startswith("net.") else v) for n, v in enc.state_dict().items()})
        fwd_e = _member(fwd, e, CaDMWorldModel, hidden=(16, 16), probabilistic=True)
        bwd_e = _member(bwd, e, BackwardModel, hidden=(16, 16))
        out_e = CaDMLoss(fwd_e, enc_e, bwd_e)(seg[e])
        for k in total:
            total[k] = total[k] + out_e[k]
    for k, v in total.items():
        assert torch.allclose(out[k], v, atol=1e-5), k
    # a [B, M] batch is shared by every member
    shared = loss(seg[0])
    assert shared["num_valid"] == 3 * seg[0]["segment_mask"].sum()
    with pytest.raises(ValueError, match="ensemble_size"):
        loss(seg[:2])


def test_keys_are_configurable(data):
    enc, fwd, bwd = _models()
    seg = _segments(data, torch.tensor([3, 17, 40]))
    ref = _loss(fwd, enc, bwd, fitted_on=data)(seg)
    renamed = seg.clone()
    for old, new in [
        ("observation", "obs"),
        (("next", "observation"), ("next", "obs")),
        (("history", "observation_delta"), ("past", "d")),
        ("segment_mask", "valid"),
    ]:
        renamed.rename_key_(old, new)
    loss = CaDMLoss(fwd, enc, bwd)
    loss.set_keys(observation="obs", next_observation=("next", "obs"), history_observation_delta=("past", "d"),
                  segment_mask="valid")  # fmt: skip
    assert ("past", "d") in loss.in_keys and "valid" in loss.in_keys
    out = loss(renamed)
    assert torch.equal(out["loss_forward"], ref["loss_forward"])
    assert torch.equal(out["loss_backward"], ref["loss_backward"])
    with pytest.raises(ValueError, match="accepted"):
        loss.set_keys(nonsense="x")


def test_baselines_and_bad_arguments(data):
    _, fwd, bwd = _models()
    vanilla = CaDMLoss(CaDMWorldModel(TASK, hidden=(8,)))
    vanilla.fit_normalizers(data)
    out = vanilla(_segments(data, torch.tensor([0, 5])))
    assert out["loss_backward"] == 0 and ("history", "observation_delta") not in vanilla.in_keys
    stacked_enc = StackedHistoryEncoder(2, 1, K)
    stacked = CaDMLoss(CaDMWorldModel(TASK, context_dim=stacked_enc.context_dim, hidden=(8,)), stacked_enc)
    stacked.fit_normalizers(data)
    assert torch.isfinite(stacked(_segments(data, torch.tensor([0, 5])))["loss_forward"])
    with pytest.raises(ValueError, match="valid modes"):
        CaDMLoss(fwd, mode="two_step")
    with pytest.raises(ValueError, match=r"\[B, M\]"):
        vanilla(_segments(data, torch.zeros(2, 2, 2, dtype=torch.long)))


def test_fit_model_reports_per_epoch_losses_and_refits_normalizers(data):
    enc, fwd, bwd = _models(ensemble_size=2, probabilistic=True)
    loss = CaDMLoss(fwd, enc, bwd)
    torch.manual_seed(0)
    result = fit_model(loss, data, epochs=4, batch_size=16, valid_fraction=0.2, segment_length=M, seed=0, lr=3e-3)
    assert len(result.train_loss) == len(result.valid_loss) == 4
    assert all(math.isfinite(v) for v in result.train_loss + result.valid_loss)
    assert result.train_loss[-1] < result.train_loss[0]
    assert result.num_train_segments + result.num_valid_segments == len(data)
    assert result.num_valid_segments == 12  # one of six 12-step episodes
    assert len(result.metrics["valid/mse_forward"]) == 4 and "train/loss_weight_decay" in result.metrics
    target = TASK.targ_proc(data["observation"], data["next", "observation"])
    assert torch.allclose(fwd.target_normalizer.mean, target.mean(0), atol=1e-6)
    again = fit_model(loss, data, epochs=0, segment_length=M)
    assert again.train_loss == [] and again.valid_loss == []


def test_fit_model_reads_a_torchrl_replay_buffer(data):
    from torchrl_cadm.data import make_replay_buffer

    rb = make_replay_buffer(1000, segment_length=2, batch_size=8)
    rb.extend(data)
    loss = CaDMLoss(CaDMWorldModel(TASK, hidden=(8,)), mode="future")
    result = fit_model(loss, rb, epochs=2, batch_size=32, seed=1, valid_fraction=0.0)
    assert len(result.train_loss) == 2 and math.isnan(result.valid_loss[0])
    assert result.num_train_segments == len(data) and result.num_valid_segments == 0
    with pytest.raises(ValueError, match="empty"):
        fit_model(loss, make_replay_buffer(10), epochs=1)


class _TrueInverse(BackwardModel):
    """The damped system's exact inverse dynamics at one known gain: from ``(s', a)`` it predicts ``s`` exactly."""

    gain, dt, damping = 1.0, 0.1, 0.5

    def inverse(self, next_obs, action):
        x_next, v_next = next_obs[..., 0], next_obs[..., 1]
        v = (v_next - self.dt * self.gain * action[..., 0]) / (1 - self.dt * self.damping)
        return torch.stack([x_next - self.dt * v_next, v], -1)

    def normalized_output(self, state, action, context=None):
        return self.normalized_target(self.inverse(state, action), state), None


def test_the_backward_term_scores_predicting_s_from_s_prime():
    """A backward model that is exact in the backward direction (s from s', a) has zero backward loss, on a system
    whose two directions differ: fed s instead of s', the same model is far off."""
    one_gain = damped_gain_data([1.0], episodes_per_gain=3, episode_length=12, history_length=K, seed=5)
    enc, fwd, _ = _models()
    exact = _TrueInverse.from_forward(fwd)
    loss = _loss(fwd, enc, exact, fitted_on=one_gain)
    batch = _segments(one_gain, torch.arange(0, 30, 3))
    out = loss(batch)
    assert float(out["mse_backward"]) < 1e-8
    obs, action, next_obs = batch["observation"], batch["action"], batch["next", "observation"]
    from_s = exact.normalized_target(exact.inverse(obs, action), obs)  # the wrong direction's prediction
    assert float((from_s - exact.normalized_target(obs, next_obs)).pow(2).mean()) > 1e-2


class _SpyLoss(torch.nn.Module):
    """A loss that records which segment starts each member's batch holds (observation x = the start's index)."""

    in_keys = ["observation", "action", ("next", "observation")]
    sample_steps = "first"

    def __init__(self, ensemble_size):
        super().__init__()
        self.ensemble_size = ensemble_size
        self.weight = torch.nn.Parameter(torch.zeros(()))
        self.seen = [[] for _ in range(ensemble_size)]

    def fit_normalizers(self, data):
        pass

    def forward(self, batch):
        from tensordict import TensorDict

        if self.training:
            starts = batch["observation"][..., 0, 0].long()  # [E, B]
            for member in range(self.ensemble_size):
                self.seen[member] += starts[member].tolist()
        return TensorDict({"loss_forward": self.weight * 0 + (self.weight - 1) ** 2})


def test_each_member_trains_on_its_own_bootstrap_of_the_train_units():
    """With an ensemble, every member sees as many units per epoch as there are train units, drawn with replacement
    (repeats, some left out) from the train episodes only, and no two members see the same units."""
    data = damped_gain_data([1.0], episodes_per_gain=10, episode_length=20, history_length=K, seed=1)
    data["observation"][:, 0] = torch.arange(data.shape[0], dtype=torch.float32)  # each step names itself
    spy = _SpyLoss(ensemble_size=3)
    result = fit_model(spy, data, epochs=1, batch_size=16, valid_fraction=0.1, segment_length=M, seed=0)
    assert result.num_valid_episodes == 1 and result.num_train_units == 9 * 20
    seen = [sorted(s) for s in spy.seen]
    episodes = {start // 20 for member in seen for start in member}
    assert len(episodes) == 9  # the held-out episode is never trained on
    assert all(len(s) == result.num_train_units for s in seen)
    assert all(len(set(s)) < len(s) for s in seen)  # repeats: a resample, not a shuffle of the same units
    assert seen[0] != seen[1] and seen[1] != seen[2] and seen[0] != seen[2]
