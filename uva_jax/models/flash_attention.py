"""Flash attention with dropout on the attention probabilities, as one Pallas (Triton) kernel each for
the forward pass, dK/dV and dQ (``model.trunk.attention=pallas``).

The official trunk (timm ``Attention``, torch's fused SDPA) applies dropout to the softmax
probabilities inside a fused kernel. JAX's cuDNN attention has no keyed dropout, and the XLA path
materialises the (B, heads, N, N) scores of every block several times per train step. Here the
scores live only in on-chip blocks (FlashAttention-2): the forward pass keeps the row log-sum-exp,
the backward passes recompute the probabilities from it.

The dropout mask is a counter-based hash of (seed, global batch row, head, query, key): the
backward kernels regenerate exactly the forward's mask, a new ``key`` gives a new mask, and the mask
does not depend on the block sizes or on how the batch is sharded (``flash_attention`` runs under
``shard_map`` over the batch axes of the current mesh and offsets the batch index per shard).
``reference_attention`` is the same computation in plain XLA (tests, and the definition).

Semantics (timm / torch SDPA): ``out = dropout(softmax(q k^T / sqrt(d))) v`` with inverted dropout
(kept probabilities scaled by ``1 / (1 - rate)``); each probability is kept with probability
``1 - round(rate * 2**24) / 2**24``. Layout (B, N, heads, head_dim), as the trunk's.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.sharding import PartitionSpec as P

from uva_jax.models.hash_prng import fmix32
from uva_jax.models.pallas_launch import launch_kwargs

Array = jax.Array

_GOLDEN = 0x9E3779B1


def _row_seed(seed: Array, bh: Array) -> Array:
    """The per-(batch row, head) stream: seed (uint32) and bh = b * heads + h (uint32)."""
    return fmix32(seed ^ fmix32(bh * jnp.uint32(_GOLDEN) + jnp.uint32(0x7F4A7C15)))


def _keep(row_seed: Array, rows: Array, cols: Array, n: int, threshold: int) -> Array:
    """Keep mask (..., len(rows), len(cols)) for query indices ``rows`` and key indices ``cols``."""
    x = rows.astype(jnp.uint32)[:, None] * jnp.uint32(n) + cols.astype(jnp.uint32)[None, :]
    h = fmix32(x ^ row_seed)
    return jax.lax.shift_right_logical(h, jnp.uint32(8)).astype(jnp.int32) >= threshold


def _threshold(rate: float) -> int:
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"attention dropout rate must be in [0, 1), got {rate}")
    return int(round(rate * 2**24))


def reference_attention(q: Array, k: Array, v: Array, seed: Array | None, rate: float, b_offset: int = 0) -> Array:
    """The kernel's computation in plain XLA (materialises the scores): same mask, same result."""
    b, n, h, d = q.shape
    s = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) / math.sqrt(d)
    p = jax.nn.softmax(s, axis=-1)
    if seed is not None and rate > 0.0:
        thr = _threshold(rate)
        bh = (jnp.arange(b, dtype=jnp.uint32)[:, None] + jnp.uint32(b_offset)) * jnp.uint32(h) + jnp.arange(
            h, dtype=jnp.uint32
        )
        rs = _row_seed(jnp.asarray(seed, jnp.uint32), bh)  # (b, h)
        idx = jnp.arange(n)
        keep = jax.vmap(jax.vmap(lambda r: _keep(r, idx, idx, n, thr)))(rs)
        p = jnp.where(keep, p / (1.0 - thr / 2**24), 0.0)
    return jnp.einsum("bhqk,bkhd->bqhd", p.astype(v.dtype), v, preferred_element_type=jnp.float32).astype(q.dtype)


# ---- kernels --------------------------------------------------------------------------------------
def _dot(a: Array, b: Array, contract: tuple[int, int]) -> Array:
    return jax.lax.dot_general(a, b, (((contract[0],), (contract[1],)), ((), ())), preferred_element_type=jnp.float32)


def _scores(q, k, cols, n, n_pad, scale):
    s = _dot(q, k, (1, 1)) * scale
    if n_pad != n:
        s = jnp.where(cols[None, :] < n, s, -jnp.inf)
    return s


def _program_stream(meta_ref, heads: int) -> Array:
    """The mask stream of this program's (batch row, head): grid axes 1 and 2; meta = (seed, batch offset)."""
    b, h = pl.program_id(1), pl.program_id(2)
    bh = (b + meta_ref[1]).astype(jnp.uint32) * jnp.uint32(heads) + h.astype(jnp.uint32)
    return _row_seed(meta_ref[0].astype(jnp.uint32), bh)


def _inv_keep(threshold: int) -> float:
    return 1.0 / (1.0 - threshold / 2**24) if threshold > 0 else 1.0


def _fwd_kernel(meta_ref, q_ref, k_ref, v_ref, o_ref, lse_ref, *, n, n_pad, bk, scale, threshold, heads):
    i = pl.program_id(0)
    q = q_ref[...]
    bq, d = q.shape
    rows = i * bq + jnp.arange(bq)
    dropping = threshold > 0
    rs = _program_stream(meta_ref, heads) if dropping else None

    def body(j, carry):
        m, den, acc = carry
        start = j * bk
        k = k_ref[pl.ds(start, bk), :]
        v = v_ref[pl.ds(start, bk), :]
        cols = start + jnp.arange(bk)
        s = _scores(q, k, cols, n, n_pad, scale)
        m_new = jnp.maximum(m, s.max(axis=-1))
        alpha = jnp.exp(m - m_new)
        p = jnp.exp(s - m_new[:, None])
        den = den * alpha + p.sum(axis=-1)
        if dropping:
            p = jnp.where(_keep(rs, rows, cols, n, threshold), p, 0.0)
        acc = acc * alpha[:, None] + _dot(p.astype(v.dtype), v, (1, 0))
        return m_new, den, acc

    init = (jnp.full((bq,), -jnp.inf, jnp.float32), jnp.zeros((bq,), jnp.float32), jnp.zeros((bq, d), jnp.float32))
    m, den, acc = jax.lax.fori_loop(0, n_pad // bk, body, init)
    inv = _inv_keep(threshold)
    o_ref[...] = (acc * (inv / den)[:, None]).astype(o_ref.dtype)
    lse_ref[...] = m + jnp.log(den)


def _probs(q, k, lse, cols, n, n_pad, scale):
    return jnp.exp(_scores(q, k, cols, n, n_pad, scale) - lse[:, None])


def _dkdv_kernel(
    meta_ref, q_ref, k_ref, v_ref, do_ref, lse_ref, delta_ref, dk_ref, dv_ref, *, n, n_pad, bq, scale, threshold, heads
):
    j = pl.program_id(0)
    k = k_ref[...]
    v = v_ref[...]
    bk, d = k.shape
    cols = j * bk + jnp.arange(bk)
    dropping = threshold > 0
    inv = _inv_keep(threshold)
    rs = _program_stream(meta_ref, heads) if dropping else None

    def body(i, carry):
        dk, dv = carry
        start = i * bq
        q = q_ref[pl.ds(start, bq), :]
        do = do_ref[pl.ds(start, bq), :]
        lse = lse_ref[pl.ds(start, bq)]
        delta = delta_ref[pl.ds(start, bq)]
        rows = start + jnp.arange(bq)
        p = _probs(q, k, lse, cols, n, n_pad, scale)
        dpd = _dot(do, v, (1, 1))  # d(dropped probs)
        if dropping:
            keep = _keep(rs, rows, cols, n, threshold)
            pd = jnp.where(keep, p * inv, 0.0)
            dp = jnp.where(keep, dpd * inv, 0.0)
        else:
            pd, dp = p, dpd
        dv = dv + _dot(pd.astype(do.dtype), do, (0, 0))
        ds = p * (dp - delta[:, None])
        dk = dk + _dot(ds.astype(q.dtype), q, (0, 0))
        return dk, dv

    init = (jnp.zeros((bk, d), jnp.float32), jnp.zeros((bk, d), jnp.float32))
    dk, dv = jax.lax.fori_loop(0, n_pad // bq, body, init)
    dk_ref[...] = (dk * scale).astype(dk_ref.dtype)
    dv_ref[...] = dv.astype(dv_ref.dtype)


def _dq_kernel(
    meta_ref, q_ref, k_ref, v_ref, do_ref, lse_ref, delta_ref, dq_ref, *, n, n_pad, bk, scale, threshold, heads
):
    i = pl.program_id(0)
    q = q_ref[...]
    do = do_ref[...]
    lse = lse_ref[...]
    delta = delta_ref[...]
    bq, d = q.shape
    rows = i * bq + jnp.arange(bq)
    dropping = threshold > 0
    inv = _inv_keep(threshold)
    rs = _program_stream(meta_ref, heads) if dropping else None

    def body(j, dq):
        start = j * bk
        k = k_ref[pl.ds(start, bk), :]
        v = v_ref[pl.ds(start, bk), :]
        cols = start + jnp.arange(bk)
        p = _probs(q, k, lse, cols, n, n_pad, scale)
        dp = _dot(do, v, (1, 1))
        if dropping:
            dp = jnp.where(_keep(rs, rows, cols, n, threshold), dp * inv, 0.0)
        ds = p * (dp - delta[:, None])
        return dq + _dot(ds.astype(k.dtype), k, (1, 0))

    dq = jax.lax.fori_loop(0, n_pad // bk, body, jnp.zeros((bq, d), jnp.float32))
    dq_ref[...] = (dq * scale).astype(dq_ref.dtype)


# ---- pallas_call wrappers ---------------------------------------------------------------------------
def _seq_spec(block: int, d: int) -> pl.BlockSpec:  # (B, N, H, d), one (block, d) tile per program
    return pl.BlockSpec((None, block, None, d), lambda i, b, h: (b, i, h, 0))


def _full_spec(n: int, d: int) -> pl.BlockSpec:  # the whole sequence of one (b, h)
    return pl.BlockSpec((None, n, None, d), lambda i, b, h: (b, 0, h, 0))


def _row_spec(block: int) -> pl.BlockSpec:  # (B, H, N) statistics
    return pl.BlockSpec((None, None, block), lambda i, b, h: (b, h, i))


def _row_full_spec(n: int) -> pl.BlockSpec:
    return pl.BlockSpec((None, None, n), lambda i, b, h: (b, h, 0))


_META = pl.BlockSpec((2,), lambda i, b, h: (0,))


def _call(kernel, grid, in_specs, out_specs, out_shape, name: str, tune: tuple[int, int] = (4, 2)):
    """One of the three kernels on this backend (Triton on GPUs, the interpreter elsewhere);
    ``tune`` = (num_warps, num_stages) of its Triton launch."""
    return pl.pallas_call(
        kernel,
        grid=grid,
        in_specs=in_specs,
        out_specs=out_specs,
        out_shape=out_shape,
        name=name,
        **launch_kwargs(*tune),
    )


def _fwd(meta, q, k, v, *, n, threshold, bq, bk, tune):
    b, n_pad, h, d = q.shape
    kern = functools.partial(
        _fwd_kernel, n=n, n_pad=n_pad, bk=bk, scale=1.0 / math.sqrt(d), threshold=threshold, heads=h
    )
    return _call(
        kern,
        (n_pad // bq, b, h),
        [_META, _seq_spec(bq, d), _full_spec(n_pad, d), _full_spec(n_pad, d)],
        [_seq_spec(bq, d), _row_spec(bq)],
        [jax.ShapeDtypeStruct(q.shape, q.dtype), jax.ShapeDtypeStruct((b, h, n_pad), jnp.float32)],
        "uva_flash_attention_fwd",
        tune[:2],
    )(meta, q, k, v)


def _bwd(meta, q, k, v, o, lse, do, *, n, threshold, bq, bk, tune):
    b, n_pad, h, d = q.shape
    delta = jnp.einsum("bnhd,bnhd->bhn", o.astype(jnp.float32), do.astype(jnp.float32))
    common = dict(n=n, n_pad=n_pad, scale=1.0 / math.sqrt(d), threshold=threshold, heads=h)
    dk, dv = _call(
        functools.partial(_dkdv_kernel, bq=bq, **common),
        (n_pad // bk, b, h),
        [
            _META,
            _full_spec(n_pad, d),
            _seq_spec(bk, d),
            _seq_spec(bk, d),
            _full_spec(n_pad, d),
            _row_full_spec(n_pad),
            _row_full_spec(n_pad),
        ],
        [_seq_spec(bk, d), _seq_spec(bk, d)],
        [jax.ShapeDtypeStruct(k.shape, k.dtype), jax.ShapeDtypeStruct(v.shape, v.dtype)],
        "uva_flash_attention_dkdv",
        tune[2:],
    )(meta, q, k, v, do, lse, delta)
    dq = _call(
        functools.partial(_dq_kernel, bk=bk, **common),
        (n_pad // bq, b, h),
        [
            _META,
            _seq_spec(bq, d),
            _full_spec(n_pad, d),
            _full_spec(n_pad, d),
            _seq_spec(bq, d),
            _row_spec(bq),
            _row_spec(bq),
        ],
        _seq_spec(bq, d),
        jax.ShapeDtypeStruct(q.shape, q.dtype),
        "uva_flash_attention_dq",
        tune[2:],
    )(meta, q, k, v, do, lse, delta)
    return dq, dk, dv


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5, 6, 7, 8))
def _flash(meta, q, k, v, n, threshold, bq, bk, tune):
    return _fwd(meta, q, k, v, n=n, threshold=threshold, bq=bq, bk=bk, tune=tune)[0]


def _flash_fwd(meta, q, k, v, n, threshold, bq, bk, tune):
    o, lse = _fwd(meta, q, k, v, n=n, threshold=threshold, bq=bq, bk=bk, tune=tune)
    return o, (meta, q, k, v, o, lse)


def _flash_bwd(n, threshold, bq, bk, tune, res, do):
    meta, q, k, v, o, lse = res
    dq, dk, dv = _bwd(meta, q, k, v, o, lse, do, n=n, threshold=threshold, bq=bq, bk=bk, tune=tune)
    return np.zeros(meta.shape, jax.dtypes.float0), dq, dk, dv


_flash.defvjp(_flash_fwd, _flash_bwd)


def _local(q, k, v, seed, b_offset, *, rate, block_q, block_k, tune):
    b, n, h, d = q.shape
    blk = max(block_q, block_k)
    if blk % block_q or blk % block_k:
        raise ValueError(f"block sizes must divide each other, got block_q={block_q} block_k={block_k}")
    n_pad = -(-n // blk) * blk
    if n_pad != n:
        pad = ((0, 0), (0, n_pad - n), (0, 0), (0, 0))
        q, k, v = (jnp.pad(x, pad) for x in (q, k, v))
    meta = jnp.stack([jnp.asarray(seed, jnp.uint32).astype(jnp.int32), jnp.asarray(b_offset, jnp.int32)])
    out = _flash(meta, q, k, v, n, _threshold(rate), block_q, block_k, tune)
    return out[:, :n]


def _batch_axes(b: int) -> tuple[str, ...]:
    """Mesh axes the batch is sharded over inside the current ``jax.set_mesh`` (none if unsharded)."""
    mesh = jax.sharding.get_abstract_mesh()
    if mesh is None or mesh.empty or mesh.size == 1:
        return ()
    axes = tuple(a for a in ("data", "fsdp") if a in mesh.axis_names and mesh.shape[a] > 1)
    if not axes or b % math.prod(mesh.shape[a] for a in axes):
        return ()
    return axes


def flash_attention(
    q: Array,
    k: Array,
    v: Array,
    key: Array | None,
    *,
    rate: float,
    block_q: int = 64,
    block_k: int = 64,
    tune: tuple[int, int, int, int] = (4, 2, 4, 2),
) -> Array:
    """softmax(q k^T / sqrt(d)) with probability dropout (``rate``, keyed by ``key``; none if
    ``key`` is None) @ v, layout (B, N, heads, d). Differentiable in q, k, v. Runs the Triton
    kernels on GPUs, the same kernels through Pallas' interpreter elsewhere (slow; for tests).
    ``tune`` = (num_warps, num_stages) of the forward kernel, then of the two backward kernels:
    launch settings only, the values do not depend on them (nor on the block sizes). The defaults
    (blocks 64 x 64, 4 warps, 2 stages) were the fastest forward + backward of
    ``benchmarks/flash_attention.py --sweep grid`` at the trunk's training shape (32 x 1024 x 12 x 64,
    bf16) on an H100: 2.77 ms against 3.15 for the former 128 x 64 (2026-12-24, run 7)."""
    if len(tune) != 4 or any(int(t) < 1 for t in tune):
        raise ValueError(
            f"flash_attention tune must be 4 positive ints (fwd warps, stages, bwd warps, stages), got {tune}"
        )
    if q.shape != k.shape or q.shape != v.shape or q.ndim != 4:
        raise ValueError(
            f"flash_attention needs q, k, v of one shape (B, N, heads, d), got {q.shape} {k.shape} {v.shape}"
        )
    if key is None:
        rate = 0.0
    seed = jnp.zeros((), jnp.uint32) if key is None else jax.random.bits(key, (), jnp.uint32)
    n = q.shape[1]
    bq, bk = (min(block_q, _pow2_at_least(n)), min(block_k, _pow2_at_least(n)))
    local = functools.partial(_local, rate=rate, block_q=bq, block_k=bk, tune=tuple(int(t) for t in tune))
    axes = _batch_axes(q.shape[0])
    if not axes:
        return local(q, k, v, seed, 0)

    def shard(q, k, v, seed):
        idx = 0
        for a in axes:  # row-major over the batch axes, as P(axes) lays the batch out
            idx = idx * jax.lax.axis_size(a) + jax.lax.axis_index(a)
        return local(q, k, v, seed, idx * q.shape[0])

    spec = P(axes)
    return jax.shard_map(shard, in_specs=(spec, spec, spec, P()), out_specs=spec, check_vma=False)(q, k, v, seed)


def _pow2_at_least(n: int) -> int:
    return max(16, 1 << (n - 1).bit_length())
