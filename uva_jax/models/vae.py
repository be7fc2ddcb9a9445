"""KL-regularised autoencoder (the LDM / MAR "KL-16" layout), NHWC.

Structure and parameter names follow the official ``vaekl.py`` (``encoder.down.{i}.block.{j}``,
``mid.block_1``, ``quant_conv``...), so checkpoint conversion is a rename + transpose.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import nnx

from uva_jax.config import VAEConfig
from uva_jax.models.layers import (
    GroupNorm,
    dropout,
    split_or_none,
    torch_default_bias_init,
    torch_default_kernel_init,
)
from uva_jax.models.patch_conv import PatchConv

Array = jax.Array


def _conv(
    cin: int, cout: int, k: int, *, stride: int = 1, padding="SAME", matmul_rows: int = 0, rngs: nnx.Rngs
) -> nnx.Conv:
    """torch.nn.Conv2d's layout and init; outputs of at most ``matmul_rows`` rows run as one patch
    matmul (``VAEConfig.conv_matmul_rows``, ``patch_conv.PatchConv``)."""
    return PatchConv(
        cin,
        cout,
        kernel_size=(k, k),
        strides=(stride, stride),
        padding=padding,
        kernel_init=torch_default_kernel_init,
        bias_init=torch_default_bias_init(cin * k * k),
        matmul_rows=matmul_rows,
        rngs=rngs,
    )


def _dense(cin: int, cout: int, *, rngs: nnx.Rngs) -> nnx.Linear:
    return nnx.Linear(
        cin, cout, kernel_init=torch_default_kernel_init, bias_init=torch_default_bias_init(cin), rngs=rngs
    )


def _norm(c: int, groups: int, *, rngs: nnx.Rngs, one_pass: bool | None = None) -> nnx.GroupNorm:
    """torch.nn.GroupNorm(groups, c, eps=1e-6). ``one_pass`` (``VAEConfig.norm_one_pass``): both
    statistics from one read of x (``layers.GroupNorm``; the same values) instead of flax's exact two
    passes; None: one pass where the model is traced for a GPU (``layers.trace_platform``). On the
    2-core CPU one pass is the slower (470 vs 309 ms for a 64 x 96² x 128 bf16 norm + SiLU,
    ``benchmarks/head_ops.py``); on an H100 the B = 50 policy's VAE took 75.9 vs 80.3 ms and the train
    step from frames ~4 ms less (docs/RESULTS.md, runs 7 and 8)."""
    return GroupNorm(c, num_groups=groups, epsilon=1e-6, use_fast_variance=False, one_pass=one_pass, rngs=rngs)


Norm = Callable[..., nnx.Module]  # (channels, *, rngs) -> a group norm
Conv = Callable[..., nnx.Conv]  # (cin, cout, k, *, stride, padding, rngs) -> a convolution


def _norms(cfg: VAEConfig) -> Norm:
    """The group norm of this VAE's blocks (its groups, one pass or two)."""
    return functools.partial(_norm, groups=cfg.norm_groups, one_pass=cfg.norm_one_pass)


def _convs(cfg: VAEConfig) -> Conv:
    """The convolution of this VAE (cuDNN, or a patch matmul for small outputs)."""
    return functools.partial(_conv, matmul_rows=cfg.conv_matmul_rows)


def swish(x: Array) -> Array:
    return x * jax.nn.sigmoid(x)


class ResnetBlock(nnx.Module):
    def __init__(self, cin: int, cout: int, norm: Norm, drop: float, *, conv: Conv = _conv, rngs: nnx.Rngs):
        self.drop = drop
        self.norm1 = norm(cin, rngs=rngs)
        self.conv1 = conv(cin, cout, 3, rngs=rngs)
        self.norm2 = norm(cout, rngs=rngs)
        self.conv2 = conv(cout, cout, 3, rngs=rngs)
        self.nin_shortcut = conv(cin, cout, 1, rngs=rngs) if cin != cout else None

    def __call__(self, x: Array, key: Array | None = None) -> Array:
        h = self.conv1(swish(self.norm1(x)))
        h = self.conv2(dropout(swish(self.norm2(h)), self.drop, key))
        if self.nin_shortcut is not None:
            x = self.nin_shortcut(x)
        return x + h


class AttnBlock(nnx.Module):
    """Single-head spatial self-attention; q/k/v/proj_out are 1x1 convs (stored as Dense)."""

    def __init__(self, c: int, norm: Norm, *, rngs: nnx.Rngs):
        self.norm = norm(c, rngs=rngs)
        self.q = _dense(c, c, rngs=rngs)
        self.k = _dense(c, c, rngs=rngs)
        self.v = _dense(c, c, rngs=rngs)
        self.proj_out = _dense(c, c, rngs=rngs)

    def __call__(self, x: Array) -> Array:
        b, h, w, c = x.shape
        hn = self.norm(x)
        q = self.q(hn).reshape(b, h * w, 1, c)
        k = self.k(hn).reshape(b, h * w, 1, c)
        v = self.v(hn).reshape(b, h * w, 1, c)
        out = jax.nn.dot_product_attention(q, k, v).reshape(b, h, w, c)
        return x + self.proj_out(out)


class Downsample(nnx.Module):
    """Zero-pad (0,1) on bottom/right, then a VALID 3x3 stride-2 conv (official asymmetric pad)."""

    def __init__(self, c: int, *, conv: Conv = _conv, rngs: nnx.Rngs):
        self.conv = conv(c, c, 3, stride=2, padding=((0, 1), (0, 1)), rngs=rngs)

    def __call__(self, x: Array) -> Array:
        return self.conv(x)


class Upsample(nnx.Module):
    def __init__(self, c: int, *, conv: Conv = _conv, rngs: nnx.Rngs):
        self.conv = conv(c, c, 3, rngs=rngs)

    def __call__(self, x: Array) -> Array:
        x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)  # nearest x2
        return self.conv(x)


class Level(nnx.Module):
    """One resolution level: res blocks, optional attention after each, optional resample."""

    def __init__(self, blocks: list, attns: list, resample: nnx.Module | None):
        self.block = nnx.List(blocks)
        self.attn = nnx.List(attns)
        self.resample = resample


class Mid(nnx.Module):
    def __init__(self, c: int, norm: Norm, drop: float, *, conv: Conv = _conv, rngs: nnx.Rngs):
        self.block_1 = ResnetBlock(c, c, norm, drop, conv=conv, rngs=rngs)
        self.attn_1 = AttnBlock(c, norm, rngs=rngs)
        self.block_2 = ResnetBlock(c, c, norm, drop, conv=conv, rngs=rngs)

    def __call__(self, x: Array, key: Array | None = None) -> Array:
        k1, k2 = split_or_none(key, 2)
        return self.block_2(self.attn_1(self.block_1(x, k1)), k2)


class Encoder(nnx.Module):
    def __init__(self, cfg: VAEConfig, *, rngs: nnx.Rngs):
        norm, conv, ch = _norms(cfg), _convs(cfg), cfg.ch
        self.conv_in = conv(cfg.in_channels, ch, 3, rngs=rngs)
        in_mult = (1,) + tuple(cfg.ch_mult)
        res = cfg.resolution
        levels = []
        block_in = ch
        for i, mult in enumerate(cfg.ch_mult):
            block_in = ch * in_mult[i]
            block_out = ch * mult
            blocks, attns = [], []
            for _ in range(cfg.num_res_blocks):
                blocks.append(ResnetBlock(block_in, block_out, norm, cfg.dropout, conv=conv, rngs=rngs))
                block_in = block_out
                if res in cfg.attn_resolutions:
                    attns.append(AttnBlock(block_in, norm, rngs=rngs))
            down = None
            if i != len(cfg.ch_mult) - 1:
                down = Downsample(block_in, conv=conv, rngs=rngs)
                res //= 2
            levels.append(Level(blocks, attns, down))
        self.down = nnx.List(levels)
        self.mid = Mid(block_in, norm, cfg.dropout, conv=conv, rngs=rngs)
        self.norm_out = norm(block_in, rngs=rngs)
        self.conv_out = conv(block_in, 2 * cfg.z_channels, 3, rngs=rngs)

    def __call__(self, x: Array, key: Array | None = None) -> Array:
        h = self.conv_in(x)
        for level in self.down:
            for j, block in enumerate(level.block):
                key, sub = (None, None) if key is None else jax.random.split(key)
                h = block(h, sub)
                if len(level.attn):
                    h = level.attn[j](h)
            if level.resample is not None:
                h = level.resample(h)
        h = self.mid(h, key)
        return self.conv_out(swish(self.norm_out(h)))


class Decoder(nnx.Module):
    def __init__(self, cfg: VAEConfig, *, rngs: nnx.Rngs):
        norm, conv, ch = _norms(cfg), _convs(cfg), cfg.ch
        n = len(cfg.ch_mult)
        block_in = ch * cfg.ch_mult[-1]
        self.conv_in = conv(cfg.z_channels, block_in, 3, rngs=rngs)
        self.mid = Mid(block_in, norm, cfg.dropout, conv=conv, rngs=rngs)
        levels: list[Level | None] = [None] * n
        for i in reversed(range(n)):
            block_out = ch * cfg.ch_mult[i]
            blocks = []
            for _ in range(cfg.num_res_blocks + 1):
                blocks.append(ResnetBlock(block_in, block_out, norm, cfg.dropout, conv=conv, rngs=rngs))
                block_in = block_out
            up = Upsample(block_in, conv=conv, rngs=rngs) if i != 0 else None
            levels[i] = Level(blocks, [], up)
        self.up = nnx.List(levels)
        self.norm_out = norm(block_in, rngs=rngs)
        self.conv_out = conv(block_in, cfg.in_channels, 3, rngs=rngs)

    def __call__(self, z: Array) -> Array:
        h = self.mid(self.conv_in(z))
        for i in reversed(range(len(self.up))):
            level = self.up[i]
            for block in level.block:
                h = block(h)
            if level.resample is not None:
                h = level.resample(h)
        return self.conv_out(swish(self.norm_out(h)))


class AutoencoderKL(nnx.Module):
    """``encode`` -> posterior moments (mean, logvar); ``decode`` latents (unscaled) -> images."""

    def __init__(self, cfg: VAEConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        z = cfg.z_channels
        self.encoder = Encoder(cfg, rngs=rngs)
        self.decoder = Decoder(cfg, rngs=rngs)
        self.quant_conv = _dense(2 * z, 2 * z, rngs=rngs)
        self.post_quant_conv = _dense(z, z, rngs=rngs)

    def moments(self, x: Array, key: Array | None = None) -> tuple[Array, Array]:
        """Images in [-1, 1], (N, H, W, 3) -> (mean, logvar), each (N, h, w, z)."""
        m = self.quant_conv(self.encoder(x, key))
        mean, logvar = jnp.split(m, 2, axis=-1)
        lo, hi = self.cfg.logvar_clip
        return mean, jnp.clip(logvar, lo, hi)

    def decode(self, z: Array) -> Array:
        """Unscaled latents (N, h, w, z) -> images in (approximately) [-1, 1]."""
        return self.decoder(self.post_quant_conv(z))


def sample_posterior(mean: Array, logvar: Array, key: Array | None) -> Array:
    """``DiagonalGaussianDistribution.sample()``; the mode when ``key`` is None."""
    if key is None:
        return mean
    std = jnp.exp(0.5 * logvar)
    return mean + std * jax.random.normal(key, mean.shape, mean.dtype)
