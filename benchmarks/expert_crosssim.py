"""The scripted PushT expert in closed loop, gym-pusht 0.1.8 (pymunk) vs MJX, per seed.

    python benchmarks/expert_crosssim.py [--dp-seeds 100000:100100] [--gym-seeds 0:300]
        [--dynamics quasistatic,pymunk] [--json OUT]

Each start state (Diffusion Policy legacy seeds and / or gym-pusht's own sampler) runs 300 steps
with the expert re-planning every step, in gym-pusht (``expert_success.run_episode``) and in MJX
with each ``PushTConfig.dynamics`` (``evaluation.expert_rollouts``). Printed per dynamics:
successes, how many seeds succeed in both simulators alike, how many take the same number of steps,
and the steps gap (median / max) over the seeds both solve; the same over the starts where the
agent's centre is inside the T (``agent_in_T``) and where its disc overlaps the T (``agent_touch``).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import warnings
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent
for _p in (str(ROOT), str(ROOT / "benchmarks")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

import expert_success  # noqa: E402  (benchmarks/expert_success.py)
import physics_flags  # noqa: E402  (benchmarks/physics_flags.py)

from uva_jax.envs import pusht_geometry as geo  # noqa: E402
from uva_jax.envs import samplers  # noqa: E402
from uva_jax.envs.experts import ExpertParams, pusht_expert_act  # noqa: E402
from uva_jax.evaluation.expert_rollouts import expert_rollouts  # noqa: E402


def start_class(states: np.ndarray) -> np.ndarray:
    """Per start state: ``"agent_in_T"`` (the agent's centre inside the T), ``"agent_touch"`` (its
    disc overlaps the T), else ``"clear"``."""
    out = []
    for st in states:
        origin = np.asarray(geo.legacy_origin(st[2:4].astype(np.float32), np.float32(st[4])))
        c, s_ = np.cos(st[4]), np.sin(st[4])
        local = np.array([[c, s_], [-s_, c]]) @ (st[:2] - origin)  # agent in the T's frame
        dist = []
        for box in geo.T_BOXES_LOCAL:
            lo, hi = box.min(0), box.max(0)
            dist.append(np.linalg.norm(np.maximum(0, np.maximum(lo - local, local - hi))))
            if np.all(local >= lo) and np.all(local <= hi):
                dist[-1] = -1.0
        d = min(dist)
        out.append("agent_in_T" if d < 0 else "agent_touch" if d < geo.AGENT_RADIUS else "clear")
    return np.array(out)


def _seeds(text: str) -> list[int]:
    if not text:
        return []
    lo, hi = (int(x) for x in text.split(":"))
    return list(range(lo, hi))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dp-seeds", default="100000:100100", help="START:STOP of DP legacy seeds ('' for none)")
    p.add_argument("--gym-seeds", default="", help="START:STOP of gym-pusht seeds (its own sampler; '' for none)")
    p.add_argument("--dynamics", default="quasistatic,pymunk")
    physics_flags.add(p)
    p.add_argument("--json", default=None, help="per-seed results and the tables as JSON")
    a = p.parse_args(argv)
    physics_flags.apply(a)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    import gym_pusht  # noqa: F401
    import gymnasium as gym

    act = jax.jit(functools.partial(pusht_expert_act, params=ExpertParams()))
    env = gym.make("gym_pusht/PushT-v0", obs_type="state")
    dyns = [d for d in a.dynamics.split(",") if d]
    out: dict = {**physics_flags.describe(dyns), "dynamics": {}, "samplers": {}}
    for sampler, seeds in (("dp_legacy", _seeds(a.dp_seeds)), ("gym_pusht", _seeds(a.gym_seeds))):
        if not seeds:
            continue
        init = samplers.states_for_seeds(seeds, sampler).astype(np.float32)
        cls = start_class(init)
        ref = [
            expert_success.run_episode(env, act, jax.random.key(i), {"options": {"reset_to_state": init[i]}}, None)
            for i in tqdm(range(len(seeds)), desc=f"gym-pusht {sampler}", leave=False)
        ]
        g_ok = np.array([r["success"] for r in ref])
        g_steps = np.array([r["steps"] for r in ref])
        n = len(seeds)
        rec = {"seeds": seeds, "start_class": cls.tolist()}
        rec["gym"] = {"success": g_ok.tolist(), "steps": g_steps.tolist()}
        counts = ", ".join(f"{k} {int((cls == k).sum())}" for k in ("clear", "agent_touch", "agent_in_T"))
        print(f"\n{sampler} seeds {seeds[0]}..{seeds[-1]} ({counts}): gym-pusht {int(g_ok.sum())} / {n}")
        print(
            f"{'MJX dynamics':<14}{'starts':<13}{'success':>11}{'gym-pusht':>11}{'same success':>14}"
            f"{'same steps':>12}{'gap median':>12}{'gap max':>9}"
        )
        for dyn in dyns:
            r = expert_rollouts(init, jax.random.key(0), dynamics=dyn)
            rec[dyn] = {"success": r.success.tolist(), "steps": r.steps.tolist()}
            for sub in ("all", "agent_in_T", "agent_touch"):
                m = np.ones(n, bool) if sub == "all" else cls == sub
                if not m.any():
                    continue
                both = r.success & g_ok & m
                gap = np.abs(r.steps[both] - g_steps[both])
                row = {
                    "n": int(m.sum()),
                    "success": int(r.success[m].sum()),
                    "gym_success": int(g_ok[m].sum()),
                    "same_success": int((r.success == g_ok)[m].sum()),
                    "same_steps": int((gap == 0).sum()),
                    "both": int(both.sum()),
                    "gap_median": float(np.median(gap)) if len(gap) else None,
                    "gap_max": int(gap.max()) if len(gap) else None,
                }
                out["dynamics"].setdefault(dyn, {}).setdefault(sampler, {})[sub] = row
                med = f"{row['gap_median']:.0f}" if len(gap) else "-"
                mx = f"{row['gap_max']}" if len(gap) else "-"
                print(
                    f"{dyn:<14}{sub:<13}{row['success']:>5} / {row['n']:<3}{row['gym_success']:>7} / {row['n']:<3}"
                    f"{row['same_success']:>10}{row['same_steps']:>8} / {row['both']:<3}{med:>10}{mx:>9}"
                )
        out["samplers"][sampler] = rec
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
