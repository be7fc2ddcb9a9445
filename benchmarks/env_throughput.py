"""PushT env-steps/s with 96x96 rendering (MJX physics + JAX renderer) at several batch sizes, next
to gym-pusht 0.1.8's single-env CPU figure measured in the same run.

    python benchmarks/env_throughput.py [--sizes 1,256,4096,16384] [--steps 30] [--no-pixels]
      [--gym-steps 300] [--devices 1,8] [--dynamics quasistatic,pymunk] [--solver 1,2] [--walls plane]
      [--substep-unroll 1,5,10]

``--devices`` splits the envs over that many local devices (a 1-D ``env`` mesh; the sharded MJX
evaluation of the runner does the same): one row per (devices, envs), with the scaling efficiency
against one device at the same envs per device.

One figure = a jitted ``lax.scan`` of ``--steps`` vmapped env steps with random actions near the
block (contact-rich), timed after compilation; gym-pusht runs ``--gym-steps`` steps in a loop.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

from uva_jax.envs import pusht_physics as phys
from uva_jax.envs.pusht import PushTConfig, PushTEnv


def mjx_rate(
    n: int, steps: int, pixels: bool, devices: int = 1, dynamics: str = phys.DEFAULT_DYNAMICS, unroll: int = 1
) -> tuple[float, float]:
    env = PushTEnv(PushTConfig(pixels=pixels, dynamics=dynamics, substep_unroll=unroll))
    devs = jax.local_devices()[:devices]
    if len(devs) < devices:
        raise SystemExit(f"--devices {devices}: only {len(devs)} local devices")
    if n % devices:
        raise SystemExit(f"{n} envs do not split over {devices} devices")
    mesh = jax.make_mesh((devices,), ("env",), axis_types=(jax.sharding.AxisType.Auto,), devices=devs)
    split = jax.sharding.NamedSharding(mesh, jax.P(None, "env"))  # (steps + 1, envs): envs over devices

    def keys_for(key):
        return jax.device_put(jax.random.split(key, n * (steps + 1)).reshape(steps + 1, n), split)

    def run(keys):
        st = jax.vmap(env.reset)(keys[0])

        def body(st, k):
            near = st.obs["state"][:, 2:4]
            a = near + jax.vmap(lambda kk: jax.random.uniform(kk, (2,), minval=-80, maxval=80))(k)
            st = jax.vmap(env.step)(st, a)
            return st, st.obs["pixels"][:, 0, 0, 0] if pixels else st.reward

        return jax.lax.scan(body, st, keys[1:])[1]

    f = jax.jit(run, in_shardings=split, out_shardings=split)
    t0 = time.perf_counter()
    jax.block_until_ready(f(keys_for(jax.random.key(0))))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for r in range(3):
        keys = jax.block_until_ready(keys_for(jax.random.key(r + 1)))
        t0 = time.perf_counter()
        jax.block_until_ready(f(keys))
        best = min(best, time.perf_counter() - t0)
    return n * steps / best, compile_s


def _cv2_fallback() -> str:
    """gym-pusht imports cv2 only to resize its 512x512 render and draw a marker; where OpenCV is
    absent (the GPU image), stand in PIL's bilinear resize so its baseline can still be measured."""
    try:
        import cv2  # noqa: F401

        return "opencv"
    except ImportError:
        import sys
        import types

        from PIL import Image

        mod = types.ModuleType("cv2")
        mod.resize = lambda img, size: np.asarray(Image.fromarray(img).resize(size, Image.BILINEAR))
        mod.drawMarker = lambda *a, **k: None
        mod.MARKER_CROSS = 0
        sys.modules["cv2"] = mod
        return "PIL stand-in for cv2.resize"


def gym_rate(steps: int) -> float:
    print(f"gym-pusht resize: {_cv2_fallback()}")
    import gym_pusht  # noqa: F401
    import gymnasium as gym

    env = gym.make("gym_pusht/PushT-v0", obs_type="pixels_agent_pos", render_mode="rgb_array")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        block = np.array(env.unwrapped.block.position)
        _, _, term, trunc, _ = env.step(block + rng.uniform(-80, 80, 2))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--sizes", default="1,256,4096,16384")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--gym-steps", type=int, default=300)
    p.add_argument("--no-pixels", action="store_true")
    p.add_argument("--devices", default="1", help="comma list of device counts to split the envs over")
    p.add_argument("--dynamics", default=phys.DEFAULT_DYNAMICS, help="comma list (uva_jax.envs.pusht_physics.DYNAMICS)")
    p.add_argument(
        "--solver",
        default=None,
        help="I,L[,P]: MJX Newton iterations, ls_iterations, passes (default: pusht_physics.SOLVER)",
    )
    p.add_argument("--walls", default=None, help=f"wall geometry {phys.WALL_KINDS} (default: pusht_physics.WALLS)")
    p.add_argument(
        "--substep-unroll",
        default="1",
        help="comma list of PushTConfig.substep_unroll values (physics sub-steps per loop iteration, 10 = no loop)",
    )
    p.add_argument("--json", default=None, help="write the rows as JSON here")
    args = p.parse_args()
    dyns = [x for x in args.dynamics.split(",") if x]
    for dyn in dyns:
        if args.solver:
            phys.set_solver(dyn, *phys.parse_solver(args.solver))
        if args.walls:
            phys.set_walls(dyn, args.walls)
    dev = jax.devices()[0]
    label = f"{dev.platform} {getattr(dev, 'device_kind', '')} x{jax.local_device_count()}"
    print(f"device: {label} | jax {jax.__version__}")
    rows: list[dict] = []

    def dump() -> None:
        if args.json:
            head = {"device": label, "jax": jax.__version__, "pixels": not args.no_pixels, "steps": args.steps}
            head |= {"solver": {d: list(phys.SOLVER[d]) for d in dyns}, "walls": {d: phys.WALLS[d] for d in dyns}}
            head |= {"gym_pusht_steps_per_s": gym}
            Path(args.json).write_text(json.dumps({**head, "rows": rows}, indent=1))

    gym = None
    if args.gym_steps:
        try:
            gym = gym_rate(args.gym_steps)
        except ImportError:
            print("gym-pusht not installed: skipping its baseline")
    print("solver (iterations, ls_iterations, passes): " + ", ".join(f"{d} {phys.SOLVER[d]}" for d in dyns))
    print("walls: " + ", ".join(f"{d} {phys.WALLS[d]}" for d in dyns))
    hdr = f"{'dynamics':<12}{'unroll':>6} {'devices':>7} {'envs':>7} {'env-steps/s':>14}"
    print(hdr + f" {'x gym-pusht':>12} {'efficiency':>10} {'compile s':>10}")
    if gym:
        print(f"{'gym-pusht':<12}{'-':>6} {'-':>7} {'gym':>7} {gym:>14,.0f} {1.0:>12.1f} {'-':>10} {'-':>10}")
    for dyn, unroll in [(dy, int(u)) for dy in dyns for u in args.substep_unroll.split(",")]:
        one: dict[int, float] = {}  # envs per device -> 1-device rate
        for d in [int(s) for s in args.devices.split(",")]:
            for n in [int(s) for s in args.sizes.split(",")]:
                if n % d:
                    continue
                rate, comp = mjx_rate(n, args.steps, not args.no_pixels, d, dyn, unroll)
                if d == 1:
                    one[n] = rate
                ratio = f"{rate / gym:.1f}" if gym else "-"
                base = one.get(n // d)
                eff = f"{rate / (d * base):.2f}" if base else "-"
                print(
                    f"{dyn:<12}{unroll:>6} {d:>7} {n:>7} {rate:>14,.0f} {ratio:>12} {eff:>10} {comp:>10.1f}", flush=True
                )
                rows.append({"dynamics": dyn, "devices": d, "envs": n, "env_steps_per_s": rate, "compile_s": comp})
                rows[-1]["substep_unroll"] = unroll
                rows[-1]["x_gym_pusht"] = rate / gym if gym else None
                dump()


if __name__ == "__main__":
    main()
