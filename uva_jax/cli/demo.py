"""``make demo`` (interim, until the MJX PushT pipeline lands): train the ``tiny`` UVA for a few
minutes on procedurally generated clips of a square pushed by 2-D velocity actions, then sample
actions (policy), generate video (MAR iterative decoding) and write ``demo_out/``:
``report.md``, ``metrics.json``, ``losses.csv`` and ``generated_vs_real.gif``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def synthetic_clips(rng: np.random.Generator, n: int, t: int, size: int, n_actions: int):
    """Clips of a white square on a dark background moving by a constant velocity (the action)."""
    frames = np.zeros((n, t, size, size, 3), np.uint8)
    frames[..., 2] = 40
    vel = rng.uniform(-1, 1, (n, 2))
    start = rng.uniform(size * 0.25, size * 0.75, (n, 2))
    half = max(size // 8, 1)
    for i in range(n):
        for k in range(t):
            cx, cy = np.clip(start[i] + vel[i] * k * size / (4 * t), half, size - half - 1).astype(int)
            frames[i, k, cy - half : cy + half, cx - half : cx + half] = 255
    actions = np.repeat(vel[:, None, :], n_actions, axis=1).astype(np.float32)
    return frames, actions


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="uva-demo", description=__doc__)
    p.add_argument("--out", default="demo_out")
    p.add_argument("--config", default="configs/uva_pusht.py:tiny")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    import imageio.v2 as imageio
    import jax
    import optax
    from tqdm import tqdm

    from uva_jax.configs_io import load_config, model_config
    from uva_jax.models.uva import UVA

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = model_config(load_config(args.config))
    model = UVA(cfg)
    rng = np.random.default_rng(args.seed)
    t_total = cfg.n_history + cfg.n_future
    frames, actions = synthetic_clips(rng, 256, t_total, cfg.image_size, cfg.n_actions)

    params = model.init(jax.random.key(args.seed))
    frozen = {"vae": params.pop("vae")}
    tx = optax.adamw(1e-3, b1=0.9, b2=0.95, weight_decay=0.02)
    opt = tx.init(params)

    @jax.jit
    def step(p, o, batch, key):
        (loss, m), g = jax.value_and_grad(lambda pp: model.compute_loss({**pp, **frozen}, batch, key), has_aux=True)(p)
        upd, o = tx.update(g, o, p)
        return optax.apply_updates(p, upd), o, m

    losses = []
    t0 = time.time()
    for i in tqdm(range(args.steps), desc="train tiny UVA"):
        idx = rng.integers(0, len(frames), args.batch)
        batch = {
            "history_frames": frames[idx, : cfg.n_history],
            "future_frames": frames[idx, cfg.n_history :],
            "actions": actions[idx],
        }
        params, opt, m = step(params, opt, batch, jax.random.key(i))
        losses.append({k: float(v) for k, v in m.items()})
    train_s = time.time() - t0

    full = {**params, **frozen}
    test_f, test_a = synthetic_clips(np.random.default_rng(args.seed + 1), 4, t_total, cfg.image_size, cfg.n_actions)
    obs = {"history_frames": test_f[:, : cfg.n_history]}
    pred_a = np.asarray(jax.jit(model.sample_actions)(full, obs, jax.random.key(1)))
    gen = jax.jit(lambda p, o, k: model.generate_video(p, o, k, num_iters=2, return_actions=True))
    video = gen(full, obs, jax.random.key(2))
    real = test_f[:, cfg.n_history :].astype(np.float32) / 255.0
    fake = np.asarray(jax.image.resize(video["frames"], real.shape, "linear"))
    strip = np.concatenate([np.concatenate(list(real), axis=2), np.concatenate(list(fake), axis=2)], axis=1)
    imageio.mimsave(out / "generated_vs_real.gif", [(f * 255).astype(np.uint8) for f in strip], duration=0.5)

    with open(out / "losses.csv", "w") as f:
        f.write("step,mode,loss,video_loss,action_loss\n")
        for i, m in enumerate(losses):
            f.write(f"{i},{int(m['mode'])},{m['loss']:.5f},{m['video_loss']:.5f},{m['action_loss']:.5f}\n")
    first = float(np.mean([m["loss"] for m in losses[:20]]))
    last = float(np.mean([m["loss"] for m in losses[-20:]]))
    metrics = {
        "config": args.config,
        "steps": args.steps,
        "train_seconds": round(train_s, 1),
        "loss_first20": first,
        "loss_last20": last,
        "action_l2_policy": float(np.sqrt(((pred_a - test_a) ** 2).sum(-1)).mean()),
        "action_l2_zero_baseline": float(np.sqrt((test_a**2).sum(-1)).mean()),
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    (out / "report.md").write_text(
        "# uva_jax demo (interim)\n\n"
        f"Trained `{args.config}` for {args.steps} steps ({train_s:.0f} s) on synthetic pushed-square clips.\n\n"
        f"- mean loss, first 20 steps: {first:.3f}; last 20 steps: {last:.3f}\n"
        f"- policy action L2 (normalised units): {metrics['action_l2_policy']:.3f} "
        f"(zero-action baseline {metrics['action_l2_zero_baseline']:.3f})\n"
        "- `generated_vs_real.gif`: top row real future frames, bottom row generated (2 iterations)\n\n"
        "The MJX PushT demo (expert data, rollouts, success rate) replaces this once the env and data "
        "pipeline land.\n"
    )
    print(json.dumps(metrics, indent=2))
    print(f"wrote {out}/report.md, metrics.json, losses.csv, generated_vs_real.gif")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
