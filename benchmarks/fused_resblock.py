"""The diffusion head's residual blocks in a sampling-style loop: XLA's six kernels per block against
the two Pallas kernels of ``models.fused_resblock`` (``action_head.fused_blocks``), at several tile
sizes and Triton launch settings.

    python benchmarks/fused_resblock.py [--rows 16,800] [--width 1024 --depth 6] [--steps 100]
        [--sweep grid | "bn,warps,stages[,bk];..."] [--json OUT]

Each row times ``--steps`` applications of the head's ``depth`` blocks in one jitted ``fori_loop``
(each step feeds the next, as the sampling loop does; on a GPU the loop body is one CUDA graph) and
prints the median ms per step, beside the largest difference from XLA's blocks (relative to the
output's largest value). Rows: 16 is the paper policy at B = 1 (16 action rows), 800 at B = 50. Off
GPU the kernels run in Pallas' interpreter: use tiny shapes (``--rows 16 --width 64 --steps 2``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.policy_latency import _timed  # noqa: E402
from uva_jax.models import fused_resblock  # noqa: E402
from uva_jax.models.diffusion_head import SimpleMLPAdaLN  # noqa: E402

GRID = "16,4,2,1024;16,2,2,1024;32,4,2,1024;64,4,2,1024;16,4,2,512;32,4,2,256;64,4,2,128;16,4,3,128"


def _net(width: int, depth: int, dtype) -> SimpleMLPAdaLN:
    net = SimpleMLPAdaLN(8, width, width, depth, rngs=nnx.Rngs(0))
    leaves, tdef = jax.tree.flatten(nnx.state(net))
    keys = jax.random.split(jax.random.key(1), len(leaves))
    new = [(0.05 * jax.random.normal(k, v.shape)).astype(dtype) for k, v in zip(keys, leaves, strict=True)]
    nnx.update(net, jax.tree.unflatten(tdef, new))
    return net


def _loop(net: SimpleMLPAdaLN, steps: int, setting: tuple[int, ...] | None):
    graphdef, state = nnx.split(net)

    @jax.jit
    def run(state, x, mods):
        m = nnx.merge(graphdef, state)

        def blocks(x):
            for i, b in enumerate(m.res_blocks):
                if setting is None:
                    x = b.modulated(x, mods[:, 3 * x.shape[1] * i : 3 * x.shape[1] * (i + 1)])
                else:
                    bn, warps, stages, bk = (*setting, 128)[:4]
                    p = fused_resblock.block_params(b)
                    x = fused_resblock.resblock(x, mods, *p, index=i, bn=bn, bk=bk, tune=(warps, stages))
            return x

        return jax.lax.fori_loop(0, steps, lambda _, x: blocks(x), x)

    return lambda x, mods: run(state, x, mods)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rows", default="16,800")
    p.add_argument("--width", type=int, default=1024)
    p.add_argument("--depth", type=int, default=6)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--dtype", default="bf16", choices=["bf16", "fp32"])
    p.add_argument("--reps", type=int, default=20)
    p.add_argument(
        "--sweep", default="grid", help="'bn,warps,stages[,bk]' settings (bk: K chunk, default 128), ';'-separated"
    )
    p.add_argument("--json", default=None)
    a = p.parse_args()
    dt = jnp.bfloat16 if a.dtype == "bf16" else jnp.float32
    settings = [tuple(int(v) for v in s.split(",")) for s in (GRID if a.sweep == "grid" else a.sweep).split(";")]
    dev = jax.devices()[0]
    label = f"{dev.device_kind} ({jax.default_backend()})"
    print(f"device: {label}, jax {jax.__version__}, width {a.width}, depth {a.depth}, {a.steps} steps, {a.dtype}")
    net = _net(a.width, a.depth, dt)
    rows_out = []
    for rows in (int(r) for r in a.rows.split(",")):
        x = jax.random.normal(jax.random.key(2), (rows, a.width)).astype(dt)
        mods = (0.1 * jax.random.normal(jax.random.key(3), (rows, net.modulation_width))).astype(dt)
        ref_fn = _loop(net, a.steps, None)
        ref = np.asarray(ref_fn(x, mods), np.float32)
        base = _timed(ref_fn, (x, mods), a.reps)
        rows_out.append({"rows": rows, "what": "xla", "ms_per_step": base["median_ms"] / a.steps, **base})
        for s in settings if fused_resblock.supported(rows, a.width) else []:
            fn = _loop(net, a.steps, s)
            try:
                err = float(np.abs(np.asarray(fn(x, mods), np.float32) - ref).max() / max(1e-9, np.abs(ref).max()))
                t = _timed(fn, (x, mods), a.reps)
            except Exception as e:  # a setting Triton rejects: say so, keep sweeping
                print(f"  rows {rows} bn,warps,stages {s}: failed: {type(e).__name__}: {str(e)[:200]}")
                continue
            rows_out.append({"rows": rows, "what": "fused", "setting": list(s), "max_rel_err": err,
                             "ms_per_step": t["median_ms"] / a.steps, **t})  # fmt: skip
    print(f"{'rows':>6}  {'path':<30}{'ms/step':>9}{'x XLA':>7}{'max rel err':>13}")
    for r in rows_out:
        xla = next(q for q in rows_out if q["rows"] == r["rows"] and q["what"] == "xla")["ms_per_step"]
        what = "xla" if r["what"] == "xla" else "fused bn,warps,stages,bk=" + ",".join(map(str, r["setting"]))
        err = f"{r['max_rel_err']:.1e}" if "max_rel_err" in r else "-"
        print(f"{r['rows']:>6}  {what:<30}{r['ms_per_step']:>9.4f}{xla / r['ms_per_step']:>7.2f}{err:>13}")
    print(f"card: {label}")
    if a.json:
        Path(a.json).write_text(
            json.dumps({"device": label, "jax": jax.__version__, "args": vars(a), "rows": rows_out}, indent=1)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
