"""Pure-JAX PushT renderer and coverage vs gym-pusht 0.1.8 (pygame + pymunk + cv2 + shapely)."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uva_jax.envs.coverage import coverage, coverage_batch, is_success, reward
from uva_jax.envs.pusht_geometry import (
    AGENT_COLOR,
    AGENT_INNER_COLOR,
    BLOCK_FILL_COLOR,
    BLOCK_OUTLINE_COLOR,
    GOAL_COLOR,
    GOAL_POSE,
    T_BOXES_LOCAL,
    WALL_COLOR,
    WHITE,
)
from uva_jax.envs.render import RenderOptions, render, render_batch, render_canvas, resize_samples

PALETTE = np.array(
    [WHITE, GOAL_COLOR, WALL_COLOR, AGENT_COLOR, AGENT_INNER_COLOR, BLOCK_FILL_COLOR, BLOCK_OUTLINE_COLOR]
)


# ------------------------------------------------------------------------------------------------------- coverage


def _shapely_t(pose: np.ndarray):
    import shapely.geometry as sg

    c, s = np.cos(pose[2]), np.sin(pose[2])
    rot = np.array([[c, -s], [s, c]])
    return sg.MultiPolygon([sg.Polygon(T_BOXES_LOCAL[b].astype(np.float64) @ rot.T + pose[:2]) for b in range(2)])


def test_coverage_matches_shapely():
    rng = np.random.default_rng(0)
    goal = GOAL_POSE.astype(np.float64)
    poses = np.concatenate(
        [
            goal + rng.normal(0, [30, 30, 0.6], (140, 3)),  # mostly partial overlaps
            rng.uniform([0, 0, -np.pi], [512, 512, np.pi], (50, 3)),  # mostly no overlap
            goal + rng.normal(0, [1, 1, 0.01], (8, 3)),  # nearly complete
            goal[None],
            (goal + [0, 0, 2 * np.pi])[None],
        ]
    ).astype(np.float32)
    ref = np.array([_shapely_t(p.astype(np.float64)).intersection(_shapely_t(goal)).area / 6300 for p in poses])
    got = np.asarray(coverage_batch(jnp.asarray(poses), jnp.asarray(GOAL_POSE)))
    err = np.abs(got - ref)
    print(f"coverage vs shapely: max |err| {err.max():.2e} over {len(poses)} poses")
    assert ((ref > 0.01) & (ref < 0.99)).sum() > 100 and (ref == 0).sum() > 20
    assert err.max() < 1e-5
    assert abs(float(coverage(GOAL_POSE, GOAL_POSE)) - 1.0) < 1e-6
    # reward / success semantics, also for a goal other than the default one
    g2 = np.array([100.0, 300.0, -1.0], np.float32)
    p = g2 + np.array([3.0, -2.0, 0.05], np.float32)
    ref2 = _shapely_t(p.astype(np.float64)).intersection(_shapely_t(g2.astype(np.float64))).area / 6300
    assert abs(float(jax.jit(coverage)(p, g2)) - ref2) < 1e-5
    assert abs(float(reward(p, g2)) - min(ref2 / 0.95, 1.0)) < 1e-5
    assert bool(is_success(p, g2)) == (ref2 > 0.95)
    assert bool(is_success(GOAL_POSE, GOAL_POSE)) and not bool(is_success(poses[150], GOAL_POSE))
    nested = jax.vmap(jax.vmap(coverage, (0, None)), (0, None))(jnp.asarray(poses[:8]).reshape(2, 4, 3), GOAL_POSE)
    np.testing.assert_allclose(np.asarray(nested).reshape(-1), got[:8], atol=1e-6)


# ----------------------------------------------------------------------------------------------------- rendering


@pytest.fixture(scope="module")
def env():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import gym_pusht  # noqa: F401
        import gymnasium as gym

        e = gym.make("gym_pusht/PushT-v0", obs_type="pixels_agent_pos", render_mode="rgb_array")
    yield e
    e.close()


def _states(rng: np.random.Generator) -> list[list[float]]:
    """reset_to_state vectors [ax, ay, bx, by, theta]: random, agent on the T, agent in / near walls, T near edges."""
    out = []
    for _ in range(10):
        out.append([*rng.uniform(30, 480, 2), *rng.uniform(100, 400, 2), rng.uniform(-np.pi, np.pi)])
    for _ in range(4):  # agent overlapping the T (physics pushes them apart a little in the settling step)
        b = rng.uniform(150, 350, 2)
        out.append([*(b + rng.uniform(-20, 20, 2) + [0, 40]), *b, rng.uniform(-np.pi, np.pi)])
    out += [
        [6.0, 200.0, 256.0, 300.0, 0.0],  # agent inside the left wall (walls are drawn over the agent)
        [500.0, 12.0, 300.0, 200.0, np.pi / 2],
        [256.0, 508.0, 80.0, 420.0, 2.5],  # T near the bottom-left corner
        [256.0, 256.0, 470.0, 60.0, -2.0],
        [100.0, 100.0, 256.0, 460.0, 0.3],  # T partly below the canvas: pygame clips its outline strokes
        [100.0, 100.0, 256.0, 256.0, float(np.pi / 4)],  # block near the goal
    ]
    return out


def _env_scene(env, state):
    obs, _ = env.reset(options={"reset_to_state": state})
    u = env.unwrapped
    agent = np.array(u.agent.position, np.float32)
    block = np.array([*u.block.position, u.block.angle], np.float32)  # body origin after the legacy reset
    return obs["pixels"], agent, block, np.array(u.goal_pose, np.float32)


def _canvas(env) -> np.ndarray:
    import pygame

    return np.transpose(np.array(pygame.surfarray.pixels3d(env.unwrapped._draw())), (1, 0, 2)).astype(np.int32)


def _marker_outputs(canvas: np.ndarray) -> np.ndarray:
    """Output pixels (96, 96) whose 2 x 2 cv2 samples include a contact-marker (non-palette) canvas pixel."""
    from uva_jax.envs.render import _SAMPLES

    marker = ~np.any(np.all(canvas[:, :, None, :] == PALETTE[None, None], -1), -1)
    return marker[_SAMPLES][:, _SAMPLES].reshape(96, 2, 96, 2).any(axis=(1, 3))


def test_render_matches_gym_pusht(env):
    rng = np.random.default_rng(1)
    refs, agents, blocks, markers = [], [], [], []
    for state in _states(rng):
        pixels, agent, block, goal = _env_scene(env, state)
        markers.append(_marker_outputs(_canvas(env)))
        refs.append(pixels)
        agents.append(agent)
        blocks.append(block)
    refs = np.stack(refs).astype(np.int32)
    got = np.asarray(render_batch(np.stack(agents), np.stack(blocks), goal)).astype(np.int32)
    assert got.shape == refs.shape and got.dtype == np.int32
    diff = np.abs(got - refs)
    per_image = diff.mean(axis=(1, 2))  # (N, 3)
    print(
        f"\nrender vs gym-pusht over {len(refs)} states: mean |d| {diff.mean():.4f}, worst image/channel "
        f"{per_image.max():.4f}, max {diff.max()}, frac > 16: {(diff > 16).mean():.2e}, "
        f"exact images: {(diff.reshape(len(refs), -1).max(1) == 0).sum()}/{len(refs)}"
    )
    markers = np.stack(markers)
    print(
        f"output pixels touched by contact markers: {markers.mean():.2e}; differing elsewhere: "
        f"{(diff.max(-1) > 0)[~markers].sum()}"
    )
    assert per_image.max() <= 1.0  # <= 1/255 per channel, per image
    assert (diff.max(-1) > 0)[~markers].sum() == 0  # every difference comes from the (undrawn) contact markers
    assert diff.mean() < 0.05
    assert (diff > 16).mean() < 1e-3


def test_render_other_goal_matches_gym_pusht(env):
    """A goal pose other than the benchmark's, set on the env (the renderer supports any goal)."""
    env.reset(options={"reset_to_state": [300.0, 400.0, 200.0, 150.0, 1.0]})
    u = env.unwrapped
    u.goal_pose = np.array([300.0, 280.0, -0.7])
    ref = u.get_obs()["pixels"].astype(np.int32)
    agent = np.array(u.agent.position, np.float32)
    block = np.array([*u.block.position, u.block.angle], np.float32)
    got = np.asarray(render(agent, block, np.array(u.goal_pose, np.float32))).astype(np.int32)
    assert np.abs(got - ref).mean() <= 1.0 / 3 and np.abs(got - ref).max() <= 64


def test_canvas_is_pixel_exact(env):
    """The shading primitives reproduce pygame's 512 x 512 canvas exactly, except the anti-aliased red contact
    markers (non-palette colours), which are deliberately not drawn."""
    rc = jax.jit(render_canvas)
    rng = np.random.default_rng(2)
    for state in [
        [256.0, 300.0, 256.0, 300.0, 0.0],  # agent on the bar's top edge
        [8.0, 200.0, 256.0, 300.0, np.pi / 2],
        [100.0, 100.0, 82.4, 442.9, -0.76],  # T clipped at the bottom edge
        [*rng.uniform(30, 480, 2), *rng.uniform(100, 400, 2), rng.uniform(-np.pi, np.pi)],
    ]:
        env.reset(options={"reset_to_state": state})
        u = env.unwrapped
        ref = _canvas(env)
        agent = np.array(u.agent.position, np.float32)
        block = np.array([*u.block.position, u.block.angle], np.float32)
        got = np.asarray(rc(agent, block, np.array(u.goal_pose, np.float32))).astype(np.int32)
        marker = ~np.any(np.all(ref[:, :, None, :] == PALETTE[None, None], -1), -1)
        mismatch = np.any(got != ref, -1) & ~marker
        assert mismatch.sum() == 0, (state, np.argwhere(mismatch)[:5])


def test_windows_equal_full_composite():
    """The windowed renderer equals cv2-resizing the full composite canvas, also at the canvas edges."""
    import cv2

    rc = jax.jit(render_canvas)
    rng = np.random.default_rng(5)
    cases = [([2.0, 509.0], [60.0, 30.0, 2.0]), ([256.0, 256.0], [500.0, 500.0, -0.8]), ([300.0, 20.0], [256, 0, 3.1])]
    cases += [(rng.uniform(-10, 520, 2), [*rng.uniform(-20, 530, 2), rng.uniform(-4, 4)]) for _ in range(3)]
    for agent, block in cases:
        agent, block = np.asarray(agent, np.float32), np.asarray(block, np.float32)
        full = cv2.resize(np.asarray(rc(agent, block, GOAL_POSE)), (96, 96))
        np.testing.assert_array_equal(np.asarray(render(agent, block, GOAL_POSE)), full)


def test_resize_is_bit_exact_vs_cv2():
    import cv2

    from uva_jax.envs.render import _SAMPLES

    img = np.random.default_rng(3).integers(0, 256, (512, 512, 3), dtype=np.uint8)
    ref = cv2.resize(img, (96, 96))
    sampled = img[_SAMPLES][:, _SAMPLES].astype(np.int32)
    got = np.stack([np.asarray(jax.jit(resize_samples)(jnp.asarray(sampled[..., c]))) for c in range(3)], -1)
    np.testing.assert_array_equal(got, ref)


def test_jit_vmap_shapes_and_shared_goal():
    rng = np.random.default_rng(4)
    n = 20  # same shapes as test_render_matches_gym_pusht: reuses its compiled program
    agents = rng.uniform(20, 490, (n, 2)).astype(np.float32)
    blocks = np.concatenate([rng.uniform(100, 400, (n, 2)), rng.uniform(-3, 3, (n, 1))], 1).astype(np.float32)
    goals = (GOAL_POSE + rng.normal(0, [20, 20, 0.5], (n, 3))).astype(np.float32)
    one = render(agents[0], blocks[0], goals[0])
    assert one.shape == (96, 96, 3) and one.dtype == jnp.uint8
    batch = render_batch(agents, blocks, goals)  # per-image goals
    assert batch.shape == (n, 96, 96, 3) and batch.dtype == jnp.uint8
    np.testing.assert_array_equal(np.asarray(batch[0]), np.asarray(one))
    shared = render_batch(agents, blocks, GOAL_POSE)  # one goal for the batch
    np.testing.assert_array_equal(np.asarray(shared[3]), np.asarray(render(agents[3], blocks[3], GOAL_POSE)))
    plain = jax.jit(jax.vmap(render, in_axes=(0, 0, None)))(agents[:4], blocks[:4], GOAL_POSE)
    np.testing.assert_array_equal(np.asarray(plain), np.asarray(shared[:4]))


def test_render_options():
    agent = np.array([400.0, 400.0], np.float32)
    block = np.array([200.0, 150.0, 0.3], np.float32)
    default = np.asarray(render(agent, block, GOAL_POSE)).astype(np.int32)
    far, in_goal, at_disc = (48, 90), (54, 42), (int(100 * 96 / 512), int(450 * 96 / 512))  # output (row, col)
    assert (
        (default[far] == WHITE).all() and (default[in_goal] == GOAL_COLOR).all() and (default[at_disc] == WHITE).all()
    )

    bg, red, blue = (30, 40, 50), (255, 0, 0), (0, 0, 255)
    opts = RenderOptions(background=bg, goal_color=blue, distractors=((450.0, 100.0, 20.0, red),))
    assert hash(opts) == hash(RenderOptions(background=bg, goal_color=blue, distractors=((450.0, 100.0, 20.0, red),)))
    img = np.asarray(render(agent, block, GOAL_POSE, opts)).astype(np.int32)
    assert (img[far] == bg).all() and (img[in_goal] == blue).all() and (img[at_disc] == red).all()
    is_red = np.all(img == red, -1)
    assert 25 < is_red.sum() < 60 and is_red[:40, 60:].sum() == is_red.sum()  # ~ pi * 3.75^2 output px, near (84, 19)
    block_px = np.all(default == BLOCK_FILL_COLOR, -1)
    np.testing.assert_array_equal(img[block_px], default[block_px])  # objects are untouched

    nogoal = np.asarray(render(agent, block, GOAL_POSE, RenderOptions(draw_goal=False)))
    assert not np.all(nogoal == np.array(GOAL_COLOR, np.uint8), -1).any()
    assert (nogoal[in_goal] == WHITE).all() and np.all(default == np.array(GOAL_COLOR), -1).sum() > 100
