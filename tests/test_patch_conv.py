"""The patch-matmul convolution (``VAEConfig.conv_matmul_rows``): nnx.Conv's values for every
padding / stride the VAE uses, the same params, and the row threshold deciding which path runs."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from uva_jax.config import VAEConfig
from uva_jax.models.patch_conv import PatchConv, patch_matmul_conv
from uva_jax.models.vae import AutoencoderKL

CASES = [(3, 1, "SAME"), (1, 1, "SAME"), (3, 2, ((0, 1), (0, 1))), (3, 1, "VALID"), (3, 2, "SAME"), (3, 1, 1)]


def _convs(fn, x) -> int:
    """Convolutions in ``fn(x)``'s lowered program."""
    return jax.jit(fn).lower(x).as_text().count("stablehlo.convolution")


@pytest.mark.parametrize("k,stride,padding", CASES)
def test_matmul_path_gives_the_conv_values(k, stride, padding):
    conv = PatchConv(6, 5, (k, k), strides=(stride, stride), padding=padding, rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.key(1), (2, 9, 8, 6))
    ref = conv(x)
    conv.matmul_rows = 10**9
    got = conv(x)
    assert got.shape == ref.shape
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=1e-5, rtol=1e-5)


def test_threshold_picks_the_path_by_output_rows():
    conv = PatchConv(4, 4, (3, 3), padding="SAME", matmul_rows=2 * 8 * 8, rngs=nnx.Rngs(0))
    small = jnp.ones((2, 8, 8, 4))
    big = jnp.ones((3, 8, 8, 4))  # 192 output rows > 128
    assert _convs(conv, small) == 0
    assert _convs(conv, big) == 1


def test_patch_matmul_conv_rejects_a_channel_mismatch():
    with pytest.raises(ValueError, match=r"x \(1, 4, 4, 3\).*kernel \(3, 3, 5, 2\)"):
        patch_matmul_conv(jnp.ones((1, 4, 4, 3)), jnp.ones((3, 3, 5, 2)), None, (1, 1), "SAME")


def test_vae_encode_and_decode_match_with_small_convs_as_matmuls():
    """A tiny VAE: every conv below 2 x 8 x 8 output rows as a matmul gives the cuDNN-path values
    and the same parameter tree (checkpoints and conversion unchanged)."""
    cfg = VAEConfig(resolution=32, ch=8, ch_mult=(1, 2, 2), num_res_blocks=1, attn_resolutions=(8,), norm_groups=4)
    ref = AutoencoderKL(cfg, rngs=nnx.Rngs(0))
    mm = AutoencoderKL(dataclasses.replace(cfg, conv_matmul_rows=2 * 16 * 16), rngs=nnx.Rngs(0))
    s_ref, s_mm = nnx.state(ref, nnx.Param), nnx.state(mm, nnx.Param)
    assert jax.tree.structure(s_ref) == jax.tree.structure(s_mm)
    for a, b in zip(jax.tree.leaves(s_ref), jax.tree.leaves(s_mm), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    x = jax.random.uniform(jax.random.key(2), (2, 32, 32, 3), minval=-1, maxval=1)
    m_ref, _ = ref.moments(x)
    m_mm, _ = mm.moments(x)
    np.testing.assert_allclose(np.asarray(m_mm), np.asarray(m_ref), atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(mm.decode(m_mm)), np.asarray(ref.decode(m_ref)), atol=1e-3, rtol=1e-3)
    # the threshold took effect: fewer convolutions in the encoder's program
    assert _convs(lambda v: mm.moments(v)[0], x) < _convs(lambda v: ref.moments(v)[0], x)
