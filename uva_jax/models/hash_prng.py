"""A counter-hash PRNG for the trunk's dropout masks (``trunk.dropout_rng="hash"``, a speed option).

JAX's default threefry spends ~50 integer operations per random 32-bit word; in the paper train
step the projection / MLP dropout masks cost ~16 ms of ~200 on an H100 (issue 24, run 3). XLA's
``RngBitGenerator`` (``"rbg"``) is cheaper per bit but writes its bits to memory first, and did not
help (208.8 vs 205.4 ms). Here every random word is murmur3's 32-bit finaliser applied twice to its
element index and the key: ~12 operations, elementwise in the index, so XLA fuses it into the mask's
consumer and nothing is written but the masked activations.

A key is two uint32 words. ``random_bits`` hashes each element's row-major index within the
requested shape (below 2**32 elements), so a mask depends only on the key and the global shape:
under ``jax.jit`` with sharded inputs every device computes its part of the same mask, identical on
any mesh. ``split`` / ``fold_in`` hash the parent key with the child's index / data. The streams are
not cryptographic. The Pallas flash kernels' attention dropout uses the same finaliser
(``flash_attention`` imports ``fmix32`` from here); here the index is also decorrelated by an odd
multiplier and a second round.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.extend import random as jex_random

Array = jax.Array

_M1, _M2 = 0x85EBCA6B, 0xC2B2AE35  # murmur3's 32-bit finaliser
_GOLDEN = 0x9E3779B1  # 2**32 / golden ratio, odd
_C = (0x7F4A7C15, 0x2545F491, 0x4F6CDD1D, 0x1B873593)


def fmix32(h: Array) -> Array:
    """murmur3's 32-bit finaliser (a bijection of uint32 with full avalanche)."""
    h = h ^ jax.lax.shift_right_logical(h, jnp.uint32(16))
    h = h * jnp.uint32(_M1)
    h = h ^ jax.lax.shift_right_logical(h, jnp.uint32(13))
    h = h * jnp.uint32(_M2)
    return h ^ jax.lax.shift_right_logical(h, jnp.uint32(16))


def _mix(k0: Array, k1: Array, x: Array) -> Array:
    """One uint32 word from the key (k0, k1) and a uint32 counter ``x`` (broadcast)."""
    return fmix32(fmix32(x * jnp.uint32(_GOLDEN) + k0) ^ k1)


def _seed(seed: Array) -> Array:
    s = jnp.asarray(seed).astype(jnp.uint32)
    k0 = fmix32(s ^ jnp.uint32(_C[0]))
    return jnp.stack([k0, fmix32(k0 + jnp.uint32(_C[1]))])


def _split(key: Array, shape: tuple[int, ...]) -> Array:
    n = math.prod(shape)
    idx = jax.lax.iota(jnp.uint32, n)
    k0, k1 = key[0], key[1]
    new = jnp.stack([_mix(k0, k1, idx ^ jnp.uint32(_C[2])), _mix(k1, k0, idx + jnp.uint32(_C[3]))], axis=-1)
    return new.reshape(*shape, 2)


def _fold_in(key: Array, data: Array) -> Array:
    d = jnp.asarray(data).astype(jnp.uint32)
    return jnp.stack([_mix(key[0], key[1], d ^ jnp.uint32(_C[1])), _mix(key[1], key[0], d + jnp.uint32(_C[2]))])


def _random_bits(key: Array, bit_width: int, shape: tuple[int, ...]) -> Array:
    n = math.prod(shape)
    if n >= 2**32:
        raise ValueError(f"hash PRNG: at most 2**32 - 1 random words per call, asked for shape {shape}")
    if bit_width not in (8, 16, 32):
        raise ValueError(f"hash PRNG: bit_width {bit_width} unsupported (8, 16 or 32)")
    idx = jax.lax.iota(jnp.uint32, n).reshape(shape) if shape else jnp.uint32(0)
    h = _mix(key[0], key[1], idx)
    if bit_width == 32:
        return h
    out = {8: jnp.uint8, 16: jnp.uint16}[bit_width]
    return jax.lax.shift_right_logical(h, jnp.uint32(32 - bit_width)).astype(out)


HASH_IMPL = jex_random.define_prng_impl(
    key_shape=(2,),
    seed=_seed,
    split=_split,
    random_bits=_random_bits,
    fold_in=_fold_in,
    name="uva_hash",
    tag="uh",
)


def hash_key(key: Array) -> Array:
    """A hash-PRNG key derived from any typed key (or uint32 key data): every ``split`` /
    ``bernoulli`` / ``bits`` below it draws through the counter hash."""
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        words = jax.random.bits(key, (2,), jnp.uint32)
    else:
        words = fmix32(jnp.asarray(key, jnp.uint32).reshape(-1)[:2])
    return jax.random.wrap_key_data(words, impl=HASH_IMPL)
