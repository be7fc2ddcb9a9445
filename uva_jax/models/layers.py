"""Shared building blocks: initializers, dropout with explicit keys, timm-style ViT block.

Randomness never lives in module state: every stochastic call takes a ``key`` (``None`` means
deterministic / eval). That keeps modules plain pytrees of ``nnx.Param`` (tree-mode safe).
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import math
from collections.abc import Iterator
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

Array = jax.Array

xavier_uniform = jax.nn.initializers.xavier_uniform()
zeros = jax.nn.initializers.zeros
normal_002 = jax.nn.initializers.normal(stddev=0.02)


def torch_default_kernel_init(key: Array, shape: tuple[int, ...], dtype=jnp.float32) -> Array:
    """PyTorch's default Linear/Conv weight init: kaiming_uniform(a=sqrt(5)) = U(+-1/sqrt(fan_in))."""
    fan_in = math.prod(shape[:-1])
    bound = 1.0 / math.sqrt(fan_in)
    return jax.random.uniform(key, shape, dtype, -bound, bound)


def torch_default_bias_init(fan_in: int):
    bound = 1.0 / math.sqrt(fan_in)

    def init(key: Array, shape: tuple[int, ...], dtype=jnp.float32) -> Array:
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def torch_linear(din: int, dout: int, *, rngs: nnx.Rngs) -> nnx.Linear:
    """A Linear initialised like ``torch.nn.Linear`` defaults (used where the official code keeps them)."""
    return nnx.Linear(
        din, dout, kernel_init=torch_default_kernel_init, bias_init=torch_default_bias_init(din), rngs=rngs
    )


def xavier_linear(din: int, dout: int, *, rngs: nnx.Rngs) -> nnx.Linear:
    return nnx.Linear(din, dout, kernel_init=xavier_uniform, bias_init=zeros, rngs=rngs)


def zero_linear(din: int, dout: int, *, rngs: nnx.Rngs) -> nnx.Linear:
    return nnx.Linear(din, dout, kernel_init=zeros, bias_init=zeros, rngs=rngs)


def dropout(x: Array, rate: float, key: Array | None) -> Array:
    """Inverted dropout; identity when ``key`` is None or ``rate`` is 0."""
    if key is None or rate <= 0.0:
        return x
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), jnp.zeros_like(x))


def floating_cast(tree: Any, dtype: Any) -> Any:
    """Every floating array of ``tree`` cast to ``dtype`` (integer / key leaves unchanged)."""
    return jax.tree_util.tree_map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def split_or_none(key: Array | None, n: int) -> list[Array | None]:
    if key is None:
        return [None] * n
    return list(jax.random.split(key, n))


_SQRT_HALF = 0.7071067811865476
_INV_SQRT_2PI = 0.3989422804014327


def _gelu_f32(x: Array) -> Array:
    xf = x.astype(jnp.float32)
    return (0.5 * xf * (1.0 + jax.lax.erf(xf * _SQRT_HALF))).astype(x.dtype)


@jax.custom_vjp
def gelu_exact(x: Array) -> Array:
    """PyTorch's ``nn.GELU()``: ``x/2 (1 + erf(x / sqrt 2))``, evaluated in float32 (PyTorch's opmath
    for half types) and returned in ``x``'s dtype.

    The same function as ``jax.nn.gelu(x, approximate=False)`` (within float32 rounding), which is
    ``x/2 erfc(-x / sqrt 2)`` with sqrt(1/2) rounded to ``x``'s dtype (0.707 in bf16). XLA evaluates
    erfc with both of its branches, an exp and two divides per element, and erf as one rational
    polynomial: the MLP's GELU was a 130-instruction fusion per trunk layer (0.52 ms at B = 50 on an
    H100, docs/RESULTS.md run 5). The backward recomputes from ``x``, so only ``x`` is kept."""
    return _gelu_f32(x)


def _gelu_fwd(x: Array) -> tuple[Array, Array]:
    return _gelu_f32(x), x


def _gelu_bwd(x: Array, g: Array) -> tuple[Array]:
    xf = x.astype(jnp.float32)
    cdf = 0.5 * (1.0 + jax.lax.erf(xf * _SQRT_HALF))
    pdf = jnp.exp(-0.5 * xf * xf) * _INV_SQRT_2PI
    return ((g.astype(jnp.float32) * (cdf + xf * pdf)).astype(x.dtype),)


gelu_exact.defvjp(_gelu_fwd, _gelu_bwd)


class GroupNorm(nnx.GroupNorm):
    """``nnx.GroupNorm`` (same parameters, same output dtype) whose statistics take one pass over ``x``.

    Flax's exact variance (``use_fast_variance=False``) is two dependent reductions, the mean and
    then ``mean((x - mean)^2)``: on a GPU two passes over the activation, which at the VAE's 256²
    levels are memory-bound (issue 24, run 6). Here both sums are over ``d = x - s`` with ``s`` one
    element of each group (a shift, held constant in the gradient): ``mean = s + E[d]``, ``var =
    E[d^2] - E[d]^2``, two independent sibling means (one variadic reduction of both ran ~5x slower
    on an H100: run 14 in docs/RESULTS.md); the shift keeps the cancellation of the one-pass
    formula to ``(mean - s)^2 / var``, which is O(1) for a sample of the group, instead of
    ``mean^2 / var``. Computed in float32 at least, as flax does; a mask, explicit reduction axes
    or a named axis fall back to ``nnx.GroupNorm``, and so does ``one_pass=False`` (``None``: one
    pass where the call is traced for a GPU, :func:`trace_platform`).
    """

    def __init__(self, *args: Any, one_pass: bool | None = True, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.one_pass = one_pass

    def __call__(self, x: Array, *, mask: Array | None = None) -> Array:
        one_pass = self.one_pass if self.one_pass is not None else trace_platform() == "gpu"
        if not one_pass or mask is not None or self.reduction_axes is not None or self.axis_name is not None:
            return super().__call__(x, mask=mask)
        scale = self.scale[...] if self.scale else None
        bias = self.bias[...] if self.bias else None
        x, scale, bias = self.promote_dtype((x, scale, bias), dtype=self.dtype)
        present = [a for a in (x, scale, bias) if a is not None]
        out_dtype = jnp.result_type(*present) if self.dtype is None else self.dtype
        g = x.reshape(x.shape[:-1] + (self.num_groups, self.group_size))
        g = g.astype(jnp.promote_types(g.dtype, jnp.float32))
        axes = (*range(1, g.ndim - 2), g.ndim - 1)  # all but the batch and the group axis
        first = (slice(None), *(slice(0, 1) for _ in range(g.ndim - 3)), slice(None), slice(0, 1))
        shift = jax.lax.stop_gradient(g[first])
        d = g - shift
        # two sibling means, not one variadic reduce: XLA:GPU emits a variadic reduce as a slow loop
        # (7.1 ms vs 2 x ~0.7 ms for a 256^2 norm on an H100, docs/RESULTS.md run 14)
        m1 = jnp.mean(d, axes, keepdims=True)
        m2 = jnp.mean(d * d, axes, keepdims=True)
        mul = jax.lax.rsqrt(jnp.maximum(m2 - m1 * m1, 0.0) + self.epsilon)
        y = ((d - m1) * mul).reshape(x.shape)
        if scale is not None:
            y = y * scale
        if bias is not None:
            y = y + bias
        return y.astype(out_dtype)


_PLATFORM: contextvars.ContextVar[str | None] = contextvars.ContextVar("uva_trace_platform", default=None)


def trace_platform() -> str:
    """The platform the model's kernel choices are made for at trace time: JAX's default backend,
    unless inside ``lowering_for``."""
    return _PLATFORM.get() or jax.default_backend()


@contextlib.contextmanager
def lowering_for(platform: str) -> Iterator[None]:
    """Trace the model's platform-dependent choices (the attention kernel, the sampling loop's adaLN
    form) for ``platform`` instead of the default backend: for lowering on another device than the
    default, e.g. a cost analysis on the host CPU of a GPU machine, whose lowering has no cuDNN."""
    token = _PLATFORM.set(platform)
    try:
        yield
    finally:
        _PLATFORM.reset(token)


def attention_kernel(mode: str, dtype: Any, dropping: bool) -> str:
    """Which kernel an attention call runs, decided at trace time: "pallas" (our flash kernels,
    dropout inside), "cudnn_dropout" (cuDNN's flash kernel with its own dropout), "cudnn" (JAX's
    cuDNN flash kernel, no dropout), "xla_dropout" (XLA with the probability dropout,
    rematerialised) or "xla"."""
    if mode == "pallas" and dropping:
        return "pallas"
    flash_ok = jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
    on_gpu = flash_ok and trace_platform() == "gpu"
    if mode == "cudnn_dropout" and dropping and on_gpu:
        return "cudnn_dropout"
    if mode != "xla" and not (mode in ("auto", "cudnn_dropout") and dropping) and on_gpu:
        return "cudnn"
    return "xla_dropout" if dropping else "xla"


def use_flash_attention(mode: str, dtype: Any, dropping: bool) -> bool:
    """Whether an attention call runs JAX's cuDNN flash kernel (decided at trace time)."""
    return attention_kernel(mode, dtype, dropping) == "cudnn"


def cudnn_dropout_attention(q: Array, k: Array, v: Array, *, rate: float, seed: int) -> Array:
    """cuDNN's fused flash attention with its probability dropout, (B, N, H, d) layout (GPUs, half
    precision; ``trunk.attention=cudnn_dropout``). cuDNN draws the mask from ``seed`` (static) and
    an offset that moves on every execution: calls with one seed in one program share a mask, so
    each attention layer needs its own seed (RESULTS, "Probe: cuDNN's flash attention with its own
    dropout"). The masks do not follow the JAX key."""
    try:
        from jax._src.cudnn.fused_attention_stablehlo import dot_product_attention
    except ImportError as e:  # a private module: name what is missing
        msg = f"trunk.attention=cudnn_dropout needs jax's cuDNN fused attention (jax {jax.__version__}): {e}"
        raise RuntimeError(msg) from e
    return dot_product_attention(
        q, k, v, scale=1.0 / math.sqrt(q.shape[-1]), dropout_rate=rate, seed=int(seed), qkv_layout="BTNH"
    )


# XLA (jax 0.11.2, H100) aborts recording a cuDNN attention graph with dropout into a command buffer
# (CUDA graph): "cuda_dnn.cc Check failed: local_device_ordinal.has_value()" in
# CudnnGraph::PackOperands (docs/RESULTS.md, run 14). A step with trunk.attention=cudnn_dropout is
# compiled with these options: command buffers without cuDNN thunks (the rest as XLA's default).
CUDNN_DROPOUT_COMPILER_OPTIONS = {"xla_gpu_enable_command_buffer": "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL"}


def train_compiler_options(attention: str | None) -> dict[str, str] | None:
    """XLA compiler options for a jitted training step whose trunk runs ``attention``
    (``TrunkConfig.attention``): :data:`CUDNN_DROPOUT_COMPILER_OPTIONS` for ``cudnn_dropout`` on a
    GPU, else None (the defaults)."""
    if attention == "cudnn_dropout" and trace_platform() == "gpu":
        return dict(CUDNN_DROPOUT_COMPILER_OPTIONS)
    return None


def _dropout_attention(q: Array, k: Array, v: Array, key: Array, *, rate: float) -> Array:
    """softmax(q k^T / sqrt(d)) with dropout on the probabilities, then @ v; (B, N, H, d) layout."""
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(q.shape[-1])
    probs = jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(v.dtype)
    probs = dropout(probs, rate, key)
    return jnp.einsum("bhqk,bkhd->bqhd", probs, v)


class Attention(nnx.Module):
    """Multi-head self-attention with a fused qkv projection ([q; k; v] on the output axis)."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        attn_drop: float,
        proj_drop: float,
        *,
        attention: str = "xla",
        seed: int = 0,
        rngs: nnx.Rngs,
    ):
        self.num_heads = num_heads
        self.attn_drop = attn_drop
        self.proj_drop = proj_drop
        self.attention = attention  # auto | cudnn | cudnn_dropout | pallas | xla (see TrunkConfig.attention)
        self.seed = int(seed)  # cuDNN's static dropout seed (attention="cudnn_dropout"): one per layer
        self.qkv = xavier_linear(dim, 3 * dim, rngs=rngs)
        self.proj = xavier_linear(dim, dim, rngs=rngs)

    def __call__(self, x: Array, key: Array | None = None) -> Array:
        b, n, d = x.shape
        h = self.num_heads
        qkv = self.qkv(x).reshape(b, n, 3, h, d // h)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        k_attn, k_proj = split_or_none(key, 2)
        dropping = k_attn is not None and self.attn_drop > 0.0
        kernel = attention_kernel(self.attention, q.dtype, dropping)
        if kernel == "pallas":
            # our Pallas flash kernels with the dropout inside (official semantics, keyed masks)
            from uva_jax.models.flash_attention import flash_attention

            out = flash_attention(q, k, v, k_attn, rate=self.attn_drop)
        elif kernel == "cudnn_dropout":
            # cuDNN's flash kernel with its own dropout (this layer's static seed; not keyed)
            out = cudnn_dropout_attention(q, k, v, rate=self.attn_drop, seed=self.seed)
        elif kernel == "cudnn":
            # cuDNN fused (flash) attention; with attention="cudnn" in training the
            # attention-probability dropout is not applied (JAX's cuDNN kernel has no keyed dropout)
            out = jax.nn.dot_product_attention(q, k, v, implementation="cudnn")
        elif kernel == "xla_dropout":
            # Training: dropout on the attention probabilities (timm semantics). Rematerialised:
            # only q, k, v are kept for the backward pass, not the (B, heads, N, N) logits,
            # probabilities and dropout mask (the paper model at B=32 would need ~4 GiB of those per
            # block; torch's fused SDPA does not store them either).
            out = jax.checkpoint(functools.partial(_dropout_attention, rate=self.attn_drop))(q, k, v, k_attn)
        else:
            # Eval: no attention dropout (the official timm 0.9.7 applies it at eval; we do not).
            out = jax.nn.dot_product_attention(q, k, v)
        out = self.proj(out.reshape(b, n, d))
        return dropout(out, self.proj_drop, k_proj)


class Mlp(nnx.Module):
    def __init__(self, dim: int, hidden: int, drop: float, *, rngs: nnx.Rngs):
        self.drop = drop
        self.fc1 = xavier_linear(dim, hidden, rngs=rngs)
        self.fc2 = xavier_linear(hidden, dim, rngs=rngs)

    def __call__(self, x: Array, key: Array | None = None) -> Array:
        k1, k2 = split_or_none(key, 2)
        x = dropout(gelu_exact(self.fc1(x)), self.drop, k1)
        return dropout(self.fc2(x), self.drop, k2)


class Block(nnx.Module):
    """Pre-norm ViT block (timm ``Block`` with qkv_bias, exact GELU, no LayerScale/drop-path)."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float,
        *,
        eps: float,
        attn_drop: float,
        proj_drop: float,
        attention: str = "xla",
        attn_seed: int = 0,
        rngs: nnx.Rngs,
    ):
        self.norm1 = nnx.LayerNorm(dim, epsilon=eps, use_fast_variance=False, rngs=rngs)
        self.attn = Attention(dim, num_heads, attn_drop, proj_drop, attention=attention, seed=attn_seed, rngs=rngs)
        self.norm2 = nnx.LayerNorm(dim, epsilon=eps, use_fast_variance=False, rngs=rngs)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), proj_drop, rngs=rngs)

    def __call__(self, x: Array, key: Array | None = None) -> Array:
        k1, k2 = split_or_none(key, 2)
        x = x + self.attn(self.norm1(x), k1)
        return x + self.mlp(self.norm2(x), k2)
