"""MJX PushT vs gym-pusht 0.1.8: T pose error after contact-rich open-loop pushes, coverage and
image differences, over many episodes.

    python benchmarks/pusht_fidelity.py [--episodes 30] [--steps 60]
"""

from __future__ import annotations

import argparse

import jax

from uva_jax.evaluation.crosscheck import run_crosscheck, summarize


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--seed0", type=int, default=0)
    args = p.parse_args()
    res = run_crosscheck(args.episodes, args.steps, args.seed0)
    dev = jax.devices()[0]
    print(f"device: {dev.platform} | {args.episodes} episodes x {args.steps} steps, gym-pusht seeds {args.seed0}..")
    print(f"{'metric':<34}{'median':>10}{'p90':>10}{'max':>10}")
    s = summarize(res)
    for k in res:
        if f"{k} median" in s:
            print(f"{k:<34}{s[k + ' median']:>10.4f}{s[k + ' p90']:>10.4f}{s[k + ' max']:>10.4f}")


if __name__ == "__main__":
    main()
