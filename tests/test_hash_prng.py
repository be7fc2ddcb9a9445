"""uva_jax.models.hash_prng: the counter-hash PRNG behind trunk.dropout_rng=hash."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uva_jax.models.hash_prng import hash_key


def test_bits_are_uniform_and_uncorrelated():
    k = hash_key(jax.random.key(0))
    keep = np.asarray(jax.random.bernoulli(k, 0.9, (64, 4096)))
    assert abs(keep.mean() - 0.9) < 0.002
    agree = 0.9**2 + 0.1**2  # neighbours (along either axis) agree as often as independent draws
    for a, b in ((keep[:, 1:], keep[:, :-1]), (keep[1:], keep[:-1])):
        assert abs((a == b).mean() - agree) < 0.004
    u = np.asarray(jax.random.uniform(k, (200_000,)))
    assert abs(u.mean() - 0.5) < 0.003 and abs(u.var() - 1 / 12) < 0.001
    hist = np.histogram(u, bins=16, range=(0, 1))[0] / u.size
    assert np.abs(hist - 1 / 16).max() < 0.003
    for width, dt in ((8, np.uint8), (16, np.uint16), (32, np.uint32)):
        bits = np.asarray(jax.random.bits(k, (4096,), jnp.dtype(dt)))
        assert bits.dtype == dt and abs(bits.mean() / np.iinfo(dt).max - 0.5) < 0.03, width


def test_keys_split_fold_and_differ():
    k = hash_key(jax.random.key(0))
    a, b = jax.random.split(k)
    draws = [np.asarray(jax.random.bits(x, (1024,), jnp.uint32)) for x in (k, a, b, jax.random.fold_in(k, 1))]
    for i in range(len(draws)):
        for j in range(i):
            assert (draws[i] == draws[j]).mean() < 0.01
    again = np.asarray(jax.random.bits(jax.random.split(hash_key(jax.random.key(0)))[1], (1024,), jnp.uint32))
    np.testing.assert_array_equal(again, draws[2])  # deterministic
    many = jax.random.split(k, (3, 5))
    assert many.shape == (3, 5)
    raw = hash_key(jnp.array([1, 2], jnp.uint32))  # from uint32 key data too
    assert not np.array_equal(np.asarray(jax.random.bits(raw, (64,), jnp.uint32)), draws[0][:64])
    from uva_jax.models import hash_prng

    with pytest.raises(ValueError, match="bit_width 64 unsupported"):
        hash_prng._random_bits(jnp.zeros(2, jnp.uint32), 64, (4,))


def test_masks_do_not_depend_on_the_sharding():
    """A mask is a function of the key and the global shape: jitted over a batch sharded on 8 CPU
    devices it equals the unsharded one (XLA_FLAGS=--xla_force_host_platform_device_count=8 in
    conftest or the environment; skipped with one device)."""
    devs = jax.devices()
    if len(devs) < 2:
        pytest.skip(f"needs several devices (XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r})")
    n = 8 if len(devs) >= 8 else 2
    mesh = jax.sharding.Mesh(np.array(devs[:n]), ("data",))
    sh = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    x = jnp.ones((16, 64, 32), jnp.float32)
    k = hash_key(jax.random.key(3))

    def drop(k, x):
        return jnp.where(jax.random.bernoulli(k, 0.9, x.shape), x / 0.9, 0.0)

    ref = np.asarray(jax.jit(drop)(k, x))
    got = np.asarray(jax.jit(drop)(k, jax.device_put(x, sh)))
    np.testing.assert_array_equal(got, ref)
