"""Closed-loop evaluation under an inference delay of ``d`` control steps (real-time chunking).

Three ways to run a chunked policy whose call takes ``d`` env steps (``schemes``):

- ``sync``: the robot waits. Each call sees the current observation; the agent holds its last
  target for ``d`` steps (env time passes, within the episode's step budget), then the chunk's
  first ``s = n_action_steps`` actions run.
- ``naive`` (asynchronous, switch at arrival): the next call starts every ``s' = max(s, d)`` steps
  (one call in flight at a time) while the current chunk keeps running; the new chunk (action
  ``j`` is for time ``t_obs + j``) takes over when it arrives, from action ``d``. When the current
  chunk runs out before the next arrives (``s' + d`` > the chunk's length) the agent holds its
  last target.
- ``rtc``: as ``naive``, with the new chunk inpainted (``serving.rtc.RTCPolicy``): its first ``d``
  actions are constrained to the ones executed meanwhile and the next ones softly to the old plan.

With ``d = 0`` all three are :func:`uva_jax.evaluation.runner.evaluate` (same keys, same actions).
Besides the scores, the smoothness of the executed actions: ``boundary_jump_px``, the mean
``|a_t - a_{t-1}|`` (px) at the steps where a new chunk takes over (after the first call; done
episodes excluded), beside ``step_jump_px``, the same over all other steps.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from uva_jax.evaluation.runner import EvalResult, Policy, RunnerConfig
from uva_jax.utils.progress import StepBar

SCHEMES = ("sync", "naive", "rtc")


@dataclasses.dataclass
class DelayedResult:
    result: EvalResult
    scheme: str
    delay: int
    period: int  # env steps between calls
    boundary_jump_px: float
    step_jump_px: float
    actions: np.ndarray  # (N, T, 2) executed actions (env units)

    def summary(self) -> dict[str, Any]:
        return {
            **self.result.summary(),
            "scheme": self.scheme,
            "delay": self.delay,
            "period": self.period,
            "boundary_jump_px": self.boundary_jump_px,
            "step_jump_px": self.step_jump_px,
        }


def feasible(scheme: str, delay: int, n_action_steps: int, n_actions: int) -> str | None:
    """None if the scheme can run a chunk of ``n_actions`` at this delay, else why not."""
    if scheme not in SCHEMES:
        return f"unknown scheme {scheme!r} ({'|'.join(SCHEMES)})"
    if delay < 0:
        return f"delay {delay} < 0"
    if n_action_steps > n_actions:
        return f"n_action_steps {n_action_steps} > the chunk's {n_actions} actions"
    if scheme != "sync" and delay > 0 and delay >= n_actions:
        return f"a chunk of {n_actions} actions is entirely in the past when it arrives {delay} steps late"
    return None


def evaluate_delayed(
    backend: Any,
    policy: Policy,
    params: Any,
    init_states: np.ndarray,
    key: jax.Array,
    *,
    delay: int,
    scheme: str,
    seeds: Sequence[int] | None = None,
    goals: np.ndarray | None = None,
    config: RunnerConfig | None = None,
) -> DelayedResult:
    """Run the episodes with ``policy`` called as ``scheme`` under ``delay`` (module doc).

    ``policy``: a runner policy ``(params, obs_history, key) -> (N, H, 2)``; for ``rtc`` one that
    also takes ``prefix=`` (``RTCPolicy.runner_policy()``, built with the same delay)."""
    config = config or RunnerConfig()
    if scheme not in SCHEMES:
        raise ValueError(f"scheme: unknown {scheme!r} ({'|'.join(SCHEMES)})")
    if scheme == "rtc" and delay > 0:
        pd = getattr(policy, "rtc_delay", None)
        if pd is None:
            raise ValueError("scheme 'rtc' needs an RTC policy (serving.rtc.RTCPolicy(...).runner_policy())")
        if pd != delay:
            raise ValueError(f"scheme 'rtc': the policy was built for delay {pd}, the run simulates {delay}")
    n, s = len(init_states), int(config.n_action_steps)
    seeds = list(range(n)) if seeds is None else list(seeds)
    obs = backend.reset(np.asarray(init_states), goals)
    keys = [k for k in config.obs_keys if k in obs]
    hist = {k: np.repeat(obs[k][:, None], config.n_obs_steps, axis=1) for k in keys}
    max_reward = np.zeros(n, np.float32)
    success = np.zeros(n, bool)
    steps = np.zeros(n, np.int32)
    nv = min(config.n_video, n) if "pixels" in obs else 0
    videos: list[list[np.ndarray]] = [[obs["pixels"][i]] for i in range(nv)]

    sync = scheme == "sync" or delay == 0
    period = s + delay if scheme == "sync" else max(s, delay)
    last = np.asarray(obs["agent_pos"], np.float32).copy()  # the target held before the first chunk
    prev: np.ndarray | None = None
    executed: list[np.ndarray] = []
    boundary: list[bool] = []
    live: list[np.ndarray] = []
    bar = StepBar(
        total=math.ceil(config.max_steps / period),
        desc=f"eval {n} episodes ({scheme}, d={delay})",
        unit="call",
        leave=False,
        disable=not config.progress,
    )
    t, c = 0, 0
    while t < config.max_steps:
        kc = jax.random.fold_in(key, c)
        if sync:
            chunk = np.asarray(policy(params, hist, kc))
            _check(chunk, n, s, scheme, delay)
            seq = np.concatenate([np.repeat(last[:, None], delay, 1), chunk[:, :s]], axis=1)
        else:
            # what runs while this call is in flight: the previous chunk's next actions, then holds
            during = _continue(prev, period, delay, last)
            if scheme == "rtc":
                tail = prev[:, period + delay :] if prev is not None else np.zeros((n, 0, 2), np.float32)
                chunk = np.asarray(policy(params, hist, kc, prefix=np.concatenate([during, tail], axis=1)))
            else:
                chunk = np.asarray(policy(params, hist, kc))
            h = _check(chunk, n, 1, scheme, delay)
            if feasible(scheme, delay, s, h):
                raise ValueError(f"scheme {scheme!r}, delay {delay}: {feasible(scheme, delay, s, h)}")
            seq = np.concatenate([during, chunk[:, delay:period]], axis=1)
            if seq.shape[1] < period:  # period > h: hold the chunk's last action
                seq = np.concatenate([seq, np.repeat(seq[:, -1:], period - seq.shape[1], 1)], axis=1)
        k = min(seq.shape[1], config.max_steps - t)
        seq = seq[:, :k].astype(np.float32)
        was_done = success.copy()
        obs_seq, rew, done, _ = backend.step_chunk(seq)
        max_reward = np.maximum(max_reward, rew.max(1))
        success |= done.any(1)
        first = np.where(done.any(1), done.argmax(1) + 1, k)
        steps += np.where(was_done, 0, first).astype(np.int32)
        for j in range(k):  # an episode is live at step j if it was not done before it
            executed.append(seq[:, j])
            # the new chunk takes over ``delay`` steps after its call: in this cycle, or at the
            # start of the next one when the call period equals the delay
            boundary.append((c > 0 and j == delay) if delay < period else (c > 1 and j == 0))
            live.append(~(was_done | (done[:, j - 1] if j > 0 else was_done)))
        for key_ in keys:
            hist[key_] = np.concatenate([hist[key_], obs_seq[key_]], axis=1)[:, -config.n_obs_steps :]
        for i in range(nv):
            if not was_done[i]:
                videos[i].extend(obs_seq["pixels"][i, : first[i]])
        last = seq[:, k - 1].copy()
        prev = chunk
        t += k
        c += 1
        bar.update(1)
        if success.all():
            break
    bar.close()
    acts = np.stack(executed, axis=1)  # (N, T, 2)
    jump = np.linalg.norm(np.diff(acts, axis=1), axis=-1)  # (N, T-1): step j+1 vs j
    lv = np.stack(live, axis=1)[:, 1:]
    bd = np.asarray(boundary[1:], bool)[None]
    bj = jump[lv & bd]
    sj = jump[lv & ~bd]
    res = EvalResult(seeds, max_reward, success, steps, [np.stack(v) for v in videos])
    return DelayedResult(
        res,
        scheme,
        int(delay),
        int(period),
        float(bj.mean()) if bj.size else float("nan"),
        float(sj.mean()) if sj.size else float("nan"),
        acts,
    )


def _continue(prev: np.ndarray | None, period: int, delay: int, last: np.ndarray) -> np.ndarray:
    """(N, delay, 2): the previous chunk's actions ``period .. period + delay - 1``, holding its last
    one past its end (or ``last`` before the first chunk)."""
    if prev is None:
        return np.repeat(last[:, None], delay, axis=1).astype(np.float32)
    idx = np.minimum(np.arange(period, period + delay), prev.shape[1] - 1)
    return prev[:, idx].astype(np.float32)


def _check(chunk: np.ndarray, n: int, k: int, scheme: str, delay: int) -> int:
    if chunk.ndim != 3 or chunk.shape[0] != n or chunk.shape[1] < k or chunk.shape[2] != 2:
        raise ValueError(
            f"policy returned actions of shape {chunk.shape} ({scheme}, delay {delay}); expected ({n}, >={k}, 2)"
        )
    return int(chunk.shape[1])
