"""Pure-JAX replica of gym-pusht 0.1.8's 96 x 96 observation image (jit / vmap friendly).

gym-pusht draws a 512 x 512 pygame canvas and shrinks it with ``cv2.resize(img, (96, 96))`` (INTER_LINEAR). This
module reproduces that pipeline without rasterising the canvas: each output pixel reads a 2 x 2 neighbourhood of
canvas pixels, so only those 192 x 192 = 36,864 canvas pixels ("samples") are shaded, each by integer point-in-
primitive tests that replicate pygame's rasterisers, and then blended with OpenCV's fixed-point weights.

What is replicated (pygame 2.6.1, pymunk 6.11, gym-pusht's ``pymunk_override.DrawOptions``, OpenCV 4.x):

* **Canvas & order.** White fill; goal T (both boxes, LightGreen) with ``pygame.draw.polygon``; then pymunk's
  ``space.debug_draw``, which visits dynamic shapes before static ones: T bar (fill + outline), T stem (fill +
  outline), agent, and only then the 4 walls, so walls paint over an agent that pokes into them.
* **Vertex rounding.** Every vertex goes through ``to_pygame`` = Python ``round`` (half to even) == ``jnp.round``.
* **Filled polygons** (``draw_fillpoly``): scanline rows ``miny..maxy``; an edge contributes on row ``y`` when
  ``y1 <= y < y2`` (or on the last row when it ends there), at ``x = trunc(x1 + (y - y1)(x2 - x1)/(y2 - y1))``
  (C truncation, done exactly with integer division); the sorted intersections are filled pairwise, inclusive;
  horizontal edges strictly between ``miny`` and ``maxy`` are drawn as well (this includes the one-pixel "edge"
  that gym-pusht's duplicated closing vertex makes), and a polygon one row high is a single span.
* **Fat segments** (``draw_fat_segment`` with radius 2 for both walls and T outlines): the union of (i) a width-4
  ``pygame.draw.lines`` stroke: Bresenham points (closed form ``ceil((k dv - du // 2) / du)`` of pygame's error
  loop) each extended by ``[-1, +2]`` across the minor axis, including pygame's canvas clipping of the stroke
  (Liang-Barsky on [0, 512]^2, the error loop restarted at the clipped point, the run-on second loop), which
  matters for a T that pokes out of the canvas; (ii) the 4-point polygon ``p1 -+ o, p2 +- o`` with
  ``o = (round(2|dy|/L), round(2|dx|/L))`` -- the override drops the signs, so for some directions this
  parallelogram is not perpendicular to the segment, which is replicated (rounded exactly with integer tests);
  (iii) pygame filled circles of radius 2 at both ends.
* **T boxes** (``draw_polygon``): fill in ``light_color`` = round(min(1.2 c, 255)) of LightSlateGray, i.e.
  (143, 163, 184), then its 4 edges as fat segments in LightSlateGray itself.
* **Agent** (``draw_circle``): pygame filled circles of radius 15 in RoyalBlue and 11 in (78, 126, 255), centred
  at the rounded position. pygame's midpoint circle covers columns ``[x0 - a, x0 + a - 1]`` of rows ``y0 - t`` and
  ``y0 + t - 1``; the half-widths ``a(t)`` are generated here by running the midpoint recurrence once in numpy.
* **Resize.** ``cv2.resize`` INTER_LINEAR on uint8: source coordinate ``(d + 0.5) * 512 / 96 - 0.5`` (no edge
  clamping is ever needed at this ratio), weights quantised to 11 bits, horizontal pass in int32, and the vertical
  pass rounded like OpenCV's SIMD kernel: ``((b0 (h0 >> 4)) >> 16) + ((b1 (h1 >> 4)) >> 16) + 2) >> 2``. This is
  bit-exact against cv2 on random images (the scalar ``(... + 2^21) >> 22`` variant is off by 1 on ~11% pixels).

Not replicated: the red contact-point markers. pymunk's debug draw also draws collision points (``draw_segment``
-> anti-aliased ``pygame.draw.aalines`` in red) whenever the last physics step had contacts; they are a few
anti-aliased 1-px strokes at the agent/block contact that leave a handful of reddish output pixels in some frames.
They depend on solver state that a pose does not carry, so they are deliberately ignored.

Exactness: on gym-pusht states the 512 x 512 canvas (``render_canvas``) matches pygame's pixel for pixel apart
from the contact markers, and so does the 96 x 96 image. The only other known source of difference is a vertex
that lands exactly on a .5 pixel boundary (e.g. half-integer positions at angles that are multiples of pi/2):
Python rounds the float64 value, which carries the noise of cos/sin in float64, while this renderer gets float32
poses; such a tie can round the other way and shift one edge by one pixel.

Speed: the static part of the scene (background, distractors, goal, walls) is shaded once per goal pose on the
sample grid and resized once (shared across the batch when the goal is). The T and the agent each lie inside a
fixed window of output pixels (30 x 30 and 7 x 7) placed at their bounding box (``lax.dynamic_slice``); each
window is shaded completely (static scene underneath, block, agent, walls on top), resized on its own and pasted
over the static image. Every output pixel depends only on its own 2 x 2 samples, so this equals resizing the full
composite, at ~1/9 of the shading work. One jitted XLA computation per batch.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from uva_jax.envs.pusht_geometry import (
    AGENT_COLOR,
    AGENT_INNER_COLOR,
    AGENT_RADIUS,
    BLOCK_FILL_COLOR,
    BLOCK_OUTLINE_COLOR,
    GOAL_COLOR,
    T_BOXES_LOCAL,
    WALL_COLOR,
    WALL_SEGMENTS,
    WHITE,
    WORLD_SIZE,
    rotation,
)

Array = jax.Array
RGB = tuple[int, int, int]

IMAGE_SIZE = 96
FAT_RADIUS = 2  # pymunk_override draws every polygon edge and wall as a fat segment of radius 2 (stroke width 4)
_INNER_RADIUS = int(round(AGENT_RADIUS - 4))  # draw_circle's inner disc
_OUTER_RADIUS = int(round(AGENT_RADIUS))

# Palette indices of the label image (distractors follow the fixed entries).
_BG, _GOAL, _AGENT, _AGENT_IN, _FILL, _OUTLINE, _WALL, _N_FIXED = range(8)


@dataclasses.dataclass(frozen=True)
class RenderOptions:
    """Visual-disturbance options (static / hashable; pass as a static argument).

    ``distractors``: discs ``(x, y, radius, (r, g, b))`` in canvas pixels, painted on the background (after the
    background fill, before the goal): canvas pixel (i, j) is covered when ``(i - x)^2 + (j - y)^2 <= radius^2``.
    """

    background: RGB = WHITE
    goal_color: RGB = GOAL_COLOR
    distractors: tuple[tuple[float, float, float, RGB], ...] = ()
    draw_goal: bool = True

    def palette(self) -> np.ndarray:
        fixed = [
            self.background,
            self.goal_color,
            AGENT_COLOR,
            AGENT_INNER_COLOR,
            BLOCK_FILL_COLOR,
            BLOCK_OUTLINE_COLOR,
            WALL_COLOR,
        ]
        return np.array(fixed + [tuple(d[3]) for d in self.distractors], np.int32).reshape(-1, 3)


# ----------------------------------------------------------------------------------------------------------------
# cv2 INTER_LINEAR sample grid and fixed-point weights (identical for rows and columns).


def _cv2_linear_taps(dst: int = IMAGE_SIZE, src: int = WORLD_SIZE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    scale = src / dst
    f = ((np.arange(dst) + 0.5) * scale - 0.5).astype(np.float32)
    s = np.floor(f).astype(np.int32)
    frac = f - s.astype(np.float32)
    w1 = np.rint(frac * np.float32(2048)).astype(np.int32)
    w0 = np.rint((np.float32(1) - frac) * np.float32(2048)).astype(np.int32)
    assert s.min() >= 0 and s.max() + 1 <= src - 1, "edge clamping would be needed"
    return s, w0, w1


_TAP0, _W0, _W1 = _cv2_linear_taps()
_SAMPLES = np.stack([_TAP0, _TAP0 + 1], -1).reshape(-1).astype(np.int32)  # (192,) canvas rows / cols read by cv2
_N_SAMPLES = _SAMPLES.shape[0]


def _window_size(extent: float) -> int:
    """Output pixels a window needs so that every sample in a canvas interval of ``extent`` pixels is inside."""
    step = WORLD_SIZE / IMAGE_SIZE
    return int(math.ceil((extent + 2.0) / step)) + 1


# Canvas extent of a T: diameter of its vertex set + 1 (vertex rounding) + 2 * 3 (stroke margin, 2 needed).
_T_DIAM = float(np.max(np.linalg.norm(T_BOXES_LOCAL.reshape(-1, 1, 2) - T_BOXES_LOCAL.reshape(1, -1, 2), axis=-1)))
_T_MARGIN = 3
_W_T = _window_size(_T_DIAM + 1 + 2 * _T_MARGIN)
_W_AGENT = _window_size(2 * _OUTER_RADIUS)


def resize_samples(channel: Array, rows: Array | None = None, cols: Array | None = None) -> Array:
    """cv2.resize(canvas, (96, 96)) INTER_LINEAR for one uint8 channel, given only the canvas pixels it reads.

    ``channel``: int32 (2H, 2W) = canvas[_SAMPLES[2 i0 : 2 (i0 + H)]][:, _SAMPLES[2 j0 : 2 (j0 + W)]] for output
    rows i0.. and columns j0..; ``rows`` / ``cols`` = (i0, H) / (j0, W) (default: the whole 96 x 96 image).
    Returns int32 (H, W) in [0, 255].
    """

    def taps(window: tuple[Array, int] | None) -> tuple[Array, Array]:
        if window is None:
            return jnp.asarray(_W0), jnp.asarray(_W1)
        start, size = window
        return lax.dynamic_slice(jnp.asarray(_W0), (start,), (size,)), lax.dynamic_slice(
            jnp.asarray(_W1), (start,), (size,)
        )

    (r0, r1), (c0, c1) = taps(rows), taps(cols)
    h2, w2 = channel.shape
    c = channel.reshape(h2 // 2, 2, w2 // 2, 2)
    h = c[:, :, :, 0] * c0 + c[:, :, :, 1] * c1  # (H, 2, W): value * 2048, exact int32
    return (((r0[:, None] * (h[:, 0] >> 4)) >> 16) + ((r1[:, None] * (h[:, 1] >> 4)) >> 16) + 2) >> 2


def _to_image(labels: Array, palette: np.ndarray, rows=None, cols=None) -> Array:
    """Label samples -> resized uint8 RGB (H, W, 3); one channel at a time (planar is much faster on CPU)."""
    out = []
    for c in range(3):
        v = jnp.full(labels.shape, int(palette[0, c]), jnp.int32)
        for k in range(1, palette.shape[0]):
            v = jnp.where(labels == k, int(palette[k, c]), v)
        out.append(resize_samples(v, rows, cols))
    return jnp.clip(jnp.stack(out, -1), 0, 255).astype(jnp.uint8)


# ----------------------------------------------------------------------------------------------------------------
# pygame rasteriser replicas: point tests on integer canvas pixels. ``px`` (1, W) and ``py`` (H, 1) broadcast.


def _sort4(v: list[Array]) -> list[Array]:
    a, b, c, d = v
    a, b = jnp.minimum(a, b), jnp.maximum(a, b)
    c, d = jnp.minimum(c, d), jnp.maximum(c, d)
    a, c = jnp.minimum(a, c), jnp.maximum(a, c)
    b, d = jnp.minimum(b, d), jnp.maximum(b, d)
    b, c = jnp.minimum(b, c), jnp.maximum(b, c)
    return [a, b, c, d]


def _fill_polygon(px: Array, py: Array, vx: Array, vy: Array, closing_duplicate: bool) -> Array:
    """pygame ``draw_fillpoly`` coverage of the polygon with int vertices ``vx, vy`` (4,).

    ``closing_duplicate``: the point list passed to pygame was ``[v0, v1, v2, v3, v0]`` (gym-pusht appends the
    first vertex); the extra zero-length edge only matters to the horizontal-edge pass.
    """
    n = 4
    miny, maxy = jnp.min(vy), jnp.max(vy)
    minx, maxx = jnp.min(vx), jnp.max(vx)
    big = jnp.int32(1 << 20)
    xs = []
    for i in range(n):
        xa, ya, xb, yb = vx[i - 1], vy[i - 1], vx[i], vy[i]
        a_low = ya < yb
        x1, y1 = jnp.where(a_low, xa, xb), jnp.where(a_low, ya, yb)
        x2, y2 = jnp.where(a_low, xb, xa), jnp.where(a_low, yb, ya)
        slanted = ya != yb
        d = jnp.where(slanted, y2 - y1, 1)
        active = slanted & (((py >= y1) & (py < y2)) | ((py == maxy) & (y2 == maxy)))
        x = lax.div(x1 * d + (py - y1) * (x2 - x1), d)  # C truncation of x1 + (y - y1)(x2 - x1) / (y2 - y1)
        xs.append(jnp.where(active, x, big))
    s = _sort4(xs)
    inside = ((s[0] <= px) & (px <= s[1])) | ((s[2] <= px) & (px <= s[3]))
    edges = [(i - 1, i) for i in range(n)] + ([(0, 0)] if closing_duplicate else [])
    for j, i in edges:
        horiz = (vy[j] == vy[i]) & (miny < vy[i]) & (vy[i] < maxy)
        lo, hi = jnp.minimum(vx[i], vx[j]), jnp.maximum(vx[i], vx[j])
        inside = inside | (horiz & (py == vy[i]) & (px >= lo) & (px <= hi))
    flat = (py == miny) & (px >= minx) & (px <= maxx)
    return jnp.where(miny == maxy, flat, inside)


def _midpoint_half_widths(radius: int) -> np.ndarray:
    """Half-widths a(t), t = 1..radius, of pygame's filled midpoint circle (rows y0 - t and y0 + t - 1 cover
    columns x0 - a(t) .. x0 + a(t) - 1)."""
    a = np.zeros(radius + 2, np.int32)
    f, ddf_x, ddf_y, x, y = 1 - radius, 0, -2 * radius, 0, radius
    while x < y:
        if f >= 0:
            y -= 1
            ddf_y += 2
            f += ddf_y
        x += 1
        ddf_x += 2
        f += ddf_x + 1
        if f >= 0:
            a[y] = max(a[y], x)
        a[x] = max(a[x], y)
    return a[1 : radius + 1]


def _disc(px: Array, py: Array, cx: Array, cy: Array, radius: int) -> Array:
    """pygame filled circle of integer ``radius`` centred on integer pixel (cx, cy)."""
    dx, dy = px - cx, py - cy
    s = jnp.where(dx >= 0, dx + 1, -dx)
    t = jnp.where(dy >= 0, dy + 1, -dy)
    half = _midpoint_half_widths(radius)
    # If one threshold on (2s - 1)^2 + (2t - 1)^2 separates the table's inside from outside, use it (cheaper).
    ss, tt = np.meshgrid(np.arange(1, radius + 3), np.arange(1, radius + 3))
    q = (2 * ss - 1) ** 2 + (2 * tt - 1) ** 2
    ins = (tt <= radius) & (ss <= np.concatenate([half, [0, 0]])[np.minimum(tt, radius + 1) - 1])
    if q[ins].max() < q[~ins].min():
        return (2 * s - 1) ** 2 + (2 * t - 1) ** 2 <= int(q[ins].max())
    row = jnp.take(jnp.asarray(half), jnp.clip(t - 1, 0, radius - 1))
    return (t <= radius) & (s <= row)


def _ceil_div(a: Array, b: Array) -> Array:
    return -((-a) // b)


def _round_ratio(a: Array, b: Array) -> Array:
    """C's ``(int)(v < 0 ? v - 0.5 : v + 0.5)`` of v = a / b (b > 0), exactly."""
    return jnp.sign(a) * ((2 * jnp.abs(a) + b) // (2 * b))


def _clip_line(x1: Array, y1: Array, x2: Array, y2: Array) -> tuple[Array, Array, Array, Array, Array]:
    """pygame's ``clip_line`` (Liang-Barsky against [0, 512] x [0, 512]) in exact rational arithmetic.

    Returns (visible, x1', y1', x2', y2')."""
    size = WORLD_SIZE
    p1, p3 = x1 - x2, y1 - y2
    q1, q2, q3, q4 = x1, size - x1, y1, size - y1
    reject = ((p1 == 0) & ((q1 < 0) | (q2 < 0))) | ((p3 == 0) & ((q3 < 0) | (q4 < 0)))
    one = jnp.int32(1)
    lo_n, lo_d, hi_n, hi_d = jnp.int32(0), one, one, one  # nmax = 0, pmin = 1 as fractions (den > 0)
    for p, qa, qb in ((p1, q1, q2), (p3, q3, q4)):
        sgn, den = jnp.where(p < 0, -1, 1), jnp.maximum(jnp.abs(p), 1)
        ra, rb = qa * sgn, -qb * sgn  # qa / p and qb / (-p) over den
        cand_lo = jnp.where(p < 0, ra, rb)
        cand_hi = jnp.where(p < 0, rb, ra)
        use = p != 0
        up = use & (cand_lo * lo_d > lo_n * den)
        lo_n, lo_d = jnp.where(up, cand_lo, lo_n), jnp.where(up, den, lo_d)
        down = use & (cand_hi * hi_d < hi_n * den)
        hi_n, hi_d = jnp.where(down, cand_hi, hi_n), jnp.where(down, den, hi_d)
    reject = reject | (lo_n * hi_d > hi_n * lo_d)
    dx, dy = x2 - x1, y2 - y1
    return (
        ~reject,
        x1 + _round_ratio(dx * lo_n, lo_d),
        y1 + _round_ratio(dy * lo_n, lo_d),
        x1 + _round_ratio(dx * hi_n, hi_d),
        y1 + _round_ratio(dy * hi_n, hi_d),
    )


def _thick_line(px: Array, py: Array, x1: Array, y1: Array, x2: Array, y2: Array) -> Array:
    """pygame ``draw_line_width`` with width 4, including its canvas clipping.

    pygame walks Bresenham's error loop (state from the *unclipped* endpoints) from the clipped start point and widens
    each point to [-1, +2] along the minor axis. With u the major and v the minor axis, the k-th point is
    ``u1' + su k, v1' + sv ceil((k dv - du // 2) / du)``. The walk stops once both coordinates reached the clipped
    end, then (second loop) keeps going while the stroke still touches the canvas and the major coordinate differs
    from the unclipped end. Only the last index K2 of that walk is needed: a pixel is covered iff its k is in
    [0, K2] and it lies in the widened span of point k.
    """
    big = jnp.int32(1 << 24)
    dx, dy = jnp.abs(x2 - x1), jnp.abs(y2 - y1)
    y_major = dx <= dy  # pygame's ``xinc``: thickness grows along x
    sel = lambda a, b: jnp.where(y_major, a, b)
    u1, v1, u2, v2 = sel(y1, x1), sel(x1, y1), sel(y2, x2), sel(x2, y2)
    du, dv = jnp.abs(u2 - u1), jnp.abs(v2 - v1)
    du_safe, dv_safe = jnp.maximum(du, 1), jnp.maximum(dv, 1)
    su, sv = jnp.where(u1 < u2, 1, -1), jnp.where(v1 < v2, 1, -1)
    half = du // 2
    minor_steps = lambda k: _ceil_div(k * dv - half, du_safe)
    first_k_with_steps = lambda m: jnp.where(dv > 0, (((m - 1) * du + half) // dv_safe) + 1, big)

    visible, cx1, cy1, cx2, cy2 = _clip_line(x1, y1, x2, y2)
    cu1, cv1, cu2, cv2 = sel(cy1, cx1), sel(cx1, cy1), sel(cy2, cx2), sel(cx2, cy2)
    target = sv * (cv2 - cv1)
    k_first = jnp.maximum(jnp.abs(cu2 - cu1), jnp.where(target <= 0, 0, first_k_with_steps(target)))
    u_k, v_k = cu1 + su * k_first, cv1 + sv * minor_steps(k_first)
    inside = (u_k >= 0) & (u_k < WORLD_SIZE) & (v_k >= -2) & (v_k <= WORLD_SIZE)
    k_end = (u2 - cu1) * su
    k_end = jnp.where(k_end >= k_first, k_end, big)
    k_out_u = jnp.where(su > 0, WORLD_SIZE - cu1, cu1 + 1)
    k_out_v = first_k_with_steps(jnp.where(sv > 0, WORLD_SIZE + 1 - cv1, cv1 + 3))
    k_out = jnp.where(inside, jnp.minimum(k_out_u, k_out_v), k_first)
    k_last = jnp.where(visible, jnp.minimum(k_end, k_out), -1)

    def covered(u: Array, v: Array) -> Array:
        k = (u - cu1) * su
        lateral = cv1 + sv * minor_steps(k)  # depends on u only: one value per row (or per column)
        return (k >= 0) & (k <= k_last) & (v >= lateral - 1) & (v <= lateral + 2)

    return jnp.where(y_major, covered(py, px), covered(px, py))


def _fat_segment(px: Array, py: Array, x1: Array, y1: Array, x2: Array, y2: Array) -> Array:
    """gym-pusht's ``draw_fat_segment`` for radius 2 between int points: stroke | (unsigned-orthog) quad | end discs."""
    dx, dy = jnp.abs(x2 - x1), jnp.abs(y2 - y1)
    l2 = dx * dx + dy * dy
    # round(2 |d| / L) in {0, 1, 2}, exactly: k - 1/2 < 2 |d| / L  <=>  (2k - 1)^2 L^2 < 16 d^2 (no ties possible).
    ox = (16 * dy * dy > l2).astype(jnp.int32) + (16 * dy * dy > 9 * l2).astype(jnp.int32)
    oy = (16 * dx * dx > l2).astype(jnp.int32) + (16 * dx * dx > 9 * l2).astype(jnp.int32)
    qx = jnp.stack([x1 - ox, x1 + ox, x2 + ox, x2 - ox])
    qy = jnp.stack([y1 - oy, y1 + oy, y2 + oy, y2 - oy])
    quad = _fill_polygon(px, py, qx, qy, closing_duplicate=False)
    ends = _disc(px, py, x1, y1, FAT_RADIUS) | _disc(px, py, x2, y2, FAT_RADIUS)
    extras = (l2 > 0) & (quad | ends)  # the override returns early for a zero-length segment
    return _thick_line(px, py, x1, y1, x2, y2) | extras


def _outlined_polygon(px: Array, py: Array, vx: Array, vy: Array) -> tuple[Array, Array]:
    """``DrawOptions.draw_polygon``: (fill mask, outline mask) of a 4-vertex polygon with int vertices.

    The 4 edges are one vmapped fat segment (same masks as unrolling; a 4x smaller XLA program to compile)."""
    fill = _fill_polygon(px, py, vx, vy, closing_duplicate=True)
    seg = jax.vmap(lambda x1, y1, x2, y2: _fat_segment(px, py, x1, y1, x2, y2))
    outline = jnp.any(seg(vx, vy, jnp.roll(vx, -1), jnp.roll(vy, -1)), axis=0)
    return fill, outline


def _pixel_vertices(pose: Array) -> Array:
    """Rounded (pygame) world vertices (2, 4, 2) int32 of the two T boxes at ``pose``."""
    pose = pose.astype(jnp.float32)
    world = jnp.einsum("ij,bnj->bni", rotation(pose[2]), jnp.asarray(T_BOXES_LOCAL)) + pose[:2]
    return jnp.round(world).astype(jnp.int32)


# ----------------------------------------------------------------------------------------------------------------
# Scene layers on (a window of) the sample grid.


def _goal_layer(px: Array, py: Array, labels: Array, goal_pose: Array) -> Array:
    v = _pixel_vertices(goal_pose)
    for b in range(2):
        labels = jnp.where(_fill_polygon(px, py, v[b, :, 0], v[b, :, 1], closing_duplicate=True), _GOAL, labels)
    return labels


def _block_layer(px: Array, py: Array, labels: Array, block_pose: Array) -> Array:
    v = _pixel_vertices(block_pose)
    fill, outline = jax.vmap(lambda vx, vy: _outlined_polygon(px, py, vx, vy))(v[..., 0], v[..., 1])
    for b in range(2):  # bar, then stem (pymunk's shape order)
        labels = jnp.where(outline[b], _OUTLINE, jnp.where(fill[b], _FILL, labels))
    return labels


def _agent_layer(px: Array, py: Array, labels: Array, agent_pos: Array) -> Array:
    c = jnp.round(agent_pos.astype(jnp.float32)).astype(jnp.int32)
    labels = jnp.where(_disc(px, py, c[0], c[1], _OUTER_RADIUS), _AGENT, labels)
    return jnp.where(_disc(px, py, c[0], c[1], _INNER_RADIUS), _AGENT_IN, labels)


def _wall_mask(px: Array, py: Array) -> Array:
    w = WALL_SEGMENTS.astype(np.int32)
    return functools.reduce(
        jnp.logical_or, [_fat_segment(px, py, *(jnp.int32(c) for c in (s[0, 0], s[0, 1], s[1, 0], s[1, 1]))) for s in w]
    )


@functools.lru_cache(maxsize=64)
def _static_labels(options: RenderOptions) -> np.ndarray:
    """Background + distractors on the sample grid, int32 (192, 192)."""
    xs = _SAMPLES[None, :].astype(np.float64)
    ys = _SAMPLES[:, None].astype(np.float64)
    labels = np.full((_N_SAMPLES, _N_SAMPLES), _BG, np.int32)
    for k, (x, y, r, _) in enumerate(options.distractors):
        labels[(xs - x) ** 2 + (ys - y) ** 2 <= r * r] = _N_FIXED + k
    return labels


@functools.lru_cache(maxsize=1)
def _static_wall_mask() -> np.ndarray:
    """The 4 walls on the sample grid, bool (192, 192), evaluated once (as one small compiled program)."""
    grid = np.asarray(_SAMPLES)
    with jax.ensure_compile_time_eval():
        return np.asarray(jax.jit(_wall_mask)(grid[None, :], grid[:, None]))


def _window_start(lo: Array, size: int) -> Array:
    """First output index j of a ``size``-wide window covering all samples >= canvas coordinate ``lo``."""
    j0 = jnp.sum((jnp.asarray(_TAP0) + 1 < lo).astype(jnp.int32))
    return jnp.clip(j0, 0, IMAGE_SIZE - size)


def _static_scene(goal_pose: Array, options: RenderOptions) -> Array:
    """Labels (192, 192) of everything but the block and the agent: background, distractors, goal, and the walls
    (painted last by pygame; kept as the _WALL label, which the dynamic layers never overwrite)."""
    labels = jnp.asarray(_static_labels(options))
    if options.draw_goal:
        grid = jnp.asarray(_SAMPLES)
        labels = _goal_layer(grid[None, :], grid[:, None], labels, goal_pose)
    return jnp.where(jnp.asarray(_static_wall_mask()), _WALL, labels)


def _patch(
    scene: Array, lo: Array, size: int, agent_pos: Array, block_pose: Array, palette: np.ndarray
) -> tuple[Array, Array, Array]:
    """Exact image patch (size, size, 3) of the output pixels whose samples contain canvas box [lo, lo + extent):
    the static scene under it, then the block and the agent, then the walls. Returns (patch, i0, j0)."""
    j0, i0 = _window_start(lo[0], size), _window_start(lo[1], size)
    grid = jnp.asarray(_SAMPLES)
    px = lax.dynamic_slice(grid, (2 * j0,), (2 * size,))[None, :]
    py = lax.dynamic_slice(grid, (2 * i0,), (2 * size,))[:, None]
    under = lax.dynamic_slice(scene, (2 * i0, 2 * j0), (2 * size, 2 * size))
    labels = _agent_layer(px, py, _block_layer(px, py, under, block_pose), agent_pos)
    # Materialise the labels: otherwise XLA fuses the whole shading expression into each colour channel's consumer.
    labels = lax.optimization_barrier(jnp.where(under == _WALL, _WALL, labels))
    return _to_image(labels, palette, (i0, size), (j0, size)), i0, j0


def _render_on(scene: Array, base: Array, agent_pos: Array, block_pose: Array, options: RenderOptions) -> Array:
    palette = options.palette()
    out = base
    lo = jnp.min(_pixel_vertices(block_pose).reshape(-1, 2), 0) - _T_MARGIN
    patch, i0, j0 = _patch(scene, lo, _W_T, agent_pos, block_pose, palette)
    out = lax.dynamic_update_slice(out, patch, (i0, j0, 0))
    lo = jnp.round(agent_pos).astype(jnp.int32) - _OUTER_RADIUS
    patch, i0, j0 = _patch(scene, lo, _W_AGENT, agent_pos, block_pose, palette)
    return lax.dynamic_update_slice(out, patch, (i0, j0, 0))


def _scene_and_base(goal_pose: Array, options: RenderOptions) -> tuple[Array, Array]:
    """Static scene labels and their resized image. The barrier keeps XLA from fusing the (possibly batch-shared)
    static scene into every per-image consumer, which would recompute it per image."""
    scene = lax.optimization_barrier(_static_scene(goal_pose, options))
    return lax.optimization_barrier((scene, _to_image(scene, options.palette())))


@functools.partial(jax.jit, static_argnames=("options",))
def render(agent_pos: Array, block_pose: Array, goal_pose: Array, options: RenderOptions = RenderOptions()) -> Array:
    """gym-pusht's 96 x 96 RGB observation (uint8 (96, 96, 3)) for agent position (2,), block and goal poses (3,)
    (body-origin poses in pygame pixels, see ``pusht_geometry``). ``jax.vmap(render, in_axes=(0, 0, None))`` works;
    :func:`render_batch` is the same with a per-image or shared goal."""
    scene, base = _scene_and_base(jnp.asarray(goal_pose, jnp.float32), options)
    return _render_on(scene, base, jnp.asarray(agent_pos, jnp.float32), jnp.asarray(block_pose, jnp.float32), options)


@functools.partial(jax.jit, static_argnames=("options",))
def render_batch(
    agent_pos: Array, block_pose: Array, goal_pose: Array, options: RenderOptions = RenderOptions()
) -> Array:
    """Batched :func:`render`: agent (B, 2), block (B, 3), goal (B, 3) or one shared goal (3,) -> (B, 96, 96, 3).

    With a shared goal the static scene and its resized image are computed once per call."""
    goal_pose = jnp.asarray(goal_pose, jnp.float32)
    fn = functools.partial(render, options=options)
    return jax.vmap(fn, in_axes=(0, 0, 0 if goal_pose.ndim == 2 else None))(agent_pos, block_pose, goal_pose)


def render_canvas(
    agent_pos: Array, block_pose: Array, goal_pose: Array, options: RenderOptions = RenderOptions()
) -> Array:
    """Debug / test helper: the full 512 x 512 pygame canvas (uint8 (512, 512, 3)), shaded with the same
    primitives on every pixel (slow; no windows)."""
    px = jnp.arange(WORLD_SIZE, dtype=jnp.int32)[None, :]
    py = jnp.arange(WORLD_SIZE, dtype=jnp.int32)[:, None]
    labels = jnp.full((WORLD_SIZE, WORLD_SIZE), _BG, jnp.int32)
    for k, (x, y, r, _) in enumerate(options.distractors):
        labels = jnp.where((px - x) ** 2 + (py - y) ** 2 <= r * r, _N_FIXED + k, labels)
    if options.draw_goal:
        labels = _goal_layer(px, py, labels, jnp.asarray(goal_pose, jnp.float32))
    labels = _block_layer(px, py, labels, jnp.asarray(block_pose, jnp.float32))
    labels = _agent_layer(px, py, labels, jnp.asarray(agent_pos, jnp.float32))
    labels = jnp.where(_wall_mask(px, py), _WALL, labels)
    return jnp.take(jnp.asarray(options.palette()), labels, axis=0).astype(jnp.uint8)
