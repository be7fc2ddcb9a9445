"""Can cuDNN's flash attention carry the trunk's attention dropout? A probe on a GPU.

    python benchmarks/cudnn_dropout.py [--batch 32 --seq 1024 --heads 12 --dim 64 --rate 0.1] [--json OUT]

JAX's cuDNN fused attention takes a dropout rate and a *static* integer seed
(``jax._src.cudnn.fused_attention_stablehlo.dot_product_attention``; private API). The official
semantics need a fresh mask every step, the same mask in the forward and backward pass, and
(for exact resumes) masks that follow the step's key. This checks, on the trunk's training shape:

* ``calls_differ``: two calls of one jitted program on the same inputs give different outputs
  (the mask changes between executions even inside XLA's CUDA graphs);
* ``in_call_mask_spread``: whether two attention calls inside one program (on v and v + 1) use
  different masks: 0 to rounding means the same mask (``..._seeds_42_43``: the second call with
  another static seed);
* ``fwd_bwd_rel_err``: ``<out, g>`` against ``<v, dL/dv>``. The output is linear in v, ``out = A v``
  with A the dropped, rescaled probabilities, so the two agree (to rounding) only if the backward
  pass uses the forward's mask. The Pallas kernel (``trunk.attention=pallas``) and cuDNN without
  dropout are printed beside it as the reference;
* ``kept``: the mean of ``out`` for v = 1 (1.0 in expectation for any rate);
* the median ms of forward + backward for the three kernels.

Off a GPU it prints that and exits (cuDNN only).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.flash_attention import add_shape_args  # noqa: E402
from benchmarks.policy_latency import _timed  # noqa: E402
from uva_jax.models import flash_attention as fa  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_shape_args(p)
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--json", default=None)
    a = p.parse_args()
    if jax.default_backend() != "gpu":
        print(f"cudnn_dropout: needs a GPU (backend {jax.default_backend()}); nothing measured")
        return 0
    from jax._src.cudnn.fused_attention_stablehlo import dot_product_attention as cudnn_attention

    dt = jnp.bfloat16
    shape = (a.batch, a.seq, a.heads, a.dim)
    ks = jax.random.split(jax.random.key(0), 5)
    q, k, v, g = (jax.random.normal(kk, shape, jnp.float32).astype(dt) for kk in ks[:4])
    scale = a.dim**-0.5
    dev = jax.devices()[0]
    label = f"{dev.device_kind} ({jax.default_backend()})"
    print(f"device: {label}, jax {jax.__version__}, shape {shape} bf16, rate {a.rate}")

    def cud(q, k, v, rate=a.rate, seed=42):
        return cudnn_attention(q, k, v, scale=scale, dropout_rate=rate, seed=seed, qkv_layout="BTNH")

    def pallas(q, k, v):
        return fa.flash_attention(q, k, v, ks[4], rate=a.rate)

    out: dict = {"device": label, "jax": jax.__version__, "shape": list(shape), "rate": a.rate}
    f = jax.jit(cud)
    o1 = np.asarray(f(q, k, v), np.float32)
    o2 = np.asarray(f(q, k, v), np.float32)
    out["calls_differ"] = float(np.abs(o1 - o2).max())
    # two calls in one program on different inputs (identical ones XLA would merge): v and v + 1.
    # With one mask A for both, o(v + 1) - o(v) = A 1 is the same in every channel of a head.
    spreads = (("in_call_mask_spread", a.rate, 42), ("in_call_mask_spread_seeds_42_43", a.rate, 43))
    for name, rate, seed2 in (*spreads, ("in_call_mask_spread_no_dropout", 0.0, 42)):
        both = jax.jit(lambda q, k, v, rate=rate, s2=seed2: (cud(q, k, v, rate), cud(q, k, v + 1, rate, s2)))
        b1, b2 = (np.asarray(x, np.float32) for x in both(q, k, v))
        d = b2 - b1
        out[name] = float(np.abs(d - d[..., :1]).max())  # rounding alone (no dropout): the same mask
    ones = jnp.ones_like(v)
    out["kept"] = float(np.asarray(jax.jit(cud)(q, k, ones), np.float32).mean())

    def consistency(fn) -> float:
        def lin(v):
            o = fn(q, k, v)
            return jnp.sum(o.astype(jnp.float32) * g.astype(jnp.float32)), o

        (s, _), dv = jax.jit(jax.value_and_grad(lin, has_aux=True))(v)
        ref = jnp.sum(v.astype(jnp.float32) * dv.astype(jnp.float32))
        return float(abs(s - ref) / max(1e-9, abs(float(ref))))

    out["fwd_bwd_rel_err"] = {
        "cudnn_dropout": consistency(cud),
        "cudnn_no_dropout": consistency(lambda q, k, v: cud(q, k, v, 0.0)),
        "pallas_dropout": consistency(pallas),
    }
    timings = {}
    for name, fn in (
        ("cudnn_dropout", cud),
        ("cudnn_no_dropout", lambda q, k, v: cud(q, k, v, 0.0)),
        ("pallas_dropout", pallas),
    )[: 3 if a.reps else 0]:
        step = jax.jit(jax.grad(lambda q, k, v, fn=fn: jnp.sum(fn(q, k, v).astype(jnp.float32) * g), argnums=(0, 1, 2)))
        timings[name] = _timed(step, (q, k, v), a.reps)["median_ms"]
    out["fwd_bwd_ms"] = timings
    print(json.dumps(out, indent=1))
    print(f"card: {label}")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
