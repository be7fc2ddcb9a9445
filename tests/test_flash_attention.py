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
    # Triton launch settings are not part of the values
    tuned = fa.flash_attention(q, k, v, jax.random.key(0), rate=0.2, block_q=16, block_k=16, tune=(8, 3, 8, 2))
    np.testing.assert_array_equal(np.asarray(tuned), out[(16, 16)])
    with pytest.raises(ValueError, match="tune must be 4 positive ints"):
        fa.flash_attention(q, k, v, jax.random.key(0), rate=0.2, tune=(4, 2))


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


def test_trunk_pallas_attention_in_training():
    """``trunk.attention=pallas``: the trunk's training pass runs the kernels with its attention
    key (equal to the XLA definition with the same key), eval is unchanged, and one loss + grads
    on a (2, 4) mesh with the batch sharded equal one device's."""
    import dataclasses

    from conftest import make_batch, tiny_model_config

    from uva_jax.models.uva import UVA
    from uva_jax.training import sharding

    cfg = tiny_model_config()
    pal = dataclasses.replace(cfg, trunk=dataclasses.replace(cfg.trunk, attention="pallas", attn_dropout=0.2))
    model = UVA(pal)
    params = model.init(jax.random.key(0))
    batch = make_batch(pal, jax.random.key(1), batch=8, frames=False)
    loss = jax.jit(lambda p, b, k: model.compute_loss(p, b, k, mode="policy_planner")[0])
    base = float(loss(params, batch, jax.random.key(2)))
    assert base == float(loss(params, batch, jax.random.key(2)))  # deterministic per key
    assert base != float(loss(params, batch, jax.random.key(3)))

    calls = []
    real = fa.flash_attention

    def as_reference(q, k, v, key, *, rate, **kw):
        calls.append(rate)
        return fa.reference_attention(q, k, v, bits(key), rate)

    try:
        fa.flash_attention = as_reference
        ref = float(
            jax.jit(lambda p, b, k: model.compute_loss(p, b, k, mode="policy_planner")[0])(
                params, batch, jax.random.key(2)
            )
        )
    finally:
        fa.flash_attention = real
    assert calls and set(calls) == {0.2}
    np.testing.assert_allclose(base, ref, rtol=1e-5)
    xla = UVA(dataclasses.replace(pal, trunk=dataclasses.replace(pal.trunk, attention="xla")))
    obs = {"history_frames": make_batch(pal, jax.random.key(4), batch=2)["history_frames"]}
    np.testing.assert_allclose(
        model.sample_actions(params, obs, jax.random.key(5)),
        xla.sample_actions(params, obs, jax.random.key(5)),
        rtol=1e-5,
        atol=1e-6,
    )  # eval: no attention dropout, same function

    grad = jax.jit(jax.value_and_grad(lambda p, b, k: model.compute_loss(p, b, k, mode="policy_planner")[0]))
    v1, g1 = grad(params, batch, jax.random.key(2))
    mesh = sharding.make_mesh(2, 4, devices=jax.devices()[:8])
    with jax.set_mesh(mesh):
        b8 = sharding.global_batch(jax.device_get(batch), mesh)
        p8 = jax.device_put(params, NamedSharding(mesh, P()))
        v8, g8 = grad(p8, b8, jax.random.key(2))
    np.testing.assert_allclose(float(v8), float(v1), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(g8), jax.tree.leaves(g1), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.filterwarnings("ignore:The Pallas Triton backend is deprecated:DeprecationWarning")
@pytest.mark.parametrize("n", [1024, 300])
def test_kernels_lower_to_triton_for_cuda(export_for_cuda, n):
    """On a CPU-only machine: the forward and both backward kernels lower to Triton IR for the cuda
    platform (the paper trunk's shape, bf16, padded and unpadded lengths), as they would on a GPU.
    Triton's own compilation to PTX happens on the GPU and is not covered here."""
    shape = jax.ShapeDtypeStruct((2, n, 12, 64), jnp.bfloat16)
    key = jax.ShapeDtypeStruct((), jax.random.key(0).dtype)

    def fwd(q, k, v, key):
        return fa.flash_attention(q, k, v, key, rate=0.1)

    grad = jax.grad(lambda *a: fwd(*a).astype(jnp.float32).sum(), argnums=(0, 1, 2))
    for fn, calls in ((fwd, 1), (grad, 3)):
        text = export_for_cuda(fn, shape, shape, shape, key)
        assert text.mlir_module().count("__gpu$xla.gpu.triton") == calls


@pytest.mark.filterwarnings("ignore:The Pallas Triton backend is deprecated:DeprecationWarning")
@pytest.mark.parametrize("variant", ["small", "paper"])
def test_uva_loss_and_grads_lower_to_triton_for_cuda(export_for_cuda, variant):
    """The `small` and `paper` UVA's loss + grads with ``trunk.attention=pallas`` (bf16) lower for cuda on this
    CPU with three Triton kernels (forward, dK/dV, dQ) per trunk block."""
    from conftest import ROOT, make_batch

    from uva_jax.configs_io import apply_override, load_config, model_config
    from uva_jax.models.uva import UVA

    cfg = load_config(str(ROOT / f"configs/uva_pusht.py:{variant}"))
    apply_override(cfg, "model.trunk.attention=pallas")
    apply_override(cfg, "model.compute_dtype=bfloat16")
    m = model_config(cfg)
    model = UVA(m)
    params = jax.eval_shape(model.init, jax.random.key(0))
    batch = jax.eval_shape(lambda k: make_batch(m, k, batch=4, frames=False), jax.random.key(1))
    key = jax.ShapeDtypeStruct((), jax.random.key(0).dtype)

    def loss_and_grads(p, b, k):
        return jax.value_and_grad(lambda p: model.compute_loss(p, b, k, mode="policy_planner")[0])(p)

    exp = export_for_cuda(loss_and_grads, params, batch, key)
    blocks = m.trunk.encoder_depth + m.trunk.decoder_depth
    assert exp.mlir_module().count("__gpu$xla.gpu.triton") == 3 * blocks
