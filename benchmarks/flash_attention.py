"""Attention with probability dropout at the trunk's training shape: our Pallas flash kernels
(``trunk.attention=pallas``) against the XLA path of ``trunk.attention=auto`` (scores materialised,
the core rematerialised) and cuDNN flash attention without dropout (``cudnn``), forward + backward.

    python benchmarks/flash_attention.py [--batch 32 --seq 1024 --heads 12 --dim 64 --dtype bf16]

Prints the agreement of the kernels with the XLA definition on the same mask (max |error| of the
output and of dq, dk, dv, relative to the largest value) and a table of median ms per fwd+bwd,
with the device it ran on. Off GPU the kernels run through Pallas' interpreter (use tiny shapes).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.policy_latency import _timed  # noqa: E402
from uva_jax.models import flash_attention as fa  # noqa: E402
from uva_jax.models.layers import _dropout_attention  # noqa: E402


def add_shape_args(p: argparse.ArgumentParser) -> None:
    """The trunk's training attention shape and dropout rate (shared with ``cudnn_dropout.py``)."""
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--seq", type=int, default=1024)
    p.add_argument("--heads", type=int, default=12)
    p.add_argument("--dim", type=int, default=64)
    p.add_argument("--rate", type=float, default=0.1)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_shape_args(p)
    p.add_argument("--dtype", default="bf16", choices=["bf16", "fp32"])
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--blocks", default="64,64", help="block_q,block_k of the kernels")
    p.add_argument("--tune", default="4,2,4,2", help="num_warps,num_stages of the forward, then the backward kernels")
    p.add_argument(
        "--sweep",
        default=None,
        help="time only our kernels, at each 'bq,bk,fwd_warps,fwd_stages,bwd_warps,bwd_stages' of a "
        "';'-separated list ('grid' = a built-in grid around the default), forward alone and forward + backward",
    )
    p.add_argument("--json", default=None)
    a = p.parse_args()
    if a.sweep:
        return sweep(a)
    dt = jnp.bfloat16 if a.dtype == "bf16" else jnp.float32
    bq, bk = (int(x) for x in a.blocks.split(","))
    shape = (a.batch, a.seq, a.heads, a.dim)
    ks = jax.random.split(jax.random.key(0), 5)
    q, k, v = (jax.random.normal(kk, shape, jnp.float32).astype(dt) for kk in ks[:3])
    w = jax.random.normal(ks[3], shape, jnp.float32).astype(dt)
    key = ks[4]
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}, shape {shape} {a.dtype}")

    def loss_of(attn):
        return jax.jit(jax.value_and_grad(lambda q, k, v: (attn(q, k, v).astype(jnp.float32) * w).sum(), (0, 1, 2)))

    tune = tuple(int(x) for x in a.tune.split(","))
    kernel = functools.partial(fa.flash_attention, key=key, rate=a.rate, block_q=bq, block_k=bk, tune=tune)
    seed = jax.random.bits(key, (), jnp.uint32)
    rows: list[dict] = []
    out: dict = {"device": dev.device_kind, "shape": list(shape), "dtype": a.dtype, "rate": a.rate, "rows": rows}
    try:  # agreement on the same mask (fp32 accumulation in both; inputs in the run's dtype)
        got = loss_of(lambda q, k, v: kernel(q, k, v))(q, k, v)
        ref = loss_of(lambda q, k, v: fa.reference_attention(q, k, v, seed, a.rate))(q, k, v)
        errs = {
            name: float(jnp.abs(x.astype(jnp.float32) - y.astype(jnp.float32)).max() / jnp.abs(y).max())
            for name, x, y in zip(("dq", "dk", "dv"), got[1], ref[1], strict=True)
        }
        errs["loss"] = abs(float(got[0]) - float(ref[0])) / max(abs(float(ref[0])), 1e-9)
        out["agreement"] = errs
        print("kernels vs XLA definition (relative max |error|): " + ", ".join(f"{k} {v:.2e}" for k, v in errs.items()))
    except Exception as e:  # a lowering failure is a result too
        out["agreement_error"] = f"{type(e).__name__}: {str(e)[:800]}"
        print("kernels failed:", out["agreement_error"])

    variants = {
        "pallas flash, dropout inside (trunk.attention=pallas)": lambda q, k, v: kernel(q, k, v),
        "XLA, dropout, core rematerialised (auto in training)": lambda q, k, v: jax.checkpoint(
            functools.partial(_dropout_attention, rate=a.rate)
        )(q, k, v, key),
        "cuDNN flash, no attention dropout (cudnn)": lambda q, k, v: jax.nn.dot_product_attention(
            q, k, v, implementation="cudnn" if jax.default_backend() == "gpu" and a.dtype == "bf16" else None
        ),
    }
    flops = 4 * a.batch * a.heads * a.seq * a.seq * a.dim * 3.5  # fwd 2 matmuls + bwd 5 (x2 flop)
    print(f"{'fwd+bwd':<56}{'median ms':>11}{'TFLOP/s':>9}")
    for name, attn in variants.items():
        try:
            ms = _timed(loss_of(attn), (q, k, v), a.reps)["median_ms"]
            rows.append({"name": name, "ms": ms})
            print(f"{name:<56}{ms:>11.2f}{flops / ms / 1e9:>9.1f}")
        except Exception as e:
            rows.append({"name": name, "error": f"{type(e).__name__}: {str(e)[:300]}"})
            print(f"{name:<56}  failed: {type(e).__name__}: {str(e)[:200]}")
        if a.json:
            Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


# around the default (128, 64, warps 4, stages 2): block sizes, warps and pipeline stages one at a time
# and in the pairs FlashAttention-2's Triton tutorial uses on Hopper
GRID = (
    "128,64,4,2,4,2;64,64,4,2,4,2;128,128,4,2,4,2;128,128,8,2,8,2;128,64,8,2,8,2;128,64,4,3,4,3;"
    "128,64,4,4,4,3;64,64,4,3,4,3;128,128,8,3,8,2;64,128,4,3,8,2;128,32,4,3,4,3;64,32,4,3,4,2"
)


def sweep(a) -> int:
    """Our kernels at several launch settings: forward alone and forward + backward, median ms."""
    dt = jnp.bfloat16 if a.dtype == "bf16" else jnp.float32
    shape = (a.batch, a.seq, a.heads, a.dim)
    ks = jax.random.split(jax.random.key(0), 5)
    q, k, v = (jax.random.normal(kk, shape, jnp.float32).astype(dt) for kk in ks[:3])
    w = jax.random.normal(ks[3], shape, jnp.float32).astype(dt)
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}, shape {shape} {a.dtype}")
    rows: list[dict] = []
    out = {"device": dev.device_kind, "shape": list(shape), "dtype": a.dtype, "rate": a.rate, "sweep": rows}
    flops_f = 4 * a.batch * a.heads * a.seq * a.seq * a.dim
    print(f"{'bq,bk,fwd warps/stages,bwd warps/stages':<40}{'fwd ms':>9}{'TFLOP/s':>9}{'fwd+bwd ms':>12}{'TFLOP/s':>9}")
    for spec in (GRID if a.sweep == "grid" else a.sweep).split(";"):
        bq, bk, *tune = (int(x) for x in spec.split(","))
        kern = functools.partial(fa.flash_attention, key=ks[4], rate=a.rate, block_q=bq, block_k=bk, tune=tuple(tune))
        fwd = jax.jit(lambda q, k, v, kern=kern: kern(q, k, v))
        both = jax.jit(
            jax.value_and_grad(lambda q, k, v, kern=kern: (kern(q, k, v).astype(jnp.float32) * w).sum(), (0, 1, 2))
        )
        row: dict = {"blocks": [bq, bk], "tune": tune}
        try:
            row["fwd_ms"] = _timed(fwd, (q, k, v), a.reps)["median_ms"]
            row["fwd_bwd_ms"] = _timed(both, (q, k, v), a.reps)["median_ms"]
            print(
                f"{spec:<40}{row['fwd_ms']:>9.3f}{flops_f / row['fwd_ms'] / 1e9:>9.1f}"
                f"{row['fwd_bwd_ms']:>12.3f}{3.5 * flops_f / row['fwd_bwd_ms'] / 1e9:>9.1f}"
            )
        except Exception as e:  # a launch setting Triton rejects (shared memory) is a row too
            row["error"] = f"{type(e).__name__}: {str(e)[:300]}"
            print(f"{spec:<40}  failed: {row['error'][:150]}")
        rows.append(row)
        if a.json:
            Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
