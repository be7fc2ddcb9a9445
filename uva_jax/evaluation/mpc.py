"""Forward-dynamics planning on two-block pushing (the UVA paper's "Success Rate on Block Pushing").

A base policy trained on random block-target assignments is steered to a *demanded* assignment
(``R-R``, ``R-G``, ``G-R``, ``G-G``: block colour - target colour) by sampling-based MPC: every
``execute`` (6) env steps the base policy proposes ``K`` (100) chunks of 16 actions, a dynamics
model predicts the future frames of each proposal, :func:`frame_reward` scores the predicted frames
(block-target distances from colour segmentation) and the best chunk's first ``execute`` actions
run. Dynamics: :func:`uva_dynamics` (a trained UVA in forward-dynamics mode) or :func:`gt_dynamics`
(the true simulator renders the proposals: the upper bound). The N parallel episodes x K proposals
are batched on the device in each call.

Pieces (all runner-compatible, see :mod:`uva_jax.evaluation.runner`):

- a *sampler* ``(params, obs_history, key, K) -> (N, K, P, 2)`` env-unit proposals
  (:func:`scripted_sampler`, :func:`uva_sampler`, :func:`policy_sampler` for any runner policy
  such as DP-C, :func:`random_sampler`);
- a *dynamics* :class:`Dynamics` ``(obs_history, actions (N, K, P, 2), key) -> frames
  (N, K, Tf, H, W, 3)`` at the env-step offsets ``frame_steps`` after the current observation;
- :func:`mpc_policy` / :func:`sampler_policy`: runner policies;
- :class:`TwoBlockBackend`: the runner backend of the MJX two-block env (the observation also
  carries ``demand`` (block, target), the task the planner is asked to do, and ``agent_vel``);
- :func:`evaluate_table`: the paper's table (base, base + UVA, base + GT) on fixed seeds.

Time alignment (the training windows of :mod:`uva_jax.data.windows`, ``shift_action=True``): the
current observation is the model's last history frame, action ``j`` of a chunk is executed at env
step ``j`` from now, and future frame ``k`` is the observation after ``(k + 1) * frame_stride``
actions (PushT layout: after 4, 8, 12, 16 actions).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.envs import pusht_geometry as geo
from uva_jax.envs.two_block import (
    ASSIGNMENTS,
    BLOCK_COLORS,
    BLOCK_SIZE,
    TARGET_COLORS,
    TARGET_SIZE,
    TwoBlockConfig,
    TwoBlockEnv,
    render_two_block,
)
from uva_jax.envs.two_block_expert import TwoBlockExpertParams, two_block_expert_act

Array = jax.Array
SPECS = ("R-R", "R-G", "G-R", "G-G")
PROPOSAL_STEPS = 16  # actions per proposal (paper: "100 trajectories of 16 future actions")
DEFAULT_FRAME_STEPS = (4, 8, 12, 16)  # PushT-layout future frames (frame_stride 4, 4 future frames)
OBS_KEYS = ("pixels", "agent_pos", "agent_vel", "blocks", "targets", "demand")
# The paper's table (10 episodes per setting).
PAPER_TABLE = {
    "base": {"R-R": 0.20, "R-G": 0.50, "G-R": 0.60, "G-G": 0.20, "avg": 0.38},
    "base+uva": {"R-R": 0.80, "R-G": 0.70, "G-R": 0.50, "G-G": 0.40, "avg": 0.60},
    "base+gt": {"R-R": 0.80, "R-G": 0.80, "G-R": 0.70, "G-G": 0.70, "avg": 0.75},
}
METHOD_LABELS = {"base": "base policy", "base+uva": "base + UVA dynamics", "base+gt": "base + GT simulator"}
PAPER_LABELS = {"base": "DP-C", "base+uva": "DP-C + UVA", "base+gt": "DP-C + GT"}


# ---- reward from frames ------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Colour segmentation and the reward's weights.

    A pixel's weight for a colour is ``clip(1 - |rgb - colour| / radius, 0, 1) ** 2`` (RGB distance
    on the 0..255 scale): a soft, blur-tolerant mask. With the default radii white background never
    counts (it is 106 from the light target colours), a 50/50 blur of a block edge on white counts
    ~0.07 as a target pixel, and the two blocks / two targets never mix.
    """

    block_radius: float = 120.0
    target_radius: float = 70.0
    other_weight: float = 0.25  # weight of the other block's distance to the other target
    block_window: float = BLOCK_SIZE / 2 * math.sqrt(2.0) + 8.0  # world px, centroid refinement window
    target_window: float = TARGET_SIZE / 2 * math.sqrt(2.0) + 8.0
    refine_iters: int = 2
    min_mass: float = 4.0  # pixels (at 96x96) below which a colour counts as missing
    missing_dist: float = float(geo.WORLD_SIZE) * math.sqrt(2.0)  # distance charged for a missing colour
    frame_weights: tuple[float, ...] | None = None  # per predicted frame; None: the final frame only


def _unit255(frames: Array) -> Array:
    x = jnp.asarray(frames)
    if x.dtype == jnp.uint8:
        return x.astype(jnp.float32)
    return x.astype(jnp.float32) * 255.0


def colour_weights(frames: Array, colours: Array, radius: float) -> Array:
    """(..., H, W, 3) frames (uint8 or float [0, 1]) x (C, 3) colours -> (..., C, H, W) weights."""
    x = _unit255(frames)
    d = jnp.linalg.norm(x[..., None, :, :, :] - jnp.asarray(colours, jnp.float32)[:, None, None, :], axis=-1)
    return jnp.clip(1.0 - d / radius, 0.0, 1.0) ** 2


def _centroids(w: Array, window: float, iters: int) -> tuple[Array, Array]:
    """(..., C, H, W) weights -> centroids (..., C, 2) in world px (x, y) and masses (..., C) (in
    pixels of a 96x96 frame). The plain weighted centroid is refined ``iters`` times over the
    pixels within ``window`` world px of the current estimate (a mean-shift step), so stray
    look-alike pixels far from the object (anti-aliased or blurred block edges on white look
    like the light target colours) do not pull it; the mass is the final window's."""
    h, wd = w.shape[-2:]
    ys = (jnp.arange(h, dtype=jnp.float32) + 0.5) * (geo.WORLD_SIZE / h)
    xs = (jnp.arange(wd, dtype=jnp.float32) + 0.5) * (geo.WORLD_SIZE / wd)

    def centroid(ww):
        m = ww.sum((-2, -1))
        cx = (ww.sum(-2) * xs).sum(-1) / jnp.maximum(m, 1e-6)
        cy = (ww.sum(-1) * ys).sum(-1) / jnp.maximum(m, 1e-6)
        return jnp.stack([cx, cy], -1), m

    c, m = centroid(w)
    for _ in range(iters):
        d2 = (xs[None, :] - c[..., 0, None, None]) ** 2 + (ys[:, None] - c[..., 1, None, None]) ** 2
        c_new, m = centroid(w * (d2 <= window**2))
        c = jnp.where((m > 1e-6)[..., None], c_new, c)
    return c, m * (96.0 * 96.0 / (h * wd))


def frame_centroids(
    frames: Array, context: Array | None = None, config: RewardConfig = RewardConfig()
) -> dict[str, Array]:
    """Block and target centres found by colour in frames (T, H, W, 3) (or one (H, W, 3) frame).

    Blocks are located in every frame: ``blocks`` (T, 2, 2) world px (index 0 = red, 1 = green),
    ``block_mass`` (T, 2). Targets never move, and a block sitting on its target hides most of it,
    so their mask is the per-pixel *max* over all the frames and the optional ``context`` frames
    (Tc, H, W, 3) (e.g. the current observation): ``targets`` (2, 2), ``target_mass`` (2,). A
    partly hidden target's centroid is pushed away from the block (measured distance grows
    monotonically with the true one, so rankings are unaffected)."""
    f = frames if frames.ndim == 4 else frames[None]
    bw = colour_weights(f, jnp.asarray(BLOCK_COLORS), config.block_radius)  # (T, 2, H, W)
    tw = colour_weights(f, jnp.asarray(TARGET_COLORS), config.target_radius).max(0)  # (2, H, W)
    if context is not None:
        c = context if context.ndim == 4 else context[None]
        c = jax.image.resize(_unit255(c), (c.shape[0],) + f.shape[1:], "linear") if c.shape[1:] != f.shape[1:] else c
        tw = jnp.maximum(tw, colour_weights(c, jnp.asarray(TARGET_COLORS), config.target_radius).max(0))
    blocks, bm = _centroids(bw, config.block_window, config.refine_iters)
    targets, tm = _centroids(tw, config.target_window, config.refine_iters)
    return {"blocks": blocks, "block_mass": bm, "targets": targets, "target_mass": tm}


def frame_reward(
    frames: Array, demand: Any, *, context: Array | None = None, config: RewardConfig = RewardConfig()
) -> Array:
    """Reward of predicted frames (T, H, W, 3) (or one frame) for ``demand`` = (block, target)
    colour indices (``ASSIGNMENTS[spec]``, an array is fine: vmappable).

    ``-(d(block, target) + other_weight * d(other block, other target))`` in world px, the paper's
    "distance between the blocks and their target squares": the demanded block's distance counts
    fully, the other block (whose target is the other square, as in ``assignment_for``) with a
    smaller weight, since success is the demanded placement only. Distances use the final frame
    (or a ``config.frame_weights`` weighted sum over the frames). A colour with mass below
    ``min_mass`` pixels fades the distance to ``missing_dist`` (a prediction that lost a block is
    scored as far away, without NaNs)."""
    cen = frame_centroids(frames, context, config)
    b, t = jnp.asarray(demand, jnp.int32)[0], jnp.asarray(demand, jnp.int32)[1]
    blocks_idx = jnp.stack([b, 1 - b])
    targets_idx = jnp.stack([t, 1 - t])
    bpos = cen["blocks"][:, blocks_idx]  # (T, 2, 2): demanded block, other block
    bconf = jnp.clip(cen["block_mass"][:, blocks_idx] / config.min_mass, 0.0, 1.0)
    tpos = cen["targets"][targets_idx]  # (2, 2)
    tconf = jnp.clip(cen["target_mass"][targets_idx] / config.min_mass, 0.0, 1.0)
    d = jnp.linalg.norm(bpos - tpos[None], axis=-1)  # (T, 2)
    conf = bconf * tconf[None]
    d = conf * d + (1.0 - conf) * config.missing_dist
    cost = d[:, 0] + config.other_weight * d[:, 1]  # (T,)
    if config.frame_weights is None:
        return -cost[-1]
    w = jnp.asarray(config.frame_weights, jnp.float32)
    if w.shape[0] != cost.shape[0]:
        raise ValueError(f"frame_weights has {w.shape[0]} entries for {cost.shape[0]} frames")
    return -(w * cost).sum() / w.sum()


# ---- the env backend ---------------------------------------------------------------------------
@functools.lru_cache(maxsize=2)
def _env(pixels: bool) -> TwoBlockEnv:
    return TwoBlockEnv(TwoBlockConfig(pixels=pixels))


def demand_assignment(demand: Array) -> tuple[Array, Array]:
    """(block, target) -> (assignment (2,) target per block, primary block), as ``assignment_for``."""
    b, t = demand[0], demand[1]
    return jnp.where(b == 0, jnp.stack([t, 1 - t]), jnp.stack([1 - t, t])), b


def pack_state(agent: Any, blocks: Any, targets: Any, demand: Any) -> np.ndarray:
    """Initial state rows (N, 14): agent (2), blocks (2 x [x, y, theta]), targets (2 x 2), demand (2)."""
    n = np.shape(agent)[0]
    return np.concatenate(
        [
            np.asarray(agent, np.float32).reshape(n, 2),
            np.asarray(blocks, np.float32).reshape(n, 6),
            np.asarray(targets, np.float32).reshape(n, 4),
            np.asarray(demand, np.float32).reshape(n, 2),
        ],
        -1,
    )


def initial_states(seeds: Sequence[int], specs: Sequence[str] = SPECS) -> np.ndarray:
    """(len(specs) * len(seeds), 14) rows: the scene of ``env.reset(jax.random.key(seed))`` for each
    seed, repeated for each demanded assignment (spec-major: all seeds of ``specs[0]`` first), so
    every setting and every method sees the same scenes."""
    env = _env(False)
    st = jax.vmap(env.reset)(jax.vmap(jax.random.key)(jnp.asarray(list(seeds), jnp.uint32)))
    o = jax.tree_util.tree_map(np.asarray, st.obs)
    rows = []
    for spec in specs:
        if spec not in ASSIGNMENTS:
            raise ValueError(f"unknown assignment {spec!r}; expected one of {tuple(ASSIGNMENTS)}")
        demand = np.tile(np.asarray(ASSIGNMENTS[spec], np.float32), (len(seeds), 1))
        rows.append(pack_state(o["agent_pos"], o["blocks"], o["targets"], demand))
    return np.concatenate(rows, 0)


class TwoBlockBackend:
    """N two-block episodes for :func:`uva_jax.evaluation.runner.evaluate` (MJX, one jitted scan per
    chunk; an episode is frozen once its demanded block is placed). ``reset(init_states (N, 14))``
    (see :func:`pack_state`); the observation holds ``pixels``, ``agent_pos``, ``agent_vel``,
    ``blocks``, ``targets``, ``assignment`` and ``demand``. ``state`` is the batched env state
    (what :func:`gt_dynamics` clones)."""

    def __init__(self):
        self.env = _env(True)
        self.state = None

    @staticmethod
    @jax.jit
    def _reset(rows: Array):
        env = _env(True)

        def one(r):
            asg, primary = demand_assignment(r[12:14].astype(jnp.int32))
            return env.reset_to(r[0:2], r[2:8].reshape(2, 3), r[8:12].reshape(2, 2), asg, primary)

        st = jax.vmap(one)(rows)
        return st, _with_extras(st, rows[:, 12:14].astype(jnp.int32))

    @staticmethod
    @jax.jit
    def _chunk(state, demand, actions):
        env = _env(True)

        def one(st, a):
            nxt = jax.vmap(env.step)(st, a)
            done = st.done > 0
            keep = lambda new, old: jnp.where(done.reshape(done.shape + (1,) * (new.ndim - 1)), old, new)  # noqa: E731
            nxt = jax.tree_util.tree_map(keep, nxt, st)
            primary = nxt.pipeline_state.primary
            dist = jnp.take_along_axis(nxt.info["block_dist"], primary[:, None], 1)[:, 0]
            return nxt, (_with_extras(nxt, demand), nxt.reward, nxt.done, dist)

        state, (obs, rew, done, dist) = jax.lax.scan(one, state, jnp.swapaxes(actions, 0, 1))
        sw = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
        return state, jax.tree_util.tree_map(sw, obs), sw(rew), sw(done), sw(dist)

    def reset(self, init_states: np.ndarray, goals: np.ndarray | None = None) -> dict[str, np.ndarray]:
        rows = np.asarray(init_states, np.float32)
        if rows.ndim != 2 or rows.shape[1] != 14:
            raise ValueError(f"init_states must be (N, 14) rows of pack_state; got {rows.shape}")
        self.demand = jnp.asarray(rows[:, 12:14].astype(np.int32))
        self.state, obs = self._reset(jnp.asarray(rows))
        return jax.tree_util.tree_map(np.asarray, obs)

    def step_chunk(self, actions: np.ndarray):
        """-> (obs_seq, reward (N, k), done (N, k), demanded block's distance to its target (N, k))."""
        self.state, obs, rew, done, dist = self._chunk(self.state, self.demand, jnp.asarray(actions, jnp.float32))
        to_np = lambda t: jax.tree_util.tree_map(np.asarray, t)  # noqa: E731
        return to_np(obs), np.asarray(rew), np.asarray(done) > 0, np.asarray(dist)


def _with_extras(state, demand: Array) -> dict[str, Array]:
    return {**state.obs, "agent_vel": state.pipeline_state.agent_vel, "demand": demand}


# ---- dynamics ----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Dynamics:
    """``fn(obs_history, actions (N, K, P, 2) env units, key) -> frames (N, K, Tf, H, W, 3)`` (uint8
    or float [0, 1]), frame ``i`` being the observation ``frame_steps[i]`` env steps from now.
    ``n_obs_steps``: the observation history it needs."""

    fn: Callable[[Mapping[str, Any], Array, Array], Array]
    frame_steps: tuple[int, ...]
    n_obs_steps: int = 1
    name: str = "dynamics"

    def __call__(self, obs_history: Mapping[str, Any], actions: Array, key: Array) -> Array:
        return self.fn(obs_history, actions, key)


def _repeat_k(x: Array, k: int) -> Array:
    """(N, ...) -> (N * K, ...), each row repeated K times (row-major: episode, proposal)."""
    return jnp.repeat(x[:, None], k, axis=1).reshape((x.shape[0] * k,) + x.shape[1:])


@functools.partial(jax.jit, static_argnames=("frame_steps",))
def gt_rollout_frames(state, actions: Array, frame_steps: tuple[int, ...]) -> Array:
    """The true simulator as a dynamics model: the batched env state (N, ...) is cloned K times,
    each clone runs its proposal (N, K, P, 2) (holding the last action past P) and is rendered
    after each of ``frame_steps`` actions -> uint8 frames (N, K, Tf, 96, 96, 3)."""
    env = _env(False)
    n, k, p = actions.shape[:3]
    st = jax.tree_util.tree_map(lambda x: _repeat_k(x, k), state)
    st = st.replace(obs={kk: v for kk, v in st.obs.items() if kk != "pixels"})
    steps = max(frame_steps)
    a = actions.reshape(n * k, p, 2)[:, jnp.minimum(jnp.arange(steps), p - 1)]

    def body(s, a_t):
        s = jax.vmap(env.step)(s, a_t)
        return s, (s.obs["agent_pos"], s.obs["blocks"])

    _, (agent, blocks) = jax.lax.scan(body, st, jnp.swapaxes(a, 0, 1))
    sel = jnp.asarray(frame_steps, jnp.int32) - 1
    agent, blocks = agent[sel], blocks[sel]  # (Tf, NK, ...)
    targets = st.obs["targets"]
    render = jax.vmap(jax.vmap(render_two_block, (0, 0, 0)), (0, 0, None))
    frames = render(agent, blocks, targets)  # (Tf, NK, H, W, 3)
    frames = jnp.swapaxes(frames, 0, 1)
    return frames.reshape((n, k) + frames.shape[1:])


def gt_dynamics(state_fn: Callable[[], Any], frame_steps: Sequence[int] = DEFAULT_FRAME_STEPS) -> Dynamics:
    """Ground-truth dynamics: ``state_fn()`` returns the env's current batched state (e.g.
    ``lambda: backend.state`` of a :class:`TwoBlockBackend`); see :func:`gt_rollout_frames`."""
    fs = tuple(int(s) for s in frame_steps)
    return Dynamics(lambda obs, actions, key: gt_rollout_frames(state_fn(), jnp.asarray(actions), fs), fs, 1, "gt")


def model_action_steps(cfg: Any, frame_stride: int) -> np.ndarray:
    """Env step (from now) of each of the model's ``n_actions`` actions: its chunk spans the
    ``n_future * frame_stride`` steps up to the last future frame, so action ``j`` is at step
    ``floor(j * n_future * frame_stride / n_actions)`` (= j when ``actions_per_frame == frame_stride``,
    as in PushT: 16 actions for 16 steps)."""
    horizon = cfg.n_future * frame_stride
    return (np.arange(cfg.n_actions) * horizon) // cfg.n_actions


def _chunked(fn: Callable[..., Any], max_batch: int, *args: Array) -> Any:
    """``fn(*args)`` over the leading axis in chunks of at most ``max_batch`` (``lax.map``)."""
    b = args[0].shape[0]
    if b <= max_batch:
        return fn(*args)
    n_chunks = -(-b // max_batch)
    pad = n_chunks * max_batch - b
    padded = [jnp.concatenate([a, jnp.repeat(a[-1:], pad, 0)], 0) if pad else a for a in args]
    split = [a.reshape((n_chunks, max_batch) + a.shape[1:]) for a in padded]
    out = jax.lax.map(lambda xs: fn(*xs), tuple(split))
    return jax.tree_util.tree_map(lambda y: y.reshape((n_chunks * max_batch,) + y.shape[2:])[:b], out)


def uva_dynamics(
    model: Any,
    params: Any,
    normalizers: Mapping[str, Any],
    *,
    n_obs_steps: int,
    frame_stride: int,
    frame_offset: int,
    num_iters: int | None = None,
    num_steps: int | str | None = None,
    max_batch: int = 256,
    out_size: int = 96,
) -> Dynamics:
    """A trained UVA as the forward-dynamics model (``generate_video(actions=...)``).

    One jitted call per MPC step: the N episodes' history frames (``frame_offset + k *
    frame_stride`` of the last ``n_obs_steps`` observations) are VAE-encoded once and their
    posterior moments repeated K times; each proposal is mapped to the model's chunk (model action
    ``j`` = the proposal's action at env step :func:`model_action_steps` ``[j]``: a 16-action
    proposal is used as is by a 16-action model, cropped for a shorter chunk, its last action held
    for a longer one), normalised with the training action normaliser (clipped to [-1, 1]) and
    the N*K futures are generated (in batches of ``max_batch``) and decoded, resized to
    ``out_size``. Frames are float [0, 1] at ``(k + 1) * frame_stride`` steps from now."""
    from uva_jax.data.transforms import as_normalizer
    from uva_jax.data.windows import history_indices
    from uva_jax.models.preprocess import resize_bilinear

    cfg = model.config
    if not cfg.predict_video:
        raise ValueError("uva_dynamics needs a video head (config.predict_video=True)")
    idx = history_indices(n_obs_steps, cfg.n_history, frame_stride, frame_offset)
    norm = as_normalizer(normalizers["action"])
    scale, offset = jnp.asarray(norm.scale, jnp.float32), jnp.asarray(norm.offset, jnp.float32)
    a_steps = jnp.asarray(model_action_steps(cfg, frame_stride), jnp.int32)
    frame_steps = tuple(int((k + 1) * frame_stride) for k in range(cfg.n_future))

    def predict(params, frames, actions, key):
        n, k, p = actions.shape[:3]
        moments = model.encode_frames(params, frames)  # (N, Th, h, w, 2z), once per episode
        a = actions[:, :, jnp.minimum(a_steps, p - 1)]  # (N, K, n_actions, 2)
        a = jnp.clip(a.astype(jnp.float32) * scale + offset, -1.0, 1.0).reshape(n * k, cfg.n_actions, cfg.act_dim)
        m = _repeat_k(moments, k)
        keys = jax.random.split(key, n * k)

        def gen(m_c, a_c, k_c):
            out = model.generate_video(
                params, {"history_moments": m_c}, k_c[0], actions=a_c, num_iters=num_iters, num_steps=num_steps
            )
            return resize_bilinear(out["frames"], out_size)

        f = _chunked(gen, max_batch, m, a, keys)  # (N*K, Tf, S, S, 3)
        return jnp.clip(f, 0.0, 1.0).reshape((n, k) + f.shape[1:])

    jitted = jax.jit(predict)

    def fn(obs_history, actions, key):
        px = np.asarray(obs_history["pixels"])
        if px.shape[1] < n_obs_steps:
            raise ValueError(f"uva_dynamics needs {n_obs_steps} observations of history, got {px.shape[1]}")
        frames = px[:, -n_obs_steps:][:, idx]
        return jitted(params, jnp.asarray(frames), jnp.asarray(actions, jnp.float32), key)

    return Dynamics(fn, frame_steps, int(n_obs_steps), "uva")


# ---- proposal samplers (base policies) ---------------------------------------------------------
Sampler = Callable[[Any, Mapping[str, Any], Array, int], Array]


def _mode_offset(targets: Array, seed: int) -> Array:
    """A per-episode integer in [0, 4) from the episode's (fixed) target positions."""
    bits = jax.lax.bitcast_convert_type(targets.reshape(-1).astype(jnp.float32), jnp.uint32)
    key = jax.random.key(seed)
    for i in range(bits.shape[0]):
        key = jax.random.fold_in(key, bits[i])
    return jax.random.randint(key, (), 0, 4)


@functools.partial(jax.jit, static_argnames=("k", "horizon", "noise", "seed"))
def _scripted_proposals(agent, agent_vel, blocks, targets, key, *, k: int, horizon: int, noise: float, seed: int):
    env = _env(False)
    n = agent.shape[0]
    mode = (jax.vmap(lambda t: _mode_offset(t, seed))(targets)[:, None] + jnp.arange(k)) % 4  # (N, K)
    asg = jnp.where((mode % 2 == 1)[..., None], jnp.array([1, 0]), jnp.array([0, 1])).reshape(n * k, 2)
    first = (mode // 2).reshape(n * k).astype(jnp.int32)
    st = jax.vmap(env.reset_to)(_repeat_k(agent, k), _repeat_k(blocks, k), _repeat_k(targets, k), asg)
    st = st.replace(pipeline_state=st.pipeline_state.replace(agent_vel=_repeat_k(agent_vel, k)))
    params = TwoBlockExpertParams(noise=noise)
    act_fn = jax.vmap(functools.partial(two_block_expert_act, params=params))

    def body(s, kk):
        o = s.obs
        a = act_fn(jax.random.split(kk, n * k), o["agent_pos"], o["blocks"], o["targets"], o["assignment"], first)
        return jax.vmap(env.step)(s, a), a

    _, acts = jax.lax.scan(body, st, jax.random.split(key, horizon))
    return jnp.swapaxes(acts, 0, 1).reshape(n, k, horizon, 2)


def scripted_sampler(noise: float = 3.0, horizon: int = PROPOSAL_STEPS, seed: int = 0) -> Sampler:
    """The noisy scripted expert that ignores the demanded assignment (the training-data policy).

    A proposal is the expert's next ``horizon`` actions for one *mode* (a random block-target
    permutation and which block goes first), recorded closed-loop in a copy of the simulator from
    the current observed state (``agent_pos``, ``agent_vel``, ``blocks``, ``targets``). Proposal
    ``k`` of an episode has mode ``(o + k) mod 4`` with ``o`` a per-episode random offset (a hash of
    the episode's targets and ``seed``): run alone (K = 1) the base keeps one random mode for the
    whole episode, as a history-conditioned policy trained on random assignments follows through
    with what it started; K >= 4 proposals cover all four modes. The expert's target noise
    (``noise`` px, the dataset default 3) differs per call."""

    def sample(params, obs_history, key, k):
        o = {n: jnp.asarray(np.asarray(obs_history[n])[:, -1]) for n in ("agent_pos", "agent_vel", "blocks", "targets")}
        return _scripted_proposals(
            o["agent_pos"],
            o["agent_vel"],
            o["blocks"],
            o["targets"],
            key,
            k=int(k),
            horizon=horizon,
            noise=float(noise),
            seed=int(seed),
        )

    return sample


def random_sampler(horizon: int = PROPOSAL_STEPS, step_std: float = 20.0) -> Sampler:
    """Random-walk position commands from the current agent position (a smoke-test base)."""

    @functools.partial(jax.jit, static_argnames=("k",))
    def _sample(agent, key, k):
        steps = jax.random.normal(key, (agent.shape[0], k, horizon, 2)) * step_std
        return jnp.clip(agent[:, None, None] + jnp.cumsum(steps, 2), 0.0, float(geo.WORLD_SIZE))

    return lambda params, obs_history, key, k: _sample(
        jnp.asarray(np.asarray(obs_history["agent_pos"])[:, -1]), key, int(k)
    )


def uva_sampler(policy: Any, max_batch: int = 256) -> Sampler:
    """K proposals per episode from a UVA policy (a :class:`uva_jax.serving.policy.Policy`): the
    history is encoded once per episode, its moments repeated K times and the action diffusion run
    for the N*K rows with independent noise, in one jitted call. Proposals have the model's
    ``n_actions`` actions (env units)."""
    model, idx, n_obs = policy.model, np.asarray(policy.layout.history_indices), policy.n_obs_steps

    @functools.partial(jax.jit, static_argnames=("k",))
    def _sample(params, frames, key, k):
        n = frames.shape[0]
        m = _repeat_k(model.encode_frames(params, frames), k)
        keys = jax.random.split(key, n * k)
        out = _chunked(
            lambda m_c, k_c: policy.program(params, {"history_moments": m_c}, k_c[0])["actions"], max_batch, m, keys
        )
        return out.reshape((n, k) + out.shape[1:])

    def sample(params, obs_history, key, k):
        px = np.asarray(obs_history["pixels"])
        if px.shape[1] < n_obs:
            raise ValueError(f"uva_sampler needs {n_obs} observations of history, got {px.shape[1]}")
        return _sample(policy.params, jnp.asarray(px[:, -n_obs:][:, idx]), key, int(k))

    sample.n_obs_steps = n_obs  # type: ignore[attr-defined]
    return sample


def policy_sampler(policy: Callable[[Any, Mapping[str, Any], Array], Any], n_obs_steps: int = 1) -> Sampler:
    """K proposals from any runner policy (e.g. a Diffusion Policy ``DPPolicy.runner_policy()``):
    the last ``n_obs_steps`` observations of every episode are repeated K times and the policy is
    called once on the N*K batch (each row gets its own diffusion noise)."""

    def sample(params, obs_history, key, k):
        k = int(k)
        rep = {name: np.repeat(np.asarray(v)[:, -int(n_obs_steps) :], k, axis=0) for name, v in obs_history.items()}
        a = np.asarray(policy(params, rep, key))
        return jnp.asarray(a.reshape((a.shape[0] // k, k) + a.shape[1:]))

    sample.n_obs_steps = int(n_obs_steps)  # type: ignore[attr-defined]
    return sample


# ---- policies ----------------------------------------------------------------------------------
def sampler_policy(sample: Sampler):
    """The base policy alone: its first proposal (K = 1)."""

    def policy(params, obs_history, key):
        return np.asarray(sample(params, obs_history, key, 1))[:, 0]

    return policy


@functools.partial(jax.jit, static_argnames=("config",))
def score_proposals(frames: Array, context: Array, demand: Array, config: RewardConfig = RewardConfig()) -> Array:
    """frames (N, K, Tf, H, W, 3), context (N, Tc, H, W, 3), demand (N, 2) -> rewards (N, K)."""
    per = lambda f, c, d: jax.vmap(lambda ff: frame_reward(ff, d, context=c, config=config))(f)  # noqa: E731
    return jax.vmap(per)(frames, context, demand)


class MPCPolicy:
    """Sampling MPC as a runner policy ``(params, obs_history, key) -> (N, P, 2)``: K proposals from
    ``sample``, their frames from ``dynamics``, :func:`frame_reward` of each (targets also located
    in the current observation), the best proposal returned (the runner executes ``execute``
    steps of it). ``last`` keeps the latest call's rewards (N, K) and choices (N,)."""

    def __init__(
        self, sample: Sampler, dynamics: Dynamics, *, proposals: int = 100, config: RewardConfig = RewardConfig()
    ):
        self.sample, self.dynamics, self.proposals, self.config = sample, dynamics, int(proposals), config
        self.last: dict[str, np.ndarray] = {}

    def __call__(self, params, obs_history, key):
        k_s, k_d = jax.random.split(key)
        props = jnp.asarray(self.sample(params, obs_history, k_s, self.proposals))  # (N, K, P, 2)
        frames = self.dynamics(obs_history, props, k_d)
        context = jnp.asarray(np.asarray(obs_history["pixels"])[:, -1:])
        demand = jnp.asarray(np.asarray(obs_history["demand"])[:, -1], jnp.int32)
        r = score_proposals(frames, context, demand, self.config)
        best = jnp.argmax(r, axis=1)
        self.last = {"rewards": np.asarray(r), "choice": np.asarray(best)}
        return np.asarray(jnp.take_along_axis(props, best[:, None, None, None], 1)[:, 0])


def mpc_policy(
    base_sample: Sampler,
    dynamics: Dynamics,
    reward_config: RewardConfig = RewardConfig(),
    *,
    K: int = 100,  # noqa: N803 - the paper's name
) -> MPCPolicy:
    """See :class:`MPCPolicy`; run it with ``RunnerConfig(n_action_steps=execute)`` (paper: 6)."""
    return MPCPolicy(base_sample, dynamics, proposals=K, config=reward_config)


# ---- the table ---------------------------------------------------------------------------------
def evaluate_table(
    base_sample: Sampler,
    *,
    uva: Dynamics | None = None,
    gt: bool = True,
    episodes: int = 10,
    seed_start: int = 0,
    specs: Sequence[str] = SPECS,
    init_states: np.ndarray | None = None,
    proposals: int = 100,
    execute: int = 6,
    max_steps: int = 300,
    n_obs_steps: int = 1,
    seed: int = 0,
    reward_config: RewardConfig = RewardConfig(),
    videos: int = 0,
    out_dir: str | Path | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """The paper's block-pushing table: success rate (the demanded block in its demanded target,
    the env's ``success``) per assignment and averaged, for the base policy alone, base + UVA
    dynamics (if ``uva``) and base + ground-truth simulator (if ``gt``). Every method runs the same
    ``episodes`` scenes per assignment (seeds ``seed_start...``, :func:`initial_states`; or the
    given ``init_states`` rows) with the same policy key; all episodes of all assignments run in
    parallel. ``n_obs_steps``: the base sampler's history need (default: its ``n_obs_steps``
    attribute, if any). Returns the JSON-able result (also
    written to ``out_dir/mpc_table.json`` with rollout videos of the first ``videos`` episodes)."""
    from uva_jax.evaluation.runner import RunnerConfig, evaluate

    if init_states is None:
        seeds = list(range(seed_start, seed_start + episodes))
        init_states = initial_states(seeds, specs)
        ep_seeds = seeds * len(specs)
    else:
        init_states = np.asarray(init_states, np.float32)
        ep_seeds = list(range(len(init_states)))
    inv = {v: k for k, v in ASSIGNMENTS.items()}
    ep_specs = [inv[(int(r[12]), int(r[13]))] for r in init_states]
    frame_steps = uva.frame_steps if uva is not None else DEFAULT_FRAME_STEPS
    n_obs = max(int(n_obs_steps), int(getattr(base_sample, "n_obs_steps", 1)), uva.n_obs_steps if uva else 1)
    rc = RunnerConfig(
        n_obs_steps=n_obs,
        n_action_steps=int(execute),
        max_steps=int(max_steps),
        obs_keys=OBS_KEYS,
        n_video=int(videos),
        progress=progress,
    )
    methods: list[tuple[str, Callable[[TwoBlockBackend], Any]]] = [("base", lambda b: sampler_policy(base_sample))]
    if uva is not None:
        methods.append(("base+uva", lambda b: mpc_policy(base_sample, uva, reward_config, K=proposals)))
    if gt:
        methods.append(
            (
                "base+gt",
                lambda b: mpc_policy(
                    base_sample, gt_dynamics(lambda: b.state, frame_steps), reward_config, K=proposals
                ),
            )
        )
    table: dict[str, dict[str, float]] = {}
    per_episode: dict[str, list[dict[str, Any]]] = {}
    for name, make in methods:
        backend = TwoBlockBackend()
        res = evaluate(backend, make(backend), None, init_states, jax.random.key(seed), seeds=ep_seeds, config=rc)
        row = {s: float(np.mean([ok for ok, sp in zip(res.success, ep_specs, strict=True) if sp == s])) for s in specs}
        row["avg"] = float(np.mean([row[s] for s in specs]))
        table[name] = row
        per_episode[name] = [
            {"spec": sp, "seed": int(sd), "success": bool(ok), "steps": int(t)}
            for sp, sd, ok, t in zip(ep_specs, ep_seeds, res.success, res.steps, strict=True)
        ]
        if out_dir and res.videos:
            from uva_jax.evaluation.runner import write_video

            vdir = Path(out_dir) / "videos"
            vdir.mkdir(parents=True, exist_ok=True)
            for i, v in enumerate(res.videos):
                write_video(vdir / f"{name.replace('+', '_')}_{ep_specs[i]}_{ep_seeds[i]}.gif", v)
    result = {
        "table": table,
        "paper": {m: PAPER_TABLE[m] for m in table},
        "settings": {
            "episodes_per_assignment": len(init_states) // max(len(specs), 1),
            "specs": list(specs),
            "seed_start": seed_start,
            "proposals": proposals,
            "execute": execute,
            "max_steps": max_steps,
            "frame_steps": list(frame_steps),
            "n_obs_steps": n_obs,
            "policy_seed": seed,
            "reward": dataclasses.asdict(reward_config),
        },
        "per_episode": per_episode,
    }
    if out_dir:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "mpc_table.json").write_text(json.dumps(result, indent=2))
    return result


def format_table(result: Mapping[str, Any]) -> str:
    """The paper's layout: one row per method, R-R R-G G-R G-G Avg.; the paper's number in
    parentheses."""
    specs = list(result["settings"]["specs"])
    cols = specs + ["avg"]
    n = result["settings"]["episodes_per_assignment"]
    lines = [f"Success rate on two-block pushing ({n} episodes per setting; paper's number in parentheses)"]
    lines.append(f"{'method':<22}" + "".join(f"{('Avg.' if c == 'avg' else c):>14}" for c in cols) + "   paper row")
    for name, row in result["table"].items():
        paper = PAPER_TABLE.get(name, {})
        cells = "".join(f"{row[c]:>7.2f} ({paper[c]:.2f})" if c in paper else f"{row[c]:>14.2f}" for c in cols)
        lines.append(f"{METHOD_LABELS.get(name, name):<22}{cells}   {PAPER_LABELS.get(name, '')}")
    return "\n".join(lines)


def load_uva(path: str | Path) -> tuple[Any, Any, dict[str, Any], dict[str, int]]:
    """(model, EMA params, normalizers, data window) of a training checkpoint."""
    from uva_jax.data.windows import window_from_config
    from uva_jax.evaluation.heldout import read_model

    meta, model, params = read_model(path)
    if "normalizers" not in meta:
        raise ValueError(f"checkpoint {path}: meta has no 'normalizers' (keys: {sorted(meta)})")
    return model, params, meta["normalizers"], window_from_config(meta.get("config", {}))
