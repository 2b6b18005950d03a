"""CartPole and Pendulum: specs in every regime, the randomized dynamics, and torch reward == env reward."""

import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_cadm.envs import REGIMES, get_task, make_env

CLASSIC = ["cartpole", "pendulum"]


@pytest.mark.parametrize("regime", REGIMES)
@pytest.mark.parametrize("name", CLASSIC)
def test_check_env_specs(name, regime):
    env = make_env(name, regime, num_envs=2, seed=0, history_length=3)
    check_env_specs(env, seed=0)


def test_task_metadata():
    cart, pend = get_task("cartpole"), get_task("pendulum")
    assert (cart.obs_dim, cart.action_dim, cart.discrete, cart.episode_length) == (4, 2, True, 200)
    assert (pend.obs_dim, pend.action_dim, pend.discrete, pend.episode_length) == (3, 1, False, 200)
    env = make_env("pendulum", num_envs=1, history_length=1)
    spec = env.action_spec
    assert torch.equal(spec.space.low, -torch.ones(1, 1)) and torch.equal(spec.space.high, torch.ones(1, 1))
    assert make_env("cartpole", num_envs=1, history_length=1).action_spec.shape == (1, 2)


@pytest.mark.parametrize("name", CLASSIC)
def test_physics_round_trip(name):
    task = get_task(name)
    base = task.make_base_env()
    params = {n: np.float32(0.5 + i) for i, n in enumerate(task.parameter_names)}
    task.set_physics(base, params)
    got = task.get_physics(base)
    assert {n: float(v) for n, v in got.items()} == {n: float(v) for n, v in params.items()}


def _simulator(name, params):
    """The gymnasium env of a reset base env of ``name`` with ``params`` applied."""
    task = get_task(name)
    base = task.make_base_env()
    base.set_seed(0)
    base.reset()
    task.set_physics(base, params)
    return base._env.unwrapped


@pytest.mark.parametrize("force,length", [(5.0, 0.4), (18.0, 0.85), (2.0, 0.15)])
def test_cartpole_dynamics_use_force_and_length(force, length):
    sim = _simulator("cartpole", {"force": force, "length": length})
    sim.state = np.zeros(4)
    obs = sim.step(1)[0]
    # from rest, pushed right: Barto-Sutton-Anderson equations with pole half-length `length`
    mass_cart, mass_pole, tau = 1.0, 0.1, 0.02
    total = mass_cart + mass_pole
    temp = force / total
    thetaacc = -temp / (length * (4.0 / 3.0 - mass_pole / total))
    xacc = temp - mass_pole * length * thetaacc / total
    np.testing.assert_allclose(obs, [0.0, tau * xacc, 0.0, tau * thetaacc], rtol=1e-6)


@pytest.mark.parametrize("mass,length", [(0.2, 1.8), (1.25, 0.75), (1.8, 0.2)])
def test_pendulum_dynamics_match_the_reference(mass, length):
    sim = _simulator("pendulum", {"mass": mass, "length": length})
    th, thdot, a = 0.7, -0.3, 0.4
    sim.state = np.array([th, thdot])
    obs, reward, *_ = sim.step(np.array([a], dtype=np.float32))
    g, dt = 10.0, 0.05
    a32 = float(np.float32(a))  # the action as the env receives it
    u = 2.0 * a32  # agent actions in [-1, 1] are torques in [-2, 2]
    new_thdot = thdot + (-3 * g / (2 * length) * math.sin(th + math.pi) + 3.0 / (mass * length**2) * u) * dt
    new_thdot = min(max(new_thdot, -8.0), 8.0)
    new_th = th + new_thdot * dt
    np.testing.assert_allclose(obs, [math.cos(new_th), math.sin(new_th), new_thdot], rtol=1e-5, atol=1e-6)
    assert reward == pytest.approx(-(th**2 + 0.1 * thdot**2 + 0.001 * a32**2))


@pytest.mark.parametrize("regime", REGIMES)
@pytest.mark.parametrize("name", CLASSIC)
def test_torch_reward_and_done_equal_env(name, regime):
    task = get_task(name)
    env = make_env(name, regime, num_envs=3, seed=4, history_length=1)
    torch.manual_seed(0)
    td = env.rollout(150, break_when_any_done=False)
    obs, act, nxt = td["observation"], td["action"], td["next", "observation"]
    reward = task.reward(obs, act, nxt)
    assert reward.shape == td["next", "reward"].shape[:-1]
    torch.testing.assert_close(reward, td["next", "reward"].squeeze(-1), rtol=1e-5, atol=1e-5)
    assert torch.equal(task.done(nxt), td["next", "terminated"].squeeze(-1))
    if name == "cartpole":
        assert td["next", "terminated"].any()  # failures were exercised
        assert (td["next", "reward"][td["next", "terminated"]] == 0).all()


def test_cartpole_failure_ends_the_episode_with_zero_reward():
    env = make_env("cartpole", "extreme", num_envs=1, seed=0, history_length=1)
    td = env.rollout(200)
    assert td["next", "terminated"][0, -1].item()
    assert td["next", "reward"][0, -1].item() == 0.0
    assert (td["next", "reward"][0, :-1] == 1.0).all()


def test_episode_length_truncates_at_200():
    env = make_env("pendulum", num_envs=1, seed=0, history_length=1)
    td = env.rollout(230)
    assert td.batch_size[1] == 200
    assert td["next", "truncated"][0, -1].item() and not td["next", "truncated"][0, :-1].any()
