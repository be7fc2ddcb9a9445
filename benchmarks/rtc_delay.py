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
    """Two panels drawn with PIL: mean score vs d (hold still dashed) and the chunk-switch jump vs d."""
    from PIL import Image, ImageDraw

    w, h, pad = 440, 340, 54
    img = Image.new("RGB", (2 * w, h), "white")
    d = ImageDraw.Draw(img)
    runs = [x for x in rows if "mean_score" in x and x["scheme"] in SCHEMES]
    dmax = max((x["delay"] for x in rows), default=1) or 1
    colors = {"sync": "#1f77b4", "naive": "#d62728", "rtc": "#2ca02c"}
    jmax = max((x["boundary_jump_px"] for x in runs), default=1.0) * 1.15
    hold = next((x["mean_score"] for x in rows if x["scheme"] == "hold_still"), None)
    smax = max([x["mean_score"] for x in runs] + [hold or 0.0]) * 1.25 or 1.0
    for panel, (key, top, title) in enumerate(
        [
            ("mean_score", smax, "mean score vs delay d"),
            ("boundary_jump_px", jmax, "|a_t - a_t-1| at chunk switch (px)"),
        ]
    ):
        x0 = panel * w

        def xy(dl: float, y: float, x0: int = x0, top: float = top) -> tuple[float, float]:
            return x0 + pad + dl / dmax * (w - 2 * pad), h - pad - y / top * (h - 2 * pad)

        d.rectangle([x0 + pad, pad, x0 + w - pad, h - pad], outline="black")
        d.text((x0 + pad, pad - 22), title, fill="black")
        for k in range(dmax + 1):
            d.text((xy(k, 0)[0] - 3, h - pad + 6), str(k), fill="black")
        d.text((x0 + w // 2 - 40, h - pad + 22), "delay d (steps)", fill="black")
        for k in range(5):
            y = top * k / 4
            d.text((x0 + 6, xy(0, y)[1] - 6), f"{y:.2f}" if top < 5 else f"{y:.0f}", fill="black")
        if key == "mean_score" and hold is not None:
            d.line([xy(0, hold), xy(dmax, hold)], fill="#999999")
            d.text((xy(dmax, hold)[0] - 70, xy(0, hold)[1] - 14), "hold still", fill="#777777")
        for i, scheme in enumerate(SCHEMES):
            pts = sorted((x["delay"], x[key]) for x in runs if x["scheme"] == scheme)
            c = colors[scheme]
            if len(pts) > 1:
                d.line([xy(*q) for q in pts], fill=c, width=2)
            for q in pts:
                px, py = xy(*q)
                d.ellipse([px - 3, py - 3, px + 3, py + 3], fill=c)
            d.text((x0 + w - pad - 60, pad + 8 + 14 * i), scheme, fill=c)
    img.save(out)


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
    plot(rows, out / "rtc_delay.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
