"""Exact PushT coverage, reward and success in pure JAX (jit / vmap friendly, float32).

gym-pusht 0.1.8 scores a state by ``area(goal_T & block_T) / area(goal_T)`` computed with shapely on the two
boxes of each T. Here the same number is computed exactly (up to float32 rounding) without shapely:

* The block's boxes are expressed in the goal body's frame, where both goal boxes are axis-aligned rectangles.
  This keeps coordinates small (|v| <~ 250 px, typically < 130 px where boxes overlap), so float32 shoelace sums
  lose far less precision than they would at canvas coordinates (~500 px).
* Each of the 2 block boxes is clipped (Sutherland-Hodgman) against each of the 2 goal boxes: 4 convex pairs. A
  convex quad clipped by 4 half-planes has at most 8 vertices, so every stage works on a fixed buffer of 8 vertices
  plus a live-vertex count; the compaction after each stage is a one-hot matrix product (no scatter, no dynamic
  shapes), which vectorises well under vmap.
* The boxes of one T only share an edge, so the intersection area is the sum of the 4 pair areas (shoelace).

Batch with ``jax.vmap`` (any number of leading dims by nesting vmaps); see :func:`coverage_batch`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.envs.pusht_geometry import SUCCESS_COVERAGE, T_AREA, T_BOXES_LOCAL, rotation

Array = jax.Array

_MAX_VERTS = 8  # a convex quad clipped by 4 half-planes has <= 8 vertices
# Goal boxes in the goal body's own frame are axis-aligned: (xmin, xmax, ymin, ymax) per box.
_GOAL_BOUNDS = np.stack(
    [
        T_BOXES_LOCAL[..., 0].min(-1),
        T_BOXES_LOCAL[..., 0].max(-1),
        T_BOXES_LOCAL[..., 1].min(-1),
        T_BOXES_LOCAL[..., 1].max(-1),
    ],
    -1,
).astype(np.float32)  # (2, 4)


def _clip_halfplane(pts: Array, n: Array, axis: int, bound: Array, sign: float) -> tuple[Array, Array]:
    """One Sutherland-Hodgman stage: keep the part of polygon ``pts[:n]`` with ``sign * (p[axis] - bound) >= 0``."""
    m = pts.shape[0]
    idx = jnp.arange(m)
    live = idx < n
    prv = pts[jnp.clip(jnp.where(idx == 0, n - 1, idx - 1), 0, m - 1)]
    d_cur = sign * (pts[:, axis] - bound)
    d_prv = sign * (prv[:, axis] - bound)
    cur_in, prv_in = d_cur >= 0, d_prv >= 0
    crossing = live & (cur_in != prv_in)
    t = d_prv / jnp.where(crossing, d_prv - d_cur, 1.0)
    inter = prv + t[:, None] * (pts - prv)
    inter = inter.at[:, axis].set(bound)  # the crossing lies exactly on the clip line
    # Edge prv -> cur emits [intersection if it crosses] then [cur if cur is inside].
    cand = jnp.stack([inter, pts], 1).reshape(2 * m, 2)
    emit = jnp.stack([crossing, live & cur_in], 1).reshape(2 * m)
    slot = jnp.cumsum(emit) - 1
    onehot = (emit[None, :] & (slot[None, :] == idx[:, None])).astype(pts.dtype)  # (m, 2m)
    return onehot @ cand, jnp.minimum(jnp.sum(emit), m)


def _polygon_area(pts: Array, n: Array) -> Array:
    idx = jnp.arange(pts.shape[0])
    nxt = pts[jnp.where(idx + 1 >= n, 0, idx + 1)]
    cross = pts[:, 0] * nxt[:, 1] - nxt[:, 0] * pts[:, 1]
    return 0.5 * jnp.abs(jnp.sum(jnp.where(idx < n, cross, 0.0)))


def _box_rect_intersection_area(quad: Array, bounds: Array) -> Array:
    """Area of convex quad (4, 2) intersected with the axis-aligned rectangle ``bounds`` = (xmin, xmax, ymin, ymax)."""
    pts = jnp.zeros((_MAX_VERTS, 2), quad.dtype).at[:4].set(quad)
    n = jnp.asarray(4, jnp.int32)
    for axis, bound, sign in ((0, bounds[0], 1.0), (0, bounds[1], -1.0), (1, bounds[2], 1.0), (1, bounds[3], -1.0)):
        pts, n = _clip_halfplane(pts, n, axis, bound, sign)
    return _polygon_area(pts, n)


def coverage(block_pose: Array, goal_pose: Array) -> Array:
    """Fraction of the goal T covered by the block T: ``area(goal & block) / area(goal)``, float32 scalar.

    Poses are ``(x, y, theta)`` of the T body origin (pymunk / pygame pixel frame, see ``pusht_geometry``).
    """
    block_pose = jnp.asarray(block_pose, jnp.float32)
    goal_pose = jnp.asarray(goal_pose, jnp.float32)
    # Block pose relative to the goal body: v_goal = R(-th_g) (R(th_b) v + p_b - p_g).
    pos = rotation(-goal_pose[2]) @ (block_pose[:2] - goal_pose[:2])
    verts = jnp.einsum("ij,bnj->bni", rotation(block_pose[2] - goal_pose[2]), jnp.asarray(T_BOXES_LOCAL)) + pos
    bounds = jnp.asarray(_GOAL_BOUNDS)
    area = sum(_box_rect_intersection_area(verts[b], bounds[g]) for b in range(2) for g in range(2))
    return (area / T_AREA).astype(jnp.float32)


def reward(block_pose: Array, goal_pose: Array) -> Array:
    """gym-pusht's reward: ``clip(coverage / 0.95, 0, 1)``."""
    return jnp.clip(coverage(block_pose, goal_pose) / SUCCESS_COVERAGE, 0.0, 1.0)


def is_success(block_pose: Array, goal_pose: Array) -> Array:
    """gym-pusht's success / termination test: ``coverage > 0.95`` (strict)."""
    return coverage(block_pose, goal_pose) > SUCCESS_COVERAGE


coverage_batch = jax.jit(jax.vmap(coverage, in_axes=(0, None)))
"""``coverage`` over a batch of block poses (B, 3) against one goal pose (3,)."""
