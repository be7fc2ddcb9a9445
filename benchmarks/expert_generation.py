"""Time the vectorised MJX PushT expert generating demonstrations (physics + expert + optional
96x96 rendering, frames brought back to the host), and its success rate.

    python benchmarks/expert_generation.py [--episodes 2000] [--batch 500] [--pixels] [--task pusht|pusht_m]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from uva_jax.envs import samplers
from uva_jax.evaluation.expert_rollouts import expert_rollouts


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=2000)
    p.add_argument("--batch", type=int, default=500)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--pixels", action="store_true")
    p.add_argument("--task", default="pusht", choices=["pusht", "pusht_m"])
    args = p.parse_args()
    dev = jax.devices()[0]
    key = jax.random.key(0)
    init = jax.vmap(samplers.random_state)(jax.random.split(key, args.episodes))
    goals = None
    if args.task == "pusht_m":
        goals = np.asarray(jax.vmap(samplers.sample_goal)(jax.random.split(jax.random.key(1), args.episodes)))
    init = np.asarray(init)
    # compile on the first batch shape (timed separately)
    t0 = time.perf_counter()
    b0 = slice(0, args.batch)
    expert_rollouts(init[b0], key, None if goals is None else goals[b0], steps=args.steps, pixels=args.pixels)
    compile_and_first = time.perf_counter() - t0
    succ, steps_to, n_frames = [], [], 0
    t0 = time.perf_counter()
    for i in range(0, args.episodes, args.batch):
        sl = slice(i, i + args.batch)
        r = expert_rollouts(
            init[sl],
            jax.random.fold_in(key, i),
            None if goals is None else goals[sl],
            steps=args.steps,
            pixels=args.pixels,
        )
        succ.append(r.success)
        steps_to.append(r.steps)
        n_frames += 0 if r.pixels is None else r.pixels.shape[0] * r.pixels.shape[1]
    total = time.perf_counter() - t0
    succ, steps_to = np.concatenate(succ), np.concatenate(steps_to)
    print(f"device: {dev.platform} {getattr(dev, 'device_kind', '')} | jax {jax.__version__} | task {args.task}")
    print(f"episodes {args.episodes} (batch {args.batch}, {args.steps} steps, pixels={args.pixels})")
    print(
        f"first batch incl. compile: {compile_and_first:.1f} s; all episodes: {total:.1f} s "
        f"({args.episodes * args.steps / total:,.0f} env-steps/s, {n_frames:,} frames)"
    )
    print(
        f"success {succ.mean():.3f} ({succ.sum()}/{len(succ)}), median steps to success {np.median(steps_to[succ]):.0f}"
    )


if __name__ == "__main__":
    main()
