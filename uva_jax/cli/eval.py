"""``uva-eval policy --checkpoint DIR --task pusht|pusht_m [--episodes 50 --seed-start 100000]``

Closed-loop evaluation of a trained (or converted) UVA checkpoint with the vectorised runner:
the same seeds for every method (Diffusion Policy's legacy initial-state sampler), mean max-reward
and success rate with 95 % intervals, per-seed JSON and rollout videos of the first k episodes in
``--out``. ``--disturbance background|distractors|goal_color`` changes the rendering (trained on
the normal look); ``--backend gym`` runs gym-pusht 0.1.8 instead of MJX (cross-simulator check).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path


def _policy_cmd(args: argparse.Namespace) -> int:
    import jax
    import numpy as np

    from uva_jax.envs import samplers
    from uva_jax.evaluation.disturbances import render_options
    from uva_jax.evaluation.runner import RunnerConfig, evaluate
    from uva_jax.serving.policy import Policy

    overrides = {}
    if args.num_steps is not None:
        overrides["num_steps"] = args.num_steps
    pol = Policy.from_checkpoint(args.checkpoint, **overrides)
    seeds = list(range(args.seed_start, args.seed_start + args.episodes))
    init = samplers.states_for_seeds(seeds, args.sampler)
    goals = None
    if args.task == "pusht_m":
        keys = jax.random.split(jax.random.key(args.seed_start), args.episodes)
        goals = np.asarray(jax.vmap(samplers.random_goal)(keys))
    if args.backend == "mjx":
        from uva_jax.envs.pusht import make_pusht
        from uva_jax.evaluation.backends import MJXBackend

        backend = MJXBackend(make_pusht(args.task, render=render_options(args.disturbance)))
    else:
        if args.disturbance != "none" or args.task != "pusht":
            raise SystemExit("uva-eval: --backend gym supports only --task pusht without disturbances")
        from uva_jax.evaluation.backends import GymPushTBackend

        backend = GymPushTBackend(args.episodes)
    rc = RunnerConfig(
        n_obs_steps=pol.n_obs_steps,
        n_action_steps=pol.n_action_steps,
        max_steps=args.max_steps,
        n_video=args.videos,
        progress=not args.no_progress,
    )
    res = evaluate(
        backend, pol.runner_policy(), None, init, jax.random.key(args.seed), seeds=seeds, goals=goals, config=rc
    )
    out = Path(args.out)
    res.write(out)
    s = res.summary()
    s.update(
        checkpoint=str(args.checkpoint),
        task=args.task,
        backend=args.backend,
        disturbance=args.disturbance,
        seeds=[seeds[0], seeds[-1]],
        action_steps=pol.num_steps,
    )
    (out / "summary.json").write_text(json.dumps(s, indent=2))
    lo, hi = s["success_ci95"]
    print(f"{'task':<9}{'backend':<8}{'disturbance':<13}{'episodes':>9}{'mean score':>12}{'success':>9}  95% CI")
    print(
        f"{args.task:<9}{args.backend:<8}{args.disturbance:<13}{s['n_episodes']:>9}{s['mean_score']:>12.3f}"
        f"{s['success_rate']:>9.3f}  [{lo:.3f}, {hi:.3f}]"
    )
    print(f"wrote {out}/summary.json, per_seed.json and {len(res.videos)} rollout video(s)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="uva-eval", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    q = sub.add_parser("policy", help="closed-loop policy evaluation (MJX or gym-pusht)")
    q.add_argument("--checkpoint", required=True, help="a checkpoints/ dir (uva-train, uva-convert) or a step dir")
    q.add_argument("--task", default="pusht", choices=["pusht", "pusht_m"])
    q.add_argument("--episodes", type=int, default=50)
    q.add_argument("--seed-start", type=int, default=100000)
    q.add_argument("--sampler", default="dp_legacy", choices=["dp_legacy", "gym_pusht"])
    q.add_argument("--max-steps", type=int, default=300)
    q.add_argument("--num-steps", default=None, help="action diffusion steps (default: the config's)")
    q.add_argument("--disturbance", default="none", choices=["none", "background", "distractors", "goal_color"])
    q.add_argument("--backend", default="mjx", choices=["mjx", "gym"])
    q.add_argument("--videos", type=int, default=4, help="rollout videos of the first k episodes")
    q.add_argument("--seed", type=int, default=0, help="policy sampling seed")
    q.add_argument("--out", default="eval_out")
    q.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.cmd == "policy":
        return _policy_cmd(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
