"""VAE building blocks against numpy references of the PyTorch semantics; exact resize."""

import jax
import jax.numpy as jnp
import numpy as np
from conftest import tiny_model_config
from flax import nnx

from uva_jax.config import VAEConfig
from uva_jax.models.preprocess import bilinear_matrix, resize_bilinear, to_model_range
from uva_jax.models.uva import UVA
from uva_jax.models.vae import AutoencoderKL, Downsample, _norm


def _np_conv(x, w, b, stride, pad):
    """NHWC conv with explicit ((top, bottom), (left, right)) zero padding, numpy float64."""
    x = np.pad(x, ((0, 0), pad[0], pad[1], (0, 0)))
    kh, kw, _, co = w.shape
    n, h, wd, _ = x.shape
    oh, ow = (h - kh) // stride + 1, (wd - kw) // stride + 1
    out = np.zeros((n, oh, ow, co))
    for i in range(oh):
        for j in range(ow):
            patch = x[:, i * stride : i * stride + kh, j * stride : j * stride + kw, :]
            out[:, i, j] = np.einsum("nhwc,hwco->no", patch, w)
    return out + b


def test_downsample_is_bottom_right_pad_then_valid_stride2():
    ds = Downsample(4, rngs=nnx.Rngs(0))
    x = np.random.default_rng(0).normal(size=(2, 8, 8, 4))
    ref = _np_conv(x, np.asarray(ds.conv.kernel[...]), np.asarray(ds.conv.bias[...]), 2, ((0, 1), (0, 1)))
    out = ds(jnp.asarray(x, jnp.float32))
    assert out.shape == (2, 4, 4, 4)
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-4)


def test_groupnorm_matches_torch_semantics():
    gn = _norm(64, 32, rngs=nnx.Rngs(0))
    x = np.random.default_rng(1).normal(size=(2, 5, 5, 64)) * 3 + 1
    g = x.reshape(2, 25, 32, 2)  # contiguous channel groups, as torch.nn.GroupNorm
    mu = g.mean(axis=(1, 3), keepdims=True)
    var = g.var(axis=(1, 3), keepdims=True)
    ref = ((g - mu) / np.sqrt(var + 1e-6)).reshape(x.shape)
    np.testing.assert_allclose(gn(jnp.asarray(x, jnp.float32)), ref, rtol=1e-4, atol=1e-4)


def test_paper_vae_shapes():
    cfg = VAEConfig()
    vae = nnx.eval_shape(lambda: AutoencoderKL(cfg, rngs=nnx.Rngs(0)))
    graph, state = nnx.split(vae)
    spec = lambda *s: jax.ShapeDtypeStruct(s, jnp.float32)  # noqa: E731
    mean, logvar = jax.eval_shape(lambda st, x: nnx.merge(graph, st).moments(x), state, spec(1, 256, 256, 3))
    assert mean.shape == logvar.shape == (1, 16, 16, 16)
    img = jax.eval_shape(lambda st, z: nnx.merge(graph, st).decode(z), state, spec(1, 16, 16, 16))
    assert img.shape == (1, 256, 256, 3)
    assert len(vae.encoder.down[4].attn) == 2 and all(len(vae.encoder.down[i].attn) == 0 for i in range(4))
    assert all(len(lvl.block) == 3 for lvl in vae.decoder.up)


def test_resize_matches_half_pixel_bilinear():
    x = jax.random.uniform(jax.random.key(0), (2, 96, 96, 3))
    ours = resize_bilinear(x, 256)
    ref = jax.image.resize(x, (2, 256, 256, 3), method="linear", antialias=False)
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    # torch's align_corners=False edge rule: source coordinates below 0 clamp to pixel 0
    w = bilinear_matrix(4, 8)
    np.testing.assert_allclose(w.sum(1), 1.0)
    np.testing.assert_allclose(w[0], [1, 0, 0, 0])
    np.testing.assert_allclose(w[1], [0.75, 0.25, 0, 0])
    np.testing.assert_allclose(w[-1], [0, 0, 0, 1])


def test_uint8_and_float_frames_map_to_the_same_range():
    u8 = jnp.array([0, 51, 255], jnp.uint8)
    np.testing.assert_allclose(to_model_range(u8), [-1.0, 51 / 127.5 - 1, 1.0], atol=1e-6)
    np.testing.assert_allclose(to_model_range(u8.astype(jnp.float32) / 255), to_model_range(u8), atol=1e-6)


def test_latent_sampling_and_patchify_roundtrip():
    cfg = tiny_model_config(patch_size=2, action_agg_pool=1)
    model = UVA(cfg)
    g, z = cfg.vae.latent_size, cfg.vae.z_channels
    lat = jax.random.normal(jax.random.key(0), (2, 3, g, g, z))
    tok = model.patchify(lat)
    assert tok.shape == (2, 3, (g // 2) ** 2, z * 4)
    np.testing.assert_array_equal(model.unpatchify(tok), lat)
    # official channel order of a patch token: (c, p, q)
    np.testing.assert_array_equal(tok[0, 0, 0].reshape(z, 2, 2)[:, 1, 0], lat[0, 0, 1, 0])
    moments = jnp.concatenate([lat, jnp.full_like(lat, -30.0)], -1)
    sampled = model.latents_from_moments(moments, jax.random.key(1))
    np.testing.assert_allclose(sampled, tok * cfg.vae.scale_factor, atol=1e-5)  # tiny variance -> mean
    wide = jnp.concatenate([lat, jnp.zeros_like(lat)], -1)
    s2 = model.latents_from_moments(wide, jax.random.key(1))
    np.testing.assert_allclose(jnp.std(s2 - tok * cfg.vae.scale_factor), cfg.vae.scale_factor, rtol=0.1)
