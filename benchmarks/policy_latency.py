"""Serving latency of the UVA policy (random weights) on the local device.

    python benchmarks/policy_latency.py [--configs small,paper] [--dtypes fp32,bf16] [--batches 1,56]
        [--steps 16,100] [--iters 1,8] [--reps 20] [--json OUT] [--profile DIR]

Rows, per config (``configs/uva_pusht.py:<variant>``) and dtype (``model.compute_dtype`` and
``model.vae_dtype``):

* ``policy``: ``Policy.infer`` wall time (host uint8 history in -> env-unit actions on the host:
  frame selection, transfer, VAE encode, trunk, the action-diffusion loop, unnormalise), per batch
  size and action-diffusion step count. B=56 is the official PushT eval batch.
* ``streaming``: ``StreamingPolicy.infer`` per policy call in steady state (``n_action_steps`` env
  steps pushed between calls; for PushT 2 of the 4 history frames are new per call and encoded).
* ``video``: ``UVA.generate_video`` (+ VAE decode of the future frames) at ``--video-batch`` for
  ``--iters`` MAR iterations, with the config's video-diffusion steps.

Median / p90 / min ms over ``--reps`` timed calls after ``--warmup`` untimed ones (the first call
compiles; its compile time is reported). ``--profile DIR`` writes a jax.profiler trace of a few
policy calls (first config and dtype, B=1) and prints
where the device time goes (``benchmarks/kernel_profile.py``). CPU smoke run: ``--configs tiny --reps 2``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
for _p in (str(ROOT), str(ROOT / "benchmarks")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

import kernel_profile  # noqa: E402  (benchmarks/kernel_profile.py)

from uva_jax.configs_io import load_config, model_config  # noqa: E402
from uva_jax.data.transforms import MinMaxNormalizer  # noqa: E402
from uva_jax.models.uva import UVA  # noqa: E402
from uva_jax.serving.policy import (  # noqa: E402
    Policy,
    StreamingPolicy,
    enable_compilation_cache,
    window_from_config,
)
from uva_jax.training.metrics import peak_flops, roofline_ms, step_flops  # noqa: E402

DTYPES = {"fp32": "float32", "bf16": "bfloat16"}


def stats(ts: list[float]) -> dict[str, float]:
    return {
        "median_ms": statistics.median(ts),
        "p90_ms": float(np.percentile(ts, 90)),
        "min_ms": min(ts),
    }


def host_init(model: UVA, seed: int = 0):
    """Random params initialised eagerly on the host CPU (a jitted init of the paper model compiles
    for minutes on a GPU), then placed on the default device."""
    try:
        cpu = jax.local_devices(backend="cpu")[0]
    except RuntimeError:
        cpu = None
    if cpu is None:
        return jax.jit(model.init)(jax.random.key(seed))
    with jax.default_device(cpu):
        host = jax.device_get(model.init(jax.device_put(jax.random.key(seed), cpu)))
    return jax.device_put(host, jax.devices()[0])


def param_shapes(model: UVA):
    """The (shape, dtype) tree of ``model``'s params, without initialising them (variants that keep
    it can share one set of params)."""
    return jax.tree_util.tree_map(lambda a: (a.shape, a.dtype), jax.eval_shape(model.init, jax.random.key(0)))


def device_label() -> tuple[str, str]:
    """(label, device kind) of the first local device, e.g. ("gpu NVIDIA H100 80GB HBM3", kind)."""
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", "")
    return (dev.platform if kind in ("", dev.platform) else f"{dev.platform} {kind}"), kind


def time_policy(pol: Policy, obs: dict, reps: int, warmup: int) -> dict:
    first = pol.infer(obs, key=0)["timing"]
    for i in range(warmup):
        pol.infer(obs, key=i)
    ts = [pol.infer(obs, key=i)["timing"]["infer_ms"] for i in range(reps)]
    return {**stats(ts), "compile_s": first.get("compile_ms", 0.0) / 1e3}


def time_streaming(
    pol: Policy, b: int, n_action_steps: int, reps: int, warmup: int, profile_dir: str | None = None
) -> dict:
    lay = pol.layout
    rng = np.random.default_rng(0)
    pool = rng.integers(0, 256, (32, b, lay.image_size, lay.image_size, 3), dtype=np.uint8)
    sp = StreamingPolicy(pol)
    sp.push(pool[0])
    t, ts, encoded, compile_s = 1, [], [], 0.0
    warmup = max(warmup, 2)  # call 0 encodes the whole history, call 1 compiles the steady-state encode
    # fill the history first, then time steady-state calls every n_action_steps env steps
    while t < lay.n_obs_steps:
        sp.push(pool[t % len(pool)])
        t += 1
    for c in range(warmup + reps + 1):
        t0 = time.perf_counter()
        out = sp.infer(key=c)
        dt = (time.perf_counter() - t0) * 1e3
        if c == 0:
            compile_s = dt / 1e3
        elif c > warmup:
            ts.append(dt)
            encoded.append(out["timing"]["encoded_frames"])
        for _ in range(n_action_steps):
            sp.push(pool[t % len(pool)])
            t += 1
    out = {**stats(ts), "compile_s": compile_s, "encoded_frames": statistics.mode(encoded) if encoded else 0}
    if profile_dir:  # the same steady-state calls, traced (the pushes between them included)
        state = {"t": t, "c": warmup + reps + 1}

        def call() -> None:
            sp.infer(key=state["c"])
            state["c"] += 1
            for _ in range(n_action_steps):
                sp.push(pool[state["t"] % len(pool)])
                state["t"] += 1

        summary = kernel_profile.profile_calls(call, 3, profile_dir)
        if summary:
            out["profile"] = summary
            print("  profile (streaming, per call):", file=sys.stderr)
            print(kernel_profile.format_summary(summary), file=sys.stderr)
    return out


def time_video(model: UVA, params, obs: dict, iters: int, reps: int, warmup: int) -> dict:
    fn = jax.jit(functools.partial(model.generate_video, num_iters=iters, decode=True))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(params, obs, jax.random.key(0)))
    compile_s = time.perf_counter() - t0
    for i in range(warmup):
        jax.block_until_ready(fn(params, obs, jax.random.key(i)))
    ts = []
    for i in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(params, obs, jax.random.key(i)))
        ts.append((time.perf_counter() - t0) * 1e3)
    return {**stats(ts), "compile_s": compile_s}


def _timed(fn, args, reps: int) -> dict:
    jax.block_until_ready(fn(*args))  # compile
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append((time.perf_counter() - t0) * 1e3)
    return stats(ts)


def breakdown(model: UVA, params, b: int, steps_list: list[int], reps: int) -> list[dict]:
    """Where a policy call's time goes, each part its own jitted program on device-resident
    inputs (no host transfer) and params in the compute dtypes (as a ``Policy`` holds them): VAE
    encode of the history, the trunk pass, the action head's aggregation, the diffusion loop at
    each step count, and one denoiser evaluation."""
    import jax.numpy as jnp

    cfg = model.config
    params = jax.jit(model.compute_params)(params)  # as a Policy holds them (cast once)
    s = cfg.image_size
    frames = jnp.asarray(np.random.default_rng(1).integers(0, 256, (b, cfg.n_history, s, s, 3), np.uint8))
    key = jax.random.key(0)
    encode = jax.jit(lambda p, f, k: model._history_tokens(p, {"history_frames": f}, k))
    hist = encode(params, frames, key)

    def trunk(p, h):
        net = model._net(p)
        fut = jnp.zeros((h.shape[0], cfg.n_future) + h.shape[2:], h.dtype)
        return net.trunk(model._trunk_inputs({}, fut, h, future_keep=False, history_real=True))

    trunk_j = jax.jit(trunk)
    z = trunk_j(params, hist)
    agg = jax.jit(lambda p, zz: model._net(p).action_head.agg(zz).reshape(b * cfg.n_actions, -1))
    cond = agg(params, z)

    def one_eval(p, c):
        net = model._net(p).action_head.net
        x = jnp.zeros((c.shape[0], net.in_channels), jnp.float32)
        return model._head_fn(net, c)(x, jnp.zeros((c.shape[0],), jnp.int32))

    head_j = jax.jit(one_eval)
    vae = params["vae"]
    weights = {  # the params each part reads, in its compute dtype
        "vae_encode": ({"encoder": vae["encoder"], "quant_conv": vae["quant_conv"]}, cfg.vae_dtype),
        "trunk": (params["trunk"], cfg.compute_dtype),
        "action_agg": (params["action_head"]["agg"], cfg.compute_dtype),
        "head_eval_x1": (params["action_head"]["net"], cfg.compute_dtype),
    }
    rows = [
        {"part": "vae_encode", **_timed(encode, (params, frames, key), reps), **_cost(encode, (params, frames, key))},
        {"part": "trunk", **_timed(trunk_j, (params, hist), reps), **_cost(trunk_j, (params, hist))},
        {"part": "action_agg", **_timed(agg, (params, z), reps), **_cost(agg, (params, z))},
        {"part": "head_eval_x1", **_timed(head_j, (params, cond), reps), **_cost(head_j, (params, cond))},
    ]
    for r in rows:
        tree, dt = weights[r["part"]]
        r["weight_mib"] = _nbytes(tree, dt) / 2**20
    head = rows[-1]
    for n in steps_list:
        loop = jax.jit(
            lambda p, zz, k, n=n: model._actions_from_z(model._net(p), zz, None, k, n, None)  # noqa: B023
        )
        # XLA's cost analysis counts a loop body once: the loop's work is n denoiser evaluations
        # (weights read once: the head fits in an H100's 50 MiB L2 in bf16; see weight_mib)
        cost = {"gflop": n * head["gflop"], "weight_mib": head["weight_mib"]}
        rows.append({"part": f"action_loop_{n}", **_timed(loop, (params, z, key), reps), **cost})
    return rows


def on_cpu(tree):
    """Abstract copies of ``tree``'s arrays placed on the host CPU device (shape, dtype, a CPU sharding)."""
    import jax.numpy as jnp

    mesh = jax.sharding.Mesh(np.array(jax.devices("cpu")[:1]), ("d",))
    cpu = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), x.dtype, sharding=cpu), tree)


def _cost(fn, args) -> dict:
    """GFLOPs of a jitted function from XLA's cost analysis of its HLO lowered for the host CPU.

    The arguments are placed on the CPU device, so the lowering's backend is the CPU client even on a
    GPU machine: ``Lowered.cost_analysis`` raises on the CUDA plugin (a PJRT C API backend), which is
    why the floors printed ``nan`` on every GPU run before. The model is traced for the CPU too
    (``layers.lowering_for``): on a GPU machine it would otherwise pick the cuDNN attention, which
    has no CPU lowering (run 7's breakdown stages failed so). The FLOPs then count the attention's
    two matmuls, which a cuDNN custom call would hide from the cost analysis."""
    from uva_jax.models.layers import lowering_for

    with lowering_for("cpu"):  # the CPU has no cuDNN attention: trace the kernel choices for it
        flops = step_flops(fn.trace(*on_cpu(args)).lower())
    return {"gflop": flops / 1e9 if flops is not None else float("nan")}


def policy_floor(
    model: UVA, b: int, steps_list: list[int], card: str, parts_out: dict | None = None
) -> dict[int, float]:
    """Roofline floor (ms) of a whole policy call at batch ``b`` per action-step count on ``card``:
    the VAE encode of the model's history frames, the trunk pass, the aggregation and ``steps``
    denoiser evaluations, each at ``max(FLOPs / dense bf16 peak, its weights once / HBM bandwidth)``
    (FLOPs from the CPU-lowered HLO of abstract inputs: nothing is run). Launch latency, host work
    and activations are not in it, so it is a lower bound. {} for a card of unknown peak.
    ``parts_out`` (a dict) receives each part's GFLOPs."""
    import jax.numpy as jnp

    cfg = model.config
    params = jax.eval_shape(model.compute_params, model.abstract_params())
    s = cfg.image_size
    frames = jax.ShapeDtypeStruct((b, cfg.n_history, s, s, 3), jnp.uint8)
    key = jax.random.key(0)
    encode = jax.jit(lambda p, f, k: model._history_tokens(p, {"history_frames": f}, k))
    hist = jax.eval_shape(encode, params, frames, key)

    def trunk(p, h):
        fut = jnp.zeros((h.shape[0], cfg.n_future) + h.shape[2:], h.dtype)
        return model._net(p).trunk(model._trunk_inputs({}, fut, h, future_keep=False, history_real=True))

    trunk_j = jax.jit(trunk)
    z = jax.eval_shape(trunk_j, params, hist)
    agg = jax.jit(lambda p, zz: model._net(p).action_head.agg(zz).reshape(b * cfg.n_actions, -1))
    cond = jax.eval_shape(agg, params, z)

    def one_eval(p, c):
        net = model._net(p).action_head.net
        x = jnp.zeros((c.shape[0], net.in_channels), jnp.float32)
        return model._head_fn(net, c)(x, jnp.zeros((c.shape[0],), jnp.int32))

    vae = params["vae"]
    parts = [
        (encode, (params, frames, key), {"encoder": vae["encoder"], "quant_conv": vae["quant_conv"]}, cfg.vae_dtype),
        (trunk_j, (params, hist), params["trunk"], cfg.compute_dtype),
        (agg, (params, z), params["action_head"]["agg"], cfg.compute_dtype),
    ]
    fixed = 0.0
    for name, (fn, args, tree, dt) in zip(("vae_encode", "trunk", "action_agg"), parts, strict=True):
        gflop = _cost(fn, args)["gflop"]
        if parts_out is not None:
            parts_out[name] = gflop
        f = roofline_ms(gflop * 1e9, _nbytes(tree, dt), card)
        if f is None:
            return {}
        fixed += f
    head_gflop = _cost(jax.jit(one_eval), (params, cond))["gflop"]
    if parts_out is not None:
        parts_out["head_eval_x1"] = head_gflop
    head_bytes = _nbytes(params["action_head"]["net"], cfg.compute_dtype)
    return {n: fixed + roofline_ms(n * head_gflop * 1e9, head_bytes, card) for n in steps_list}


def _nbytes(tree, dtype) -> int:
    import jax.numpy as jnp

    item = jnp.dtype(dtype).itemsize
    return sum(
        int(np.prod(x.shape)) * (item if jnp.issubdtype(x.dtype, jnp.floating) else x.dtype.itemsize)
        for x in jax.tree.leaves(tree)
    )


def add_floors(rows: list[dict], card: str) -> None:
    """Each part row's roofline floor on ``card`` (``floor_ms``: FLOPs at the dense bf16 peak or
    its weights read once from HBM, whichever is longer; launch latency and activations not in it)."""
    for r in rows:
        if "gflop" in r and "weight_mib" in r:
            f = roofline_ms(r["gflop"] * 1e9, r["weight_mib"] * 2**20, card)
            if f is not None:
                r["floor_ms"], r["floor_card"] = f, card


def csv(text: str, cast=str) -> list:
    return [cast(x.strip()) for x in text.split(",") if x.strip()]


def print_floors(args) -> int:
    """``--floors-only``: the roofline floors of whole policy calls, nothing timed."""
    card = args.floor_card or "H100"
    print(f"roofline floors on {card} (dense bf16 peak / HBM, weights read once; no launch latency, no activations)")
    print(f"{'config':<7}{'dtype':<6}{'B':>4}{'steps':>7}{'floor ms':>10}  GFLOP: vae_encode / trunk / agg / head x1")
    for variant in csv(args.configs):
        cfg = model_config(load_config(f"{args.config_file}:{variant}", args.set))
        for dname in csv(args.dtypes):
            dtype = DTYPES.get(dname, dname)
            model = UVA(dataclasses.replace(cfg, compute_dtype=dtype, vae_dtype=dtype))
            for b in csv(args.batches, int):
                parts: dict = {}
                fl = policy_floor(model, b, csv(args.steps, int), card, parts)
                g = " / ".join(f"{parts[k]:.1f}" for k in ("vae_encode", "trunk", "action_agg", "head_eval_x1"))
                for steps, ms in fl.items():
                    print(f"{variant:<7}{dname:<6}{b:>4}{steps:>7}{ms:>10.2f}  {g}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", default="small,paper", help="variants of configs/uva_pusht.py (tiny|small|paper)")
    p.add_argument("--config-file", default=str(ROOT / "configs/uva_pusht.py"))
    p.add_argument("--dtypes", default="fp32,bf16")
    p.add_argument("--batches", default="1,56")
    p.add_argument("--steps", default="16,100", help="action-diffusion step counts")
    p.add_argument("--iters", default="1,8", help="video-generation MAR iterations")
    p.add_argument("--video-batch", type=int, default=1)
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--no-streaming", action="store_true")
    p.add_argument("--no-video", action="store_true")
    p.add_argument("--compilation-cache", default=None, help="persistent XLA cache dir (compile_s then shows hits)")
    p.add_argument("--json", default=None, help="write the rows as JSON here")
    p.add_argument("--profile", default=None, help="write a jax.profiler trace of a few policy calls here")
    p.add_argument("--profile-batch", type=int, default=1, help="the batch whose policy call --profile traces")
    p.add_argument("--breakdown", action="store_true", help="time the parts of a policy call separately")
    p.add_argument("--breakdown-batch", type=int, default=1, help="the batch of --breakdown")
    p.add_argument(
        "--floor-card",
        default=None,
        help="card for the breakdown's roofline floors (default: this device if known, else H100)",
    )
    p.add_argument(
        "--floors-only",
        action="store_true",
        help="print the roofline floor of a whole call (and each part's GFLOPs) per config / dtype / batch / steps"
        " from abstract shapes, timing nothing (runs on a CPU)",
    )
    p.add_argument("--set", action="append", default=[], help="config override k=v (repeatable)")
    p.add_argument(
        "--variant",
        action="append",
        default=[],
        help="extra row set per config: comma-separated k=v overrides on top of --set (repeatable; '' = none),"
        " e.g. model.action_head.sample_unroll=0",
    )
    args = p.parse_args(argv)

    if args.floors_only:
        return print_floors(args)
    if args.compilation_cache:
        enable_compilation_cache(args.compilation_cache)
    dev = jax.devices()[0]
    device, kind = device_label()
    rows: list[dict] = []
    rng = np.random.default_rng(0)
    xla_flags = os.environ.get("XLA_FLAGS", "").strip()

    def dump() -> None:  # after every row, so a run cut off at its time limit keeps what it measured
        if args.json:
            head = {"device": device, "jax": jax.__version__, "xla_flags": xla_flags, "reps": args.reps}
            Path(args.json).write_text(json.dumps({**head, "rows": rows}, indent=1))

    profiled = False
    floor_card = args.floor_card or (kind if peak_flops(dev) else "H100")
    floor_cache: dict = {}

    def floors(model: UVA, b: int) -> dict[int, float]:
        k = (id(model), b)
        if k not in floor_cache:
            try:
                floor_cache[k] = policy_floor(model, b, csv(args.steps, int), floor_card)
            except Exception as e:  # noqa: BLE001 - a floor is extra: never lose the timing row
                print(f"  (no roofline floor at B={b}: {type(e).__name__}: {e})", file=sys.stderr)
                floor_cache[k] = {}
        return floor_cache[k]

    overrides = [[kv for kv in v.split(",") if kv] for v in (args.variant or [""])]
    runs = [(c, o) for c in csv(args.configs) for o in overrides]
    params, params_shapes = None, None
    for variant, extra in runs:
        sets = [*args.set, *extra]
        exp = load_config(f"{args.config_file}:{variant}", sets)
        window = window_from_config(exp)
        n_action_steps = window.get("n_action_steps", 8)
        base = UVA(model_config(exp))
        shapes = param_shapes(base)
        if params is None or shapes != params_shapes:  # variants that keep the params' shapes reuse them
            t0 = time.perf_counter()
            params = None  # free the previous config's params before initialising the next
            params, params_shapes = host_init(base), shapes
            print(f"[{variant}] params initialised in {time.perf_counter() - t0:.1f}s", file=sys.stderr)
        cfg = base.config
        norm = {"action": MinMaxNormalizer.from_min_max(np.zeros(cfg.act_dim), np.full(cfg.act_dim, 512.0))}
        for dname in csv(args.dtypes):
            dtype = DTYPES.get(dname, dname)
            # one model object per dtype: the streaming encoder program is shared across step counts
            model = UVA(dataclasses.replace(cfg, compute_dtype=dtype, vae_dtype=dtype))
            common = dict(config=variant, dtype=dname, overrides=",".join(sets) or "-")
            for steps in csv(args.steps, int):
                pol = Policy(model, params, norm, **window, num_steps=steps)
                for b in csv(args.batches, int):
                    s = cfg.image_size
                    obs = {"pixels": rng.integers(0, 256, (b, pol.layout.n_obs_steps, s, s, 3), dtype=np.uint8)}
                    r = time_policy(pol, obs, args.reps, args.warmup)
                    floor = floors(model, b).get(steps)
                    if floor is not None:
                        r = {**r, "floor_ms": floor, "floor_card": floor_card}
                    policy_row = {**common, "what": "policy", "batch": b, "steps": steps, **r}
                    rows.append(policy_row)
                    print(f"  {rows[-1]}", file=sys.stderr)
                    if not args.no_streaming:
                        prof = None
                        if args.profile and not profiled and b == args.profile_batch:
                            prof = args.profile.rstrip("/") + "_streaming"
                        r = time_streaming(pol, b, n_action_steps, args.reps, args.warmup, prof)
                        if floor is not None:  # the same floor (the VAE at full history: an upper floor)
                            r = {**r, "floor_ms": floor, "floor_card": floor_card}
                        rows.append({**common, "what": "streaming", "batch": b, "steps": steps, **r})
                        print(f"  {rows[-1]}", file=sys.stderr)
                    if args.profile and not profiled and b == args.profile_batch:
                        summary = kernel_profile.profile_calls(lambda o=obs, q=pol: q.infer(o, key=0), 3, args.profile)
                        if summary:
                            policy_row["profile"] = summary
                            print(f"  profile ({variant} {dname} B={b}, {steps} steps, per call):", file=sys.stderr)
                            print(kernel_profile.format_summary(summary), file=sys.stderr)
                        profiled = True
                    dump()
                del pol
            if args.breakdown:
                bb = args.breakdown_batch
                parts = breakdown(model, params, bb, csv(args.steps, int), args.reps)
                add_floors(parts, floor_card)
                for r in parts:
                    rows.append({**common, "what": "part:" + r.pop("part"), "batch": bb, "steps": "", **r})
                    print(f"  {rows[-1]}", file=sys.stderr)
                dump()
            if not args.no_video and cfg.predict_video:
                b, s = args.video_batch, cfg.image_size
                obs = {"history_frames": jax.numpy.asarray(rng.integers(0, 256, (b, cfg.n_history, s, s, 3), np.uint8))}
                for iters in csv(args.iters, int):
                    r = time_video(model, params, obs, iters, max(1, args.reps // 2), min(args.warmup, 1))
                    rows.append(
                        {
                            **common,
                            "what": "video",
                            "batch": b,
                            "iters": iters,
                            "steps": cfg.video_head.sample_steps,
                            **r,
                        }
                    )
                    print(f"  {rows[-1]}", file=sys.stderr)
                    dump()

    print(f"device: {device} | jax {jax.__version__} | reps {args.reps} | random weights")
    if xla_flags:
        print(f"XLA_FLAGS: {xla_flags}")
    head = f"{'config':<7}{'dtype':<6}{'what':<19}{'B':>4}{'steps':>7}{'iters':>6}"
    print(
        head + f"{'median ms':>11}{'p90 ms':>9}{'min ms':>9}{'floor ms':>10}{'compile s':>11}{'new fr':>7}  overrides"
    )
    for r in rows:
        fl = f"{r['floor_ms']:.3f}" if "floor_ms" in r else ""
        print(
            f"{r['config']:<7}{r['dtype']:<6}{r['what']:<19}{r['batch']:>4}{r['steps']!s:>7}{r.get('iters', ''):>6}"
            f"{r['median_ms']:>11.2f}{r['p90_ms']:>9.2f}{r['min_ms']:>9.2f}{fl:>10}{r.get('compile_s', 0.0):>11.1f}"
            f"{r.get('encoded_frames', ''):>7}  {r.get('overrides', '-')}"
        )
    if any("floor_ms" in r and not r["what"].startswith("part:") for r in rows):
        print(f"floor ms: roofline of the whole call on {floor_card} (dense bf16 peak / HBM; no launch latency)")
    parts = [r for r in rows if "floor_ms" in r and r["what"].startswith("part:")]
    if parts:
        print(f"\nroofline floors of the B=1 parts on {parts[0]['floor_card']} (not launch latency, not activations):")
        print(f"{'config':<7}{'dtype':<6}{'part':<19}{'GFLOP':>9}{'weights MiB':>13}{'floor ms':>10}{'measured':>10}")
        for r in parts:
            print(
                f"{r['config']:<7}{r['dtype']:<6}{r['what'][5:]:<19}{r['gflop']:>9.2f}{r['weight_mib']:>13.1f}"
                f"{r['floor_ms']:>10.3f}{r['median_ms']:>10.2f}"
            )
    dump()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
