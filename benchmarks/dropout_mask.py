"""One dropout of the trunk's activations (rate 0.1, bf16), jitted, per ``trunk.dropout_rng``:
threefry (JAX's default), rbg (XLA's RngBitGenerator) and hash (``uva_jax.models.hash_prng``).

    python benchmarks/dropout_mask.py [--shapes 32x1024x3072,32x1024x768] [--reps 20] [--json OUT]

The shapes default to the paper train step's MLP hidden and block outputs at B = 32. Prints median
/ min ms per mask and the device it ran on.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from uva_jax.models.hash_prng import hash_key  # noqa: E402
from uva_jax.models.layers import dropout  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shapes", default="32x1024x3072,32x1024x768")
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    base = jax.random.key(0)
    keys = {
        "threefry": base,
        "rbg": jax.random.wrap_key_data(jax.random.bits(base, (4,), jnp.uint32), impl="rbg"),
        "hash": hash_key(base),
    }
    dev = jax.devices()[0]
    out: dict = {"device": dev.device_kind, "jax": jax.__version__, "rows": []}
    print(f"device: {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    print(f"{'shape':<18}{'rng':<10}{'median ms':>10}{'min ms':>9}")
    for spec in a.shapes.split(","):
        shape = tuple(int(s) for s in spec.split("x"))
        x = jnp.ones(shape, jnp.bfloat16)
        for name, k in keys.items():
            f = jax.jit(lambda k, x: dropout(x, 0.1, k))
            f(k, x).block_until_ready()
            ts = []
            for _ in range(a.reps):
                t0 = time.perf_counter()
                f(k, x).block_until_ready()
                ts.append((time.perf_counter() - t0) * 1e3)
            row = {"shape": list(shape), "rng": name, "median_ms": float(np.median(ts)), "min_ms": float(min(ts))}
            out["rows"].append(row)
            print(f"{spec:<18}{name:<10}{row['median_ms']:>10.3f}{row['min_ms']:>9.3f}", flush=True)
            if a.json:
                Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
