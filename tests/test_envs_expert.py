"""Scripted PushT expert: unit tests (shapes, jit/vmap, determinism, geometry) and a closed-loop run in gym-pusht."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uva_jax.envs import pusht_geometry as geo
from uva_jax.envs.experts import (
    CAND_NORMALS_LOCAL,
    CAND_POINTS_LOCAL,
    KINETIC_LENGTH,
    NUM_CANDIDATES,
    ExpertParams,
    ExpertState,
    pusht_expert_act,
    pusht_expert_act_batch,
    pusht_expert_init,
    t_coverage,
)

PARAMS = ExpertParams()
GOAL = jnp.asarray(geo.GOAL_POSE)


@pytest.fixture(scope="module")
def act():
    return jax.jit(lambda k, s, a, b, g: pusht_expert_act(k, s, a, b, g, PARAMS))


def test_candidate_geometry():
    pts, nrm = CAND_POINTS_LOCAL, CAND_NORMALS_LOCAL
    assert 90 <= NUM_CANDIDATES <= 120
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=-1), 1.0, atol=1e-6)
    boxes = geo.T_BOXES_LOCAL
    for p, n in zip(pts, nrm, strict=True):
        # on the boundary of the T: inside (closed) one box and the normal points out of both
        assert any(np.all((p >= b.min(0) - 1e-4) & (p <= b.max(0) + 1e-4)) for b in boxes)
        q = p + 0.5 * n
        assert not any(np.all((q > b.min(0)) & (q < b.max(0))) for b in boxes)
        # the agent disc touching there keeps clear of the other box (concave corners dropped)
        c = p + n * geo.AGENT_RADIUS
        for b in boxes:
            d = np.linalg.norm(c - np.clip(c, b.min(0), b.max(0)))
            assert d >= geo.AGENT_RADIUS - 1e-3
    # spacing ~4 px along the 480 px outline
    gaps = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
    assert np.median(gaps) == pytest.approx(4.0, abs=0.5)
    assert KINETIC_LENGTH == pytest.approx(math.sqrt(3000.0))


def test_coverage_exact():
    assert float(t_coverage(GOAL, GOAL)) == pytest.approx(1.0, abs=1e-4)
    far = GOAL + jnp.array([300.0, 0.0, 0.0])
    assert float(t_coverage(far, GOAL)) == pytest.approx(0.0, abs=1e-6)
    # a pure translation by dx along the bar: bar loses 30*dx, stem loses 90*dx (for dx < 30)
    pose = jnp.array([100.0, 100.0, 0.0])
    shifted = pose + jnp.array([10.0, 0.0, 0.0])
    assert float(t_coverage(shifted, pose)) == pytest.approx(1 - (30 * 10 + 90 * 10) / geo.T_AREA, abs=1e-4)
    # agrees with shapely on random poses
    sg = pytest.importorskip("shapely.geometry")
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = np.array([256, 256, 0.0]) + rng.normal(0, [20, 20, 0.5])
        b = np.array([256, 256, 0.0]) + rng.normal(0, [20, 20, 0.5])
        va, vb = np.asarray(geo.block_vertices(jnp.asarray(a))), np.asarray(geo.block_vertices(jnp.asarray(b)))
        ga = sg.Polygon(va[0]).union(sg.Polygon(va[1]))
        gb = sg.Polygon(vb[0]).union(sg.Polygon(vb[1]))
        ref = ga.intersection(gb).area / gb.area
        got = float(t_coverage(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
        assert got == pytest.approx(ref, abs=2e-4)


def test_shapes_determinism_and_vmap(act):
    key = jax.random.PRNGKey(0)
    state = pusht_expert_init()
    agent, block = jnp.array([100.0, 400.0]), jnp.array([300.0, 200.0, 1.0])
    s1, a1 = act(key, state, agent, block, GOAL)
    s2, a2 = act(key, state, agent, block, GOAL)
    assert isinstance(s1, ExpertState) and a1.shape == (2,) and a1.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))
    assert int(s1.cand) >= 0 and int(s1.step) == 1
    assert np.all((np.asarray(a1) >= 0) & (np.asarray(a1) <= 512))
    # noisy / top-k expert: deterministic given the key, differs across keys
    noisy = dataclasses.replace(PARAMS, noise_std=3.0, top_k=3)
    fn = jax.jit(lambda k, s, a, b, g: pusht_expert_act(k, s, a, b, g, noisy))
    b1 = np.asarray(fn(key, state, agent, block, GOAL)[1])
    np.testing.assert_array_equal(b1, np.asarray(fn(key, state, agent, block, GOAL)[1]))
    assert not np.array_equal(b1, np.asarray(fn(jax.random.PRNGKey(1), state, agent, block, GOAL)[1]))
    # vmap over a batch equals the per-env calls
    bsz = 4
    keys = jax.random.split(key, bsz)
    agents = jnp.stack([agent + 10.0 * i for i in range(bsz)])
    blocks = jnp.stack([block + jnp.array([0.0, 5.0 * i, 0.2 * i]) for i in range(bsz)])
    goals = jnp.broadcast_to(GOAL, (bsz, 3))
    sb, ab = jax.jit(lambda *a: pusht_expert_act_batch(*a, PARAMS))(
        keys, pusht_expert_init((bsz,)), agents, blocks, goals
    )
    assert ab.shape == (bsz, 2) and sb.cand.shape == (bsz,)
    for i in range(bsz):
        _, ai = act(keys[i], pusht_expert_init(), agents[i], blocks[i], goals[i])
        np.testing.assert_allclose(np.asarray(ab[i]), np.asarray(ai), atol=1e-3)


def test_closed_loop_gym_pusht(act):
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("gym_pusht")
    env = gym.make("gym_pusht/PushT-v0", obs_type="state")
    n_ok = 0
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        goal = jnp.asarray(env.unwrapped.goal_pose, jnp.float32)
        state, key = pusht_expert_init(), jax.random.PRNGKey(seed)
        for _ in range(geo.MAX_EPISODE_STEPS):
            key, k = jax.random.split(key)
            state, a = act(k, state, jnp.asarray(obs[:2], jnp.float32), jnp.asarray(obs[2:], jnp.float32), goal)
            obs, _, terminated, _, info = env.step(np.asarray(a, np.float64))
            if terminated:
                n_ok += 1
                break
    assert n_ok >= 5, f"expert solved only {n_ok}/6 gym-pusht seeds"
