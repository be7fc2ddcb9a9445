"""MJX PushT / PushT-M: benchmark samplers, physics fidelity against gym-pusht, API, wrappers, runner."""

import gym_pusht  # noqa: F401
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uva_jax.envs import pusht_geometry as geo
from uva_jax.envs import samplers
from uva_jax.envs.pusht import PushTConfig, PushTEnv, make_pusht
from uva_jax.evaluation.backends import MJXBackend
from uva_jax.evaluation.crosscheck import run_crosscheck
from uva_jax.evaluation.runner import RunnerConfig, constant_policy, evaluate


@pytest.fixture(scope="module")
def env():
    return PushTEnv(PushTConfig())


@pytest.fixture(scope="module")
def jstep(env):
    return jax.jit(jax.vmap(env.step))


def test_samplers_match_the_benchmarks():
    ref = gym.make("gym_pusht/PushT-v0", obs_type="state")
    for seed in (0, 7, 100000):
        obs, _ = ref.reset(seed=seed)
        s = samplers.gym_pusht_state(seed)
        origin = np.asarray(geo.legacy_origin(jnp.asarray(s[2:4], jnp.float32), jnp.float32(s[4])))
        np.testing.assert_allclose(obs[:2], s[:2])
        np.testing.assert_allclose(obs[2:4], origin, atol=1e-3)
        np.testing.assert_allclose(obs[4], s[4] % (2 * np.pi), atol=1e-6)
    # Diffusion Policy's legacy RandomState sampler, test seed 100000
    np.testing.assert_allclose(samplers.dp_legacy_state(100000)[:2], [235, 124])
    assert samplers.states_for_seeds(samplers.DP_TEST_SEEDS).shape == (50, 5)


def test_physics_matches_gym_pusht_after_contact_rich_pushes():
    res = run_crosscheck(n_episodes=12, steps=60)
    e = res["pos_err_px@60"]
    assert np.median(res["displacement_px"]) > 50  # the pushes really moved the T
    assert np.median(e) <= 0.5, e
    # Open loop over 60 contact-rich steps is chaotic: a few episodes diverge by px whatever the
    # dynamics. 2026-12-23, these 12 episodes: "pymunk" (default, solver (1, 1, 2), the same as
    # (4, 8, 1) here) median 0.35, 10 / 12 <= 0.53 px, the other two 2.25 and 4.85 (p90 2.08);
    # solver (1, 1, 1) p90 4.59 (three diverge); "quasistatic" median 0.45, p90 0.83, max 3.51. The
    # one-step error, where "pymunk" is 10x closer, is tested in test_pusht_onestep.py.
    # 2026-12-24, agent-T contacts at impedance 0.995: median 0.19, 10 / 12 <= 0.42 px, the other two
    # 3.22 and 5.67 (p90 2.94); on 500 open-loop episodes of two held-out pymunk sets the p90 at 40
    # steps fell (18.4 -> 17.0 and 35.3 -> 34.3 px), so the bound below is the tail of 12 episodes.
    assert np.mean(e <= 1.0) >= 0.75, e
    assert np.percentile(e, 90) <= 3.5, e
    assert np.median(res["ang_err_deg@60"]) <= 0.5


def test_reset_step_reward_and_success(env, jstep):
    goal = jnp.asarray(geo.GOAL_POSE)
    # start with the block exactly on the goal (origin given directly: undo the legacy rotation)
    s5 = jnp.concatenate([jnp.array([60.0, 60.0]), goal[:2] - geo.legacy_origin(jnp.zeros(2), goal[2]), goal[2:]])
    far = jnp.array([60.0, 60.0, 120.0, 400.0, 0.0])
    st = jax.vmap(env.reset_to_state)(jnp.stack([s5, far]))
    assert st.obs["pixels"].shape == (2, 96, 96, 3) and st.obs["pixels"].dtype == jnp.uint8
    assert set(st.obs) == {"pixels", "agent_pos", "state", "keypoints", "goal_pose"}
    np.testing.assert_allclose(st.info["coverage"], [1.0, 0.0], atol=1e-5)
    st = jstep(st, jnp.array([[60.0, 60.0], [60.0, 60.0]]))
    assert st.done.tolist() == [1.0, 0.0] and float(st.reward[0]) == 1.0
    np.testing.assert_allclose(jax.vmap(env.block_pose)(st)[0], goal, atol=1e-4)  # untouched T stays
    # the agent follows the PD law: 10 sub-steps toward a target
    st = jstep(st, jnp.array([[160.0, 60.0], [160.0, 60.0]]))
    assert 60.0 < float(st.obs["agent_pos"][1, 0]) < 160.0


def test_pusht_m_goals_are_random_inside_and_drawn():
    env = make_pusht("pusht_m")
    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 8))
    goals = np.asarray(st.obs["goal_pose"])
    assert len({tuple(np.round(g, 2)) for g in goals}) == 8
    v = np.asarray(geo.block_vertices(jnp.asarray(goals))).reshape(8, -1, 2)
    assert v.min() >= geo.WALL_INNER_LO + 20 and v.max() <= geo.WALL_INNER_HI - 20
    green = np.all(np.asarray(st.obs["pixels"]) == np.array(geo.GOAL_COLOR, np.uint8), axis=-1).sum((1, 2))
    assert np.all(green > 50)  # the goal T is visible in every image


def test_brax_wrappers_and_gymnasium_adapter(env):
    from brax.envs.wrappers.training import wrap

    wrapped = wrap(env, episode_length=5, action_repeat=1)
    st = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 3))  # brax wants raw uint32 keys
    st = jax.jit(wrapped.step)(st, jnp.full((3, 2), 256.0))
    assert st.obs["pixels"].shape == (3, 96, 96, 3) and "truncation" in st.info

    from uva_jax.envs.gym_adapter import PushTVectorEnv

    venv = PushTVectorEnv(2)
    obs, _ = venv.reset(seed=[0, 7])
    ref = gym.make("gym_pusht/PushT-v0", obs_type="state")
    for i, seed in enumerate((0, 7)):
        np.testing.assert_allclose(obs["agent_pos"][i], ref.reset(seed=seed)[0][:2])
    obs, rew, term, trunc, info = venv.step(np.full((2, 2), 256.0, np.float32))
    assert obs["pixels"].shape == (2, 96, 96, 3) and rew.shape == (2,) and term.dtype == bool


def test_runner_on_mjx_backend_sharded_over_devices(env):
    n = len(jax.devices())  # 8 simulated CPU devices in the tests
    states = samplers.states_for_seeds(samplers.DP_TEST_SEEDS[:n])
    cfg = RunnerConfig(n_obs_steps=3, n_action_steps=4, max_steps=8, n_video=1, progress=False)
    backend = MJXBackend(env)
    res = evaluate(
        backend, constant_policy(4), None, states, jax.random.key(0), seeds=samplers.DP_TEST_SEEDS[:n], config=cfg
    )
    spec = backend.state.obs["agent_pos"].sharding.spec
    assert n == 1 or spec[0] == "env"  # episodes are split over the devices
    assert res.steps.tolist() == [8] * n and not res.success.any()
    assert res.videos[0].shape == (9, 96, 96, 3)
    assert 0.0 <= res.mean_score <= 1.0


def test_expert_in_mjx_and_replayed_in_gym_pusht():
    from uva_jax.evaluation.expert_rollouts import expert_rollouts, replay_in_gym_pusht

    states = samplers.states_for_seeds(samplers.DP_TEST_SEEDS[:4])
    r = expert_rollouts(states, jax.random.key(0))
    assert r.success.sum() >= 3, r.max_coverage
    rp = replay_in_gym_pusht(states, r.actions, r.steps)
    assert rp["success"].sum() >= 3, rp["max_coverage"]


def test_unrolled_substeps_give_the_loops_values_and_bad_unrolls_are_refused():
    """``PushTConfig.substep_unroll``: the sub-step loop unrolled 2x steps the T and the agent as the
    loop does (the same operations in the same order; bit for bit on this CPU); a value that does
    not divide the 10 sub-steps is refused with the field's name."""
    from uva_jax.envs import pusht_physics as phys

    state = np.asarray(samplers.states_for_seeds([100001]))[0]
    block = jnp.concatenate([geo.legacy_origin(state[2:4], state[4]), state[4:5]])
    data = phys.make_data(block, jnp.asarray(state[:2]))
    target = jnp.asarray(state[2:4] + np.array([-60.0, 10.0]), jnp.float32)  # into the T
    out = []
    for unroll in (1, 2):
        f = jax.jit(lambda d, p, v, u=unroll: phys.physics_step(d, p, v, target, unroll=u))
        d, p, v = data, jnp.asarray(state[:2]), jnp.zeros(2)
        for _ in range(2):
            d, p, v = f(d, p, v)
        out.append((np.asarray(d.qpos), np.asarray(d.qvel), np.asarray(p)))
    for a, b in zip(out[1], out[0], strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.abs(out[0][0][2:5] - np.asarray(data.qpos[2:5])).max() > 0  # the push moved the T
    with pytest.raises(ValueError, match="substep_unroll"):
        phys.physics_step(data, jnp.zeros(2), jnp.zeros(2), target, unroll=3)
