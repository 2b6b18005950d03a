"""``PlanningStep`` (the per-plan folded forward) against ``predict``, and the planners' fast rollout path
against the step-by-step one."""

import pytest
import torch

from torchrl_cadm.envs import get_task
from torchrl_cadm.envs.classic import PendulumTask
from torchrl_cadm.modules import BackwardModel, CaDMWorldModel
from torchrl_cadm.planners.rollout import imagined_returns, member_context


def _fitted(model, scale=3.0, seed=0):
    """Fit the model's normalizers on random data with non-trivial statistics."""
    gen = torch.Generator().manual_seed(seed)
    e, d, a = model.ensemble_size, model.obs_dim, model.action_dim
    obs = torch.randn(e, 64, d, generator=gen) * scale + 1.0
    act = torch.randn(e, 64, a, generator=gen) * 0.5 - 0.2
    model.fit_normalizers(obs, act, obs + torch.randn(e, 64, d, generator=gen))
    return model


CASES = [  # task, ensemble size, probabilistic, context dim
    ("halfcheetah", 1, False, 10),
    ("halfcheetah", 5, True, 10),
    ("pendulum", 5, True, 0),
    ("cartpole", 1, False, 4),
    ("ant", 3, True, 6),
]


@pytest.mark.parametrize("task,e,prob,ctx_dim", CASES)
@pytest.mark.parametrize("sample", [False, True])
def test_planning_step_equals_predict(task, e, prob, ctx_dim, sample):
    model = _fitted(CaDMWorldModel(task, context_dim=ctx_dim, ensemble_size=e, probabilistic=prob, hidden=(32, 32)))
    d, a = model.obs_dim, model.action_dim
    gen = torch.Generator().manual_seed(1)
    obs = torch.randn(e, 4, 7, 2, d, generator=gen) * 2
    act = torch.rand(1, 4, 7, 1, a, generator=gen).expand(e, 4, 7, 2, a)  # an expanded view, as in the planners
    ctx = torch.randn(e, 4, 1, 1, ctx_dim, generator=gen) if ctx_dim else None  # per member and per env
    step = model.planning_step(ctx, sample=sample)
    torch.manual_seed(3)
    fast = step(obs, act)
    torch.manual_seed(3)
    ref = model.predict(obs, act, ctx, sample=sample)
    assert fast.shape == ref.shape == (e, 4, 7, 2, d)
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)


def test_planning_step_keeps_each_env_and_member_with_its_context():
    model = _fitted(CaDMWorldModel("pendulum", context_dim=3, ensemble_size=2, hidden=(16,)))
    obs = torch.randn(2, 3, 5, 1, 3)
    act = torch.rand(2, 3, 5, 1, 1)
    ctx = torch.randn(2, 3, 1, 1, 3)
    out = model.planning_step(ctx, sample=False)(obs, act)
    for m in range(2):
        for b in range(3):  # each (member, env) block alone, with only its own context
            alone = model.predict(obs[m : m + 1, b : b + 1].expand(2, 1, 5, 1, 3),
                                  act[m : m + 1, b : b + 1].expand(2, 1, 5, 1, 1), ctx[:, b : b + 1], sample=False)
            torch.testing.assert_close(out[m, b], alone[m, 0], rtol=1e-5, atol=1e-5)
    swapped = model.planning_step(ctx.flip(1), sample=False)(obs, act)
    assert not torch.allclose(swapped, out)  # the contexts matter, so the check above can fail


def test_planning_step_shared_context_and_backward_model():
    fwd = _fitted(CaDMWorldModel("halfcheetah", context_dim=4, ensemble_size=3, hidden=(16, 16)))
    back = _fitted(BackwardModel.from_forward(fwd))
    ctx = torch.randn(1, 2, 1, 4)  # one context per env shared by the members
    nxt, act = torch.randn(3, 2, 6, 18), torch.rand(3, 2, 6, 6)
    torch.testing.assert_close(back.planning_step(ctx, sample=False)(nxt, act),
                               back.predict(nxt, act, ctx, sample=False), rtol=1e-5, atol=1e-5)


class _OddPostprocTask(PendulumTask):
    """Post-processing that is not ``obs * keep + pred``: the planning step must call it."""

    def obs_postproc(self, obs, pred):
        return obs * 0.5 + pred


def test_planning_step_calls_a_general_postproc():
    task = _OddPostprocTask()
    model = _fitted(CaDMWorldModel(task, hidden=(8,)))
    step = model.planning_step(None, sample=False)
    assert step.params(5).keep is None
    obs, act = torch.randn(1, 5, 3), torch.rand(1, 5, 1)
    torch.testing.assert_close(step(obs, act), model.predict(obs, act, sample=False), rtol=1e-5, atol=1e-5)
    assert model.planning_step(None).params(5).keep is None


def test_planning_step_needs_the_context_and_the_right_env_count():
    model = CaDMWorldModel("pendulum", context_dim=2, hidden=(8,))
    with pytest.raises(ValueError, match="context"):
        model.planning_step(None)
    step = model.planning_step(torch.randn(1, 3, 1, 2))
    with pytest.raises(ValueError, match="envs"):
        step(torch.randn(1, 4, 5, 3), torch.rand(1, 4, 5, 1))


class _PredictOnly:
    """The same model seen through ``predict`` only: the planners' step-by-step path."""

    def __init__(self, model):
        self.model, self.ensemble_size, self.context_dim = model, model.ensemble_size, model.context_dim

    def predict(self, *args, **kwargs):
        return self.model.predict(*args, **kwargs)


@pytest.mark.parametrize("task,e,prob,ctx_dim", [("halfcheetah", 5, True, 10), ("cartpole", 1, False, 4)])
@pytest.mark.parametrize("sample", [False, True])
def test_fast_rollout_equals_stepwise_rollout(task, e, prob, ctx_dim, sample):
    """Same returns through the folded step with batched rewards as through ``predict`` step by step, also with
    a task that terminates (cartpole: rewards after the first predicted ``done`` are dropped)."""
    model = _fitted(CaDMWorldModel(task, context_dim=ctx_dim, ensemble_size=e, probabilistic=prob, hidden=(32,)),
                    scale=0.3)
    t = get_task(task)
    gen = torch.Generator().manual_seed(4)
    b, n, h, p = 3, 6, 12, 2 * e
    obs = torch.randn(b, t.obs_dim, generator=gen) * 0.05
    acts = torch.rand(b, n, h, t.action_dim, generator=gen)
    ctx = member_context(torch.randn(b, e, ctx_dim, generator=gen) if e > 1 else torch.randn(b, ctx_dim,
                                                                                            generator=gen), e, b)
    torch.manual_seed(5)
    fast = imagined_returns(model, t, obs, acts, ctx, num_particles=p, sample=sample)
    torch.manual_seed(5)
    slow = imagined_returns(_PredictOnly(model), t, obs, acts, ctx, num_particles=p, sample=sample)
    torch.testing.assert_close(fast, slow, rtol=1e-4, atol=1e-4)
    if task == "cartpole":  # the done mask was exercised: some trajectories end before the horizon
        assert (slow < h - 0.5).any()


def test_compiled_rollout_equals_eager():
    """``compile=True`` (one ``torch.compile``-d trajectory per shape) gives the eager returns, noise included."""
    model = _fitted(CaDMWorldModel("halfcheetah", context_dim=3, ensemble_size=2, probabilistic=True, hidden=(8,)))
    t = model.task
    gen = torch.Generator().manual_seed(6)
    obs, acts = torch.randn(2, t.obs_dim, generator=gen), torch.rand(2, 4, 3, t.action_dim, generator=gen)
    ctx = member_context(torch.randn(2, 2, 3, generator=gen), 2, 2)
    for sample in (False, True):  # sampled: the same noise too (torch's RNG inside the compiled code)
        torch.manual_seed(7)
        eager = imagined_returns(model, t, obs, acts, ctx, num_particles=4, sample=sample)
        torch.manual_seed(7)
        compiled = imagined_returns(model, t, obs, acts, ctx, num_particles=4, sample=sample, compile=True)
        torch.testing.assert_close(compiled, eager, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kind", ["rs", "cem"])
def test_recipe_planner_compile_setting_reaches_the_planner(kind):
    from torchrl_cadm.methods import build_planner

    task = "pendulum"
    model = CaDMWorldModel(task, context_dim=2, hidden=(8,))
    cfg = {"type": kind, "horizon": 3, "num_candidates": 8, "particles": 1, "elites": 2, "cem_iterations": 2,
           "alpha": 0.1}
    assert not build_planner(model, get_task(task), cfg).compile  # default: eager
    assert build_planner(model, get_task(task), {**cfg, "compile": True}).compile


def test_planning_step_edge_inputs():
    """Broadcast env dims, a non-finite observation in a column the post-processing drops, bad contexts, and a
    model without hidden layers (no planning step: the planners use predict)."""
    model = _fitted(CaDMWorldModel("halfcheetah", context_dim=2, ensemble_size=2, hidden=(8,)))
    ctx = torch.randn(2, 3, 1, 1, 2)
    step = model.planning_step(ctx, sample=False)
    obs, act = torch.randn(2, 1, 4, 1, 18), torch.rand(1, 3, 4, 1, 6)  # obs shared by the 3 envs
    torch.testing.assert_close(step(obs, act), model.predict(obs, act, ctx, sample=False), rtol=1e-5, atol=1e-5)
    obs = torch.randn(2, 3, 4, 1, 18)
    obs[0, 0, 0, 0, 0] = float("inf")  # column 0 is predicted absolute: the input's value is not used
    torch.testing.assert_close(step(obs, act.expand(2, 3, 4, 1, 6)),
                               model.predict(obs, act.expand(2, 3, 4, 1, 6), ctx, sample=False), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="same number of dims"):
        step(obs, act[0])
    with pytest.raises(ValueError, match="one per env"):
        model.planning_step(torch.randn(2, 1, 3, 1, 2))  # a context per candidate is not a per-env context
    flat = CaDMWorldModel("pendulum", hidden=())
    assert flat.planning_step(None) is None
    out = imagined_returns(flat, flat.task, torch.randn(2, 3), torch.rand(2, 5, 4, 1))
    assert out.shape == (2, 5) and torch.isfinite(out).all()
