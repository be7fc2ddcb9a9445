"""What a trained VAE's latents know about the PushT state: linear and MLP probes from the latent
means of one frame to the agent position and the block pose, fitted on training frames and scored
on held-out ones (docs/RESULTS.md, "What the latents know").

    python benchmarks/latent_probe.py --data RUN/data --vae RUN/vae [--vae OTHER/vae ...]

A policy that sees the world only through these latents (UVA) cannot place the agent more
precisely than they do: the agent error here is a floor on its open-loop error. Prints one row per
VAE: the held-out RMS error (px of the 512 px workspace) of the agent position and the block
position, the block angle error (degrees), against predicting the training mean.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from uva_jax.data.storage import open_dataset  # noqa: E402
from uva_jax.training.cache_latents import vae_encoder  # noqa: E402
from uva_jax.training.vae_trainer import read_vae_config  # noqa: E402


def frames_and_state(data: str, split: str, max_frames: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``max_frames`` (frame, state) pairs of one split; state = agent xy, block xy, block angle."""
    src = open_dataset(data, split)
    fr, st = [], []
    for i in range(len(src)):
        ep = src[i]
        if ep.get("state") is None:
            raise ValueError(f"{data}: split {split!r} episode {i} has no field 'state' (the probe's target)")
        fr.append(ep["frames"])
        st.append(ep["state"][:, :5])
    f, s = np.concatenate(fr), np.concatenate(st).astype(np.float64)
    idx = np.random.default_rng(seed).permutation(len(f))[:max_frames]
    return f[idx], s[idx]


def targets(state: np.ndarray) -> np.ndarray:
    """agent xy, block xy (px) and the block angle as (cos, sin) scaled to px-like magnitude."""
    return np.concatenate([state[:, :4], 100.0 * np.cos(state[:, 4:5]), 100.0 * np.sin(state[:, 4:5])], -1)


def errors(pred: np.ndarray, state: np.ndarray) -> dict[str, float]:
    ang = np.arctan2(pred[:, 5], pred[:, 4])
    d_ang = np.degrees(np.abs((ang - state[:, 4] + np.pi) % (2 * np.pi) - np.pi))
    return {
        "agent_rms_px": float(np.sqrt(np.mean(np.sum((pred[:, :2] - state[:, :2]) ** 2, -1)))),
        "block_rms_px": float(np.sqrt(np.mean(np.sum((pred[:, 2:4] - state[:, 2:4]) ** 2, -1)))),
        "angle_median_deg": float(np.median(d_ang)),
    }


def ridge(xtr: np.ndarray, ytr: np.ndarray, xte: np.ndarray, lam: float) -> np.ndarray:
    mu, sd = xtr.mean(0), np.maximum(xtr.std(0), 1e-2)  # constant inputs (pixels) stay finite
    a, b = (xtr - mu) / sd, (xte - mu) / sd
    a1, b1 = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
    w = np.linalg.solve(a1.T @ a1 + lam * np.eye(a1.shape[1]), a1.T @ ytr)
    return b1 @ w


def mlp(xtr: np.ndarray, ytr: np.ndarray, xte: np.ndarray, steps: int, seed: int = 0) -> np.ndarray:
    """A 2-layer MLP (256 GELU units) fitted by Adam on MSE of standardised targets."""
    mu, sd = xtr.mean(0), np.maximum(xtr.std(0), 1e-2)  # constant inputs (pixels) stay finite
    ym, ys = ytr.mean(0), ytr.std(0) + 1e-6
    a, b = jnp.asarray((xtr - mu) / sd, jnp.float32), jnp.asarray((xte - mu) / sd, jnp.float32)
    y = jnp.asarray((ytr - ym) / ys, jnp.float32)
    k1, k2 = jax.random.split(jax.random.key(seed))
    d, h = a.shape[1], 256
    p = {
        "w1": jax.random.normal(k1, (d, h)) / np.sqrt(d),
        "b1": jnp.zeros(h),
        "w2": jax.random.normal(k2, (h, y.shape[1])) / np.sqrt(h),
        "b2": jnp.zeros(y.shape[1]),
    }

    def f(p, x):
        return jax.nn.gelu(x @ p["w1"] + p["b1"]) @ p["w2"] + p["b2"]

    opt = optax.adamw(1e-3, weight_decay=1e-4)
    s = opt.init(p)

    @jax.jit
    def step(p, s, key):
        i = jax.random.randint(key, (256,), 0, a.shape[0])
        g = jax.grad(lambda p: jnp.mean((f(p, a[i]) - y[i]) ** 2))(p)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s

    key = jax.random.key(seed + 1)
    for _ in range(steps):
        key, k = jax.random.split(key)
        p, s = step(p, s, k)
    return np.asarray(f(p, b)) * ys + ym


def probe(vae: str, data: str, max_frames: int, mlp_steps: int) -> dict:
    cfg = read_vae_config(vae)
    enc = vae_encoder(vae)
    ftr, str_ = frames_and_state(data, "train", max_frames)
    fte, ste = frames_and_state(data, "val", max_frames // 4)
    z = cfg.z_channels
    xtr = enc(ftr)[..., :z].reshape(len(ftr), -1)
    xte = enc(fte)[..., :z].reshape(len(fte), -1)
    ytr = targets(str_)
    row = {"vae": vae, "resolution": cfg.resolution, "latent_shape": list(enc(ftr[:1]).shape[1:-1]) + [z]}
    row["n_train"], row["n_heldout"] = len(ftr), len(fte)
    row["mean"] = errors(np.broadcast_to(ytr.mean(0), (len(fte), ytr.shape[1])), ste)
    row["ridge"] = errors(ridge(xtr, ytr, xte, lam=10.0), ste)
    if mlp_steps:
        row["mlp"] = errors(mlp(xtr, ytr, xte, mlp_steps), ste)
    return row


def probe_pixels(data: str, res: int, max_frames: int, mlp_steps: int) -> dict:
    """The same probes from the frames themselves, bilinearly resized to ``res`` (what a VAE of
    that resolution is given): how much of the state the input still shows."""
    from uva_jax.training.vae_trainer import preprocess

    ftr, str_ = frames_and_state(data, "train", max_frames)
    fte, ste = frames_and_state(data, "val", max_frames // 4)

    def flat(f: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(preprocess(f[i : i + 256], res)) for i in range(0, len(f), 256)]).reshape(
            len(f), -1
        )

    xtr, xte, ytr = flat(ftr), flat(fte), targets(str_)
    row = {"vae": f"pixels@{res}", "resolution": res, "latent_shape": [res, res, 3]}
    row["n_train"], row["n_heldout"] = len(ftr), len(fte)
    row["mean"] = errors(np.broadcast_to(ytr.mean(0), (len(fte), ytr.shape[1])), ste)
    row["ridge"] = errors(ridge(xtr, ytr, xte, lam=10.0), ste)
    if mlp_steps:
        row["mlp"] = errors(mlp(xtr, ytr, xte, mlp_steps), ste)
    return row


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", required=True, help="a dataset with a 'state' field (uva-demo's data/)")
    p.add_argument("--vae", action="append", default=[], help="a uva-train-vae workdir (repeatable)")
    p.add_argument("--pixels", action="append", type=int, default=[], help="also probe the frames resized to RES")
    p.add_argument("--max-frames", type=int, default=8000)
    p.add_argument("--mlp-steps", type=int, default=3000, help="0: ridge only")
    p.add_argument("--json", default="", help="also write the rows here")
    a = p.parse_args()
    rows = [probe(v, a.data, a.max_frames, a.mlp_steps) for v in a.vae]
    rows += [probe_pixels(a.data, r, a.max_frames, a.mlp_steps) for r in a.pixels]
    print(f"device: {jax.devices()[0].device_kind}")
    print("| VAE | res | latent | probe | agent RMS px | block RMS px | angle median deg |")
    print("| --- | ---: | --- | --- | ---: | ---: | ---: |")
    for r in rows:
        for k in ("mean", "ridge", "mlp"):
            if k in r:
                e = r[k]
                print(
                    f"| {r['vae']} | {r['resolution']} | {'x'.join(map(str, r['latent_shape']))} | {k} | "
                    f"{e['agent_rms_px']:.1f} | {e['block_rms_px']:.1f} | {e['angle_median_deg']:.1f} |"
                )
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
