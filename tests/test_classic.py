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


# ---------------------------------------------------------------------- the batched step (fused backend)
def _classic_sims(name: str, n: int):
    task = get_task(name)
    handles = [task.make_base_env() for _ in range(n)]
    rng = np.random.default_rng(1)
    for i, handle in enumerate(handles):
        from torchrl_cadm.envs import sample_parameters

        task.set_physics(handle, sample_parameters(task, "extreme" if i % 2 else "train", rng))
        task.gym_env(handle).reset(seed=i)
    return [task.gym_env(handle) for handle in handles]


def _actions(name, rng, n):
    return rng.integers(0, 2, n) if name == "cartpole" else rng.uniform(-1.5, 1.5, (n, 1)).astype(np.float32)


@pytest.mark.parametrize("name", CLASSIC)
def test_batched_step_equals_each_env_step(name):
    """One BatchedSimStepper step of several envs (different physics) == each env's own step, bit for bit."""
    from torchrl_cadm.envs.steppers import BatchedSimStepper

    n = 4
    batched, single = _classic_sims(name, n), _classic_sims(name, n)
    stepper = BatchedSimStepper(batched)
    rng = np.random.default_rng(0)
    for _ in range(12):
        action = _actions(name, rng, n)
        obs, reward, terminated, _, _ = stepper.step(action)
        for i, env in enumerate(single):
            o, r, term, _, _ = env.step(int(action[i]) if name == "cartpole" else action[i])
            assert np.array_equal(obs[i], o) and reward[i] == r and terminated[i] == term
            assert np.array_equal(batched[i].state, env.state)


def test_cartpole_batched_step_is_gymnasiums_dynamics():
    """The batched CartPole dynamics are gymnasium's CartPoleEnv.step, bit for bit (reward: the task's rule)."""
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    ours, ref = get_task("cartpole").make_base_env()._env, CartPoleEnv()
    for env in (ours, ref):
        env.force_mag, env.length = 13.0, 0.35
        env.polemass_length = env.masspole * env.length
        env.reset(seed=3)
    rng = np.random.default_rng(2)
    for _ in range(40):
        action = int(rng.integers(2))
        o, r, term, _, _ = ours.step(action)
        o_ref, _, _, _, _ = ref.step(action)
        assert np.array_equal(o, o_ref) and np.array_equal(ours.state, ref.state)
        failed = abs(o_ref[0]) > 2.4 or abs(o_ref[2]) > 12 * 2 * math.pi / 360
        assert term == failed and r == (0.0 if failed else 1.0)
        if term:
            break


def test_pendulum_batched_step_matches_the_scalar_formula():
    """Pendulum's step against the reference formula written out here (Python floats, math.sin): the same
    trajectory up to rounding. (Batched == scalar step bit for bit: test_batched_step_equals_each_env_step.)"""
    from gymnasium.envs.classic_control.pendulum import angle_normalize

    env = get_task("pendulum").make_base_env()._env
    env.m, env.l = 1.3, 0.7
    env.reset(seed=0)
    th, thdot = (float(v) for v in env.state)
    rng = np.random.default_rng(4)
    for _ in range(50):
        a = float(rng.uniform(-1.5, 1.5))
        obs, reward, _, _, _ = env.step(np.array([a], dtype=np.float32))
        a = min(max(float(np.float32(a)), -1.0), 1.0)
        cost = angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * a**2
        thdot = thdot + (3 * env.g / (2 * env.l) * math.sin(th) + 3.0 / (env.m * env.l**2) * 2.0 * a) * env.dt
        thdot = min(max(thdot, -env.max_speed), env.max_speed)
        th = th + thdot * env.dt
        assert reward == pytest.approx(-cost, rel=0, abs=1e-12)
        assert np.allclose(env.state, [th, thdot], rtol=0, atol=1e-12)
        assert np.allclose(obs, np.array([math.cos(th), math.sin(th), thdot], dtype=np.float32), rtol=0, atol=1e-6)


def test_pendulum_starts_hanging_down_as_the_original():
    from torchrl_cadm.envs.classic import RandomPendulumEnv

    env = RandomPendulumEnv()
    states = np.array([(env.reset(seed=s), env.state.copy())[1] for s in range(400)])
    theta, thdot = states[:, 0], states[:, 1]
    off_bottom = np.abs(np.angle(np.exp(1j * (theta - math.pi))))  # distance from the hanging position
    assert off_bottom.max() <= math.pi / 8 + 1e-9 and off_bottom.max() > 0.9 * math.pi / 8
    assert (np.abs(thdot) <= 0.2).all() and np.abs(thdot).max() > 0.18
    assert (np.abs(theta) <= math.pi).all() and (theta > 0).any() and (theta < 0).any()  # wrapped, both sides
    np.testing.assert_array_equal(env.reset(seed=7)[0], env.reset(seed=7)[0])
    uniform = RandomPendulumEnv(reset_mode="uniform")
    thetas = np.array([(uniform.reset(seed=s), uniform.state[0])[1] for s in range(400)])
    assert np.abs(thetas).min() < 0.5  # gymnasium's start also covers the top
    with pytest.raises(ValueError, match="down, uniform"):
        RandomPendulumEnv(reset_mode="top")


@pytest.mark.parametrize("backend", ["fused", "serial"])
def test_pendulum_episodes_start_at_the_bottom_in_every_regime(backend):
    for regime in REGIMES:
        env = make_env("pendulum", regime, num_envs=4, seed=3, history_length=1, backend=backend)
        for _ in range(3):
            obs = env.reset()["observation"]
            assert (obs[..., 0] <= math.cos(7 * math.pi / 8) + 1e-6).all() and (obs[..., 2].abs() <= 0.2).all()
