"""``uva-eval policy --checkpoint DIR --task pusht|pusht_m [--episodes 50 --seed-start 100000]``

Closed-loop evaluation of a trained (or converted) UVA checkpoint with the vectorised runner:
the same seeds for every method (Diffusion Policy's legacy initial-state sampler), mean max-reward
and success rate with 95 % intervals, per-seed JSON and rollout videos of the first k episodes in
``--out``. ``--disturbance background|distractors|goal_color`` changes the rendering (trained on
the normal look); ``--backend gym`` runs gym-pusht 0.1.8 instead of MJX (cross-simulator check).
``--hold-still`` (no checkpoint) scores the trivial baseline on the same seeds: the agent commanded
to stay where it starts (its score is about the T's initial overlap with the goal).
``--delay D --delay-scheme sync|naive|rtc`` runs the policy as if each call took D control steps
(``uva_jax.evaluation.delay``); the summary adds the chunk-switch jump.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from uva_jax.cli.common import ArgumentParser, cli_path, run

HOLD_STILL_ACTION_STEPS = 8  # re-planning period of the hold-still baseline (it commands its own position)


def default_method_name(model) -> str:
    """The row name of a model in the results tables: ``DP-C``, ``UVA-action`` or ``UVA``."""
    if "Diffusion" in type(model).__name__:
        return "DP-C"
    return "UVA" if getattr(model.config, "predict_video", True) else "UVA-action"


def _policy_cmd(args: argparse.Namespace) -> int:
    import jax

    from uva_jax.envs import samplers
    from uva_jax.evaluation.disturbances import render_options
    from uva_jax.evaluation.runner import RunnerConfig, constant_policy, evaluate
    from uva_jax.serving.policy import Policy

    if args.hold_still:  # the trivial baseline: the agent held where it starts, no model
        if args.checkpoint is not None or args.all_checkpoints:
            raise SystemExit("uva-eval policy: --hold-still takes no --checkpoint / --all-checkpoints")
        pol = None
    elif args.checkpoint is None:
        raise SystemExit("uva-eval policy: --checkpoint DIR is required (or --hold-still for the trivial baseline)")
    else:
        overrides = {}
        if args.num_steps is not None:
            overrides["num_steps"] = args.num_steps
        pol = Policy.from_checkpoint(args.checkpoint, **overrides)
    seeds = list(range(args.seed_start, args.seed_start + args.episodes))
    init = samplers.states_for_seeds(seeds, args.sampler)
    goals = None
    if args.task == "pusht_m":
        goals = samplers.goals_for_episodes(args.seed_start, args.episodes, args.goal_sampler)
    if args.backend == "mjx":
        from uva_jax.envs.pusht import make_pusht
        from uva_jax.evaluation.backends import MJXBackend

        kw = {} if args.dynamics is None else {"dynamics": args.dynamics}
        backend = MJXBackend(make_pusht(args.task, render=render_options(args.disturbance), **kw))
    else:
        if args.disturbance != "none" or args.task != "pusht":
            raise SystemExit("uva-eval: --backend gym supports only --task pusht without disturbances")
        from uva_jax.evaluation.backends import GymPushTBackend

        backend = GymPushTBackend(args.episodes)
    rc = RunnerConfig(
        n_obs_steps=pol.n_obs_steps if pol else 1,
        n_action_steps=pol.n_action_steps if pol else HOLD_STILL_ACTION_STEPS,
        max_steps=args.max_steps,
        n_video=args.videos,
        progress=not args.no_progress,
    )
    out = Path(args.out)
    if args.all_checkpoints:
        if args.delay:
            raise SystemExit("uva-eval policy: --delay evaluates one checkpoint (not --all-checkpoints)")
        return _policy_over_checkpoints(args, pol, backend, init, seeds, goals, rc, out)
    policy = pol.runner_policy() if pol else constant_policy(HOLD_STILL_ACTION_STEPS)
    delayed = None
    if args.delay:
        if pol is None:
            raise SystemExit("uva-eval policy: --delay needs --checkpoint (a policy whose calls take time)")
        from uva_jax.evaluation.delay import evaluate_delayed

        if args.delay_scheme == "rtc":
            from uva_jax.serving.rtc import RTCPolicy

            policy = RTCPolicy(pol, delay=args.delay, width=args.rtc_width).runner_policy()
        delayed = evaluate_delayed(
            backend,
            policy,
            None,
            init,
            jax.random.key(args.seed),
            delay=args.delay,
            scheme=args.delay_scheme,
            seeds=seeds,
            goals=goals,
            config=rc,
        )
        res = delayed.result
    else:
        res = evaluate(backend, policy, None, init, jax.random.key(args.seed), seeds=seeds, goals=goals, config=rc)
    res.write(out)
    s = res.summary()
    if delayed is not None:
        s.update({k: v for k, v in delayed.summary().items() if k not in s})
    s.update(
        checkpoint=str(args.checkpoint) if pol else None,
        task=args.task,
        backend=args.backend,
        dynamics=backend.env.config.dynamics if args.backend == "mjx" else "pymunk (gym-pusht)",
        disturbance=args.disturbance,
        seeds=[seeds[0], seeds[-1]],
        action_steps=pol.num_steps if pol else None,
        method=args.method or (default_method_name(pol.model) if pol else "hold still"),
        n_history=int(getattr(pol.model.config, "n_history", 0) or pol.n_obs_steps) if pol else 0,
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


def _policy_over_checkpoints(args, pol, backend, init, seeds, goals, rc, out: Path) -> int:
    """Every kept step of a checkpoints dir on the same seeds (one compiled policy, params swapped).

    The UVA and Diffusion Policy papers report the best checkpoint of rollouts on the test seeds;
    ``checkpoints.json`` gives each step's score, the last step's and that maximum (labelled as
    selected on the test seeds, so not a held-out estimate)."""
    import jax

    from uva_jax.evaluation.runner import evaluate
    from uva_jax.utils import checkpoints

    steps = checkpoints.list_steps(args.checkpoint)
    if not steps:
        raise SystemExit(f"uva-eval policy --all-checkpoints: no checkpoint steps in {args.checkpoint}")
    target = pol.model.abstract_params()
    rows = []
    for step in steps:
        root = Path(args.checkpoint)
        step_dir = root if root.name == str(step) and not (root / str(step)).exists() else root / str(step)
        params = checkpoints.restore_params(step_dir, target=target)
        pol.params = jax.device_put(params, pol.device)
        res = evaluate(
            backend, pol.runner_policy(), None, init, jax.random.key(args.seed), seeds=seeds, goals=goals, config=rc
        )
        res.write(out / f"step_{step}")
        s = res.summary()
        rows.append({"step": step, **{k: s[k] for k in ("mean_score", "success_rate", "n_episodes")}})
        print(f"step {step:>8}: mean score {s['mean_score']:.3f}  success {s['success_rate']:.3f}")
    best = max(rows, key=lambda r: r["mean_score"])
    summary = {
        "checkpoint": str(args.checkpoint),
        "task": args.task,
        "backend": args.backend,
        "seeds": [seeds[0], seeds[-1]],
        "method": args.method or default_method_name(pol.model),
        "steps": rows,
        "last": rows[-1],
        "best_on_test_seeds": best,
        "note": "best_on_test_seeds is the papers' protocol (checkpoint picked on the evaluation seeds)",
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "checkpoints.json").write_text(json.dumps(summary, indent=2))
    print(
        f"last (step {rows[-1]['step']}): {rows[-1]['mean_score']:.3f}; best on the test seeds (step "
        f"{best['step']}): {best['mean_score']:.3f}; wrote {out}/checkpoints.json"
    )
    return 0


def _inverse_cmd(args: argparse.Namespace) -> int:
    from uva_jax.evaluation import heldout
    from uva_jax.evaluation.inverse_dynamics import evaluate_inverse, format_table

    res = evaluate_inverse(
        args.checkpoint,
        args.data,
        split=args.split,
        windows=args.windows or None,
        baseline_steps=args.baseline_steps,
        baseline_batch=args.baseline_batch,
        baseline_lr=args.baseline_lr,
        batch=args.batch,
        num_steps=args.num_steps,
        seed=args.seed,
        n_boot=args.n_boot,
        progress=not args.no_progress,
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = format_table(res)
    heldout.write_json(out / "inverse.json", res)
    (out / "inverse.md").write_text(table + "\n")
    print(table)
    print(f"wrote {out}/inverse.json and inverse.md")
    return 0


def _video_cmd(args: argparse.Namespace) -> int:
    from uva_jax.evaluation import heldout
    from uva_jax.evaluation.video_eval import evaluate_video, format_table

    iters = [int(k) for k in str(args.iters).split(",") if k.strip()]
    if not iters or min(iters) < 1:
        raise SystemExit(f"uva-eval video: --iters must be positive integers, got {args.iters!r}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = evaluate_video(
        args.checkpoint,
        args.data,
        split=args.split,
        clips=args.clips or None,
        iters=iters,
        batch=args.batch,
        num_steps=args.num_steps,
        fvd=args.fvd == "on",
        fvd_clips=["history+future", "future"] if args.fvd_clips == "both" else [args.fvd_clips],
        i3d_batch=args.i3d_batch,
        strip=args.strip,
        out=out,
        seed=args.seed,
        n_boot=args.n_boot,
        progress=not args.no_progress,
        x0_clip=args.x0_clip,
    )
    table = format_table(res)
    heldout.write_json(out / "video.json", res)
    (out / "video.md").write_text(table + "\n")
    print(table)
    print(f"wrote {out}/video.json, video.md" + (" and strip.png / strip.gif" if res["files"] else ""))
    return 0


def _mpc_cmd(args: argparse.Namespace) -> int:
    """Two-block forward-dynamics planning: the paper's block-pushing table (``evaluation.mpc``)."""
    from uva_jax.evaluation import mpc

    if (args.base == "scripted") == bool(args.base_checkpoint):
        raise SystemExit("uva-eval mpc: give exactly one of --base scripted and --base-checkpoint DIR")
    dyn = args.dynamics or ("both" if args.dynamics_checkpoint else "gt")
    if dyn in ("both", "uva") and not args.dynamics_checkpoint:
        raise SystemExit(f"uva-eval mpc: --dynamics {dyn} needs --dynamics-checkpoint DIR")
    if args.base == "scripted":
        base = mpc.scripted_sampler(noise=args.noise, seed=args.seed)
        base_name = "scripted two-block expert (random assignment)"
    else:
        from uva_jax.models.uva import UVA
        from uva_jax.serving.policy import Policy

        overrides = {} if args.base_num_steps is None else {"num_steps": args.base_num_steps}
        pol = Policy.from_checkpoint(args.base_checkpoint, **overrides)
        if isinstance(pol.model, UVA):
            base = mpc.uva_sampler(pol, max_batch=args.max_batch)
        else:
            base = mpc.policy_sampler(pol.runner_policy(), pol.n_obs_steps)
        base_name = str(args.base_checkpoint)
    uva = None
    if dyn in ("both", "uva"):
        model, params, normalizers, window = mpc.load_uva(args.dynamics_checkpoint)
        missing = {"n_obs_steps", "frame_stride", "frame_offset"} - set(window)
        if missing:
            raise SystemExit(f"uva-eval mpc: the dynamics checkpoint's config has no data.{sorted(missing)}")
        uva = mpc.uva_dynamics(
            model,
            params,
            normalizers,
            n_obs_steps=window["n_obs_steps"],
            frame_stride=window["frame_stride"],
            frame_offset=window["frame_offset"],
            num_iters=args.num_iters,
            num_steps=args.num_steps,
            max_batch=args.max_batch,
        )
    res = mpc.evaluate_table(
        base,
        uva=uva,
        gt=dyn in ("both", "gt"),
        episodes=args.episodes,
        seed_start=args.seed_start,
        proposals=args.proposals,
        execute=args.execute,
        max_steps=args.max_steps,
        seed=args.seed,
        reward_config=mpc.RewardConfig(other_weight=args.other_weight),
        videos=args.videos,
        out_dir=args.out if args.videos else None,
        progress=not args.no_progress,
    )
    res["settings"].update(
        base=base_name, dynamics_checkpoint=str(args.dynamics_checkpoint or ""), dynamics=dyn, noise=args.noise
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "mpc_table.json").write_text(json.dumps(res, indent=2))
    table = mpc.format_table(res)
    (out / "mpc_table.md").write_text(table + "\n")
    print(table)
    print(f"wrote {out}/mpc_table.json and mpc_table.md")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = ArgumentParser(prog="uva-eval", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    q = sub.add_parser("policy", help="closed-loop policy evaluation (MJX or gym-pusht)")
    q.add_argument("--checkpoint", type=cli_path, help="a checkpoints/ dir (uva-train, uva-convert) or a step dir")
    q.add_argument(
        "--hold-still",
        action="store_true",
        help="score the trivial baseline instead of a checkpoint: the agent held where it starts, same seeds",
    )
    q.add_argument("--task", default="pusht", choices=["pusht", "pusht_m"])
    q.add_argument("--episodes", type=int, default=50)
    q.add_argument("--seed-start", type=int, default=100000)
    q.add_argument("--sampler", default="dp_legacy", choices=["dp_legacy", "gym_pusht"])
    q.add_argument(
        "--goal-sampler",
        default="official",
        choices=["official", "walls"],
        help="PushT-M goals: the official env's (origin in 256+-100, any angle) or anywhere with a 20 px wall margin",
    )
    q.add_argument("--max-steps", type=int, default=300)
    q.add_argument("--num-steps", default=None, help="action diffusion steps (default: the config's)")
    q.add_argument("--disturbance", default="none", choices=["none", "background", "distractors", "goal_color"])
    q.add_argument("--backend", default="mjx", choices=["mjx", "gym"])
    q.add_argument(
        "--dynamics",
        default=None,
        choices=["quasistatic", "pymunk"],
        help="MJX PushT contact dynamics (default: PushTConfig's; uva_jax.envs.pusht_physics)",
    )
    q.add_argument("--videos", type=int, default=4, help="rollout videos of the first k episodes")
    q.add_argument("--seed", type=int, default=0, help="policy sampling seed")
    q.add_argument("--out", default="eval_out", type=cli_path)
    q.add_argument("--method", default=None, help="name in the results tables (default: from the checkpoint)")
    q.add_argument(
        "--all-checkpoints",
        action="store_true",
        help="evaluate every kept step of --checkpoint (the papers' best-checkpoint protocol; checkpoints.json)",
    )
    q.add_argument("--no-progress", action="store_true")
    q.add_argument(
        "--delay",
        type=int,
        default=0,
        help="simulate an inference delay of D control steps (uva_jax.evaluation.delay; 0: none)",
    )
    q.add_argument(
        "--delay-scheme",
        default="sync",
        choices=["sync", "naive", "rtc"],
        help="with --delay: wait for each call, switch to the new chunk at arrival, or real-time chunking",
    )
    q.add_argument("--rtc-width", type=int, default=2, help="with --delay-scheme rtc: soft-constrained actions")
    v = sub.add_parser("inverse", help="inverse dynamics on held-out windows: action L2 vs baselines")
    v.add_argument("--checkpoint", required=True, type=cli_path, help="a checkpoints/ dir (uva-train) or a step dir")
    v.add_argument(
        "--data", default=None, type=cli_path, help="dataset dir (default: the checkpoint config's data.path)"
    )
    v.add_argument("--split", default=None, help="held-out split (default: the config's data.val_split)")
    v.add_argument("--windows", type=int, default=256, help="random held-out windows (0: all)")
    v.add_argument("--baseline-steps", type=int, default=2000, help="two-frame IDM training steps (0: skip)")
    v.add_argument("--baseline-batch", type=int, default=64)
    v.add_argument("--baseline-lr", type=float, default=1e-3)
    v.add_argument("--batch", type=int, default=32, help="UVA inference batch")
    v.add_argument("--num-steps", default=None, help="action diffusion steps (default: the config's)")
    v.add_argument("--n-boot", type=int, default=1000)
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--out", default="eval_inverse", type=cli_path)
    v.add_argument("--no-progress", action="store_true")
    v = sub.add_parser("video", help="video generation on held-out windows: FVD / PSNR / SSIM")
    v.add_argument("--checkpoint", required=True, type=cli_path, help="a checkpoints/ dir (uva-train) or a step dir")
    v.add_argument(
        "--data", default=None, type=cli_path, help="dataset dir (default: the checkpoint config's data.path)"
    )
    v.add_argument("--split", default=None, help="held-out split (default: the config's data.val_split)")
    v.add_argument("--clips", type=int, default=256, help="random held-out windows (0: all)")
    v.add_argument("--iters", default="1,8", help="decoding iterations K, comma separated")
    v.add_argument("--batch", type=int, default=16, help="generation batch")
    v.add_argument("--num-steps", default=None, help="video diffusion steps (default: the config's)")
    v.add_argument("--fvd", default="on", choices=["on", "off"], help="I3D FVD (slow on CPU)")
    v.add_argument(
        "--fvd-clips",
        default="both",
        choices=["both", "history+future", "future"],
        help="FVD clips: real history + future frames, the future frames only (official UVA eval), or both",
    )
    v.add_argument("--i3d-batch", type=int, default=16)
    v.add_argument("--strip", type=int, default=4, help="clips in strip.png / strip.gif (0: none)")
    v.add_argument("--n-boot", type=int, default=1000)
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--x0-clip", type=float, default=None, help="override video_head.x0_clip (0: off, as official)")
    v.add_argument("--out", default="eval_video", type=cli_path)
    v.add_argument("--no-progress", action="store_true")
    m = sub.add_parser("mpc", help="two-block forward-dynamics planning (the paper's block-pushing table)")
    m.add_argument("--base-checkpoint", default=None, type=cli_path, help="base policy checkpoint (UVA or DP-C)")
    m.add_argument("--base", default=None, choices=["scripted"], help="scripted: the noisy two-block expert")
    m.add_argument(
        "--dynamics-checkpoint", default=None, type=cli_path, help="UVA checkpoint used as the forward-dynamics model"
    )
    m.add_argument(
        "--dynamics",
        default=None,
        choices=["both", "uva", "gt"],
        help="planners to run besides the base (default: both with --dynamics-checkpoint, else gt)",
    )
    m.add_argument("--episodes", type=int, default=10, help="episodes per assignment")
    m.add_argument("--seed-start", type=int, default=0, help="scene seeds (the same for every assignment)")
    m.add_argument("--proposals", type=int, default=100, help="sampled trajectories per step (K)")
    m.add_argument("--execute", type=int, default=6, help="steps executed of the selected trajectory")
    m.add_argument("--max-steps", type=int, default=300)
    m.add_argument("--num-iters", type=int, default=None, help="video decoding iterations (default: the config's)")
    m.add_argument("--num-steps", default=None, help="video diffusion steps of the dynamics model")
    m.add_argument("--base-num-steps", default=None, help="action diffusion steps of the base policy")
    m.add_argument("--max-batch", type=int, default=256, help="model rows per device batch")
    m.add_argument("--noise", type=float, default=3.0, help="scripted base: expert target noise (px)")
    m.add_argument("--other-weight", type=float, default=0.25, help="reward weight of the other block")
    m.add_argument("--videos", type=int, default=0, help="rollout videos of the first k episodes per method")
    m.add_argument("--seed", type=int, default=0, help="policy sampling seed")
    m.add_argument("--out", default="eval_mpc", type=cli_path)
    m.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    cmds = {"policy": _policy_cmd, "inverse": _inverse_cmd, "video": _video_cmd, "mpc": _mpc_cmd}
    return run(f"uva-eval {args.cmd}", lambda: cmds[args.cmd](args))


if __name__ == "__main__":
    sys.exit(main())
