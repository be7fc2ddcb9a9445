"""Real-time chunking (RTC; Black, Galliker, Levine 2025) for a UVA :class:`~uva_jax.serving.policy.Policy`.

When one inference takes ``d`` control steps, the robot keeps executing the current chunk while
the next is computed; the next chunk (whose action ``j`` is for time ``t_obs + j``) arrives when
its first ``d`` actions are already in the past, replaced by the ones the robot executed. RTC
samples the next chunk *inpainted*: its first ``d`` actions fixed to those executed ones and the
following ``width`` actions pulled towards the previous chunk's plan (a soft mask decaying from 1
to 0, RTC's exponential schedule), so the switch at arrival does not jerk.

The constraint is the previous chunk's unexecuted remainder, ``prefix`` (B, P, act_dim) in env
units: entry ``j`` is the previous plan for the new chunk's step ``j`` (``prev[s + j]`` when ``s``
actions of the previous chunk ran since its observation). The client keeps it (it knows what it
executes), so the server stays stateless and batches requests of many robots as before: send it
as ``obs["action_prefix"]``; without it (the first call) the chunk is the plain policy's.

Inpainting runs inside the action-diffusion loop of ``UVA.sample_actions`` (replacement of the
known part at every step with the soft weights, ``models.diffusion.p_sample_loop``), in the same
jitted program as the plain policy: one policy call. UVA's action head denoises every action of
a chunk as its own row given its condition from Z (official), so the constraint reaches the free
actions only through the transition region's weights, not through the denoiser.

With ``delay = 0`` nothing is executed during inference, and the wrapper is the plain policy.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.serving.exported import _fmt_shape
from uva_jax.serving.policy import Policy

PREFIX_KEY = "action_prefix"


def rtc_weights(n_actions: int, delay: int, width: int, n_prefix: int | None = None) -> np.ndarray:
    """Inpainting weights (n_actions,): 1 for the ``delay`` frozen actions, then ``width`` actions
    decaying as RTC's soft mask ``c * (e^c - 1) / (e - 1)`` with ``c`` going linearly from 1 to 0,
    then 0; nothing beyond the ``n_prefix`` actions a prefix holds (default: all)."""
    if delay < 0 or width < 0:
        raise ValueError(f"rtc_weights: delay ({delay}) and width ({width}) must be >= 0")
    if delay > n_actions:
        raise ValueError(f"rtc_weights: delay {delay} exceeds the chunk's {n_actions} actions")
    n_prefix = n_actions if n_prefix is None else int(n_prefix)
    w = np.zeros(n_actions, np.float32)
    w[:delay] = 1.0
    for i in range(width):
        j = delay + i
        if j >= n_actions:
            break
        c = 1.0 - (i + 1) / (width + 1)
        w[j] = c * (math.exp(c) - 1.0) / (math.e - 1.0)
    w[n_prefix:] = 0.0
    return w


def rtc_program(policy: Policy) -> Callable[..., dict[str, jax.Array]]:
    """``(params, obs, prefix (B, n_actions, act_dim) env units, weights (B, n_actions), key) ->
    {"actions"}``: the policy's program with the chunk inpainted towards ``prefix``."""
    model, norm = policy.model, policy.action_normalizer
    scale = np.asarray(norm.scale, np.float32)
    offset = np.asarray(norm.offset, np.float32)
    num_steps, temperature = policy.num_steps, policy.temperature

    def program(params: Any, obs: Mapping[str, jax.Array], prefix: jax.Array, weights: jax.Array, key: jax.Array):
        known = jnp.asarray(prefix, jnp.float32) * scale + offset  # MinMaxNormalizer.normalize
        a = model.sample_actions(
            params, obs, key, num_steps=num_steps, temperature=temperature, inpaint=(known, weights)
        )
        return {"actions": ((a.astype(jnp.float32) - offset) / scale).astype(jnp.float32)}

    return program


class RTCPolicy:
    """A :class:`Policy` with real-time chunking: ``infer(obs, key)`` / ``infer_batch(obs, seed)``
    as the policy's, where ``obs`` may hold ``"action_prefix"`` ((B,) P, act_dim, env units, P <=
    n_actions): the previous chunk's actions for this chunk's steps 0..P-1 (see module doc).

    Args:
      policy: the UVA policy (its params, normaliser, sampling settings and window are used).
      delay: inference delay d in control steps: the chunk's first d actions equal the prefix's.
      width: transition width: the next ``width`` actions are soft-constrained (0: hard prefix only).
      n_action_steps: actions the caller executes per chunk (metadata; default the policy's).
    """

    def __init__(self, policy: Policy, *, delay: int, width: int = 0, n_action_steps: int | None = None):
        if not isinstance(policy, Policy) or getattr(policy.model.config, "name", "uva") != "uva":
            raise ValueError(f"RTCPolicy wraps a UVA Policy; got {type(policy).__name__}")
        cfg = policy.model.config
        if not 0 <= int(delay) < cfg.n_actions:
            raise ValueError(f"RTCPolicy: delay must be in [0, {cfg.n_actions - 1}] (the chunk has {cfg.n_actions})")
        self.policy, self.delay, self.width = policy, int(delay), int(width)
        self.n_action_steps = int(n_action_steps) if n_action_steps is not None else policy.n_action_steps
        self.n_actions, self.act_dim = cfg.n_actions, cfg.act_dim
        self.layout = policy.layout
        treedef, program = policy._treedef, rtc_program(policy)
        self._fn = jax.jit(lambda leaves, x, p, w, k: program(jax.tree.unflatten(treedef, leaves), x, p, w, k))

    @property
    def metadata(self) -> dict[str, Any]:
        m = dict(self.policy.metadata)
        m["n_action_steps"] = self.n_action_steps
        if self.delay > 0:  # the server then requires the prefix (the first call sends the held target)
            m["inputs"] = dict(m["inputs"])
            m["inputs"][PREFIX_KEY] = {
                "shape": ["B", "P", self.act_dim],
                "dtype": "float32",
                "P": list(range(self.delay, self.n_actions + 1)),
            }
        m["rtc"] = {
            "delay": self.delay,
            "width": self.width,
            "prefix_key": PREFIX_KEY,
            "prefix_shape": ["B", f"<= {self.n_actions}", self.act_dim],
            "execute_from": self.delay,
        }
        return m

    def weights(self, n_prefix: int) -> np.ndarray:
        return rtc_weights(self.n_actions, self.delay, self.width, n_prefix)

    def _prefix(self, obs: Mapping[str, Any], b: int, batched: bool) -> np.ndarray | None:
        if PREFIX_KEY not in obs or obs[PREFIX_KEY] is None:
            return None
        x = np.asarray(obs[PREFIX_KEY])
        x = x if batched else x[None]
        want = f"(B, P, {self.act_dim}) with B = {b} and {self.delay} <= P <= {self.n_actions}"
        ok = x.ndim == 3 and x.shape[0] == b and x.shape[2] == self.act_dim
        if not ok or not self.delay <= x.shape[1] <= self.n_actions:
            raise ValueError(f"obs[{PREFIX_KEY!r}]: expected shape {want}; got {_fmt_shape(np.shape(obs[PREFIX_KEY]))}")
        if not np.issubdtype(x.dtype, np.floating) or not np.isfinite(x).all():
            raise ValueError(f"obs[{PREFIX_KEY!r}]: expected finite floats {want}; got {x.dtype}")
        return x.astype(np.float32)

    def infer(self, obs: Mapping[str, Any], key: Any = None) -> dict[str, Any]:
        """Like ``Policy.infer``; with a prefix and ``delay > 0`` the chunk is inpainted."""
        prefix = None
        if isinstance(obs, Mapping) and PREFIX_KEY in obs:
            rest = {k: v for k, v in obs.items() if k != PREFIX_KEY}
            px = np.asarray(obs.get("pixels"))
            batched = px.ndim == 5
            prefix = self._prefix(obs, px.shape[0] if batched else 1, batched)
            obs = rest
        if prefix is None or self.delay == 0:
            return self.policy.infer(obs, key)
        t0 = time.perf_counter()
        inputs, batched = self.layout.prepare(obs)
        b, p = prefix.shape[0], prefix.shape[1]
        full = np.concatenate([prefix, np.repeat(prefix[:, -1:], self.n_actions - p, axis=1)], axis=1)
        w = np.broadcast_to(self.weights(p), (b, self.n_actions)).astype(np.float32)
        out = self._fn(self.policy._leaves, inputs, full, w, self.policy._key(key))
        actions = np.asarray(out["actions"])
        timing = {"infer_ms": (time.perf_counter() - t0) * 1e3, "batch_size": int(b)}
        return {"actions": actions if batched else actions[0], "timing": timing}

    def infer_batch(self, obs: Mapping[str, Any], seed: int | None = None) -> dict[str, np.ndarray]:
        """Batched request -> ``{"actions": (B, n_actions, act_dim)}`` (the server's interface)."""
        px = np.asarray(obs["pixels"]) if isinstance(obs, Mapping) and "pixels" in obs else None
        if px is not None and px.ndim != 5:
            raise ValueError(f"obs['pixels']: infer_batch expects a batch (B, T, H, W, 3); got {_fmt_shape(px.shape)}")
        return {"actions": self.infer(obs, key=seed)["actions"]}

    def runner_policy(self) -> Callable[..., np.ndarray]:
        """``(params, obs_history, key, prefix=None) -> actions`` for ``evaluation.delay``."""

        def f(_params: Any, obs_history: Mapping[str, np.ndarray], key: Any, prefix: np.ndarray | None = None):
            obs = {"pixels": obs_history["pixels"]}
            if prefix is not None:
                obs[PREFIX_KEY] = prefix
            return self.infer(obs, key=key)["actions"]

        f.rtc_delay = self.delay  # type: ignore[attr-defined]  (checked by evaluation.delay)
        return f
