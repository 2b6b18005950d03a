"""On a task with a hidden per-episode gain, CaDM predicts unseen gains far better than Vanilla DM.

Train on gains {0.4, 0.6, 0.8, 1.2, 1.4, 1.6}; test on unseen gains inside the range (0.5, 1.5) and
outside it (0.3, 1.8). Measured on this machine with these seeds (raw one-step MSE, mean over test
transitions): Vanilla DM 7.7e-4, Stacked DM 2.0e-4, Vanilla+CaDM 4.1e-5 (ratio CaDM / Vanilla 0.05,
Stacked / Vanilla 0.26). Only the robust orderings are asserted.
"""

import pytest
import torch

from synthetic import DampedGainTask, damped_gain_data
from torchrl_cadm.modules import BackwardModel, CaDMWorldModel, ContextEncoder, PhysicsContext, StackedHistoryEncoder
from torchrl_cadm.objectives import CaDMLoss
from torchrl_cadm.training.fit import fit_model, one_step_prediction_error

K, M = 5, 5
TRAIN_GAINS = [0.4, 0.6, 0.8, 1.2, 1.4, 1.6]
TEST_GAINS = [0.3, 0.5, 1.5, 1.8]
TASK = DampedGainTask()
HIDDEN = (64, 64)


def _loss(kind: str) -> CaDMLoss:
    torch.manual_seed(0)
    if kind == "vanilla":
        return CaDMLoss(CaDMWorldModel(TASK, hidden=HIDDEN), mode="future")
    if kind == "oracle":  # the true gain, normalized over the training range
        enc = PhysicsContext(TASK, ranges={"gain": (min(TRAIN_GAINS), max(TRAIN_GAINS))})
        return CaDMLoss(CaDMWorldModel(TASK, context_dim=enc.context_dim, hidden=HIDDEN), enc, mode="future")
    if kind == "stacked":
        enc = StackedHistoryEncoder(TASK.obs_dim, TASK.action_dim, K)
        return CaDMLoss(CaDMWorldModel(TASK, context_dim=enc.context_dim, hidden=HIDDEN), enc, mode="future")
    enc = ContextEncoder(TASK.obs_dim, TASK.action_dim, K, context_dim=4, hidden=(64, 32))
    fwd = CaDMWorldModel(TASK, context_dim=4, hidden=HIDDEN)
    return CaDMLoss(fwd, enc, BackwardModel.from_forward(fwd), mode="future_backward", beta=0.5)


@pytest.fixture(scope="module")
def errors():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny models: one thread is faster on a shared, loaded CPU
    try:
        train = damped_gain_data(TRAIN_GAINS, episodes_per_gain=6, episode_length=40, history_length=K, seed=0)
        test = damped_gain_data(TEST_GAINS, episodes_per_gain=3, episode_length=40, history_length=K, seed=1)
        out = {}
        for kind in ("vanilla", "stacked", "cadm", "oracle"):
            loss = _loss(kind)
            fit = fit_model(loss, train, epochs=30, batch_size=64, lr=3e-3, segment_length=M, seed=0)
            assert fit.train_loss[-1] < fit.train_loss[0]
            out[kind] = one_step_prediction_error(loss.forward_model, test, loss.context_encoder)
        out["gain"] = test["physics", "gain"]
        return out
    finally:
        torch.set_num_threads(threads)


def test_cadm_beats_vanilla_on_unseen_gains(errors):
    cadm, vanilla = errors["cadm"].mean(), errors["vanilla"].mean()
    assert cadm < 0.5 * vanilla, (cadm.item(), vanilla.item())
    # inside and outside the training range alike
    for g in TEST_GAINS:
        sel = errors["gain"] == g
        assert errors["cadm"][sel].mean() < 0.5 * errors["vanilla"][sel].mean(), g


def test_stacked_dm_reported_honestly(errors):
    # Stacked DM sees the same history as raw input: better than no history here, not asserted against CaDM
    stacked, vanilla = errors["stacked"].mean(), errors["vanilla"].mean()
    assert stacked < vanilla, (stacked.item(), vanilla.item())


def test_the_oracle_bounds_the_learned_context(errors):
    oracle, vanilla, cadm = errors["oracle"].mean(), errors["vanilla"].mean(), errors["cadm"].mean()
    assert oracle < 0.5 * vanilla, (oracle.item(), vanilla.item())
    assert oracle < 2.0 * cadm, (oracle.item(), cadm.item())  # no learned context should be far better than it


SIGNED_TRAIN, SIGNED_TEST = [-1.5, -1.0, 1.0, 1.5], [-1.25, 1.25]


def _signed_loss(kind: str) -> CaDMLoss:
    torch.manual_seed(0)
    if kind == "vanilla":
        return CaDMLoss(CaDMWorldModel(TASK, hidden=(32, 32)), mode="future")
    if kind == "oracle":
        enc = PhysicsContext(TASK, ranges={"gain": (min(SIGNED_TRAIN), max(SIGNED_TRAIN))})
        return CaDMLoss(CaDMWorldModel(TASK, context_dim=enc.context_dim, hidden=(32, 32)), enc, mode="future")
    enc = ContextEncoder(TASK.obs_dim, TASK.action_dim, K, context_dim=4, hidden=(32, 16))
    fwd = CaDMWorldModel(TASK, context_dim=4, hidden=(32, 32))
    enc.share_action_normalizer(fwd.action_normalizer)
    return CaDMLoss(fwd, enc, BackwardModel.from_forward(fwd), mode="future_backward", beta=0.5)


@pytest.fixture(scope="module")
def closed_loop_returns():
    """Each model fit on random-action data of gains {-1.5, -1, 1, 1.5}, then MPC (random shooting, 200 candidates,
    horizon 10) on 3 episodes of each unseen gain -1.25 / +1.25. Measured here: mean return Vanilla DM -54, CaDM
    -15, oracle -14 (seeds 1-3 of the data and models: -59 / -10 / -8, -41 / -8 / -7, -15 / -6 / -5)."""
    from synthetic import damped_gain_episode
    from tensordict.nn import TensorDictSequential
    from torchrl_cadm.planners import DynamicsModelEnv, RandomShootingPlanner

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train = damped_gain_data(SIGNED_TRAIN, episodes_per_gain=6, episode_length=40, history_length=K, seed=0)
        out = {}
        for kind in ("vanilla", "cadm", "oracle"):
            loss = _signed_loss(kind)
            fit_model(loss, train, epochs=30, batch_size=64, lr=3e-3, segment_length=M, seed=0)
            planner = RandomShootingPlanner(DynamicsModelEnv(loss.forward_model, TASK), planning_horizon=10,
                                            num_candidates=200)
            policy = planner if loss.context_encoder is None else TensorDictSequential(loss.context_encoder, planner)
            torch.manual_seed(1)
            out[kind] = damped_gain_episode(policy, [g for g in SIGNED_TEST for _ in range(3)], history_length=K)
        return out
    finally:
        torch.set_num_threads(threads)


def test_mpc_with_the_learned_context_earns_more_on_unseen_gains(closed_loop_returns):
    """The gain's sign flips between episodes, so a model without context predicts the average (no) effect of an
    action; with the context inferred from the last K transitions the planner controls every unseen gain."""
    cadm, vanilla = closed_loop_returns["cadm"].mean(), closed_loop_returns["vanilla"].mean()
    assert cadm > 0.5 * vanilla, (cadm.item(), vanilla.item())  # returns are <= 0: at most half the cost
    negative = slice(0, 3)  # the unseen negative gain, where acting on the average gain pushes the wrong way
    assert closed_loop_returns["cadm"][negative].mean() > 0.5 * closed_loop_returns["vanilla"][negative].mean()


def test_mpc_with_the_true_gain_earns_at_least_as_much(closed_loop_returns):
    oracle, cadm = closed_loop_returns["oracle"].mean(), closed_loop_returns["cadm"].mean()
    assert oracle >= cadm - 0.1 * abs(cadm), (oracle.item(), cadm.item())
