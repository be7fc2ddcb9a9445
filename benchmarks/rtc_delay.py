"""Score and smoothness of a trained PushT policy under an inference delay of d control steps, for
the three ways of running it (docs/RESULTS.md, "Real-time chunking"):

    python benchmarks/rtc_delay.py --checkpoint checkpoints/pusht_uva_tiny_cpu/checkpoints \\
        --episodes 16 --delays 0,1,2,3,4,5,6 --width 2 --out docs/results/rtc_delay_cpu_DATE

``sync`` waits for each call, ``naive`` switches to the new chunk when it arrives, ``rtc`` samples
it inpainted (``uva_jax.serving.rtc``); all in MJX on the Diffusion-Policy test seeds (100000 on),
the same keys for every scheme. A scheme that cannot run a chunk of the policy's length at a delay
(it would arrive entirely in the past) is printed as n/a with the reason. Writes ``results.json``
and ``rtc_delay.png`` (score and boundary jump vs d) to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import sys
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from uva_jax.envs import samplers  # noqa: E402
from uva_jax.envs.pusht import make_pusht  # noqa: E402
from uva_jax.evaluation.backends import MJXBackend  # noqa: E402
from uva_jax.evaluation.delay import SCHEMES, evaluate_delayed, feasible  # noqa: E402
from uva_jax.evaluation.runner import RunnerConfig  # noqa: E402
from uva_jax.serving.policy import Policy  # noqa: E402
from uva_jax.serving.rtc import RTCPolicy  # noqa: E402


def plot(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), dpi=120)
    for scheme in SCHEMES:
        r = [x for x in rows if x["scheme"] == scheme and "mean_score" in x]
        if not r:
            continue
        d = [x["delay"] for x in r]
        axes[0].plot(d, [x["mean_score"] for x in r], "o-", label=scheme)
        axes[1].plot(d, [x["boundary_jump_px"] for x in r], "o-", label=scheme)
    hold = [x for x in rows if x["scheme"] == "hold_still"]
    if hold:
        axes[0].axhline(hold[0]["mean_score"], color="gray", ls="--", label="hold still")
    axes[0].set(xlabel="inference delay d (control steps)", ylabel="mean score")
    axes[1].set(xlabel="inference delay d (control steps)", ylabel="mean |Δa| at chunk switch (px)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--max-steps", type=int, default=300)
    p.add_argument("--delays", default="0,1,2,3,4,5,6")
    p.add_argument("--schemes", default=",".join(SCHEMES))
    p.add_argument("--width", type=int, default=2, help="RTC transition width (actions)")
    p.add_argument("--seed-start", type=int, default=100000)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    pol = Policy.from_checkpoint(a.checkpoint)
    h, s = pol.model.config.n_actions, pol.n_action_steps
    seeds = list(range(a.seed_start, a.seed_start + a.episodes))
    init = samplers.states_for_seeds(seeds)
    rc = RunnerConfig(n_obs_steps=pol.n_obs_steps, n_action_steps=s, max_steps=a.max_steps, n_video=0, progress=True)
    backend = MJXBackend(make_pusht("pusht"))
    meta = {
        "checkpoint": a.checkpoint,
        "device": jax.devices()[0].device_kind,
        "date": datetime.date.today().isoformat(),
        "command": "python " + " ".join(sys.argv),
        "n_actions": h,
        "n_action_steps": s,
        "rtc_width": a.width,
        "seeds": [seeds[0], seeds[-1]],
    }
    rows: list[dict] = []
    from uva_jax.evaluation.runner import constant_policy, evaluate

    hold = evaluate(
        backend,
        constant_policy(s),
        None,
        init,
        jax.random.key(0),
        seeds=seeds,
        config=dataclasses.replace(rc, progress=False),
    )
    rows.append({"scheme": "hold_still", "delay": 0, **hold.summary()})
    results = out / "results.json"
    for d in [int(x) for x in a.delays.split(",")]:
        for scheme in a.schemes.split(","):
            why = feasible(scheme, d, s, h)
            if why:
                rows.append({"scheme": scheme, "delay": d, "n_a": why})
                continue
            if d == 0 and scheme != "sync":  # all three are the plain runner at d = 0
                same = next(r for r in rows if r["scheme"] == "sync" and r["delay"] == 0)
                rows.append({**same, "scheme": scheme})
                continue
            fn = RTCPolicy(pol, delay=d, width=a.width).runner_policy() if scheme == "rtc" else pol.runner_policy()
            t0 = time.time()
            r = evaluate_delayed(
                backend, fn, None, init, jax.random.key(0), delay=d, scheme=scheme, seeds=seeds, config=rc
            )
            rows.append(
                {
                    **r.summary(),
                    "seconds": round(time.time() - t0, 1),
                    "per_seed_max_reward": [float(x) for x in r.result.max_reward],
                }
            )
            results.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
            print(
                f"d={d} {scheme}: score {rows[-1]['mean_score']:.3f}, jump {rows[-1]['boundary_jump_px']:.1f} px",
                flush=True,
            )
    results.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"device: {meta['device']}; chunk {h} actions, {s} executed per call; RTC width {a.width}")
    print("| d | scheme | calls every | mean score [95 %] | mean |Δa| at chunk switch (px) | elsewhere (px) |")
    print("| ---: | --- | ---: | --- | ---: | ---: |")
    for r in rows:
        if "n_a" in r:
            print(f"| {r['delay']} | {r['scheme']} | – | n/a: {r['n_a']} | – | – |")
        elif r["scheme"] == "hold_still":
            lo, hi = r["mean_score_ci95"]
            print(f"| – | hold still | – | {r['mean_score']:.3f} [{lo:.3f}, {hi:.3f}] | – | – |")
        else:
            lo, hi = r["mean_score_ci95"]
            print(
                f"| {r['delay']} | {r['scheme']} | {r['period']} | {r['mean_score']:.3f} [{lo:.3f}, {hi:.3f}] | "
                f"{r['boundary_jump_px']:.1f} | {r['step_jump_px']:.1f} |"
            )
    try:
        plot(rows, out / "rtc_delay.png")
    except ImportError:
        print("matplotlib not installed: no plot")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
