"""One-step T pose errors of MJX PushT against gym-pusht 0.1.8 (pymunk), per case family.

    python benchmarks/pusht_onestep.py [--data data/pymunk_transitions.npz] [--per-family 100] [--json OUT]

Without ``--data`` the transitions are generated first (``data_pipelines.pymunk_transitions``,
``--per-family`` episodes of ``--steps`` env steps per family). Prints, per family, over the steps
with contact: our position / angle error from the observation-level state (T at rest) beside
pymunk's own floor for that state (a fresh pymunk space), the T's motion in contact-free steps it
entered still moving (pymunk) vs ours, the wall-penetration depth difference (wall jams) and the
first-step push out of an overlap (overlaps).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parent.parent
for _p in (str(ROOT), str(ROOT / "benchmarks")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

import physics_flags  # noqa: E402  (benchmarks/physics_flags.py)

from data_pipelines import pymunk_transitions as pt  # noqa: E402
from uva_jax.evaluation.onestep import onestep_errors, open_loop_errors  # noqa: E402


def report(dyn: str, res: dict) -> None:
    print(f"\n[{dyn}] contact steps, from the observation-level state (T at rest): ours vs pymunk's own floor")
    hdr = f"{'family':<12}{'n':>6}{'T moves':>9}{'pos px med':>12}{'p90':>8}{'floor med':>11}{'p90':>8}"
    print(hdr + f"{'ang deg med':>13}{'p90':>7}{'floor med':>11}{'p90':>7}")
    for name, r in res.items():
        print(
            f"{name:<12}{r['n_contact']:>6}{r['move_px']['median']:>9.2f}{r['pos_px']['median']:>12.3f}"
            f"{r['pos_px']['p90']:>8.2f}{r['floor_pos_px']['median']:>11.3f}{r['floor_pos_px']['p90']:>8.2f}"
            f"{r['ang_deg']['median']:>13.3f}{r['ang_deg']['p90']:>7.2f}{r['floor_ang_deg']['median']:>11.3f}"
            f"{r['floor_ang_deg']['p90']:>7.2f}"
        )
    if "pos_px_true_vel" in res["all"]:
        print("\nfrom pymunk's full state (the T's velocity at the step start given too): position error px")
        for name, r in res.items():
            q = r["pos_px_true_vel"]
            print(f"{name:<12}{r['n_contact']:>6}  median {q['median']:.3f}  p90 {q['p90']:.2f}")
    print("\ncontact-free steps entered with the T still moving (pymunk carries its velocity):")
    for name, r in res.items():
        c = r["carried"]
        if c["n"]:
            print(
                f"{name:<12}{c['n']:>6}  pymunk moves {c['true_move_px']['median']:.2f} px median "
                f"(p90 {c['true_move_px']['p90']:.2f}), ours {c['ours_move_px']['median']:.2f} "
                f"(p90 {c['ours_move_px']['p90']:.2f})"
            )
    if "wall_jam" in res:
        r = res["wall_jam"]
        print(
            f"\nwall jams: depth beyond the walls, ours {r['depth_px']['ours']['median']:.2f} / "
            f"{r['depth_px']['ours']['p90']:.2f} px (median / p90), pymunk {r['depth_px']['pymunk']['median']:.2f} / "
            f"{r['depth_px']['pymunk']['p90']:.2f}; |difference| {r['depth_abs_diff_px']['median']:.2f} / "
            f"{r['depth_abs_diff_px']['p90']:.2f}"
        )
    if "overlap" in res:
        f = res["overlap"]["first_push_px"]
        print(
            f"overlaps: first-step push {f['ours']['median']:.2f} / {f['ours']['p90']:.2f} px (ours, median / p90), "
            f"pymunk {f['pymunk']['median']:.2f} / {f['pymunk']['p90']:.2f}"
        )


def solver_budget(d: dict, iterations: list[int]) -> dict:
    """pymunk against itself: the next T pose from the full state with ``iterations`` solver
    iterations vs the recorded one (10), per family over contact steps (position, wall depth)."""
    import numpy as np

    from uva_jax.evaluation.onestep import _q, family_masks, wall_depth

    contact, out = d["contacts"] > 0, {}
    print("\npymunk vs itself, from its full state in a fresh space with N solver iterations (gym-pusht: 10): "
          "px, median / p90")  # fmt: skip
    for it in iterations:
        nxt = pt.replay(d, it, progress=False)
        rows = {}
        for name, fam in family_masks(d):
            m = contact & fam
            r = {"pos_px": _q(np.linalg.norm(nxt[m, :2] - d["next_block"][m, :2], axis=1))}
            if name == "wall_jam":
                r["depth_abs_diff_px"] = _q(np.abs(wall_depth(nxt[m]) - wall_depth(d["next_block"][m])))
            rows[name] = r
            extra = f"  depth {r['depth_abs_diff_px']['median']:.2f} / {r['depth_abs_diff_px']['p90']:.2f}" if (
                "depth_abs_diff_px" in r) else ""  # fmt: skip
            print(f"x{it:<5}{name:<12}{r['pos_px']['median']:8.3f} / {r['pos_px']['p90']:6.2f}{extra}")
        out[str(it)] = rows
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=None, help="transitions from data_pipelines.pymunk_transitions")
    p.add_argument("--per-family", type=int, default=100)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dynamics", default="quasistatic,pymunk", help="comma list (uva_jax.envs.pusht_physics.DYNAMICS)")
    physics_flags.add(p)
    p.add_argument(
        "--pymunk-iterations",
        default="",
        help="comma list: also replay every transition from pymunk's full state with this many solver "
        "iterations (gym-pusht: 10) and print how far pymunk's own answer moves, per family",
    )
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    physics_flags.apply(a)
    if a.data:
        d = pt.load(a.data)
        src = a.data
    else:
        d = pt.generate(a.per_family, a.steps, a.seed)
        d["family_names"] = __import__("numpy").array(pt.FAMILIES)
        src = f"generated: {a.per_family} episodes x {a.steps} steps per family, seed {a.seed}"
    dev = jax.devices()[0]
    print(f"device: {dev.platform} | jax {jax.__version__} | {src} | {len(d['t'])} transitions")
    out = {"source": src, "device": dev.platform, **physics_flags.describe(), "dynamics": {}}
    for dyn in [x for x in a.dynamics.split(",") if x]:
        res = onestep_errors(d, dynamics=dyn)
        report(dyn, res)
        ol = open_loop_errors(d, dynamics=dyn)
        print(f"[{dyn}] open loop from each episode's first state: T position error px, median / p90")
        for name, r in ol.items():
            print(f"{name:<12}" + "".join(f"{k:>5} {q['median']:6.2f} / {q['p90']:6.1f}" for k, q in r.items()))
        out["dynamics"][dyn] = {"one_step": res, "open_loop": ol}
    iters = [int(x) for x in a.pymunk_iterations.split(",") if x]
    if iters:
        out["pymunk_iterations"] = solver_budget(d, iters)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
