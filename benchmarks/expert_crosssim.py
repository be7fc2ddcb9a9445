"""The scripted PushT expert in closed loop, gym-pusht 0.1.8 (pymunk) vs MJX, per seed.

    python benchmarks/expert_crosssim.py [--dp-seeds 100000:100100] [--dynamics quasistatic,pymunk]

Each Diffusion Policy legacy test state runs 300 steps with the expert re-planning every step, in
gym-pusht (``expert_success.run_episode``) and in MJX with each ``PushTConfig.dynamics``
(``evaluation.expert_rollouts``). Printed per dynamics: successes, how many seeds succeed in both
simulators alike, how many take the same number of steps, and the steps gap (median / max) over the
seeds both solve.
"""

from __future__ import annotations

import argparse
import functools
import sys
import warnings
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
for _p in (str(ROOT), str(ROOT / "benchmarks")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

import expert_success  # noqa: E402  (benchmarks/expert_success.py)

from uva_jax.envs import samplers  # noqa: E402
from uva_jax.envs.experts import ExpertParams, pusht_expert_act  # noqa: E402
from uva_jax.evaluation.expert_rollouts import expert_rollouts  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dp-seeds", default="100000:100100", help="START:STOP of DP legacy seeds")
    p.add_argument("--dynamics", default="quasistatic,pymunk")
    a = p.parse_args(argv)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    import gym_pusht  # noqa: F401
    import gymnasium as gym

    lo, hi = (int(x) for x in a.dp_seeds.split(":"))
    seeds = list(range(lo, hi))
    init = samplers.states_for_seeds(seeds).astype(np.float32)
    act = jax.jit(functools.partial(pusht_expert_act, params=ExpertParams()))
    env = gym.make("gym_pusht/PushT-v0", obs_type="state")
    ref = [
        expert_success.run_episode(env, act, jax.random.key(i), {"options": {"reset_to_state": init[i]}}, None)
        for i in range(len(seeds))
    ]
    g_ok = np.array([r["success"] for r in ref])
    g_steps = np.array([r["steps"] for r in ref])
    n = len(seeds)
    print(f"DP seeds {lo}..{hi - 1}: gym-pusht {int(g_ok.sum())} / {n}")
    print(f"{'MJX dynamics':<14}{'success':>9}{'same success':>14}{'same steps':>12}{'gap median':>12}{'gap max':>9}")
    for dyn in (d for d in a.dynamics.split(",") if d):
        r = expert_rollouts(init, jax.random.key(0), dynamics=dyn)
        both = r.success & g_ok
        gap = np.abs(r.steps[both] - g_steps[both])
        med = f"{np.median(gap):.0f}" if len(gap) else "-"
        mx = f"{gap.max()}" if len(gap) else "-"
        print(
            f"{dyn:<14}{int(r.success.sum()):>5} / {n:<3}{int((r.success == g_ok).sum()):>12}"
            f"{int((gap == 0).sum()):>8} / {int(both.sum()):<3}{med:>10}{mx:>9}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
