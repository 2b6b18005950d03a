"""dm_control tasks: specs, physics round trips, reward formula, seeding, instability, randomization."""

import numpy as np
import pytest
import torch
from sim_checks import checked_make_env, final_observation
from torchrl.envs.utils import check_env_specs

from torchrl_cadm.envs import get_task, make_env, task_names
from torchrl_cadm.envs.dmc import tasks as dmc
from torchrl_cadm.envs.presets import DMC_PRESETS, REGIMES

TASKS = {"dmc_cheetah_run": (17, 6), "dmc_walker_walk": (24, 6)}


@pytest.fixture(scope="module")
def envs():
    out = {name: get_task(name).make_base_env() for name in TASKS}
    yield out
    for env in out.values():
        env.close()


@pytest.mark.parametrize("name", TASKS)
def test_metadata_and_specs(name, envs):
    task, env = get_task(name), envs[name]
    assert name in task_names()
    assert (task.obs_dim, task.action_dim) == TASKS[name]
    assert env.observation_spec["observation"].shape == (task.obs_dim,)
    for spec in (env.observation_spec["observation"], env.action_spec, env.reward_spec):
        assert spec.dtype == torch.float32
    assert task.episode_length == 1000 and task.parameter_names == ("mass", "damping")
    assert task.regime_corners("extreme") == DMC_PRESETS[name]["regimes"]["extreme"]
    with pytest.raises(ValueError, match="valid regimes"):
        task.regime_corners("hard")
    check_env_specs(env)


@pytest.mark.parametrize("name", TASKS)
def test_observation_is_the_suite_observation(name, envs):
    task, env = get_task(name), envs[name]
    env.set_seed(0)
    td = env.reset()
    suite_obs = env._env.task.get_observation(env.physics)
    flat = np.concatenate([np.asarray(v, dtype=np.float32).reshape(-1) for v in suite_obs.values()])
    np.testing.assert_array_equal(td["observation"].numpy(), flat)


@pytest.mark.parametrize("name", TASKS)
def test_physics_round_trip_and_effect(name, envs):
    task, env = get_task(name), envs[name]
    sim = task._sim(env)
    task.set_physics(env, {"mass": 1.7, "damping": 0.3})
    np.testing.assert_allclose(sim.model.body_mass, sim.nominal_body_mass * 1.7)
    np.testing.assert_allclose(sim.model.dof_damping, sim.nominal_dof_damping * 0.3)
    got = task.get_physics(env)
    assert got["mass"] == pytest.approx(1.7) and got["damping"] == pytest.approx(0.3)
    actions = torch.rand(20, task.action_dim) * 2 - 1

    def run(params):
        return final_observation(task, env, params, actions, seed=5)

    nominal = {"mass": 1.0, "damping": 1.0}
    assert torch.equal(run(nominal), run(nominal))
    assert not torch.allclose(run(nominal), run({"mass": 0.3, "damping": 1.8}), atol=1e-4)
    task.set_physics(env, nominal)
    np.testing.assert_allclose(sim.model.body_mass, sim.nominal_body_mass)
    with pytest.raises(ValueError, match="valid parameters: mass, damping"):
        task.set_physics(env, {"crippled": np.zeros(6)})


@pytest.mark.parametrize("name", TASKS)
def test_reward_formula_exact_given_true_speed(name, envs):
    """With the torso subtree velocity supplied, the torch formula is dm_control's reward; from the
    observation alone it is an approximation (documented) that stays in [0, 1]."""
    task, env = get_task(name), envs[name]
    assert task.reward_is_exact is False
    env.set_seed(1)
    td = env.reset()
    torch.manual_seed(0)
    exact, approx, true = [], [], []
    for _ in range(60):
        out = env.step(td.set("action", env.action_spec.rand()))
        nxt = out["next", "observation"]
        speed = torch.tensor(float(env.physics.named.data.sensordata["torso_subtreelinvel"][0]))
        exact.append(task.reward_from_speed(nxt, speed))
        approx.append(task.reward(td["observation"], td["action"], nxt))
        true.append(out["next", "reward"].squeeze(-1))
        td = out["next"]
    exact, approx, true = torch.stack(exact), torch.stack(approx), torch.stack(true)
    torch.testing.assert_close(exact, true, rtol=1e-5, atol=1e-6)
    assert ((approx >= 0) & (approx <= 1)).all()


def test_tolerance_helpers_match_dm_control():
    from dm_control.utils import rewards

    x = np.linspace(-2.0, 12.0, 57)
    lin = dmc._linear_tolerance_above(torch.tensor(x), 10.0, 10.0, 0.0).numpy()
    np.testing.assert_allclose(lin, rewards.tolerance(x, (10.0, np.inf), 10.0, "linear", 0.0), atol=1e-12)
    lin5 = dmc._linear_tolerance_above(torch.tensor(x), 1.0, 0.5, 0.5).numpy()
    np.testing.assert_allclose(lin5, rewards.tolerance(x, (1.0, np.inf), 0.5, "linear", 0.5), atol=1e-12)
    gau = dmc._gaussian_tolerance_above(torch.tensor(x), 1.2, 0.6).numpy()
    np.testing.assert_allclose(gau, rewards.tolerance(x, (1.2, np.inf), 0.6), atol=1e-12)


def test_np_random_follows_seed(envs):
    task, env = get_task("dmc_cheetah_run"), envs["dmc_cheetah_run"]
    env.set_seed(7)
    a = task.np_random(env).integers(1000, size=5)
    assert task.np_random(env) is task.np_random(env)
    env.set_seed(7)
    b = task.np_random(env).integers(1000, size=5)
    env.set_seed(8)
    c = task.np_random(env).integers(1000, size=5)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_unstable_fires_without_raising(envs):
    task, env = get_task("dmc_walker_walk"), envs["dmc_walker_walk"]
    env.set_seed(0)
    td = env.reset()
    env.step(td.set("action", torch.zeros(6)))
    assert not task.unstable(env)
    env.physics.data.qvel[:] = 1e12
    env.step(td.set("action", torch.zeros(6)))  # dm_control would raise PhysicsError here
    assert task.unstable(env)
    env.reset()
    assert not task.unstable(env)
    env.physics.data.qvel[:] = 1e12
    env.step(td.set("action", torch.zeros(6)))
    assert task.unstable(env)
    env.step(td.set("action", torch.zeros(6)))  # warnings are per step
    assert not task.unstable(env)
    env.physics.data.qpos[0] = np.inf
    assert task.unstable(env)
    env.reset()


def test_from_pixels_rejected():
    with pytest.raises(ValueError, match="state observations only"):
        dmc.FlatDMControlEnv("cheetah", "run", from_pixels=True)


@pytest.mark.parametrize("regime", REGIMES)
@pytest.mark.parametrize("name", TASKS)
def test_make_env_specs(name, regime):
    checked_make_env(name, regime).close()


@pytest.mark.parametrize("name", TASKS)
def test_make_env_randomizes(name):
    task = get_task(name)
    env = make_env(name, regime="train", num_envs=2, seed=3)
    allowed = {p: set(task.regime_corners("train")[0][p]) for p in task.parameter_names}
    seen = {p: set() for p in task.parameter_names}
    simulators = env.handles  # the default (fused) backend: the suite envs it steps, one per env
    assert len(simulators) == 2
    checked = 0
    for _ in range(6):
        td = env.reset()
        values = {p: td["physics", p].tolist() for p in task.parameter_names}
        for i, simulator in enumerate(simulators):  # their MjModels carry the values the env reports
            for p, v in task.get_physics(simulator).items():
                assert float(v) == pytest.approx(values[p][i], rel=1e-5)
                checked += 1
        for p, vals in values.items():
            for v in vals:
                assert any(abs(v - a) < 1e-6 for a in allowed[p]), (p, v)
                seen[p].add(round(v, 6))
    assert all(len(s) > 1 for s in seen.values())  # the physics changes across resets
    assert checked == 6 * 2 * len(task.parameter_names)
    env.close()


@pytest.mark.parametrize("domain,task_name", [("cheetah", "run"), ("walker", "walk"), ("walker", "stand"),
                                              ("walker", "run")])
def test_direct_stepper_equals_the_suite_step(domain, task_name):
    """DMCDirectStepper (raw MjData, batched rewards) gives what the suite's own step gives, bit for bit, through
    the suite's time limit, for randomized physics and strong random actions."""
    from torchrl_cadm.envs.dmc.steppers import DMCDirectStepper, DMCLoopStepper

    def handles():
        out = [dmc.FlatDMControlEnv(domain, task_name) for _ in range(3)]
        for i, h in enumerate(out):
            h.set_seed(i)
            h.reset()
            h.model.body_mass[:] = h.nominal_body_mass * (0.5 + 0.4 * i)
            h._env._step_limit = 7
        return out

    direct, loop = DMCDirectStepper(handles()), DMCLoopStepper(handles())
    rng = np.random.default_rng(0)
    ndim = direct.handles[0].action_spec.shape[-1]
    for t in range(9):
        commands = rng.uniform(-1, 1, size=(3, ndim)).astype(np.float32)
        out_d, out_l = direct.step(commands), loop.step(commands)
        for a, b in zip(out_d, out_l):
            np.testing.assert_array_equal(a, b)
        if out_d[3].any():  # the suite's time limit ends the episode (truncation) at step 7
            assert t == 6 and out_d[3].all()
            for i in range(3):
                np.testing.assert_array_equal(direct.reset_sim(i), loop.reset_sim(i))
            direct.after_reset([0, 1, 2])


def test_direct_stepper_refuses_other_suite_tasks():
    from torchrl_cadm.envs.dmc.steppers import DMCDirectStepper

    hopper = [dmc.FlatDMControlEnv("hopper", "hop")]
    assert not DMCDirectStepper.supports(hopper)
    with pytest.raises(ValueError, match="cheetah-run and walker"):
        DMCDirectStepper(hopper)


def test_fused_dmc_tasks_use_the_direct_stepper():
    from torchrl_cadm.envs.dmc.steppers import DMCDirectStepper

    for name in ("dmc_cheetah_run", "dmc_walker_walk"):
        assert isinstance(make_env(name, "train", num_envs=2, seed=0)._stepper, DMCDirectStepper)
