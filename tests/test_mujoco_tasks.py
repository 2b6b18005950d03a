"""MuJoCo tasks: metadata, physics round trips, reward equality, crippling, instability."""

import numpy as np
import pytest
import torch
from sim_checks import checked_make_env, final_observation

from torchrl_cadm.envs import get_task, make_env, task_names
from torchrl_cadm.envs.mujoco import tasks as mt
from torchrl_cadm.envs.mujoco.sims import HUMANOID_ACTION_SCALE, unwrap_mujoco_env
from torchrl_cadm.envs.presets import REGIMES

TASKS = ["halfcheetah", "crippled_halfcheetah", "ant", "slim_humanoid"]
DIMS = {  # obs, action, model input obs
    "halfcheetah": (18, 6, 18),
    "crippled_halfcheetah": (18, 6, 18),
    "ant": (28, 8, 27),
    "slim_humanoid": (45, 17, 45),
}


@pytest.fixture(scope="module")
def envs():
    out = {name: get_task(name).make_base_env() for name in TASKS}
    yield out
    for env in out.values():
        env.close()


def _encode(task, name, value):
    if task.parameter_shape(name) == ():
        return np.asarray(value, dtype=np.float64)
    return mt.crippled_mask(value, task.action_dim)


def _draw(task, regime, rng):
    corners = task.regime_corners(regime)
    corner = corners[rng.integers(len(corners))]
    return {n: _encode(task, n, corner[n][rng.integers(len(corner[n]))]) for n in task.parameter_names}


@pytest.mark.parametrize("name", TASKS)
def test_metadata_matches_env(name, envs):
    task, env = get_task(name), envs[name]
    obs_dim, act_dim, proc_dim = DIMS[name]
    assert name in task_names()
    assert (task.obs_dim, task.action_dim, task.proc_obs_dim) == (obs_dim, act_dim, proc_dim)
    assert env.observation_spec["observation"].shape == (obs_dim,)
    assert env.observation_spec["observation"].dtype == torch.float32
    assert env.action_spec.shape == (act_dim,)
    assert float(env.action_spec.space.low.min()) == task.action_low == -1.0
    assert float(env.action_spec.space.high.max()) == task.action_high == 1.0
    assert task.episode_length == 1000
    assert not task.discrete


@pytest.mark.parametrize("name", TASKS)
def test_physics_round_trip_changes_model(name, envs):
    task, env = get_task(name), envs[name]
    sim = unwrap_mujoco_env(env)
    rng = np.random.default_rng(1)
    for regime in REGIMES:
        params = _draw(task, regime, rng)
        task.set_physics(env, params)
        got = task.get_physics(env)
        assert set(got) == set(task.parameter_names)
        for key, value in params.items():
            np.testing.assert_allclose(got[key], value, rtol=1e-12)
        if "mass" in params and name != "ant":
            np.testing.assert_allclose(sim.model.body_mass, sim.nominal_body_mass * params["mass"])
        if "damping" in params:
            np.testing.assert_allclose(sim.model.dof_damping, sim.nominal_dof_damping * params["damping"])
        if "crippled" in params:
            np.testing.assert_array_equal(sim.actuator_mask, 1.0 - params["crippled"])
    task.set_physics(env, {n: _encode(task, n, 1.0 if n != "crippled" else []) for n in task.parameter_names})
    np.testing.assert_allclose(sim.model.body_mass, sim.nominal_body_mass)


def test_ant_legs_scaled_in_opposite_directions(envs):
    task, env = get_task("ant"), envs["ant"]
    sim = unwrap_mujoco_env(env)
    task.set_physics(env, {"mass": 0.5})
    names = [sim.model.body(i).name for i in range(sim.model.nbody)]
    ratio = dict(zip(names, sim.model.body_mass / np.where(sim.nominal_body_mass > 0, sim.nominal_body_mass, 1)))
    for body in ("front_left_leg", "aux_1", "front_right_leg", "aux_2"):
        assert ratio[body] == pytest.approx(0.5)
    for body in ("back_leg", "aux_3", "right_back_leg", "aux_4"):
        assert ratio[body] == pytest.approx(2.0)
    assert ratio["torso"] == pytest.approx(1.0)
    changed = sim.model.body_mass != sim.nominal_body_mass
    assert int(changed.sum()) == 12  # 4 legs x 3 bodies, nothing else
    task.set_physics(env, {"mass": 1.0})


@pytest.mark.parametrize("name", ["halfcheetah", "ant", "slim_humanoid"])
def test_physics_changes_dynamics(name, envs):
    task, env = get_task(name), envs[name]
    actions = torch.rand(10, task.action_dim) * 2 - 1

    def run(params):
        return final_observation(task, env, params, actions, seed=3)

    nominal = {n: 1.0 for n in task.parameter_names}
    heavy = {n: 1.7 for n in task.parameter_names}
    assert torch.equal(run(nominal), run(nominal))
    assert not torch.allclose(run(nominal), run(heavy), atol=1e-4)
    task.set_physics(env, nominal)


@pytest.mark.parametrize("name", TASKS)
def test_torch_reward_equals_env_reward(name, envs):
    task, env = get_task(name), envs[name]
    rng = np.random.default_rng(0)
    for i, regime in enumerate(REGIMES):
        task.set_physics(env, _draw(task, regime, rng))
        env.set_seed(i)
        td = env.rollout(40)  # random actions
        reward = task.reward(td["observation"], td["action"], td["next", "observation"])
        assert reward.shape == (40,)
        torch.testing.assert_close(reward, td["next", "reward"].squeeze(-1), rtol=1e-5, atol=1e-5)
        assert not td["next", "terminated"].any()
    # batched leading dims
    obs, act, nxt = td["observation"], td["action"], td["next", "observation"]
    batched = task.reward(obs.view(4, 10, -1), act.view(4, 10, -1), nxt.view(4, 10, -1))
    torch.testing.assert_close(batched.reshape(-1), task.reward(obs, act, nxt))


def test_cheetah_velocity_observation(envs):
    env = envs["halfcheetah"]
    sim = unwrap_mujoco_env(env)
    td = env.reset()
    assert td["observation"][0] == 0.0
    x0 = sim.data.qpos[0]
    td = env.step(td.set("action", torch.full((6,), 0.5)))
    expected = (sim.data.qpos[0] - x0) / sim.dt
    assert td["next", "observation"][0].item() == pytest.approx(expected, rel=1e-6)
    torch.testing.assert_close(td["next", "observation"][1:], torch.as_tensor(
        np.concatenate([sim.data.qpos[1:], sim.data.qvel]), dtype=torch.float32))


@pytest.mark.parametrize("name", TASKS)
def test_target_processing_round_trip(name):
    task = get_task(name)
    obs, nxt = torch.randn(2, 5, task.obs_dim), torch.randn(2, 5, task.obs_dim)
    torch.testing.assert_close(task.obs_postproc(obs, task.targ_proc(obs, nxt)), nxt)
    assert task.obs_preproc(obs).shape == (2, 5, task.proc_obs_dim)


def test_cheetah_preproc_uses_sin_cos_of_root_angle():
    task = get_task("halfcheetah")
    obs = torch.arange(18, dtype=torch.float32)
    pre = task.obs_preproc(obs)
    torch.testing.assert_close(pre[:3], torch.tensor([1.0, np.sin(2.0), np.cos(2.0)], dtype=torch.float32))
    torch.testing.assert_close(pre[3:], obs[3:])


def test_crippled_actuators_have_no_effect(envs):
    task, env = get_task("crippled_halfcheetah"), envs["crippled_halfcheetah"]
    sim = unwrap_mujoco_env(env)
    task.set_physics(env, {"crippled": mt.crippled_mask([4, 5])})
    env.set_seed(0)
    env.reset()
    qpos, qvel = sim.data.qpos.copy(), sim.data.qvel.copy()
    base = np.full(6, 0.3, dtype=np.float32)

    def step_from_state(action):
        sim.set_state(qpos, qvel)
        return sim.step(action)

    obs_a, rew_a, *_ = step_from_state(base)
    changed_crippled = base.copy()
    changed_crippled[[4, 5]] = [-1.0, 1.0]
    obs_b, rew_b, *_ = step_from_state(changed_crippled)
    np.testing.assert_array_equal(obs_a, obs_b)  # the crippled commands never reach the simulator
    assert rew_a != rew_b  # ... but the control cost is charged on the commanded action
    changed_working = base.copy()
    changed_working[0] = -1.0
    obs_c, *_ = step_from_state(changed_working)
    assert not np.allclose(obs_a, obs_c)
    task.set_physics(env, {"crippled": mt.crippled_mask([])})


def test_crippled_mask_and_presets():
    task = get_task("crippled_halfcheetah")
    np.testing.assert_array_equal(mt.crippled_mask([4, 5]), [0, 0, 0, 0, 1, 1])
    assert task.parameter_shape("crippled") == (6,)
    for regime in REGIMES:
        for corner in task.regime_corners(regime):
            for value in corner["crippled"]:
                assert mt.crippled_mask(value).sum() == len(value)
    if hasattr(task, "encode_parameter"):  # the shared preset encoder agrees with ours
        np.testing.assert_array_equal(task.encode_parameter("crippled", [4, 5]), mt.crippled_mask([4, 5]))
    with pytest.raises(ValueError, match="0..5"):
        mt.crippled_mask([6])


def test_humanoid_action_rescaled_and_never_terminates(envs):
    task, env = get_task("slim_humanoid"), envs["slim_humanoid"]
    sim = unwrap_mujoco_env(env)
    assert sim.dt == pytest.approx(task.dt)
    env.set_seed(0)
    td = env.reset()
    action = torch.linspace(-1, 1, 17)
    env.step(td.set("action", action))
    np.testing.assert_allclose(sim.data.ctrl, HUMANOID_ACTION_SCALE * action.numpy(), rtol=1e-6)
    td = env.rollout(120, break_when_any_done=False)  # falls over under random actions
    assert not td["next", "done"].any()
    fallen = td["next", "observation"][:, 0] < 1.0
    reward = task.reward(td["observation"], td["action"], td["next", "observation"])
    torch.testing.assert_close(reward, td["next", "reward"].squeeze(-1), rtol=1e-5, atol=1e-5)
    assert fallen.any() and (~fallen).any()  # both branches of the alive bonus exercised


@pytest.mark.parametrize("name", ["halfcheetah", "slim_humanoid"])
def test_unstable_fires_on_blown_up_sim(name, envs):
    task, env = get_task(name), envs[name]
    sim = unwrap_mujoco_env(env)
    env.set_seed(0)
    td = env.reset()
    env.step(td.set("action", torch.zeros(task.action_dim)))
    assert not task.unstable(env)
    sim.data.qvel[:] = 1e12  # MuJoCo warns (and auto-resets) during the next step
    env.step(td.set("action", torch.zeros(task.action_dim)))
    assert task.unstable(env)
    env.reset()
    assert not task.unstable(env)
    sim.data.qvel[:] = 1e12
    env.step(td.set("action", torch.zeros(task.action_dim)))
    assert task.unstable(env)
    env.step(td.set("action", torch.zeros(task.action_dim)))  # warnings are per step, no reset needed
    assert not task.unstable(env)
    sim.data.qpos[3] = np.nan  # non-finite state without a step
    assert task.unstable(env)
    env.reset()


def test_bad_parameters_raise(envs):
    task, env = get_task("halfcheetah"), envs["halfcheetah"]
    with pytest.raises(ValueError, match="valid parameters: mass, damping"):
        task.set_physics(env, {"length": 1.0})
    with pytest.raises(ValueError, match="positive finite"):
        task.set_physics(env, {"mass": -1.0})
    with pytest.raises(ValueError, match="0/1 mask"):
        get_task("crippled_halfcheetah").set_physics(envs["crippled_halfcheetah"], {"crippled": [4, 5]})
    with pytest.raises(ValueError, match="not a MuJoCo environment"):
        unwrap_mujoco_env(object())


@pytest.mark.parametrize("regime", REGIMES)
@pytest.mark.parametrize("name", TASKS)
def test_make_env_specs(name, regime):
    env = checked_make_env(name, regime)
    td = env.rollout(5)
    task = get_task(name)
    reward = task.reward(td["observation"], td["action"], td["next", "observation"])
    torch.testing.assert_close(reward, td["next", "reward"].squeeze(-1), rtol=1e-5, atol=1e-5)
    for pname in task.parameter_names:
        assert td["physics", pname].shape == (*td.batch_size, *task.parameter_shape(pname))
    env.close()


def test_unwrap_through_wrappers(envs):
    import gymnasium
    from torchrl.envs import StepCounter, TransformedEnv

    env = envs["ant"]
    sim = unwrap_mujoco_env(env)
    assert unwrap_mujoco_env(TransformedEnv(env, StepCounter())) is sim
    wrapped = gymnasium.wrappers.TimeLimit(get_task("ant").make_gym_env(), 5)
    assert unwrap_mujoco_env(wrapped) is wrapped.unwrapped
    assert get_task("ant").get_physics(wrapped)["mass"] == pytest.approx(1.0)


def test_base_env_is_device_less_on_cpu(envs):
    assert mt.host_device("cpu") is None and mt.host_device(None) is None
    assert mt.host_device(torch.device("cuda", 0)) == torch.device("cuda", 0)
    assert envs["halfcheetah"].device is None  # no per-step TensorDict.to on CPU
    td = envs["halfcheetah"].rollout(2)
    assert td["next", "observation"].device == torch.device("cpu")


def test_guard_truncates_blown_up_mujoco_episode():
    env = make_env("halfcheetah", regime="extreme", num_envs=1, seed=0, history_length=2, backend="serial")
    td = env.reset()
    sim = unwrap_mujoco_env(env._envs[0])
    sim.data.qvel[:] = 1e12
    td.set("action", torch.zeros(1, 6))
    with pytest.warns(RuntimeWarning, match="unstable"):
        out = env.step(td)
    assert out["next", "truncated"].all() and out["next", "done"].all()
    assert torch.isfinite(out["next", "observation"]).all()
    env.close()


# ---------------------------------------------------------------------- the fused backend's batched stepper
def _sims_with_varied_physics(task_name: str, n: int):
    """``n`` simulators of the task, each with its own physics (the task's own set_physics) and initial state."""
    task = get_task(task_name)
    handles = [task.make_base_env() for _ in range(n)]
    corners = task.regime_corners("extreme") + task.regime_corners("train")
    for i, handle in enumerate(handles):
        corner = corners[i % len(corners)]
        params = {p: _encode(task, p, values[i % len(values)]) for p, values in corner.items()}
        task.set_physics(handle, params)
        task.gym_env(handle).reset(seed=i)
    return [task.gym_env(handle) for handle in handles]


@pytest.mark.parametrize("name", TASKS)
def test_batch_stepper_equals_each_env_step(name):
    """MujocoBatchStepper (the fused backend) gives bit for bit what env.step gives, env by env."""
    from torchrl_cadm.envs.mujoco.steppers import MujocoBatchStepper

    n = 3
    batched, single = _sims_with_varied_physics(name, n), _sims_with_varied_physics(name, n)
    stepper = MujocoBatchStepper(batched)
    rng = np.random.default_rng(0)
    for _ in range(15):
        action = rng.uniform(-1.5, 1.5, (n, single[0].action_space.shape[0])).astype(np.float32)
        obs, reward, terminated, truncated, unstable = stepper.step(action)
        for i, env in enumerate(single):
            o, r, term, trunc, _ = env.step(action[i])
            assert np.array_equal(obs[i], o) and reward[i] == r
            assert not (term or trunc or terminated[i] or truncated[i])
            assert unstable[i] == get_task(name).unstable(env)
            assert np.array_equal(batched[i].data.qpos, env.data.qpos)
            assert np.array_equal(batched[i].data.qvel, env.data.qvel)
    assert obs.dtype == np.float32 and reward.shape == (n,)


def test_batch_stepper_flags_instability_and_refuses_overridden_steps():
    from torchrl_cadm.envs.mujoco.steppers import MujocoBatchStepper

    sims = _sims_with_varied_physics("halfcheetah", 2)
    sims[1].data.qvel[:] = 1e12
    *_, unstable = MujocoBatchStepper(sims).step(np.zeros((2, 6)))
    assert unstable.tolist() == [False, True] and sims[1].last_step_warned

    class OwnStep(type(sims[0])):
        def step(self, action):
            return super().step(action)

    assert not MujocoBatchStepper.supports([OwnStep()])
    assert not MujocoBatchStepper.supports(sims + [get_task("ant").make_gym_env()])
    with pytest.raises(ValueError, match="one class"):
        MujocoBatchStepper([OwnStep()])
