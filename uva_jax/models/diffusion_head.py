"""MAR's per-token denoiser: ``SimpleMLPAdaLN`` (residual MLP blocks with adaLN modulation)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from uva_jax.models import fused_resblock
from uva_jax.models.layers import normal_002, xavier_linear, zero_linear, zeros

Array = jax.Array


def timestep_embedding(t: Array, dim: int, max_period: float = 10000.0) -> Array:
    """Sinusoidal embedding: [cos(t f), sin(t f)], f_i = exp(-ln(max_period) i / (dim/2))."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t.astype(jnp.float32)[..., None] * freqs
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
    if dim % 2:
        emb = jnp.concatenate([emb, jnp.zeros_like(emb[..., :1])], axis=-1)
    return emb


class TimestepEmbedder(nnx.Module):
    def __init__(self, hidden: int, freq_dim: int = 256, *, rngs: nnx.Rngs):
        self.freq_dim = freq_dim
        self.mlp_0 = nnx.Linear(freq_dim, hidden, kernel_init=normal_002, bias_init=zeros, rngs=rngs)
        self.mlp_2 = nnx.Linear(hidden, hidden, kernel_init=normal_002, bias_init=zeros, rngs=rngs)

    def __call__(self, t: Array) -> Array:
        return self.mlp_2(jax.nn.silu(self.mlp_0(timestep_embedding(t, self.freq_dim))))


def modulate(x: Array, shift: Array, scale: Array) -> Array:
    return x * (1 + scale) + shift


class ResBlock(nnx.Module):
    def __init__(self, c: int, *, rngs: nnx.Rngs):
        self.in_ln = nnx.LayerNorm(c, epsilon=1e-6, use_fast_variance=False, rngs=rngs)
        self.mlp_0 = xavier_linear(c, c, rngs=rngs)
        self.mlp_2 = xavier_linear(c, c, rngs=rngs)
        self.adaLN_modulation = zero_linear(c, 3 * c, rngs=rngs)

    def __call__(self, x: Array, y: Array) -> Array:
        return self.modulated(x, self.adaLN_modulation(jax.nn.silu(y)))

    def modulated(self, x: Array, mod: Array) -> Array:
        """The block given its adaLN output ``mod`` = adaLN_modulation(silu(y)) (..., 3c)."""
        shift, scale, gate = jnp.split(mod, 3, axis=-1)
        h = modulate(self.in_ln(x), shift, scale)
        h = self.mlp_2(jax.nn.silu(self.mlp_0(h)))
        return x + gate * h


class FinalLayer(nnx.Module):
    def __init__(self, c: int, out: int, *, rngs: nnx.Rngs):
        self.norm_final = nnx.LayerNorm(
            c, epsilon=1e-6, use_bias=False, use_scale=False, use_fast_variance=False, rngs=rngs
        )
        self.linear = zero_linear(c, out, rngs=rngs)
        self.adaLN_modulation = zero_linear(c, 2 * c, rngs=rngs)

    def __call__(self, x: Array, y: Array) -> Array:
        return self.modulated(x, self.adaLN_modulation(jax.nn.silu(y)))

    def modulated(self, x: Array, mod: Array) -> Array:
        shift, scale = jnp.split(mod, 2, axis=-1)
        return self.linear(modulate(self.norm_final(x), shift, scale))


class SimpleMLPAdaLN(nnx.Module):
    """eps/variance predictor for one token: (x_t (N, C), t (N,), z (N, Dz)) -> (N, 2C)."""

    def __init__(self, in_channels: int, width: int, z_channels: int, depth: int, *, rngs: nnx.Rngs):
        self.in_channels = in_channels
        self.time_embed = TimestepEmbedder(width, rngs=rngs)
        self.cond_embed = xavier_linear(z_channels, width, rngs=rngs)
        self.input_proj = xavier_linear(in_channels, width, rngs=rngs)
        self.res_blocks = nnx.List([ResBlock(width, rngs=rngs) for _ in range(depth)])
        self.final_layer = FinalLayer(width, 2 * in_channels, rngs=rngs)

    def __call__(self, x: Array, t: Array, c: Array) -> Array:
        return self.apply_y(x, self.time_embed(t).astype(c.dtype) + self.cond_embed(c))

    def apply_y(self, x: Array, y: Array) -> Array:
        """The network given its conditioning ``y = time_embed(t) + cond_embed(c)``."""
        x = self.input_proj(x.astype(y.dtype))
        for block in self.res_blocks:
            x = block(x, y)
        return self.final_layer(x, y)

    # The same network split in two for sampling loops: everything that depends only on (t, c),
    # i.e. the conditioning y and every adaLN modulation, for all steps at once before the loop
    # (one batched matmul per block instead of one per step), then the x path per step.
    @property
    def modulation_width(self) -> int:
        w = self.input_proj.out_features
        return 3 * w * len(self.res_blocks) + 2 * w

    def modulations(self, t: Array, c: Array) -> Array:
        """(t (...,), c (..., Dz)) broadcastable -> every adaLN output, concatenated (..., modulation_width)."""
        y = self.time_embed(t).astype(c.dtype) + self.cond_embed(c)
        sy = jax.nn.silu(y)
        return jnp.concatenate([lin(sy) for lin in self._adaln_layers()], axis=-1)

    def _adaln_layers(self) -> list[nnx.Linear]:
        """Every adaLN modulation layer, in the order of ``modulations``' output."""
        return [b.adaLN_modulation for b in self.res_blocks] + [self.final_layer.adaLN_modulation]

    def loop_parts(self, t: Array, c: Array) -> tuple[Array, Array, Array, Array]:
        """For a sampling loop whose modulations do not fit before it: the parts of ``modulations``
        that do not change from step to step, computed once. ``t`` (n,) the loop's timesteps, ``c``
        (rows, Dz). Returns (time embedding per step (n, w) in ``c``'s dtype, ``cond_embed(c)``
        (rows, w), every adaLN kernel concatenated (w, modulation_width) and their biases). Inside
        the loop, ``modulations_at`` gives ``modulations(t[j], c)``: per step only the one adaLN
        matmul is left (XLA:GPU merged the per-block adaLN matmuls itself, but concatenated their
        kernels again in every step: 42 MB of copies per step for the paper head, 3 ms of a 32 ms
        100-step loop at B = 50 on an H100), or ``apply_y(x, te[j] + cz)``."""
        te = self.time_embed(t).astype(c.dtype)
        layers = self._adaln_layers()
        kernel = jnp.concatenate([lin.kernel[...] for lin in layers], axis=-1)
        bias = jnp.concatenate([lin.bias[...] for lin in layers], axis=-1)
        return te, self.cond_embed(c), kernel, bias

    @staticmethod
    def modulations_at(te: Array, cz: Array, kernel: Array, bias: Array) -> Array:
        """``modulations(t, c)`` from ``loop_parts``: ``te`` one step's time embedding (w,), ``cz``
        = ``cond_embed(c)`` (rows, w)."""
        sy = jax.nn.silu(te + cz)
        return jnp.dot(sy, kernel.astype(sy.dtype)) + bias.astype(sy.dtype)

    def apply_modulated(self, x: Array, mods: Array, fused: bool = False) -> Array:
        """``__call__`` given ``modulations(t, c)``: ``apply_modulated(x, modulations(t, c)) == net(x, t, c)``.
        ``fused``: the residual blocks as ``fused_resblock.resblock`` kernels, where the shapes allow
        (2-D rows, a multiple of 16 of them)."""
        x = self.input_proj(x.astype(mods.dtype))
        w3 = mods.shape[-1] - 2 * x.shape[-1]
        per = 3 * x.shape[-1]
        if fused and x.ndim == 2 and mods.ndim == 2 and fused_resblock.supported(*x.shape):
            for i, b in enumerate(self.res_blocks):
                x = fused_resblock.resblock(x, mods, *fused_resblock.block_params(b), index=i, eps=b.in_ln.epsilon)
        else:
            for i, block in enumerate(self.res_blocks):
                x = block.modulated(x, mods[..., i * per : (i + 1) * per])
        return self.final_layer.modulated(x, mods[..., w3:])
