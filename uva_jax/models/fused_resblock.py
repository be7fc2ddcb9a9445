"""MAR's adaLN residual block (``diffusion_head.ResBlock.modulated``) as two Pallas (Triton) kernels,
for the diffusion heads' sampling loops on a GPU (``action_head.fused_blocks``).

XLA runs one block of the paper action head as six kernels per sampling step: the LayerNorm and
modulation, an add, the first matmul, the SiLU, the second matmul and the gated residual (an H100
trace of the B = 1 policy, 2026-12-24: 44 kernels of ~2 µs per step, ~80 µs a step). Here:

* ``block_in``: ``silu(modulate(LayerNorm(x), shift, scale) @ W1 + b1)``, the LayerNorm's two
  passes and the modulation done per K chunk in front of the matmul;
* ``block_out``: ``x + gate * (a @ W2 + b2)``.

Each program owns a (``bm`` rows, ``bn`` columns) output tile and reads the whole K dimension at
once (the default, up to 1024 wide) or loops over it in ``bk`` chunks. Measured on H100 / H200 GPUs
the kernels are slower than XLA's six (docs/RESULTS.md, runs 11-13), so the option is off. The
adaLN modulations come in as the whole (rows, modulation_width) array: the block specs pick the
block's shift / scale / gate columns, so nothing is sliced or copied per step. Values are those of
``ResBlock.modulated`` to rounding: the same operations in float32, rounded to the input dtype
where XLA's fusions end (the matmuls' inputs and outputs, the output), as XLA does with its
default excess precision; in bf16 within a rounding or two of XLA's values on the CPU. On other
backends the kernels run in Pallas' interpreter (for tests; slow).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from uva_jax.models.pallas_launch import launch_kwargs

Array = jax.Array


def _dot(a: Array, b: Array) -> Array:
    return jax.lax.dot_general(a, b, (((1,), (0,)), ((), ())), preferred_element_type=jnp.float32)


def _in_kernel(x_ref, g_ref, beta_ref, shift_ref, scale_ref, w_ref, b_ref, o_ref, *, c, bk, eps):
    # Arithmetic in float32, rounded to the input dtype where XLA's fusions end (the matmuls' inputs
    # and outputs, the block's output); no bf16 arithmetic for Triton to lower.
    dt, f32 = x_ref.dtype, jnp.float32
    r = lambda v: v.astype(dt).astype(f32)  # noqa: E731
    bm, bn = o_ref.shape
    nk = c // bk
    chunk = lambda ref, j: ref[:, pl.ds(j * bk, bk)].astype(f32)  # noqa: E731

    if nk == 1:  # the whole row in one load: no K loop (Triton does not pipeline Pallas' loops)
        xs = x_ref[...].astype(f32)
        mean = xs.mean(1)
        d = xs - mean[:, None]
        rstd = jax.lax.rsqrt((d * d).mean(1) + eps)
        y = d * (rstd[:, None] * g_ref[...].astype(f32)[None, :]) + beta_ref[...].astype(f32)[None, :]
        h = y * (1.0 + scale_ref[...].astype(f32)) + shift_ref[...].astype(f32)
        u = r(_dot(h.astype(dt), w_ref[...])) + b_ref[...].astype(f32)[None, :]
        o_ref[...] = (u / (1.0 + jnp.exp(-u))).astype(o_ref.dtype)
        return

    mean = jax.lax.fori_loop(0, nk, lambda j, s: s + chunk(x_ref, j).sum(1), jnp.zeros((bm,), f32)) / c

    def sq(j, s):
        d = chunk(x_ref, j) - mean[:, None]
        return s + (d * d).sum(1)

    rstd = jax.lax.rsqrt(jax.lax.fori_loop(0, nk, sq, jnp.zeros((bm,), f32)) / c + eps)

    def mm(j, acc):
        sl = pl.ds(j * bk, bk)
        # flax LayerNorm: (x - mean) * (rsqrt(var + eps) * scale) + bias, then the modulation
        y = (chunk(x_ref, j) - mean[:, None]) * (rstd[:, None] * g_ref[sl].astype(f32)[None, :])
        y = y + beta_ref[sl].astype(f32)[None, :]
        h = y * (1.0 + chunk(scale_ref, j)) + chunk(shift_ref, j)  # modulate: x * (1 + scale) + shift
        return acc + _dot(h.astype(dt), w_ref[sl, :])

    acc = jax.lax.fori_loop(0, nk, mm, jnp.zeros((bm, bn), f32))
    u = r(acc) + b_ref[...].astype(f32)[None, :]
    o_ref[...] = (u / (1.0 + jnp.exp(-u))).astype(o_ref.dtype)  # jax.nn.silu


def _out_kernel(a_ref, w_ref, b_ref, gate_ref, x_ref, o_ref, *, c, bk):
    dt, f32 = x_ref.dtype, jnp.float32
    r = lambda v: v.astype(dt).astype(f32)  # noqa: E731
    bm, bn = o_ref.shape
    if c == bk:  # one dot over the whole K (no loop)
        acc = _dot(a_ref[...], w_ref[...])
    else:
        acc = jax.lax.fori_loop(
            0,
            c // bk,
            lambda j, s: s + _dot(a_ref[:, pl.ds(j * bk, bk)], w_ref[pl.ds(j * bk, bk), :]),
            jnp.zeros((bm, bn), f32),
        )
    h = r(acc) + b_ref[...].astype(f32)[None, :]
    o_ref[...] = (x_ref[...].astype(f32) + gate_ref[...].astype(f32) * h).astype(o_ref.dtype)


def row_tile(rows: int) -> int | None:
    """The row tile for ``rows`` rows: the largest of 64, 32, 16 that divides it (None: none does;
    Triton's matmuls need at least 16 rows)."""
    return next((bm for bm in (64, 32, 16) if rows % bm == 0), None)


def supported(rows: int, width: int) -> bool:
    """Whether :func:`resblock` takes these shapes (whole row tiles, a power-of-two width >= 16)."""
    return row_tile(rows) is not None and width >= 16 and width & (width - 1) == 0


@functools.partial(jax.jit, static_argnames=("index", "eps", "bn", "bk", "tune"))
def resblock(
    x: Array,
    mods: Array,
    ln_scale: Array,
    ln_bias: Array,
    w1: Array,
    b1: Array,
    w2: Array,
    b2: Array,
    *,
    index: int,
    eps: float = 1e-6,
    bn: int = 16,
    bk: int | None = None,
    tune: tuple[int, int] = (4, 2),
) -> Array:
    """``ResBlock.modulated(x, mods[:, 3c*index : 3c*(index+1)])`` for ``x`` (rows, c) and ``mods``
    (rows, modulation_width), the block's parameters given (``in_ln`` scale / bias, ``mlp_0``,
    ``mlp_2``). Output tiles of ``row_tile(rows)`` x ``bn``, K chunks of ``bk`` (both capped at the
    width; None: the whole width up to 1024, one load and no K loop); ``tune`` = (num_warps,
    num_stages) of both Triton launches. Slower than XLA's six kernels on H100 / H200 (RESULTS runs
    11-13)."""
    rows, c = x.shape
    if not supported(rows, c):
        raise ValueError(f"fused_resblock: x {x.shape}: rows must be a multiple of 16 and the width a power of 2 >= 16")
    if mods.ndim != 2 or mods.shape[0] != rows or mods.shape[1] % c or mods.shape[1] < 3 * c * (index + 1):
        raise ValueError(
            f"fused_resblock: mods {mods.shape} do not hold block {index}'s 3 x {c} columns for {rows} rows"
        )
    bm, bn, bk = row_tile(rows), min(bn, c), min(bk or 1024, c)
    dt = x.dtype
    ln_scale, ln_bias, w1, b1, w2, b2 = (p.astype(dt) for p in (ln_scale, ln_bias, w1, b1, w2, b2))
    mods = mods.astype(dt)
    grid = (rows // bm, c // bn)
    rows_spec = pl.BlockSpec((bm, c), lambda i, j: (i, 0))
    mod_spec = lambda k: pl.BlockSpec((bm, c), lambda i, j: (i, 3 * index + k))  # noqa: E731
    col_w = pl.BlockSpec((c, bn), lambda i, j: (0, j))
    col_b = pl.BlockSpec((bn,), lambda i, j: (j,))
    vec = pl.BlockSpec((c,), lambda i, j: (0,))
    tile = pl.BlockSpec((bm, bn), lambda i, j: (i, j))
    gate_tile = pl.BlockSpec((bm, bn), lambda i, j: (i, (3 * index + 2) * (c // bn) + j))
    common = dict(grid=grid, **launch_kwargs(*tune))
    a = pl.pallas_call(
        functools.partial(_in_kernel, c=c, bk=bk, eps=eps),
        in_specs=[rows_spec, vec, vec, mod_spec(0), mod_spec(1), col_w, col_b],
        out_specs=tile,
        out_shape=jax.ShapeDtypeStruct((rows, c), dt),
        name="uva_resblock_in",
        **common,
    )(x, ln_scale, ln_bias, mods, mods, w1, b1)
    return pl.pallas_call(
        functools.partial(_out_kernel, c=c, bk=bk),
        in_specs=[rows_spec, col_w, col_b, gate_tile, tile],
        out_specs=tile,
        out_shape=jax.ShapeDtypeStruct((rows, c), dt),
        name="uva_resblock_out",
        **common,
    )(a, w2, b2, mods, x)


def block_params(block: Any) -> tuple[Array, ...]:
    """A ``diffusion_head.ResBlock``'s parameters in :func:`resblock`'s order (``in_ln`` scale and
    bias, ``mlp_0`` kernel and bias, ``mlp_2`` kernel and bias)."""
    return tuple(
        v[...]
        for v in (
            block.in_ln.scale,
            block.in_ln.bias,
            block.mlp_0.kernel,
            block.mlp_0.bias,
            block.mlp_2.kernel,
            block.mlp_2.bias,
        )
    )
