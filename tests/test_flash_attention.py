"""Pallas flash attention with in-kernel dropout (``trunk.attention=pallas``), run through Pallas'
interpreter on CPU: the kernels equal the XLA definition (forward and gradients, padded lengths),
the dropout mask has the right rate and is keyed, and it does not depend on block sizes or on how
the batch is sharded over the mesh."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from uva_jax.models import flash_attention as fa


def qkv(shape, seed=0):
    ks = jax.random.split(jax.random.key(seed), 3)
    return tuple(jax.random.normal(k, shape, jnp.float32) for k in ks)


def bits(key):
    return jax.random.bits(key, (), jnp.uint32)


@pytest.mark.parametrize(
    ("shape", "blocks", "rate"), [((2, 40, 2, 16), (16, 16), 0.3), ((1, 64, 3, 16), (32, 16), 0.1)]
)
def test_kernels_equal_the_xla_definition(shape, blocks, rate):
    q, k, v = qkv(shape)
    w = jax.random.normal(jax.random.key(9), shape)
    key = jax.random.key(3)

    def kern(q, k, v, key=key, rate=rate):
        return fa.flash_attention(q, k, v, key, rate=rate, block_q=blocks[0], block_k=blocks[1])

    def ref(q, k, v):
        return fa.reference_attention(q, k, v, bits(key), rate)

    np.testing.assert_allclose(kern(q, k, v), ref(q, k, v), rtol=1e-5, atol=1e-6)
    g = jax.grad(lambda *a: (kern(*a) * w).sum(), argnums=(0, 1, 2))(q, k, v)
    g_ref = jax.grad(lambda *a: (ref(*a) * w).sum(), argnums=(0, 1, 2))(q, k, v)
    for a, b in zip(g, g_ref, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * float(jnp.abs(b).max()))
    # no dropout: exactly softmax attention; no key means no dropout
    plain = jax.nn.dot_product_attention(q, k, v)
    np.testing.assert_allclose(kern(q, k, v, rate=0.0), plain, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(kern(q, k, v, key=None), plain, rtol=1e-5, atol=1e-6)
    assert not np.allclose(kern(q, k, v), plain, atol=1e-3)  # the dropout does something


def test_mask_rate_keying_and_block_independence():
    n, rate = 256, 0.1
    idx = jnp.arange(n)
    thr = fa._threshold(rate)
    seeds = fa._row_seed(jnp.uint32(12345), jnp.arange(8, dtype=jnp.uint32))
    keep = np.asarray(jax.vmap(lambda r: fa._keep(r, idx, idx, n, thr))(seeds))  # (8, n, n)
    assert abs(keep.mean() - 0.9) < 0.002
    # rows, columns and streams are not correlated: neighbours agree as often as independent draws
    agree = 0.9**2 + 0.1**2
    for a, b in ((keep[:, :, 1:], keep[:, :, :-1]), (keep[:, 1:], keep[:, :-1]), (keep[1:], keep[:-1])):
        assert abs((a == b).mean() - agree) < 0.004
    q, k, v = qkv((2, 64, 2, 16), seed=1)
    out = {
        blocks: np.asarray(
            fa.flash_attention(q, k, v, jax.random.key(0), rate=0.2, block_q=blocks[0], block_k=blocks[1])
        )
        for blocks in ((16, 16), (64, 32), (32, 64))
    }
    for o in out.values():
        np.testing.assert_allclose(o, out[(16, 16)], rtol=1e-5, atol=1e-6)
    other = fa.flash_attention(q, k, v, jax.random.key(1), rate=0.2, block_q=16, block_k=16)
    assert not np.allclose(other, out[(16, 16)], atol=1e-3)
    with pytest.raises(ValueError, match="dropout rate"):
        fa.flash_attention(q, k, v, jax.random.key(0), rate=1.0)


def test_same_result_on_a_sharded_batch():
    """Under jax.set_mesh with the batch over ("data", "fsdp") the kernels run per shard
    (shard_map) with the global batch index in the mask: output and gradients equal one device's."""
    from uva_jax.training import sharding

    q, k, v = qkv((8, 32, 2, 16), seed=2)
    w = jax.random.normal(jax.random.key(5), q.shape)
    key = jax.random.key(7)

    def loss(q, k, v):
        return (fa.flash_attention(q, k, v, key, rate=0.25, block_q=16, block_k=16) * w).sum()

    ref = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))(q, k, v)
    mesh = sharding.make_mesh(2, 4, devices=jax.devices()[:8])
    spec = NamedSharding(mesh, P(("data", "fsdp")))
    with jax.set_mesh(mesh):
        args = [jax.device_put(x, spec) for x in (q, k, v)]
        assert fa._batch_axes(8) == ("data", "fsdp") and len(args[0].sharding.device_set) == 8
        fn = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
        text = fn.lower(*args).as_text()
        got = fn(*args)
    assert "shard_map" in text or "sdy.manual_computation" in text  # ran per shard, not all-gathered
    np.testing.assert_allclose(got[0], ref[0], rtol=1e-5)
    for a, b in zip(got[1], ref[1], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
