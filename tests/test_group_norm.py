"""layers.GroupNorm: nnx.GroupNorm's exact-variance values with the statistics in one pass over x."""

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from uva_jax.models.layers import GroupNorm


def _pair(c, groups, seed=0):
    ref = nnx.GroupNorm(c, num_groups=groups, epsilon=1e-6, use_fast_variance=False, rngs=nnx.Rngs(seed))
    ours = GroupNorm(c, num_groups=groups, epsilon=1e-6, rngs=nnx.Rngs(seed))
    k1, k2 = jax.random.split(jax.random.key(seed + 1))
    for m in (ref, ours):  # the same non-trivial affine parameters
        m.scale[...] = 1.0 + 0.1 * jax.random.normal(k1, (c,))
        m.bias[...] = 0.1 * jax.random.normal(k2, (c,))
    return ref, ours


def _exact(m, x, groups):
    """The group norm in float64."""
    n, h, w, c = x.shape
    xd = np.asarray(x, np.float64).reshape(n, h, w, groups, c // groups)
    mu = xd.mean((1, 2, 4), keepdims=True)
    var = ((xd - mu) ** 2).mean((1, 2, 4), keepdims=True)
    y = ((xd - mu) / np.sqrt(var + 1e-6)).reshape(x.shape)
    return y * np.asarray(m.scale[...], np.float64) + np.asarray(m.bias[...], np.float64)


def test_matches_the_exact_variance_group_norm_even_far_from_zero_mean():
    ref, ours = _pair(64, 32)
    key = jax.random.key(3)
    for offset, std in [(0.0, 1.0), (300.0, 0.5), (-40.0, 3.0)]:  # mean^2 / var up to 3.6e5
        x = offset + std * jax.random.normal(key, (2, 8, 8, 64), jnp.float32)
        a, b = ref(x), ours(x)
        assert a.dtype == b.dtype == jnp.float32
        exact = _exact(ref, x, 32)
        err_ref, err_ours = np.abs(np.asarray(a) - exact).max(), np.abs(np.asarray(b) - exact).max()
        # the shifted sums are as exact as flax's two passes (more, far from zero: x - s is exact there)
        assert err_ours < 1e-5 and err_ours <= err_ref + 2e-6, (offset, err_ours, err_ref)
    xb = jax.random.normal(key, (2, 4, 4, 64)).astype(jnp.bfloat16)  # bf16 in: same dtype promotion as flax
    assert ours(xb).dtype == ref(xb).dtype
    np.testing.assert_allclose(np.asarray(ours(xb), np.float32), np.asarray(ref(xb), np.float32), atol=1e-5)


def test_gradients_match_and_no_reduction_reads_another_reductions_output():
    ref, ours = _pair(32, 8)
    x = 2.0 + jax.random.normal(jax.random.key(5), (2, 6, 6, 32))
    w = jax.random.normal(jax.random.key(6), x.shape)
    ga = jax.grad(lambda v: jnp.sum(ref(v) * w))(x)
    gb = jax.grad(lambda v: jnp.sum(ours(v) * w))(x)
    np.testing.assert_allclose(np.asarray(gb), np.asarray(ga), atol=1e-4)
    # one pass: both statistics are reductions of x alone (siblings XLA fuses), none of a mean's output
    jaxpr = jax.make_jaxpr(ours.__call__)(x).jaxpr
    tainted, reductions = set(), 0
    for eq in jaxpr.eqns:
        ins = {v for v in eq.invars if not hasattr(v, "val")}  # Vars, not Literals
        if eq.primitive.name == "reduce_sum":
            reductions += 1
            assert not ins & tainted, "a reduction reads another reduction's output (two passes)"
            tainted |= set(eq.outvars)
        elif ins & tainted:
            tainted |= set(eq.outvars)
    assert reductions == 2


def test_the_vae_with_one_pass_norms_encodes_as_the_default():
    """``VAEConfig.norm_one_pass``: the same parameters (tree and values) and the same moments; the
    default (None) is the exact two passes on this CPU and one pass where traced for a GPU."""
    import dataclasses

    from uva_jax.config import VAEConfig
    from uva_jax.models.layers import lowering_for
    from uva_jax.models.vae import AutoencoderKL

    cfg = VAEConfig(resolution=32, ch=16, ch_mult=(1, 2), norm_groups=8, attn_resolutions=(16,))
    assert cfg.norm_one_pass is None
    a = AutoencoderKL(dataclasses.replace(cfg, norm_one_pass=False), rngs=nnx.Rngs(0))
    b = AutoencoderKL(dataclasses.replace(cfg, norm_one_pass=True), rngs=nnx.Rngs(0))
    auto = AutoencoderKL(cfg, rngs=nnx.Rngs(0))
    sa, sb = nnx.state(a), nnx.state(b)
    assert jax.tree.structure(sa) == jax.tree.structure(sb) == jax.tree.structure(nnx.state(auto))
    x = jax.random.uniform(jax.random.key(1), (2, 32, 32, 3), minval=-1.0, maxval=1.0)
    for ma, mb in zip(a.moments(x), b.moments(x), strict=True):
        np.testing.assert_allclose(np.asarray(mb), np.asarray(ma), atol=2e-5)
        assert not np.array_equal(np.asarray(mb), np.asarray(ma))  # the two forms do differ in the last bits
    for ma, mc in zip(a.moments(x), auto.moments(x), strict=True):
        np.testing.assert_array_equal(np.asarray(mc), np.asarray(ma))
    with lowering_for("gpu"):
        gpu = auto.moments(x)
    for mb, mc in zip(b.moments(x), gpu, strict=True):
        np.testing.assert_array_equal(np.asarray(mc), np.asarray(mb))
