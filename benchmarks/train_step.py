"""Train-step time and samples/s of the jitted, sharded UVA step (all local devices, data
parallel), from frames (VAE encoding in the step) and from latent-cache moments (no encoder).

    python benchmarks/train_step.py [--configs paper,small] [--batch 32] [--steps 10]
        [--dtypes float32,bfloat16] [--inputs frames,latents] [--json OUT]

Random weights and synthetic inputs of the config's shapes; one mode per step drawn as in training
(all five for PushT). MFU = the analytic model FLOPs of a step (``training.metrics.model_flops``:
trunk + both heads, forward + backward, frozen VAE not counted) / step time / the card's dense bf16
peak (989 TFLOP/s for H100/H200), for every dtype. XLA's own count is in the JSON
(``xla_tflops_per_step``): it undercounts the paper step on GPUs (cuBLAS calls).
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
import kernel_profile  # noqa: E402

from uva_jax.configs_io import load_config
from uva_jax.training import sharding
from uva_jax.training.metrics import model_flops, peak_flops, step_flops
from uva_jax.training.trainer import Setup


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def program_memory(compiled) -> float | None:
    """Device memory of one compiled step (GiB, per device): arguments + outputs + temporaries -
    donated aliases, from XLA's memory analysis (per row, unlike the process-wide peak)."""
    try:
        m = compiled.memory_analysis()
        total = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes - m.alias_size_in_bytes
    except Exception:  # not reported by this backend
        return None
    return total / 2**30


def synthetic_batch(model_cfg, b: int, inputs: str, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    h = model_cfg.image_size
    out = {"actions": rng.uniform(-1, 1, (b, model_cfg.n_actions, model_cfg.act_dim)).astype(np.float32)}
    if inputs == "frames":
        out["history_frames"] = rng.integers(0, 256, (b, model_cfg.n_history, h, h, 3), dtype=np.uint8)
        out["future_frames"] = rng.integers(0, 256, (b, model_cfg.n_future, h, h, 3), dtype=np.uint8)
    else:
        g, z = model_cfg.vae.latent_size, model_cfg.vae.z_channels
        for name, t in (("history_moments", model_cfg.n_history), ("future_moments", model_cfg.n_future)):
            mean = rng.normal(size=(b, t, g, g, z)).astype(np.float32) * 4
            out[name] = np.concatenate([mean, np.full_like(mean, -4.0)], -1).astype(np.float16)
    return out


def bench(
    config: str,
    batch: int,
    steps: int,
    dtype: str,
    inputs: str,
    dispatch: str = "switch",
    overrides=(),
    profile_dir: str | None = None,
) -> dict:
    cfg = load_config(f"configs/uva_pusht.py:{config}", list(overrides))
    cfg.model.mode_dispatch = dispatch
    cfg.model.compute_dtype = dtype
    cfg.model.vae_dtype = dtype
    cfg.train.batch_size = batch
    t_start = time.perf_counter()
    s = Setup(cfg)
    gb = sharding.global_batch(synthetic_batch(s.model_cfg, batch, inputs), s.mesh)
    state = jax.block_until_ready(s.init(jax.random.key(0)))
    _log(f"  [{config} {dtype} {inputs}] setup + init {time.perf_counter() - t_start:.1f} s")
    with jax.set_mesh(s.mesh):
        t0 = time.perf_counter()
        lowered = s.jit_step.lower(state, gb)
        _log(f"  [{config} {dtype} {inputs}] traced + lowered {time.perf_counter() - t0:.1f} s")
        compiled = lowered.compile()
        compile_s = time.perf_counter() - t0
        _log(f"  [{config} {dtype} {inputs}] compiled {compile_s:.1f} s")
        flops = step_flops(compiled)
        for _ in range(3):  # warm-up (all mode branches exist in one program)
            state, m = compiled(state, gb)
        jax.block_until_ready(m)
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            state, m = compiled(state, gb)
            jax.block_until_ready(m["loss"])
            times.append(time.perf_counter() - t0)
        profile = None
        if profile_dir:
            holder = [state]

            def one_step():
                holder[0], mm = compiled(holder[0], gb)
                jax.block_until_ready(mm["loss"])

            tag = f"{config}_{dtype}_{inputs}_{len(os.listdir(profile_dir)) if os.path.isdir(profile_dir) else 0}"
            profile = kernel_profile.profile_calls(one_step, 2, os.path.join(profile_dir, tag))
            if profile:
                _log(f"  [{config} {dtype} {inputs}] profile (per step):\n{kernel_profile.format_summary(profile)}")
    med = float(np.median(times))
    mem = program_memory(compiled)
    peak = peak_flops()
    mflops = model_flops(s.model, batch)
    return {
        "config": config,
        "dispatch": dispatch,
        "dtype": dtype,
        "inputs": inputs,
        "batch": batch,
        "step_ms": med * 1e3,
        "p90_ms": float(np.percentile(times, 90)) * 1e3,
        "samples_per_s": batch / med,
        "tflops_per_step": (mflops or 0) / 1e12,
        "xla_tflops_per_step": (flops or 0) / 1e12,
        "mfu": (mflops / med / (peak * s.mesh.size)) if (mflops and peak) else None,
        "compile_s": compile_s,
        "devices": s.mesh.size,
        "program_gib": mem,
        "overrides": list(overrides),
        "profile": profile,
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--configs", default="paper,small")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--dtypes", default="float32,bfloat16")
    p.add_argument("--inputs", default="frames,latents")
    p.add_argument("--dispatch", default="switch", help="mode dispatch(es): switch,masked")
    p.add_argument("--json", default=None)
    p.add_argument("--set", action="append", default=[], help="config override k=v (repeatable)")
    p.add_argument(
        "--variant",
        action="append",
        default=[],
        help="extra row set: comma-separated k=v overrides on top of --set (repeatable; '' = none)",
    )
    p.add_argument("--profile", default=None, help="trace 2 steps per row into DIR and print where time goes")
    args = p.parse_args()
    dev = jax.devices()[0]
    print(f"device: {dev.platform} {getattr(dev, 'device_kind', '')} x{jax.device_count()} | jax {jax.__version__}")
    rows = []
    hdr = f"{'config':<7}{'dispatch':<9}{'dtype':<10}{'inputs':<9}{'B':>4}{'step ms':>10}{'p90 ms':>9}"
    print(hdr + f"{'samples/s':>11}{'TFLOP':>8}{'MFU':>7}{'GiB':>7}{'compile s':>11}  variant")
    variants = [[kv for kv in v.split(",") if kv] for v in (args.variant or [""])]
    combos = [
        (c, d, dt, inp, var)
        for c in args.configs.split(",")
        for var in variants
        for d in args.dispatch.split(",")
        for dt in args.dtypes.split(",")
        for inp in args.inputs.split(",")
    ]
    for c, d, dt, inp, var in combos:
        label = ",".join(var) or "-"
        try:
            r = bench(c, args.batch, args.steps, dt, inp, d, [*args.set, *var], args.profile)
        except Exception as e:  # e.g. out of memory: report it and go on with the other rows
            print(
                f"{c:<7}{d:<9}{dt:<10}{inp:<9}{args.batch:>4}  FAILED ({label}): {type(e).__name__}: {str(e)[:200]}",
                flush=True,
            )
            rows.append(
                {
                    "config": c,
                    "dispatch": d,
                    "dtype": dt,
                    "inputs": inp,
                    "batch": args.batch,
                    "overrides": [*args.set, *var],
                    "error": str(e)[:500],
                }
            )
            continue
        rows.append(r)
        mfu = f"{r['mfu'] * 100:.1f}%" if r["mfu"] else "-"
        gib = f"{r['program_gib']:.1f}" if r["program_gib"] else "-"
        print(
            f"{c:<7}{d:<9}{dt:<10}{inp:<9}{r['batch']:>4}{r['step_ms']:>10.1f}{r['p90_ms']:>9.1f}"
            f"{r['samples_per_s']:>11.1f}{r['tflops_per_step']:>8.2f}{mfu:>7}{gib:>7}{r['compile_s']:>11.1f}  {label}",
            flush=True,
        )
        if args.json:  # after every row, so a run cut off at its time limit keeps what it measured
            os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
            with open(args.json, "w") as f:
                json.dump({"device": getattr(dev, "device_kind", dev.platform), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
