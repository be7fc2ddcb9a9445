"""Vectorised closed-loop evaluation with a policy in the loop (Diffusion Policy / UVA protocol).

N episodes run in parallel on a backend (``backends.MJXBackend`` or ``GymPushTBackend``). The
policy sees an observation history of ``n_obs_steps`` frames (padded by repeating the first
observation at reset), is called every ``n_action_steps`` env steps, and the first
``n_action_steps`` actions of its chunk are executed. Scores: the max reward over each episode
(``test/mean_score`` in Diffusion Policy) and success (coverage > 0.95 at any step).

A policy is any ``(params, obs_history, key) -> action_chunk`` with ``obs_history`` a dict of
arrays (N, n_obs_steps, ...) and the chunk (N, >= n_action_steps, 2) in env units (pixels), so UVA,
baselines, replay and remote policies plug in the same way.

The history is numpy, except for a policy marked ``accepts_device_arrays`` (the serving policies'
``runner_policy()``) on a backend with ``step_chunk_device`` (MJX): the history then stays on the
device as jax arrays and only actions, rewards and the video episodes' frames cross to the host
(at 50 envs and 256 px, 8 steps of frames are ~80 MB per call).

**Pipelined** (``RunnerConfig.pipelined``, on by default): where the history is on the device and
the policy also offers ``device_call(obs_history, key, continues) -> actions`` (a device array;
the serving policies' ``runner_policy()`` do), nothing waits for the device inside the loop: the
actions go from the policy to the env chunk on the device, the scores are kept there, and the
early-exit check reads the previous chunk's "all succeeded" while the current chunk runs. The host
enqueues call after call, so its own work (dispatch, bookkeeping) overlaps the device's. The
results are those of the synchronous loop: after every episode has succeeded at most one more
chunk runs, and it changes nothing (done episodes are frozen and no longer counted). ``continues``
tells a streaming policy how many env steps its history moved on since its last call (None at
the first call), so it need not check on the device.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.utils.progress import StepBar

Policy = Callable[[Any, dict[str, np.ndarray], jax.Array], Any]


@dataclasses.dataclass(frozen=True)
class RunnerConfig:
    n_obs_steps: int = 16
    n_action_steps: int = 8
    max_steps: int = 300
    obs_keys: tuple[str, ...] = ("pixels", "agent_pos", "state", "goal_pose")
    n_video: int = 4  # rollout videos of the first k episodes
    video_fps: int = 10
    progress: bool = True
    device_history: bool = True  # keep the history on the device where the policy and backend allow it
    pipelined: bool = True  # with a device history: no host sync inside the loop (see the module doc)


@dataclasses.dataclass
class EvalResult:
    seeds: list[int]
    max_reward: np.ndarray  # (N,)
    success: np.ndarray  # (N,) bool
    steps: np.ndarray  # (N,) env steps executed (until success or the limit)
    videos: list[np.ndarray]  # first k episodes, (T, H, W, 3) uint8 each

    @property
    def mean_score(self) -> float:
        return float(self.max_reward.mean())

    def summary(self) -> dict[str, Any]:
        n = len(self.max_reward)
        sr = float(self.success.mean())
        lo, hi = wilson_interval(int(self.success.sum()), n)
        return {
            "n_episodes": n,
            "mean_score": self.mean_score,
            "mean_score_ci95": list(bootstrap_mean_interval(self.max_reward)),
            "success_rate": sr,
            "success_ci95": [lo, hi],
            "mean_steps": float(self.steps.mean()),
        }

    def per_seed(self) -> list[dict[str, Any]]:
        return [
            {"seed": int(s), "max_reward": float(r), "success": bool(ok), "steps": int(t)}
            for s, r, ok, t in zip(self.seeds, self.max_reward, self.success, self.steps, strict=True)
        ]

    def write(self, out_dir: str | Path, fps: int = 10) -> None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps(self.summary(), indent=2))
        (out / "per_seed.json").write_text(json.dumps(self.per_seed(), indent=2))
        for i, v in enumerate(self.videos):
            write_video(out / f"rollout_{self.seeds[i]}.gif", v, fps)


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_mean_interval(
    scores: np.ndarray, *, level: float = 0.95, n_boot: int = 2000, seed: int = 0, bounds: tuple[float, float] = (0, 1)
) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean of ``scores`` (seeded: the same scores give the
    same interval), inside ``bounds``: unlike mean +- 1.96 SEM it never leaves the range a score in
    [0, 1] can have (a few successes among zeros gave a negative lower end). One or no episode says
    nothing about the spread: the whole range."""
    x = np.asarray(scores, np.float64).ravel()
    lo_b, hi_b = float(bounds[0]), float(bounds[1])
    if len(x) < 2:
        return lo_b, hi_b
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), (n_boot, len(x)))].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(np.clip(lo, lo_b, hi_b)), float(np.clip(hi, lo_b, hi_b))


def write_video(path: str | Path, frames: np.ndarray, fps: int = 10) -> None:
    """mp4 when an ffmpeg backend is installed and the suffix asks for it, else a gif."""
    import imageio.v2 as imageio

    path = Path(path)
    if path.suffix == ".mp4":
        try:
            imageio.mimsave(path, list(frames), fps=fps)
            return
        except Exception:  # noqa: BLE001 - no ffmpeg plugin: fall back to gif
            path = path.with_suffix(".gif")
    imageio.mimsave(path, list(frames), duration=1.0 / fps, loop=0)


def evaluate(
    backend: Any,
    policy: Policy,
    params: Any,
    init_states: np.ndarray,
    key: jax.Array,
    *,
    seeds: Sequence[int] | None = None,
    goals: np.ndarray | None = None,
    config: RunnerConfig = RunnerConfig(),
) -> EvalResult:
    """Run ``len(init_states)`` episodes to success or ``max_steps`` and score them."""
    n = len(init_states)
    seeds = list(range(n)) if seeds is None else list(seeds)
    obs = backend.reset(np.asarray(init_states), goals)
    keys = [k for k in config.obs_keys if k in obs]
    on_device = (
        config.device_history
        and bool(getattr(policy, "accepts_device_arrays", False))
        and hasattr(backend, "step_chunk_device")
        and (jax.local_device_count() == 1 or not getattr(backend, "shard", True))  # one device holds it all
    )
    if on_device:
        hist = _device_history({k: obs[k] for k in keys}, config.n_obs_steps)
    else:
        hist = {k: np.repeat(obs[k][:, None], config.n_obs_steps, axis=1) for k in keys}
    max_reward: np.ndarray = np.zeros(n, np.float32)
    success: np.ndarray = np.zeros(n, bool)
    steps: np.ndarray = np.zeros(n, np.int32)
    nv = min(config.n_video, n) if "pixels" in obs else 0
    videos: list[list[np.ndarray]] = [[obs["pixels"][i]] for i in range(nv)]

    n_calls = math.ceil(config.max_steps / config.n_action_steps)
    bar = StepBar(  # "compiling" during the first policy call
        total=n_calls, desc=f"eval {n} episodes", unit="call", leave=False, disable=not config.progress
    )
    if on_device and config.pipelined and hasattr(policy, "device_call") and hasattr(backend, "step_chunk_async"):
        max_reward, success, steps, parts = _evaluate_pipelined(
            backend, policy.device_call, hist, keys, key, n, nv, n_calls, config, bar
        )
        bar.close()
        return EvalResult(seeds, max_reward, success, steps, _clips(videos, parts))
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    t = 0
    for c in range(n_calls):
        k = min(config.n_action_steps, config.max_steps - t)
        chunk = _checked(np.asarray(policy(params, hist, jax.random.fold_in(key, c))), n, k)
        if on_device:
            obs_seq, rew, done, _ = backend.step_chunk_device(chunk[:, :k])
            hist = _roll_history(hist, {k_: obs_seq[k_] for k_ in keys}, config.n_obs_steps)
            obs_seq = {"pixels": np.asarray(obs_seq["pixels"][:nv])} if nv else {}
        else:
            obs_seq, rew, done, _ = backend.step_chunk(chunk[:, :k])
            for key_ in keys:
                hist[key_] = np.concatenate([hist[key_], obs_seq[key_]], axis=1)[:, -config.n_obs_steps :]
        was_done = success
        max_reward, success, steps, first = _scores(np, max_reward, success, steps, rew, done)
        if nv:
            parts.append((obs_seq["pixels"][:nv], was_done[:nv], first[:nv]))
        t += k
        bar.update(1)
        if success.all():
            break
    bar.close()
    return EvalResult(seeds, max_reward, success, steps, _clips(videos, parts))


def _checked(chunk: Any, n: int, k: int) -> Any:
    if chunk.ndim != 3 or chunk.shape[0] != n or chunk.shape[1] < k or chunk.shape[2] != 2:
        raise ValueError(f"policy returned actions of shape {chunk.shape}; expected ({n}, >={k}, 2)")
    return chunk


def _scores(xp: Any, max_r: Any, succ: Any, steps: Any, rew: Any, done: Any) -> tuple[Any, Any, Any, Any]:
    """One chunk's scores (``xp`` = numpy on the host, jax.numpy on the device): the max reward,
    success at any step, and the env steps until (and including) the first success or all k of
    the chunk for episodes not yet done; also each episode's steps in this chunk (``first``)."""
    done = done > 0
    first = xp.where(done.any(1), done.argmax(1) + 1, rew.shape[1]).astype(xp.int32)
    steps = (steps + xp.where(succ, 0, first)).astype(xp.int32)
    return xp.maximum(max_r, rew.max(1)), succ | done.any(1), steps, first


_scores_on_device = jax.jit(functools.partial(_scores, jnp))


def _clips(videos: list[list[np.ndarray]], parts: list[tuple[Any, Any, Any]]) -> list[np.ndarray]:
    """The video episodes' clips: each first frame, then every chunk's frames up to its first
    success, for episodes not done before the chunk (``parts``: (frames, was_done, first) per chunk)."""
    for px, wd, fi in parts:
        px, wd, fi = np.asarray(px), np.asarray(wd), np.asarray(fi)
        for i, v in enumerate(videos):
            if not wd[i]:
                v.extend(px[i, : fi[i]])
    return [np.stack(v) for v in videos]


def _evaluate_pipelined(backend, call, hist, keys, key, n, nv, n_calls, config, bar):
    """``evaluate``'s loop without host syncs (the module doc): (max_reward, success, steps, the
    video episodes' frames per chunk, on the device until the end)."""
    max_r = jnp.zeros(n, jnp.float32)
    succ = jnp.zeros(n, bool)
    steps = jnp.zeros(n, jnp.int32)
    parts: list[tuple[jax.Array, jax.Array, jax.Array]] = []
    all_done_prev = None
    t, moved = 0, None
    for c in range(n_calls):
        k = min(config.n_action_steps, config.max_steps - t)
        chunk = _checked(call(hist, jax.random.fold_in(key, c), moved), n, k)
        obs_seq, rew, done, _ = backend.step_chunk_async(chunk[:, :k])
        hist = _roll_history(hist, {k_: obs_seq[k_] for k_ in keys}, config.n_obs_steps)
        was_done = succ
        max_r, succ, steps, first = _scores_on_device(max_r, succ, steps, rew, done)
        if nv:
            parts.append((obs_seq["pixels"][:nv], was_done[:nv], first[:nv]))
        t, moved = t + k, k
        bar.update(1)
        if all_done_prev is not None and bool(all_done_prev):  # the last chunk's, read while this one runs
            break
        all_done_prev = succ.all()
    return np.asarray(max_r), np.asarray(succ), np.asarray(steps), parts


@functools.partial(jax.jit, static_argnums=1)
def _device_history(obs: dict[str, Any], n: int) -> dict[str, jax.Array]:
    """The reset history on the device: each first observation repeated ``n`` times."""
    return {k: jnp.repeat(jnp.asarray(v)[:, None], n, axis=1) for k, v in obs.items()}


@functools.partial(jax.jit, static_argnums=2)
def _roll_history(hist: dict[str, jax.Array], new: dict[str, jax.Array], n: int) -> dict[str, jax.Array]:
    """The last ``n`` steps of history + the chunk's observations, on the device (one program)."""
    return {k: jnp.concatenate([hist[k], new[k].astype(hist[k].dtype)], axis=1)[:, -n:] for k in hist}


# ---- simple policies ---------------------------------------------------------------------------
def replay_policy(actions: np.ndarray, n_action_steps: int = 8) -> Policy:
    """Replays fixed per-episode action sequences (N, T, 2); pads with the last action."""
    actions = np.asarray(actions, np.float32)
    state = {"t": 0}

    def policy(params, obs_history, key):
        t = state["t"]
        idx = np.minimum(np.arange(t, t + n_action_steps), actions.shape[1] - 1)
        state["t"] = t + n_action_steps
        return actions[:, idx]

    return policy


def constant_policy(n_action_steps: int = 8) -> Policy:
    """Holds the agent where it is (the 'zero' policy of a position-controlled env)."""

    def policy(params, obs_history, key):
        pos = obs_history["agent_pos"][:, -1]
        return np.repeat(pos[:, None], n_action_steps, axis=1)

    return policy
