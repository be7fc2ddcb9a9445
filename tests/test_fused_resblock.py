"""The diffusion heads' residual block as two Pallas kernels (``models.fused_resblock``, run here in
Pallas' interpreter): the values of ``ResBlock.modulated``, and the same samples as XLA's path."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_batch, perturb_heads, tiny_model_config
from flax import nnx

from uva_jax.models import fused_resblock
from uva_jax.models.diffusion_head import SimpleMLPAdaLN
from uva_jax.models.uva import UVA


def _random_net(width: int, depth: int, dtype) -> SimpleMLPAdaLN:
    """A head with every parameter random (the zero-initialised adaLN layers would hide the
    modulation path), cast to ``dtype`` as the policies cast their params."""
    net = SimpleMLPAdaLN(8, width, 32, depth, rngs=nnx.Rngs(0))
    leaves, tdef = jax.tree.flatten(nnx.state(net))
    keys = jax.random.split(jax.random.key(1), len(leaves))
    nnx.update(
        net,
        jax.tree.unflatten(
            tdef, [(0.3 * jax.random.normal(k, v.shape)).astype(dtype) for k, v in zip(keys, leaves, strict=True)]
        ),
    )
    return net


@pytest.mark.parametrize("rows,width", [(16, 64), (96, 32)])
def test_kernels_give_the_blocks_values(rows, width):
    """bf16: to a rounding or two (2^-6 of the output's scale: XLA may or may not round inside its
    fusions); fp32: to the matmuls' summation order."""
    for dtype, tol in ((jnp.bfloat16, 2.0**-6), (jnp.float32, 1e-5)):
        net = _random_net(width, 2, dtype)
        x = jax.random.normal(jax.random.key(2), (rows, width)).astype(dtype)
        mods = (0.5 * jax.random.normal(jax.random.key(3), (rows, net.modulation_width))).astype(dtype)
        for i, b in enumerate(net.res_blocks):
            want = b.modulated(x, mods[:, 3 * width * i : 3 * width * (i + 1)])
            got = fused_resblock.resblock(x, mods, *fused_resblock.block_params(b), index=i)
            assert got.dtype == want.dtype and got.shape == want.shape
            scale = float(np.abs(np.asarray(want, np.float32)).max())
            assert scale > 1.0  # not a trivial block
            np.testing.assert_allclose(
                np.asarray(got, np.float32), np.asarray(want, np.float32), atol=tol * scale, rtol=0
            )


def test_apply_modulated_fused_equals_xla_and_falls_back():
    net = _random_net(64, 3, jnp.bfloat16)
    x = jax.random.normal(jax.random.key(4), (32, 8))
    mods = (0.5 * jax.random.normal(jax.random.key(5), (32, net.modulation_width))).astype(jnp.bfloat16)
    fused, ref = (np.asarray(net.apply_modulated(x, mods, fused=f), np.float32) for f in (True, False))
    np.testing.assert_allclose(fused, ref, atol=2.0**-6 * np.abs(ref).max(), rtol=0)
    assert not np.array_equal(fused[:1], fused[1:2])  # the rows differ: not a broadcast
    assert fused_resblock.row_tile(32) == 32 and fused_resblock.row_tile(48) == 16
    assert not fused_resblock.supported(17, 64) and not fused_resblock.supported(16, 48)
    odd = net.apply_modulated(x[:17], mods[:17], fused=True)  # 17 rows: XLA's blocks
    np.testing.assert_array_equal(
        np.asarray(odd, np.float32), np.asarray(net.apply_modulated(x[:17], mods[:17]), np.float32)
    )
    with pytest.raises(ValueError, match="rows must be a multiple of 16"):
        fused_resblock.resblock(x[:17], mods[:17], *fused_resblock.block_params(net.res_blocks[0]), index=0)


def test_fused_blocks_sample_the_same_actions(monkeypatch):
    """``action_head.fused_blocks``: the tiny policy samples the same actions, with the modulations
    precomputed and per step; the kernels are really in the loop."""
    cfg = tiny_model_config()
    batch_size = 16 // np.gcd(16, cfg.n_actions)  # whole 16-row tiles of (batch x actions) rows
    model = UVA(cfg)
    params = perturb_heads(model.init(jax.random.key(0)), jax.random.key(11), scale=0.2)
    batch = make_batch(cfg, jax.random.key(1), batch=batch_size)
    calls = []
    real = fused_resblock.resblock
    monkeypatch.setattr(fused_resblock, "resblock", lambda *a, **k: calls.append(k["index"]) or real(*a, **k))

    def actions(fused: bool, mib: int):
        head = dataclasses.replace(cfg.action_head, fused_blocks=fused, sample_precompute_mib=mib)
        m = UVA(dataclasses.replace(cfg, action_head=head))
        return np.asarray(jax.jit(functools.partial(m.sample_actions, num_steps=8))(params, batch, jax.random.key(4)))

    from uva_jax.models import uva as uva_mod

    monkeypatch.setattr(uva_mod, "per_block_adaln", lambda: False)  # the GPU's loop, taken on the CPU
    for mib in (512, 0):
        ref = actions(False, mib)
        assert not calls
        got = actions(True, mib)
        assert calls == list(range(cfg.action_head.depth))
        calls.clear()
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
        assert np.abs(ref).max() > 1e-3


@pytest.mark.filterwarnings("ignore:The Pallas Triton backend is deprecated:DeprecationWarning")
def test_kernels_lower_to_triton_for_cuda(export_for_cuda):
    """On this CPU: both kernels lower to Triton IR for the cuda platform (``export_for_cuda`` fakes
    an H100), in bf16 and fp32, which catches operations Pallas' Triton backend cannot lower (bf16
    division, say) that the interpreter runs happily. Triton's PTX compile on a GPU is not covered."""
    c, rows = 256, 32
    for dt in (jnp.bfloat16, jnp.float32):
        x = jax.ShapeDtypeStruct((rows, c), dt)
        mods = jax.ShapeDtypeStruct((rows, 3 * c * 2 + 2 * c), dt)
        v, w = jax.ShapeDtypeStruct((c,), dt), jax.ShapeDtypeStruct((c, c), dt)
        fn = lambda x, mods, v, w: fused_resblock.resblock(x, mods, v, v, w, v, w, v, index=1)  # noqa: E731
        assert export_for_cuda(fn, x, mods, v, w).mlir_module().count("__gpu$xla.gpu.triton") == 2
