"""``make demo`` / ``uva-demo``: the whole UVA pipeline on PushT at CPU scale, in ~8 minutes.

1. **Data**: PushT expert demonstrations generated in MJX (``data_pipelines.generate``; 96x96
   frames, absolute-position actions; the expert takes its best contact, ``--expert-top-k 1``),
   written as a dataset with a held-out split.
2. **VAE**: the tiny KL autoencoder trained on those frames (``uva-train-vae``,
   ``configs/vae_pusht.py:tiny``, L2 reconstruction); PSNR reported beside the mean frame's.
3. **Latents**: every frame encoded once by the frozen VAE (``uva-cache``), so UVA trains from
   the stored moments (``--no-cache``: encode in every step).
4. **UVA**: the tiny UVA (``configs/uva_pusht.py:tiny``, 96x96 inputs) trained on the demos with that
   VAE frozen (``uva-train``: all five task modes, EMA, checkpoints, metrics, the conditioning gap).
5. **Evaluation**: the EMA policy in vectorised MJX envs on fixed seeds (``uva-eval policy``'s
   runner): mean score, success rate, rollout videos, and holding still on the same seeds; video
   generation on held-out windows (``uva-eval video``'s code, FVD off for speed): a
   predicted-vs-real strip, PSNR / SSIM.
6. **Report**: ``demo_out/report.md`` with the numbers, ``loss.png`` (training curves) and the
   videos.

At this size the policy beats holding still (0.11-0.17 against 0.10 mean score) but does not solve
PushT (a tiny model, 64 demonstrations, ~4 minutes of UVA training); the same commands scale up:
``--episodes 2000 --uva-config configs/uva_pusht.py:small --vae-config configs/vae_pusht.py:small
--uva-steps 30000`` on a GPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def _log(msg: str) -> None:
    print(f"[uva-demo] {msg}", flush=True)


def generate_data(
    out: Path, episodes: int, seed: int, max_steps: int, top_k: int = 1, batch: int = 64
) -> dict[str, Any]:
    """``episodes`` MJX expert demonstrations. ``top_k`` 1: the expert always takes its best contact
    (one behaviour per state, what a small model learns from few demos); 3 is the generator's
    default (a multimodal expert, as human demonstrations are)."""
    from data_pipelines.generate import GENERATOR_VERSION, generate_episodes
    from data_pipelines.writer import write_dataset

    stats: dict[str, int] = {}
    eps = generate_episodes(
        "pusht", episodes, seed=seed, batch=min(episodes, batch), max_steps=max_steps, stats=stats, top_k=top_k
    )
    meta = {
        "task": "pusht",
        "generator": "data_pipelines.generate (MJX scripted expert), via uva-demo",
        "generator_version": GENERATOR_VERSION,
        "expert_top_k": top_k,
        "seed": seed,
        "fps": 10,
        "action_units": "absolute agent target position (px, 512x512 workspace)",
        "generation_stats": stats,
    }
    m = write_dataset(eps, out, metadata=meta, val_ratio=0.1, seed=seed, overwrite=True, source="generate:pusht")
    return {"counts": m["counts"], **stats}


def train_vae(data: Path, out: Path, spec: str, steps: int) -> dict[str, Any]:
    from uva_jax.configs_io import load_config
    from uva_jax.training.vae_trainer import train_vae as run

    cfg = load_config(
        spec, [f"train.steps={steps}", f"train.eval_every={max(steps // 2, 1)}", "train.async_save=False"]
    )
    r = run(cfg, data, out)
    keys = ("psnr", "psnr_orig", "psnr_orig_mean_frame")
    return {"step": int(r["step"]), **{k: float(r[k]) for k in keys if k in r}}


def build_latents(data: Path, vae: Path, out: Path, spec: str, variants: int) -> dict[str, Any]:
    """The latent cache of every frame (+ ``variants`` augmented copies of each train episode):
    UVA then trains from VAE moments, without the encoder and the per-window augmentation."""
    from uva_jax.configs_io import load_config
    from uva_jax.training.cache_latents import build_cache
    from uva_jax.training.inputs import augment_config

    aug = augment_config(load_config(spec).data)
    variants = variants if aug is not None else 0
    paths = build_cache(vae, data, out, variants=variants, augment=aug)
    return {"variants": variants, "paths": {**paths, "augmented": variants > 0}}


def train_uva(
    data: Path,
    vae: Path,
    out: Path,
    spec: str,
    steps: int,
    overrides: Sequence[str],
    cache: dict[str, Any] | None = None,
) -> dict[str, Any]:
    from uva_jax.configs_io import load_config
    from uva_jax.training.trainer import train

    ov = [
        f"data.path={data}",
        f"train.vae_checkpoint={vae}",
        f"train.num_steps={steps}",
        f"train.ckpt_every={max(steps // 4, 1)}",
        f"train.val_every={max(steps // 4, 1)}",
        "train.eval_every=0",
        "train.sample_every=0",
        "train.tensorboard=False",
        "train.log_every=100",
        "train.optim.warmup_steps=200",
        "train.val_modes=policy",  # the report's conditioning gap; each more mode is one more compile
    ]
    if cache:
        ov.append(f"data.latent_cache={cache['train']}")
        if "val" in cache:
            ov.append(f"data.val_latent_cache={cache['val']}")
        if not cache.get("augmented", True):
            ov.append("data.augment.enabled=False")  # the cache holds the un-augmented latents only
    ov += list(overrides)
    if "tiny" in spec:
        ov.insert(0, "model.image_size=96")  # the env's frames; the model resizes them for its VAE
    cfg = load_config(spec, ov)
    t0 = time.time()
    s = train(cfg, out)
    return {"final_step": int(s.get("step", steps)), "seconds": round(time.time() - t0, 1), "config": spec}


def read_metrics(path: Path) -> tuple[list[dict], list[dict]]:
    train, val = [], []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except ValueError:
                continue
            split = r.get("split", "train")
            if split == "val":
                val.append(r)
            elif split == "train":
                train.append(r)
    return train, val


PRESETS: dict[str, dict[str, Any]] = {
    # ~8 minutes on 2 CPU cores (483 s, 2026-12-24, docs/RESULTS.md "Samples, not the data"): 64
    # demos of the unimodal expert, the L2 VAE for 500 steps, UVA from the latent cache (no
    # augmentation) for 8,000 steps (~50 steps/s since the loader decodes each episode once)
    "demo": dict(episodes=64, vae_steps=500, cache_variants=0, uva_steps=8000, eval_episodes=16),
    # ~25 minutes on 2 CPU cores (1,502 s, 2026-12-24): 3x the demos, more VAE steps, 60,000 UVA
    # steps (480 k samples), 50 seeds
    "cpu-hour": dict(episodes=192, vae_steps=800, cache_variants=0, uva_steps=60000, eval_episodes=50),
}


# The report's "What to expect" per preset (for the preset's own sizes; flags that change them void it).
_EXPECT_HEAD = (
    "At this size ({size}) the policy uses its observation (a clear shuffled-history gap above) and moves the "
    "block, but does not solve PushT: "
)
EXPECT: dict[str, str] = {
    "demo": _EXPECT_HEAD.format(size="a tiny model, 64 demonstrations, minutes of CPU training")
    + "expect a mean score of 0.11-0.17 against about 0.1 for holding still, no successes, and blurry "
    "predicted frames. A diffusion policy that sees the true state scores 0.24 after 160 k training "
    "samples of these demos and 0.64 after 5 M; this run sees 64 k "
    '(docs/RESULTS.md "Samples, not the data").',
    "cpu-hour": _EXPECT_HEAD.format(size="a tiny model, 192 demonstrations, ~25 minutes of CPU training")
    + "expect a mean score of about 0.21 on the 50 seeds against 0.076 for holding still, no successes. "
    "A diffusion policy that sees the true state scores 0.30 after this run's 480 k training samples "
    "of such demos, and 0.37-0.56 after 1.6-1.8 M; the tiny UVA at batch 32 for 50,000 steps (1.6 M, "
    '~51 minutes) scored 0.226 (docs/RESULTS.md "Batch size and run length at the CPU budgets").',
}


def conditioning_gap(rec: dict[str, Any]) -> dict[str, float]:
    """Policy-mode validation loss with the true history vs another window's (the trainer's val)."""
    true, shuf = float(rec["loss/policy"]), float(rec["loss/policy_shuffled_history"])
    gap = float(rec.get("policy_gap", shuf - true))  # the trainer's: both losses over the same batches
    return {"step": int(rec["step"]), "true": shuf - gap, "shuffled": shuf, "gap": gap}


def plot_losses(records: list[dict], out: Path, keys: Sequence[str] = ("loss", "video_loss", "action_loss")) -> bool:
    """A line plot of the training curves (matplotlib when installed, else drawn with PIL)."""
    series = {k: [(r["step"], r[k]) for r in records if k in r and "step" in r] for k in keys}
    series = {k: v for k, v in series.items() if v}
    if not series:
        return False
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
        for k, v in series.items():
            ax.plot(*zip(*v, strict=True), label=k)
        ax.set_xlabel("step")
        ax.set_ylabel("loss")
        ax.set_yscale("log")
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out)
        plt.close(fig)
        return True
    except ImportError:
        pass
    import numpy as np
    from PIL import Image, ImageDraw

    w, h, pad = 720, 420, 50
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    steps = [s for v in series.values() for s, _ in v]
    vals = np.log10([max(y, 1e-8) for v in series.values() for _, y in v])
    x0, x1, y0, y1 = min(steps), max(steps) or 1, float(vals.min()), float(vals.max())
    y1 = y1 if y1 > y0 else y0 + 1

    def xy(s: float, y: float) -> tuple[float, float]:
        fx = (s - x0) / max(x1 - x0, 1)
        fy = (np.log10(max(y, 1e-8)) - y0) / (y1 - y0)
        return pad + fx * (w - 2 * pad), h - pad - fy * (h - 2 * pad)

    d.rectangle([pad, pad, w - pad, h - pad], outline="black")
    d.text((w // 2 - 15, h - pad + 15), "step", fill="black")
    d.text((5, pad - 20), f"loss (log10 {y0:.2f}..{y1:.2f})", fill="black")
    d.text((pad, h - pad + 3), str(x0), fill="black")
    d.text((w - pad - 30, h - pad + 3), str(x1), fill="black")
    colors = ["#1f77b4", "#ff7f0e", "#2ca02c"]
    for i, (k, v) in enumerate(series.items()):
        pts = [xy(s, y) for s, y in v]
        if len(pts) > 1:
            d.line(pts, fill=colors[i % 3], width=2)
        d.text((w - pad - 110, pad + 8 + 14 * i), k, fill=colors[i % 3])
    img.save(out)
    return True


def evaluate_policy(ckpt: Path, out: Path, episodes: int, max_steps: int, seed_start: int) -> dict[str, Any]:
    import jax

    from uva_jax.envs import samplers
    from uva_jax.envs.pusht import make_pusht
    from uva_jax.evaluation.backends import MJXBackend
    from uva_jax.evaluation.runner import RunnerConfig, constant_policy, evaluate
    from uva_jax.serving.policy import Policy

    pol = Policy.from_checkpoint(ckpt)
    seeds = list(range(seed_start, seed_start + episodes))
    rc = RunnerConfig(
        n_obs_steps=pol.n_obs_steps, n_action_steps=pol.n_action_steps, max_steps=max_steps, n_video=2, progress=True
    )
    backend, init = MJXBackend(make_pusht("pusht")), samplers.states_for_seeds(seeds)
    res = evaluate(backend, pol.runner_policy(), None, init, jax.random.key(0), seeds=seeds, config=rc)
    res.write(out)
    # the trivial baseline on the same seeds: the agent held where it starts
    hold = evaluate(
        backend,
        constant_policy(pol.n_action_steps),
        None,
        init,
        jax.random.key(0),
        seeds=seeds,
        config=dataclasses.replace(rc, n_video=0, progress=False),
    )
    return {**res.summary(), "hold_still": hold.summary()}


def evaluate_video(ckpt: Path, data: Path, out: Path, clips: int) -> dict[str, Any]:
    from uva_jax.evaluation.video_eval import evaluate_video as run

    r = run(str(ckpt), str(data), clips=clips, iters=(1, 4), batch=8, fvd=False, strip=4, out=out, progress=True)
    rows = {row["name"]: {k: row.get(k) for k in ("psnr", "ssim")} for row in r["rows"]}
    return {"n_clips": r["n_clips"], "rows": rows, "files": r["files"]}


def report(out: Path, info: dict[str, Any]) -> str:
    d, v, u, p, vid = info["data"], info["vae"], info["uva"], info["policy"], info.get("video", {})
    lo, hi = p["success_ci95"]
    cached = ""
    if "latents" in info:
        cached = f" from the latent cache ({info['latents']['variants']} augmented copies per episode)"
    seeds = f"seeds {info['seeds'][0]}..{info['seeds'][1]}, {info.get('eval_max_steps', '?')} steps"
    lines = [
        "# uva_jax demo: PushT in MJX, tiny VAE + tiny UVA on the CPU",
        "",
        f"Total wall time {info['seconds_total']:.0f} s ({info['timings']}).",
        "",
        "## Data",
        f"- {sum((d['counts'] or {}).values())} ({', '.join(f'{k} {v}' for k, v in (d['counts'] or {}).items())}) "
        f"PushT expert episodes generated in MJX ({d.get('rollouts', '?')} rollouts, "
        f"{d.get('dropped', 0)} failures dropped), 96x96 frames: `data/`",
        "",
        "## VAE (`configs/vae_pusht.py:tiny`)",
        f"- {v['step']} steps; held-out reconstruction PSNR {v['psnr']:.2f} dB at the model's resolution, "
        f"{v['psnr_orig']:.2f} dB at 96x96 (the mean training frame: {v.get('psnr_orig_mean_frame', float('nan')):.2f}"
        " dB; a VAE that does not beat it sees no block and no agent): `vae/`",
        "",
        f"## UVA (`{u['config']}`, 96x96 inputs)",
        f"- {u['final_step']} steps in {u['seconds']:.0f} s{cached}; loss {u['loss_first']:.3f} (first log) -> "
        f"{u['loss_last']:.3f} (last log); curves in `loss.png`, all metrics in `uva/metrics.jsonl`",
    ]
    c = u.get("conditioning")
    if c:
        lines.append(
            f"- conditioning (step {c['step']}, held-out windows): policy loss {c['true']:.4f} with the true history, "
            f"{c['shuffled']:.4f} with another window's (gap {c['gap']:+.4f}; a model that ignores its "
            "observation has gap ~0)"
        )
    hold = p.get("hold_still")
    lines += [
        "",
        "## Policy in vectorised MJX PushT",
        f"- {p['n_episodes']} episodes ({seeds}): mean score {p['mean_score']:.3f}, "
        f"success rate {p['success_rate']:.3f} (95 % CI [{lo:.3f}, {hi:.3f}])",
    ]
    if hold:
        lines.append(
            f"- holding the agent still on the same seeds: mean score {hold['mean_score']:.3f} "
            f"(the policy {'beats' if p['mean_score'] > hold['mean_score'] else 'does not beat'} it by "
            f"{p['mean_score'] - hold['mean_score']:+.3f})"
        )
    lines += [
        "- rollout videos: " + ", ".join(f"`{f}`" for f in info["rollout_files"]),
        "",
        "## Video generation on held-out windows",
    ]
    for name, r in vid.get("rows", {}).items():
        if r.get("psnr") is not None:
            lines.append(f"- {name}: PSNR {r['psnr']:.2f} dB, SSIM {r['ssim']:.3f}")
    if vid.get("files"):
        lines.append("- predicted vs real: " + ", ".join(f"`{Path(f).name}`" for f in vid["files"]))
    lines += [
        "",
        "## What to expect",
        EXPECT.get(info.get("preset", "demo"), EXPECT["demo"]) + " The same pipeline at scale: "
        "`python -m data_pipelines.generate --task pusht --episodes 2000 --top-k 1 --out data/pusht`, "
        "`uva-train-vae --config configs/vae_pusht.py:small --data data/pusht --workdir runs/vae`, "
        "`uva-train --config configs/uva_pusht.py:small --workdir runs/uva --config.data.path=data/pusht "
        "--config.train.vae_checkpoint=runs/vae`, `uva-eval policy --checkpoint runs/uva/checkpoints`.",
        "",
    ]
    text = "\n".join(lines)
    (out / "report.md").write_text(text)
    return text


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="uva-demo", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", default="demo_out")
    p.add_argument(
        "--preset",
        default="demo",
        choices=sorted(PRESETS),
        help="sizes of every stage: demo (~10 min on 2 CPU cores) or cpu-hour (~25 min); flags below override",
    )
    p.add_argument("--episodes", type=int, default=None, help="expert demonstrations to generate")
    p.add_argument("--max-steps", type=int, default=300, help="expert episode budget (steps)")
    p.add_argument("--expert-top-k", type=int, default=1, help="expert contact choice among its k best (1: its best)")
    p.add_argument("--vae-config", default="configs/vae_pusht.py:tiny")
    p.add_argument("--vae-steps", type=int, default=None)
    p.add_argument("--cache-variants", type=int, default=None, help="augmented copies per episode in the latent cache")
    p.add_argument("--no-cache", action="store_true", help="train UVA from frames (VAE encode in every step)")
    p.add_argument("--uva-config", default="configs/uva_pusht.py:tiny")
    p.add_argument("--uva-steps", type=int, default=None)
    p.add_argument("--eval-episodes", type=int, default=None)
    p.add_argument("--eval-max-steps", type=int, default=300)
    p.add_argument("--video-clips", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep", action="store_true", help="reuse data/ and vae/ from an earlier run in --out")
    p.add_argument("--set", action="append", default=[], help="extra UVA config override k=v (repeatable)")
    args = p.parse_args(argv)
    for k, v in PRESETS[args.preset].items():
        if getattr(args, k) is None:
            setattr(args, k, v)

    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    data, vae, uva = out / "data", out / "vae", out / "uva"
    timings: dict[str, float] = {}
    t_all = time.time()

    def stage(name: str):
        timings[name] = time.time()
        _log(f"{name} ...")

    def done(name: str) -> None:
        timings[name] = round(time.time() - timings[name], 1)
        _log(f"{name} done in {timings[name]:.0f} s")

    info: dict[str, Any] = {"preset": args.preset}
    stage("data")
    if args.keep and (data / "metadata.json").exists():
        meta = json.loads((data / "metadata.json").read_text())
        info["data"] = {"counts": meta.get("counts"), **meta.get("generation_stats", {})}
    else:
        info["data"] = generate_data(data, args.episodes, args.seed, args.max_steps, top_k=args.expert_top_k)
    done("data")

    stage("vae")
    if not (args.keep and vae.exists()):
        shutil.rmtree(vae, ignore_errors=True)
    info["vae"] = train_vae(data, vae, args.vae_config, args.vae_steps)
    done("vae")

    cache = None
    if not args.no_cache:
        stage("latents")
        shutil.rmtree(out / "latents", ignore_errors=True)
        info["latents"] = build_latents(data, vae, out / "latents", args.uva_config, args.cache_variants)
        cache = info["latents"]["paths"]
        done("latents")

    stage("uva")
    shutil.rmtree(uva, ignore_errors=True)
    info["uva"] = train_uva(data, vae, uva, args.uva_config, args.uva_steps, args.set, cache=cache)
    train_recs, _ = read_metrics(uva / "metrics.jsonl")
    losses = [r["loss"] for r in train_recs if "loss" in r]
    _, val_recs = read_metrics(uva / "metrics.jsonl")
    gap = [r for r in val_recs if "policy_gap" in r]
    info["uva"].update(
        loss_first=losses[0] if losses else float("nan"),
        loss_last=losses[-1] if losses else float("nan"),
        conditioning=conditioning_gap(gap[-1]) if gap else None,
    )
    plot_losses(train_recs, out / "loss.png")
    done("uva")

    stage("policy_eval")
    seed_start = 100000
    info["policy"] = evaluate_policy(
        uva / "checkpoints", out / "rollouts", args.eval_episodes, args.eval_max_steps, seed_start
    )
    info["seeds"] = [seed_start, seed_start + args.eval_episodes - 1]
    info["eval_max_steps"] = args.eval_max_steps
    info["rollout_files"] = sorted(str(f.relative_to(out)) for f in (out / "rollouts").glob("rollout_*"))
    done("policy_eval")

    stage("video_eval")
    info["video"] = evaluate_video(uva / "checkpoints", data, out / "video", args.video_clips)
    done("video_eval")

    info["seconds_total"] = round(time.time() - t_all, 1)
    info["timings"] = ", ".join(f"{k} {v:.0f} s" for k, v in timings.items())
    (out / "metrics.json").write_text(json.dumps(info, indent=2, default=str))
    print(report(out, info))
    _log(f"wrote {out}/report.md, metrics.json, loss.png, rollouts/, video/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
