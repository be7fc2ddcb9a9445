"""Which trunk size fits on which mesh: per-device memory of the compiled UVA train step, from XLA.

    python benchmarks/model_fit.py [--sizes mar_base,mar_large,mar_huge] [--meshes 1x1,8x1,1x8,2x4]
        [--per-device-batch 32] [--remat off,on] [--card-gib 80] [--inputs latents] [--run]

The ``paper`` config (PushT, bf16 compute, fp32 master params + AdamW + EMA) with the official MAR
trunk sizes. Each row lowers and compiles the sharded step for a ``(data, fsdp)`` mesh over the
first D*F local devices, without allocating anything, and reads XLA's memory analysis: per-device
arguments (params, optimizer, EMA, batch), temporaries (activations kept for the backward pass)
and their sum less the donated aliases. ``fits`` compares that with ``--card-gib`` less 10 % for
the runtime. On GPUs these are the real compiler's numbers, and ``--run`` also runs 3 steps of
every row that fits, reporting the measured step time and the device's peak memory; on a CPU
with simulated devices (``XLA_FLAGS=--xla_force_host_platform_device_count=8``) the partitioning
is the same but the CPU compiler's temporaries are not a GPU's (paper trunk, 1x1, 4 samples: 14.9
GiB of temporaries on the CPU, where the GPU step ran 32 samples on an 80 GB card), so read
``fits`` only from a GPU run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from train_step import synthetic_batch  # noqa: E402

from configs.common import MAR_SIZES  # noqa: E402
from uva_jax.configs_io import load_config  # noqa: E402
from uva_jax.training import sharding  # noqa: E402
from uva_jax.training.trainer import Setup  # noqa: E402


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def parse_mesh(text: str) -> tuple[int, int]:
    try:
        d, f = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--meshes: {text!r} is not DATAxFSDP (e.g. 2x4)") from None
    return d, f


def row(size: str, mesh_shape: tuple[int, int], per_device: int, remat: bool, inputs: str, run: bool) -> dict:
    width, enc, dec, heads = MAR_SIZES[size]
    d, f = mesh_shape
    n = d * f
    devices = jax.local_devices()
    if n > len(devices):
        raise SystemExit(f"mesh {d}x{f} needs {n} devices; {len(devices)} are visible")
    cfg = load_config("configs/uva_pusht.py:paper")
    cfg.model.trunk.update(width=width, encoder_depth=enc, decoder_depth=dec, num_heads=heads, remat=remat)
    cfg.model.compute_dtype = "bfloat16"
    cfg.model.vae_dtype = "bfloat16"
    cfg.model.mode_dispatch = "masked"
    cfg.train.batch_size = per_device * n
    t0 = time.perf_counter()
    s = Setup(cfg, sharding.make_mesh(d, f, devices[:n]))
    state = s.abstract_state()
    params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(s.abstract.params))
    host = synthetic_batch(s.model_cfg, cfg.train.batch_size, inputs)
    batch = {k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=s.batch_sharding) for k, v in host.items()}
    with jax.set_mesh(s.mesh):
        compiled = s.jit_step.lower(state, batch).compile()
    compile_s = time.perf_counter() - t0
    m = compiled.memory_analysis()
    gib = 2**30
    out = {
        "size": size,
        "params_m": params / 1e6,
        "mesh": f"{d}x{f}",
        "remat": remat,
        "global_batch": cfg.train.batch_size,
        "args_gib": m.argument_size_in_bytes / gib,
        "temp_gib": m.temp_size_in_bytes / gib,
        "total_gib": (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes - m.alias_size_in_bytes)
        / gib,
        "compile_s": compile_s,
        "platform": devices[0].platform,
    }
    if run:
        live = s.init(jax.random.key(0))
        gb = sharding.global_batch(host, s.mesh)
        with jax.set_mesh(s.mesh):
            for _ in range(2):
                live, met = compiled(live, gb)
            jax.block_until_ready(met["loss"])
            t1 = time.perf_counter()
            live, met = compiled(live, gb)
            jax.block_until_ready(met["loss"])
            out["step_ms"] = (time.perf_counter() - t1) * 1e3
        stats = devices[0].memory_stats() or {}
        if "peak_bytes_in_use" in stats:
            out["peak_gib"] = stats["peak_bytes_in_use"] / gib
        del live
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", default="mar_base,mar_large,mar_huge")
    p.add_argument("--meshes", default="1x1,8x1,1x8,2x4")
    p.add_argument("--per-device-batch", type=int, default=32)
    p.add_argument("--remat", default="off,on")
    p.add_argument("--inputs", default="latents", choices=["latents", "frames"])
    p.add_argument("--card-gib", type=float, default=80.0)
    p.add_argument("--run", action="store_true", help="also run 3 steps of each row that fits (GPUs)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    for s in args.sizes.split(","):
        if s not in MAR_SIZES:
            raise SystemExit(f"--sizes: unknown {s!r} (known: {', '.join(MAR_SIZES)})")
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", "")
    print(f"device: {dev.platform} {kind} x{jax.local_device_count()} | jax {jax.__version__}")
    budget = args.card_gib * 0.9
    rows = []
    hdr = f"{'trunk':>9} {'params M':>9} {'mesh':>5} {'remat':>5} {'args GiB':>9} {'temp GiB':>9} {'total GiB':>10}"
    print(hdr + f" {'fits ' + format(args.card_gib, 'g') + ' GiB':>12} {'step ms':>8} {'compile s':>9}", flush=True)
    for size in args.sizes.split(","):
        for mesh in args.meshes.split(","):
            for remat in [r.strip() == "on" for r in args.remat.split(",")]:
                r = row(size, parse_mesh(mesh), args.per_device_batch, remat, args.inputs, False)
                r["fits"] = r["total_gib"] <= budget
                if args.run and r["fits"]:
                    r = {**row(size, parse_mesh(mesh), args.per_device_batch, remat, args.inputs, True), "fits": True}
                rows.append(r)
                step = f"{r['step_ms']:.1f}" if "step_ms" in r else "-"
                print(
                    f"{size:>9} {r['params_m']:>9.1f} {r['mesh']:>5} {'on' if remat else 'off':>5} "
                    f"{r['args_gib']:>9.2f} {r['temp_gib']:>9.2f} {r['total_gib']:>10.2f} "
                    f"{'yes' if r['fits'] else 'no':>12} {step:>8} {r['compile_s']:>9.1f}",
                    flush=True,
                )
                if args.json:
                    with open(args.json, "w") as fh:
                        json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
