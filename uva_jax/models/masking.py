"""MAR/MAE-style masking: random orders, truncated-normal mask ratios, tube masks, unmask schedule.

A mask value of 1 (True) means *masked* (unknown, replaced by the learned fake latent), as in MAR.
Masks are spatial, (B, S): the same positions are masked in every future frame ("tube" masks).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


def sample_orders(key: Array, batch: int, seq: int) -> Array:
    """A random permutation of the ``seq`` spatial positions per example, (B, S) int32."""
    keys = jax.random.split(key, batch)
    return jax.vmap(lambda k: jax.random.permutation(k, seq))(keys).astype(jnp.int32)


def sample_mask_ratio(key: Array, min_ratio: float = 0.7, std: float = 0.25, shape: tuple[int, ...] = ()) -> Array:
    """``scipy.stats.truncnorm((min-1)/std, 0, loc=1, scale=std)``: left half-normal at 1, cut at min."""
    lower = (min_ratio - 1.0) / std
    return 1.0 + std * jax.random.truncated_normal(key, lower, 0.0, shape, jnp.float32)


def mask_from_orders(orders: Array, num_masked: Array | int) -> Array:
    """Mask the first ``num_masked`` positions of each order: (B, S) bool."""
    b, s = orders.shape
    rank = jnp.zeros((b, s), jnp.int32).at[jnp.arange(b)[:, None], orders].set(jnp.arange(s, dtype=jnp.int32))
    num = jnp.asarray(num_masked, jnp.int32)
    if num.ndim == 1:
        num = num[:, None]
    return rank < num


def random_tube_mask(
    key: Array,
    batch: int,
    seq: int,
    min_ratio: float,
    std: float = 0.25,
    per_example: bool = False,
    ratio_key: Array | None = None,
) -> Array:
    """Training mask: one ratio per batch (official) or per example; ``ceil(S * ratio)`` masked.
    ``ratio_key``: draw the ratio from it instead of ``key`` (micro-batches of one batch share it)."""
    k_ratio, k_order = jax.random.split(key)
    if ratio_key is not None:
        k_ratio = jax.random.split(ratio_key)[0]
    ratio = sample_mask_ratio(k_ratio, min_ratio, std, (batch,) if per_example else ())
    num = jnp.ceil(seq * ratio).astype(jnp.int32)
    return mask_from_orders(sample_orders(k_order, batch, seq), num)


def unmask_schedule(seq: int, num_iters: int) -> np.ndarray:
    """Number of positions still masked *after* each iteration (MaskGIT cosine, MAR clamping).

    Iteration k keeps ``floor(S cos(pi/2 (k+1)/K))`` masked, clamped to [1, remaining-1]; the last
    iteration reveals everything. Returns ``(K+1,)`` ints: ``counts[0] = S``, ``counts[K] = 0``.
    """
    if num_iters < 1:
        raise ValueError(f"num_iters must be >= 1, got {num_iters}")
    if num_iters > seq:
        raise ValueError(f"num_iters={num_iters} exceeds the {seq} positions to reveal")
    counts = [seq]
    for k in range(num_iters):
        if k == num_iters - 1:
            counts.append(0)
            break
        ml = math.floor(seq * math.cos(math.pi / 2.0 * (k + 1) / num_iters))
        ml = max(1, min(counts[-1] - 1, ml))
        counts.append(ml)
    return np.asarray(counts, dtype=np.int32)
