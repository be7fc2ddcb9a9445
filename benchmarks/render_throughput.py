"""Throughput of the pure-JAX PushT renderer and coverage on the local device.

    python benchmarks/render_throughput.py [--sizes 1,256,4096] [--reps 10] [--per-image-goal]

Prints a table of images/s for ``render_batch`` at each batch size (one shared goal pose unless
``--per-image-goal``), coverage evaluations/s, and the device it ran on. Random in-workspace states.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.envs.coverage import coverage_batch
from uva_jax.envs.pusht_geometry import GOAL_POSE
from uva_jax.envs.render import render_batch


def timeit(fn, *args, reps: int) -> float:
    """Median wall time (s) of ``fn(*args)`` after compile + one warm-up call."""
    jax.block_until_ready(fn(*args))
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def random_states(rng: np.random.Generator, b: int) -> tuple[jax.Array, jax.Array]:
    agent = rng.uniform(20, 492, (b, 2)).astype(np.float32)
    block = np.concatenate([rng.uniform(100, 400, (b, 2)), rng.uniform(-np.pi, np.pi, (b, 1))], 1).astype(np.float32)
    return jnp.asarray(agent), jnp.asarray(block)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--sizes", default="1,256,4096", help="comma-separated batch sizes")
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--per-image-goal", action="store_true", help="batch the goal pose too (no goal sharing)")
    p.add_argument("--coverage-batch", type=int, default=65536)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    dev = jax.devices()[0]
    print(f"device: {dev.platform} / {dev.device_kind} (x{jax.device_count()})")
    print(f"{'what':<28}{'batch':>8}{'ms/call':>12}{'per second':>16}")
    for b in [int(s) for s in args.sizes.split(",") if s]:
        agent, block = random_states(rng, b)
        goal = jnp.asarray(GOAL_POSE)
        if args.per_image_goal:
            goal = jnp.broadcast_to(goal, (b, 3))
        t = timeit(render_batch, agent, block, goal, reps=args.reps)
        print(f"{'render_batch (images)':<28}{b:>8}{t * 1e3:>12.2f}{b / t:>16,.0f}")
    b = args.coverage_batch
    _, block = random_states(rng, b)
    t = timeit(coverage_batch, block, jnp.asarray(GOAL_POSE), reps=args.reps)
    print(f"{'coverage (evaluations)':<28}{b:>8}{t * 1e3:>12.2f}{b / t:>16,.0f}")


if __name__ == "__main__":
    main()
