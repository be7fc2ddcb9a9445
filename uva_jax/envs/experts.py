"""A scripted PushT expert in JAX: a greedy quasi-static push-point controller.

The T block of PushT (gym-pusht 0.1.8 / Diffusion Policy) is quasi-static (its velocity is reset every
physics sub-step) and its contacts are frictionless, so a push by the agent disc at a boundary point
``r`` (relative to the centre of gravity) along the inward face normal ``n`` moves the block along the
twist ``w = (n, (r x n) / L)`` in the kinetic metric ``(d_cog, L d_theta)`` with ``L = sqrt(I / m)``: an
agent advance ``delta`` displaces the block by ``delta * w / |w|^2``.

Every control step (10 Hz) the expert

1. measures the pose error ``u = (goal_cog - cog, L wrap(goal_theta - theta))`` (optionally towards an
   intermediate "pre-push" target that first moves the block away from the walls),
2. scores ~100 fixed candidate contacts on the T's outer boundary by their progress ``u . w / |w|``
   minus a travel cost (shortest collision-free agent path to the candidate's approach point), with
   hysteresis on the current candidate; once the coverage exceeds ``settle_coverage`` the score is the
   exact predicted coverage gain instead,
3. pushes through the contact when the agent is on the candidate's push line, and otherwise follows
   the shortest path in a small visibility graph (start, goal, 6 inflated convex corners of the T).

Everything is fixed-size and free of Python control flow on traced values, so
:func:`pusht_expert_act` jits and vmaps (:func:`pusht_expert_act_batch`).
"""

from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.envs import pusht_geometry as geo

Array = jax.Array

KINETIC_LENGTH = math.sqrt(geo.T_MOMENT / geo.T_MASS)  # L = sqrt(I / m) ~ 54.8 px
_BIG = 1e6

# Outer boundary of the T (local coords, positive shoelace orientation like the pymunk boxes).
T_OUTLINE_LOCAL = np.array(
    [[-60, 0], [60, 0], [60, 30], [15, 30], [15, 120], [-15, 120], [-15, 30], [-60, 30]], np.float32
)
_CONCAVE = (3, 6)  # indices of the two concave vertices of the outline


def _make_candidates(
    spacing: float = 4.0, convex_inset: float = 3.0, concave_inset: float = 18.0
) -> tuple[np.ndarray, np.ndarray]:
    """Fixed contact candidates: points every ~``spacing`` px along the T outline and outward normals.

    Points closer than ``convex_inset`` to a convex corner are dropped (ambiguous normal) and so are
    points closer than ``concave_inset`` to a concave corner (the agent disc would touch the other box).
    """
    pts, nrm = [], []
    n = len(T_OUTLINE_LOCAL)
    for i in range(n):
        a, b = T_OUTLINE_LOCAL[i], T_OUTLINE_LOCAL[(i + 1) % n]
        d = b - a
        length = float(np.linalg.norm(d))
        t_dir = d / length
        normal = np.array([t_dir[1], -t_dir[0]], np.float32)  # outward for this orientation
        s0 = concave_inset if i in _CONCAVE else convex_inset
        s1 = concave_inset if (i + 1) % n in _CONCAVE else convex_inset
        usable = length - s0 - s1
        k = int(round(usable / spacing)) + 1
        for s in np.linspace(s0, length - s1, k):
            pts.append(a + t_dir * s)
            nrm.append(normal)
    return np.asarray(pts, np.float32), np.asarray(nrm, np.float32)


CAND_POINTS_LOCAL, CAND_NORMALS_LOCAL = _make_candidates()  # (K, 2) each, outward normals
NUM_CANDIDATES = CAND_POINTS_LOCAL.shape[0]
# The 6 convex corners of the T and their diagonal outward directions (for inflated graph nodes).
_CONVEX = np.array([0, 1, 2, 4, 5, 7])
_CORNER_DIRS = np.array([[-1, -1], [1, -1], [1, 1], [1, 1], [-1, 1], [-1, 1]], np.float32)


@dataclasses.dataclass(frozen=True)
class ExpertParams:
    """Static expert hyper-parameters (hashable: pass as a static / closed-over argument).

    Attributes:
        noise_std: std (px) of Gaussian noise added to the commanded target.
        top_k: when switching contact, sample uniformly among the ``top_k`` best candidates.
        hysteresis: keep the current contact unless its score is below ``hysteresis`` x the best score.
        max_push: maximal commanded advance (px) past the contact per step.
        travel_weight: cost per px of agent travel to a candidate's approach point (in score units, px).
        approach_dist: distance (px) of the approach point behind the contact (agent centre).
        push_extra: extra advance (px) added to the optimal push depth.
        line_tol: lateral tolerance (px) for "the agent is on the push line".
        clearance: clearance (px) beyond the agent radius for the collision-free paths.
        backoff: distance (px) to back off from the T when touching it off the push line.
        near_goal_dist: below this kinetic error (px) the push is limited to ``near_goal_max_push``.
        near_goal_max_push: maximal advance (px) near the goal.
        settle_coverage: above this coverage the objective becomes the exact coverage gain.
        settle_pushes: candidate push depths (px) evaluated in the settle phase.
        settle_candidates: number of candidates (best first-order coverage gain) evaluated exactly.
        wall_margin: a block vertex closer than this to a wall cannot move further into it.
        world_margin: contact, approach and graph points must lie this far inside the action box.
        prepush_margin: the pre-push moves the COG at least this far from the walls (T radius ~76 px).
        prepush_angle: the pre-push is active only while the angle error exceeds this (rad).
        prepush_extra: the pre-push aims this many px beyond the free region's border.
        prepush_min: the pre-push is skipped when no candidate scores above this (px).
        lead: navigation command = waypoint + lead x (waypoint - agent) for far waypoints (PD lag).
    """

    noise_std: float = 0.0
    top_k: int = 1
    hysteresis: float = 0.7
    max_push: float = 25.0
    travel_weight: float = 0.02
    approach_dist: float = 25.0
    push_extra: float = 2.0
    line_tol: float = 4.0
    clearance: float = 2.0
    backoff: float = 20.0
    near_goal_dist: float = 20.0
    near_goal_max_push: float = 8.0
    settle_coverage: float = 0.85
    settle_pushes: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0)
    settle_candidates: int = 24
    wall_margin: float = 3.0
    world_margin: float = 3.0
    prepush_margin: float = 80.0
    prepush_angle: float = 0.5
    prepush_extra: float = 10.0
    prepush_min: float = 2.0
    lead: float = 0.0


@flax.struct.dataclass
class ExpertState:
    """Expert memory: the current contact candidate (-1: none) and the control step counter."""

    cand: Array  # int32 (...,)
    step: Array  # int32 (...,)


def pusht_expert_init(batch_shape: tuple[int, ...] = ()) -> ExpertState:
    """Initial expert memory for a batch of ``batch_shape`` environments."""
    return ExpertState(
        cand=jnp.full(batch_shape, -1, jnp.int32),
        step=jnp.zeros(batch_shape, jnp.int32),
    )


# ----------------------------------------------------------------------------------------------------
# geometry helpers


def _wrap(a: Array) -> Array:
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _cross(a: Array, b: Array) -> Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _point_seg_dist(p: Array, a: Array, b: Array) -> Array:
    """Distance from points ``p`` to segments ``[a, b]`` (broadcasting, last dim 2)."""
    d = b - a
    t = jnp.clip(jnp.sum((p - a) * d, -1) / jnp.maximum(jnp.sum(d * d, -1), 1e-9), 0.0, 1.0)
    return jnp.linalg.norm(p - (a + t[..., None] * d), axis=-1)


def _seg_box_dist(p0: Array, p1: Array, box: Array) -> Array:
    """Distance between segments ``[p0, p1]`` (..., 2) and a convex quad ``box`` (4, 2), 0 if they meet."""
    a = box
    b = jnp.roll(box, -1, axis=0)
    p0e, p1e = p0[..., None, :], p1[..., None, :]
    # proper crossings of the segment with any box edge
    d1 = _cross(b - a, p0e - a)
    d2 = _cross(b - a, p1e - a)
    d3 = _cross(p1e - p0e, a - p0e)
    d4 = _cross(p1e - p0e, b - p0e)
    crosses = jnp.any((d1 * d2 < 0) & (d3 * d4 < 0), -1)
    # endpoint inside (positive orientation: all edge cross products >= 0)
    inside0 = jnp.all(d1 >= 0, -1)
    dist = jnp.minimum(
        jnp.min(_point_seg_dist(p0e, a, b), -1),
        jnp.min(_point_seg_dist(p1e, a, b), -1),
    )
    dist = jnp.minimum(dist, jnp.min(_point_seg_dist(a, p0e, p1e), -1))
    return jnp.where(crosses | inside0, 0.0, dist)


def _seg_t_dist(p0: Array, p1: Array, boxes: Array) -> Array:
    """Distance between segments and the T given by its two world boxes (2, 4, 2)."""
    return jnp.minimum(_seg_box_dist(p0, p1, boxes[0]), _seg_box_dist(p0, p1, boxes[1]))


def _point_box_signed(p: Array, box: Array) -> Array:
    """Distance from points to a convex quad (0 inside)."""
    a, b = box, jnp.roll(box, -1, axis=0)
    inside = jnp.all(_cross(b - a, p[..., None, :] - a) >= 0, -1)
    return jnp.where(inside, 0.0, jnp.min(_point_seg_dist(p[..., None, :], a, b), -1))


def _clip_halfplane(poly: Array, q: Array, m: Array) -> Array:
    """Clip a polygon (..., N, 2) to the half-plane ``(x - q) . m <= 0``; returns (..., 2N, 2) vertices.

    Every edge contributes the two ends of its inside part; an edge wholly outside contributes two copies
    of a point on the clip line, which is collinear with its neighbours and so leaves the area unchanged.
    """
    s = poly
    e = jnp.roll(poly, -1, axis=-2)
    fs = jnp.sum((s - q[..., None, :]) * m[..., None, :], -1)
    fe = jnp.sum((e - q[..., None, :]) * m[..., None, :], -1)
    denom = fs - fe
    tc = jnp.clip(fs / jnp.where(jnp.abs(denom) < 1e-12, 1.0, denom), 0.0, 1.0)
    t0 = jnp.where(fs <= 0, 0.0, tc)
    t1 = jnp.where(fe <= 0, 1.0, tc)
    d = e - s
    p0 = s + t0[..., None] * d
    p1 = s + t1[..., None] * d
    mm = jnp.sum(m * m, -1)[..., None, None]
    proj = s - (fs[..., None] / mm) * m[..., None, :]  # projection of s onto the clip line
    out = (fs > 0) & (fe > 0)
    p0 = jnp.where(out[..., None], proj, p0)
    p1 = jnp.where(out[..., None], proj, p1)
    return jnp.stack([p0, p1], -2).reshape(*poly.shape[:-2], 2 * poly.shape[-2], 2)


def _box_intersection_area(pa: Array, pb: Array) -> Array:
    """Exact intersection area of two positively oriented convex quads (..., 4, 2) (Sutherland-Hodgman)."""
    ref = pb[..., :1, :]
    pa, pb = pa - ref, pb - ref  # local coordinates for float32 accuracy
    poly = pa
    qe = jnp.roll(pb, -1, axis=-2) - pb
    normals = jnp.stack([qe[..., 1], -qe[..., 0]], -1)  # outward normals of pb
    for k in range(4):
        poly = _clip_halfplane(poly, pb[..., k, :], normals[..., k, :])
    return 0.5 * jnp.sum(_cross(poly, jnp.roll(poly, -1, axis=-2)), -1)


def t_coverage(block_pose: Array, goal_pose: Array) -> Array:
    """Exact coverage ``area(goal & block) / area(goal)`` of two T poses (..., 3) (broadcasting)."""
    vb = geo.block_vertices(block_pose)  # (..., 2, 4, 2)
    vg = geo.block_vertices(goal_pose)
    vb, vg = jnp.broadcast_arrays(vb, vg)
    area = _box_intersection_area(vb[..., :, None, :, :], vg[..., None, :, :, :])
    return jnp.sum(area, (-1, -2)) / geo.T_AREA


# ----------------------------------------------------------------------------------------------------
# the expert


def _pose_from_cog(cog: Array, theta: Array) -> Array:
    origin = cog - jnp.einsum("...ij,j->...i", geo.rotation(theta), jnp.asarray(geo.T_COG_LOCAL))
    return jnp.concatenate([origin, theta[..., None]], -1)


def _shortest_next(nodes: Array, vis: Array) -> tuple[Array, Array]:
    """Floyd-Warshall on a small graph; returns (dist from node 0 to last node, next node after 0)."""
    diff = nodes[:, None, :] - nodes[None, :, :]
    w = jnp.where(vis, jnp.linalg.norm(diff, axis=-1), _BIG)
    n = nodes.shape[0]
    w = jnp.where(jnp.eye(n, dtype=bool), 0.0, w)
    d = w
    for k in range(n):
        d = jnp.minimum(d, d[:, k : k + 1] + d[k : k + 1, :])
    to_goal = d[:, -1]
    via = jnp.where(jnp.arange(n) == 0, _BIG, w[0] + to_goal)
    return d[0, -1], jnp.argmin(via)


def pusht_expert_act(
    key: Array,
    state: ExpertState,
    agent_pos: Array,
    block_pose: Array,
    goal_pose: Array,
    params: ExpertParams = ExpertParams(),
) -> tuple[ExpertState, Array]:
    """One expert control step (10 Hz). Returns the new memory and the commanded agent target (2,).

    Args:
        key: PRNG key (used for the action noise and the top-k contact choice).
        state: expert memory from :func:`pusht_expert_init` or the previous call.
        agent_pos: agent position (2,) in px.
        block_pose: block body-origin pose ``(x, y, theta)`` (3,).
        goal_pose: goal body-origin pose (3,) (any goal, e.g. PushT-M).
        params: static hyper-parameters.
    """
    p = params
    f32 = jnp.float32
    agent_pos = jnp.asarray(agent_pos, f32)
    block_pose = jnp.asarray(block_pose, f32)
    goal_pose = jnp.asarray(goal_pose, f32)
    r_agent = geo.AGENT_RADIUS
    lk = KINETIC_LENGTH
    k_noise, k_choice = jax.random.split(key)

    theta = block_pose[2]
    rot = geo.rotation(theta)
    cog = geo.block_cog(block_pose)
    goal_cog = geo.block_cog(goal_pose)
    boxes = geo.block_vertices(block_pose)  # (2, 4, 2)
    outline = block_pose[:2] + jnp.asarray(T_OUTLINE_LOCAL) @ rot.T  # (8, 2)

    # --- objective: kinetic pose error (towards a pre-push target while the block hugs a wall)
    dtheta = _wrap(goal_pose[2] - theta)
    lo_w, hi_w = geo.WALL_INNER_LO, geo.WALL_INNER_HI
    # pre-push: while a large rotation is left and the COG is too close to a wall for the T to turn
    # freely (its vertices reach ~76 px from the COG), first translate the COG away from the wall
    free_lo, free_hi = lo_w + p.prepush_margin, hi_w - p.prepush_margin
    shift = jnp.clip(cog, free_lo, free_hi) - cog
    d_goal = goal_cog - cog
    prepush = jnp.any(jnp.abs(shift) > 1.0) & (jnp.abs(dtheta) > p.prepush_angle)
    u_pre = jnp.concatenate([shift + p.prepush_extra * shift / jnp.maximum(jnp.linalg.norm(shift), 1e-6), jnp.zeros(1)])
    u = jnp.concatenate([d_goal, (lk * dtheta)[None]])
    err = jnp.linalg.norm(u)

    # --- candidates in the world
    pts = block_pose[:2] + jnp.asarray(CAND_POINTS_LOCAL) @ rot.T  # (K, 2)
    n_out = jnp.asarray(CAND_NORMALS_LOCAL) @ rot.T
    n_in = -n_out
    contact = pts + n_out * r_agent  # agent centre when touching
    approach = contact + n_out * p.approach_dist
    rel = pts - cog
    rxn = _cross(rel, n_in)
    w = jnp.concatenate([n_in, (rxn / lk)[:, None]], -1)  # (K, 3)
    w2 = jnp.sum(w * w, -1)
    wn = jnp.sqrt(w2)

    wm = p.world_margin
    in_world = jnp.all((contact > wm) & (contact < geo.WORLD_SIZE - wm), -1) & jnp.all(
        (approach > wm) & (approach < geo.WORLD_SIZE - wm), -1
    )
    # a push that drives a vertex touching a wall further into it is blocked
    vel_v = n_in[:, None, :] / w2[:, None, None] + (rxn / geo.T_MOMENT / w2)[:, None, None] * jnp.stack(
        [-(outline[None, :, 1] - cog[1]), outline[None, :, 0] - cog[0]], -1
    )  # (K, 8, 2) vertex velocity per unit advance
    into_lo = (outline[None] < lo_w + p.wall_margin) & (vel_v < -1e-3)
    into_hi = (outline[None] > hi_w - p.wall_margin) & (vel_v > 1e-3)
    blocked = jnp.any(into_lo | into_hi, (-1, -2))
    valid = in_world & ~blocked

    # --- travel: shortest collision-free path from the agent to each approach point
    corners = outline[_CONVEX] + jnp.asarray(_CORNER_DIRS) @ rot.T * (r_agent + p.clearance + 1.0)  # (6, 2)
    thr = r_agent + p.clearance - 0.5
    d_agent = jnp.minimum(_point_box_signed(agent_pos, boxes[0]), _point_box_signed(agent_pos, boxes[1]))
    thr_start = jnp.minimum(thr, d_agent - 0.5)
    corner_ok = jnp.all((corners > p.world_margin) & (corners < geo.WORLD_SIZE - p.world_margin), -1)
    vis_sc = (_seg_t_dist(jnp.broadcast_to(agent_pos, corners.shape), corners, boxes) >= thr_start) & corner_ok
    vis_cc = _seg_t_dist(
        jnp.broadcast_to(corners[:, None], (6, 6, 2)), jnp.broadcast_to(corners[None], (6, 6, 2)), boxes
    )
    vis_cc = (vis_cc >= thr) & corner_ok[:, None] & corner_ok[None, :]
    vis_sa = _seg_t_dist(jnp.broadcast_to(agent_pos, approach.shape), approach, boxes) >= thr_start  # (K,)
    ca_shape = (6, NUM_CANDIDATES, 2)
    vis_ca = _seg_t_dist(
        jnp.broadcast_to(corners[:, None], ca_shape), jnp.broadcast_to(approach[None], ca_shape), boxes
    )
    vis_ca = (vis_ca >= thr) & corner_ok[:, None]  # (6, K)
    # shortest start -> corner distances (Floyd-Warshall on start + 6 corners)
    nodes = jnp.concatenate([agent_pos[None], corners], 0)  # (7, 2)
    vis7 = jnp.zeros((7, 7), bool).at[0, 1:].set(vis_sc).at[1:, 0].set(vis_sc).at[1:, 1:].set(vis_cc)
    dd = jnp.where(vis7, jnp.linalg.norm(nodes[:, None] - nodes[None], axis=-1), _BIG)
    dd = jnp.where(jnp.eye(7, dtype=bool), 0.0, dd)
    for k in range(7):
        dd = jnp.minimum(dd, dd[:, k : k + 1] + dd[k : k + 1, :])
    d_sc = dd[0, 1:]  # (6,)
    direct = jnp.where(vis_sa, jnp.linalg.norm(approach - agent_pos, axis=-1), _BIG)
    via = jnp.min(
        jnp.where(vis_ca, d_sc[:, None] + jnp.linalg.norm(corners[:, None] - approach[None], axis=-1), _BIG), 0
    )
    travel = jnp.minimum(direct, via)  # (K,)

    # agent on a candidate's push line: lateral offset small, behind the contact
    rel_a = agent_pos - contact
    along = jnp.sum(rel_a * n_out, -1)
    lateral = jnp.abs(_cross(n_out, rel_a))
    on_line = (lateral < p.line_tol) & (along > -3.0) & (along < p.approach_dist + 5.0)
    travel = jnp.where(on_line, 0.0, travel)
    reachable = travel < _BIG / 2
    valid = valid & reachable

    # --- scores
    # greedy objectives (px of kinetic-error reduction per push): towards the goal, or the pre-push target
    max_push = jnp.where(err < p.near_goal_dist, p.near_goal_max_push, p.max_push)
    progress_goal = (w @ u) / wn
    progress_pre = (w @ u_pre) / wn
    prepush = prepush & (jnp.max(jnp.where(valid, progress_pre - p.travel_weight * travel, -_BIG)) > p.prepush_min)
    progress = jnp.where(prepush, progress_pre, progress_goal)
    delta = jnp.clip(jnp.where(prepush, w @ u_pre, w @ u), 0.0, max_push)

    cov = t_coverage(block_pose, goal_pose)
    # settle: exact coverage after each candidate push depth, for the settle_candidates best candidates
    # by the first-order coverage gain (coverage gradient along each push twist) plus the current one
    cov_fn = lambda c, th: t_coverage(_pose_from_cog(c, th), goal_pose)
    g_cog, g_th = jax.grad(cov_fn, argnums=(0, 1))(cog, theta)
    lin_gain = (n_in @ g_cog + rxn / geo.T_MOMENT * g_th) / w2
    m = min(p.settle_candidates, NUM_CANDIDATES)
    _, sel = jax.lax.top_k(jnp.where(valid, lin_gain, -_BIG), m)
    sel = sel.at[-1].set(jnp.maximum(state.cand, 0))  # (M,)
    pushes = jnp.asarray(p.settle_pushes, f32)  # (S,)
    j = pushes[None, :] / w2[sel, None]  # (M, S) impulse per unit mass
    new_cog = cog + j[..., None] * n_in[sel, None, :]
    new_theta = theta + j * (rxn[sel] / geo.T_MOMENT)[:, None]
    cov_new = t_coverage(_pose_from_cog(new_cog, new_theta), goal_pose)  # (M, S)
    best_s = jnp.zeros(NUM_CANDIDATES, jnp.int32).at[sel].set(jnp.argmax(cov_new, -1).astype(jnp.int32))
    gain = jnp.full(NUM_CANDIDATES, -_BIG).at[sel].set((jnp.max(cov_new, -1) - cov) * 1000.0)  # 0.1 % ~ 1 px
    # settle on the exact coverage once close, unless no push is predicted to improve it
    settle = (cov > p.settle_coverage) & ~prepush & jnp.any(valid & (gain > 0.0))
    delta = jnp.where(settle, pushes[best_s], delta)
    objective = jnp.where(settle, gain, progress)
    score = jnp.where(valid, objective - p.travel_weight * travel, -_BIG)

    # --- contact choice with hysteresis (+ top-k sampling for diversity)
    best = jnp.argmax(score)
    if p.top_k > 1:
        top_scores, top_idx = jax.lax.top_k(score, p.top_k)
        ok = top_scores > -_BIG / 2
        pick = jax.random.categorical(k_choice, jnp.where(ok, 0.0, -jnp.inf))
        best = top_idx[pick]
    cur = state.cand
    cur_ok = (cur >= 0) & valid[jnp.maximum(cur, 0)]
    cur_score = score[jnp.maximum(cur, 0)]
    cur_ok = cur_ok & (objective[jnp.maximum(cur, 0)] > 0.0)
    keep = cur_ok & ((cur_score >= p.hysteresis * score[best]) | (score[best] <= 0.0))
    idx = jnp.where(keep, cur, best)
    any_valid = jnp.any(valid)
    idx = jnp.where(any_valid, idx, -1)
    i = jnp.maximum(idx, 0)

    # --- command
    c_i, n_i, a_i = contact[i], n_out[i], approach[i]
    push_cmd = c_i - n_i * (delta[i] + p.push_extra)
    push_cmd = jnp.where(objective[i] > 0.0, push_cmd, agent_pos)  # nothing useful to do: hold
    # navigation to the approach point through the visibility graph
    nodes8 = jnp.concatenate([agent_pos[None], corners, a_i[None]], 0)
    vis8 = jnp.zeros((8, 8), bool)
    vis8 = vis8.at[0, 1:7].set(vis_sc).at[1:7, 0].set(vis_sc).at[1:7, 1:7].set(vis_cc)
    vis8 = (
        vis8.at[0, 7].set(vis_sa[i]).at[7, 0].set(vis_sa[i]).at[1:7, 7].set(vis_ca[:, i]).at[7, 1:7].set(vis_ca[:, i])
    )
    _, nxt = _shortest_next(nodes8, vis8)
    wp = nodes8[nxt]
    far = nxt != 7
    nav_cmd = wp + jnp.where(far, p.lead, 0.0) * (wp - agent_pos)
    touching = d_agent < r_agent + 1.0
    # back off along the outward direction from the nearest T point
    near_pt = _nearest_on_t(agent_pos, outline)
    away = agent_pos - near_pt
    away = away / jnp.maximum(jnp.linalg.norm(away), 1e-6)
    back_cmd = agent_pos + away * p.backoff
    nav_cmd = jnp.where(touching, back_cmd, nav_cmd)
    cmd = jnp.where(on_line[i], push_cmd, nav_cmd)
    cmd = jnp.where(any_valid, cmd, agent_pos)
    if p.noise_std > 0:
        cmd = cmd + p.noise_std * jax.random.normal(k_noise, (2,), f32)
    cmd = jnp.clip(cmd, 0.0, float(geo.WORLD_SIZE))
    return ExpertState(cand=idx.astype(jnp.int32), step=state.step + 1), cmd


def _nearest_on_t(p: Array, outline: Array) -> Array:
    """Nearest point to ``p`` on the T outline (8, 2)."""
    a, b = outline, jnp.roll(outline, -1, axis=0)
    d = b - a
    t = jnp.clip(jnp.sum((p - a) * d, -1) / jnp.maximum(jnp.sum(d * d, -1), 1e-9), 0.0, 1.0)
    q = a + t[:, None] * d
    return q[jnp.argmin(jnp.linalg.norm(q - p, axis=-1))]


def pusht_expert_act_batch(
    key: Array,
    state: ExpertState,
    agent_pos: Array,
    block_pose: Array,
    goal_pose: Array,
    params: ExpertParams = ExpertParams(),
) -> tuple[ExpertState, Array]:
    """:func:`pusht_expert_act` vmapped over a leading env axis of every argument (keys (B, 2) or typed (B,))."""
    fn = lambda k, s, a, b, g: pusht_expert_act(k, s, a, b, g, params)
    return jax.vmap(fn)(key, state, agent_pos, block_pose, goal_pose)
