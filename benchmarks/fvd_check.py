"""Checks of our FVD (uva_jax.evaluation.video_metrics) against the reference conventions.

    python benchmarks/fvd_check.py                  # CPU-sized (a few minutes on 2 cores)
    python benchmarks/fvd_check.py --n 256 --counts 16,64,256,1024 --json out.json   # GPU

Prints tables:

1. anchor: the reference example (google-research frechet_video_distance/example.py: 16 black vs
   16 white clips of 15 frames, "should be around 131"), with the TF-Hub BatchNorm eps and with
   the official UVA copy's eps (1e-5);
2. resize: our 224 resize against the official UVA one (torch ``F.interpolate`` bilinear,
   align_corners=False, shorter side + centre crop; torch when importable, else the same
   formula in numpy), the TF1 reference's ``resize_bilinear`` (legacy, no half-pixel centres)
   and an antialiased resize; pixel error and FVD between the same clips preprocessed both ways;
3. features: 400-d logits (FVD) vs 1024-d pooled features, and the BatchNorm eps, on clips
   against noisy copies;
4. short clips: UVA's 4- and 8-frame clips under the official x4 repeat and alternatives;
5. clip count: FVD between two independent draws of the same synthetic distribution (true value
   0) and against a blurred draw, with bootstrap intervals, for several clip counts.

Synthetic clips: moving squares on textured backgrounds, 4 frames (UVA's predicted horizon) at
128x128 unless stated. They are not robot videos; the point is the conventions and the
statistics, not the absolute numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.ndimage

from uva_jax.evaluation import video_metrics as vm


def synthetic_clips(n: int, t: int = 4, size: int = 128, seed: int = 0) -> np.ndarray:
    """(n, t, size, size, 3) uint8: 1-3 moving squares over a smooth random background."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, t, size, size, 3), np.float32)
    yy, xx = np.mgrid[0:size, 0:size] / size
    for i in range(n):
        c0, c1 = rng.uniform(0, 1, 3), rng.uniform(0, 1, 3)
        ang = rng.uniform(0, 2 * np.pi)
        ramp = np.cos(ang) * yy + np.sin(ang) * xx
        bg = c0 + (c1 - c0) * ramp[..., None] * 0.7
        squares = []
        for _ in range(rng.integers(1, 4)):
            s = int(rng.integers(size // 10, size // 4))
            squares.append((rng.uniform(0, size - s, 2), rng.normal(0, size / 25, 2), s, rng.uniform(0, 1, 3)))
        for k in range(t):
            frame = bg.copy()
            for pos, vel, s, col in squares:
                y, x = np.clip(pos + k * vel, 0, size - s).astype(int)
                frame[y : y + s, x : x + s] = col
            out[i, k] = frame
    return (np.clip(out, 0, 1) * 255).round().astype(np.uint8)


def blur(videos: np.ndarray, sigma: float) -> np.ndarray:
    f = scipy.ndimage.gaussian_filter(videos.astype(np.float32), sigma=(0, 0, sigma, sigma, 0))
    return np.clip(f, 0, 255).round().astype(np.uint8)


def add_noise(videos: np.ndarray, sigma: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(videos / 255.0 + sigma * rng.normal(size=videos.shape), 0, 1).astype(np.float32)


# ---------------------------------------------------------------------------------- resizes


def _bilinear_axis_weights(n_in: int, n_out: int, half_pixel: bool) -> np.ndarray:
    """(n_out, n_in) interpolation matrix: torch align_corners=False (half_pixel) or TF1
    resize_bilinear's legacy mapping src = dst * n_in / n_out."""
    scale = n_in / n_out
    dst = np.arange(n_out, dtype=np.float64)
    src = (dst + 0.5) * scale - 0.5 if half_pixel else dst * scale
    src = np.clip(src, 0, None)
    i0 = np.minimum(np.floor(src).astype(int), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    lam = src - i0
    w = np.zeros((n_out, n_in))
    np.add.at(w, (np.arange(n_out), i0), 1 - lam)
    np.add.at(w, (np.arange(n_out), i1), lam)
    return w


def _short_side_target(h: int, w: int, size: int) -> tuple[int, int]:
    scale = size / min(h, w)
    return (size, math.ceil(w * scale)) if h < w else (math.ceil(h * scale), size)


def resize_numpy(frames: np.ndarray, size: int, half_pixel: bool, crop: bool) -> np.ndarray:
    """frames (M, H, W, C) float in [0, 1] -> (M, size, size, C)."""
    m, h, w, c = frames.shape
    th, tw = _short_side_target(h, w, size) if crop else (size, size)
    wy, wx = _bilinear_axis_weights(h, th, half_pixel), _bilinear_axis_weights(w, tw, half_pixel)
    out = np.einsum("yh,mhwc->mywc", wy, frames.astype(np.float64), optimize=True)
    out = np.einsum("mywc,xw->myxc", out, wx, optimize=True)
    h0, w0 = (th - size) // 2, (tw - size) // 2
    return out[:, h0 : h0 + size, w0 : w0 + size]


def resize_torch_official(frames: np.ndarray, size: int) -> np.ndarray | None:
    """The official UVA preprocessing's resize (torch), or None without torch."""
    try:
        import torch
        import torch.nn.functional as F
    except ImportError:
        return None
    x = torch.from_numpy(np.ascontiguousarray(frames.transpose(0, 3, 1, 2))).float()
    th, tw = _short_side_target(x.shape[2], x.shape[3], size)
    x = F.interpolate(x, size=(th, tw), mode="bilinear", align_corners=False)
    h0, w0 = (th - size) // 2, (tw - size) // 2
    return x[:, :, h0 : h0 + size, w0 : w0 + size].permute(0, 2, 3, 1).numpy()


def ours_resize(frames: np.ndarray, size: int = 224) -> np.ndarray:
    return np.asarray(vm._resize_frames(jnp.asarray(frames, jnp.float32), size, "crop"))


def antialiased_resize(frames: np.ndarray, size: int = 224) -> np.ndarray:
    m, h, w, c = frames.shape
    th, tw = _short_side_target(h, w, size)
    x = jax.image.resize(jnp.asarray(frames, jnp.float32), (m, th, tw, c), "bilinear", antialias=True)
    h0, w0 = (th - size) // 2, (tw - size) // 2
    return np.asarray(x[:, h0 : h0 + size, w0 : w0 + size])


class PreResized(vm.I3DFeatures):
    """I3DFeatures fed with frames already resized to 224 by another convention."""

    def __init__(self, resize_fn, **kw):
        super().__init__(**kw)
        self._resize_fn = resize_fn

    def __call__(self, videos):
        v = vm._check_videos(videos)
        n, t, h, w, c = v.shape
        frames = (v.astype(np.float32) / 255.0 if v.dtype == np.uint8 else v).reshape(n * t, h, w, c)
        r = np.clip(self._resize_fn(frames), 0, 1).astype(np.float32).reshape(n, t, 224, 224, c)
        return super().__call__(r)  # 224 already: our resize is the identity


# ---------------------------------------------------------------------------------- report


def table(title: str, header: list[str], rows: list[list]) -> None:
    print(f"\n## {title}\n")
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---" for _ in header) + "|")
    for r in rows:
        print("| " + " | ".join(f"{x:.4g}" if isinstance(x, float) else str(x) for x in r) + " |")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=8, help="clips per set in sections 2-4")
    p.add_argument("--counts", default="16", help="clip counts for section 5, comma separated")
    p.add_argument("--n-boot", type=int, default=200)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args()
    counts = [int(c) for c in args.counts.split(",") if c]
    results: dict = {"device": str(jax.devices()[0]), "n": args.n}
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), clips per set: {args.n}")
    t_start = time.perf_counter()
    bs = args.batch

    # 1. anchor ------------------------------------------------------------------------------
    black = np.zeros((1, 15, 64, 64, 3), np.uint8)
    white = np.full((1, 15, 64, 64, 3), 255, np.uint8)
    rows = []
    for name, eps in (("TF-Hub BN eps 1e-3 (ours, default)", 1e-3), ("official UVA copy, BN eps 1e-5", 1e-5)):
        ex = vm.I3DFeatures(batch_size=2, short_clip_repeat=1, bn_eps=eps)
        f = ex(np.concatenate([black, white]))
        rows.append([name, float(np.sum((f[0] - f[1]) ** 2))])
    rows.append(["reference: example.py comment", "around 131"])
    rows.append(["reference: JunyaoHu's PyTorch port (in Araachie/frechet_video_distance-pytorch- issue #1)", "134"])
    table("1. anchor: FVD(16 black, 16 white clips; 15 frames, 64x64)", ["network", "FVD"], rows)
    results["anchor"] = rows[:2]

    # 2. resize ------------------------------------------------------------------------------
    rng = np.random.default_rng(0)
    rows = []
    for h, w in ((256, 256), (96, 96), (128, 160)):
        fr = scipy.ndimage.gaussian_filter(rng.uniform(size=(4, h, w, 3)), sigma=(0, 1.5, 1.5, 0))
        fr = ((fr - fr.min()) / (fr.max() - fr.min())).astype(np.float32)
        ours = ours_resize(fr)
        official = resize_torch_official(fr, 224)
        src = "torch"
        if official is None:
            official, src = resize_numpy(fr, 224, half_pixel=True, crop=True), "numpy formula"
        tf1 = resize_numpy(fr, 224, half_pixel=False, crop=True)  # interpolation convention only
        aa = antialiased_resize(fr)
        rows.append(
            [
                f"{h}x{w}",
                f"{2 * np.abs(ours - official).max():.2e} ({src})",
                f"{2 * np.abs(ours - tf1).max():.3f}",
                f"{2 * np.abs(ours - aa).max():.3f}",
            ]
        )
    table(
        "2a. resize to 224: max |ours - other| in [-1, 1] units (non-square: shorter side + centre crop; "
        "the TF reference would stretch instead)",
        ["frames", "official UVA (F.interpolate, align_corners=False)", "TF1 resize_bilinear (legacy)", "antialiased"],
        rows,
    )
    results["resize_pixels"] = rows

    clips = synthetic_clips(args.n, t=4, size=256, seed=1)
    ex = vm.I3DFeatures(batch_size=bs)
    f_ours = ex(clips)
    f_other = synthetic_clips(args.n, t=4, size=256, seed=2)
    spread = vm.fvd(f_ours, ex(f_other))
    rows = [["ours vs an independent set of clips (scale)", spread, "-"]]
    for name, fn in (
        ("TF1 resize_bilinear (legacy)", lambda x: resize_numpy(x, 224, half_pixel=False, crop=False)),
        ("antialiased bilinear", antialiased_resize),
    ):
        f_var = PreResized(fn, batch_size=bs)(clips)
        rel = float(np.linalg.norm(f_var - f_ours, axis=1).mean() / np.linalg.norm(f_ours, axis=1).mean())
        rows.append([f"same clips, {name}", vm.fvd(f_ours, f_var), rel])
    f_def = vm.I3DFeatures(batch_size=bs, precision="default")(clips)
    rel = float(np.linalg.norm(f_def - f_ours, axis=1).mean() / np.linalg.norm(f_ours, axis=1).mean())
    rows.append(["same clips, precision='default' (TF32 convs on GPUs)", vm.fvd(f_ours, f_def), rel])
    table(
        f"2b. resize convention -> FVD between the same {args.n} clips (256x256, 4 frames x4)",
        ["comparison", "FVD", "mean |df| / |f|"],
        rows,
    )
    results["resize_fvd"] = rows

    # 3. features ----------------------------------------------------------------------------
    pool = vm.I3DFeatures(batch_size=bs, feature="pool")
    eps5 = vm.I3DFeatures(batch_size=bs, bn_eps=1e-5)
    p_real, e_real = pool(clips), eps5(clips)
    rows = []
    for sigma in (0.02, 0.05, 0.1):
        noisy = add_noise(clips, sigma)
        rows.append([sigma, vm.fvd(f_ours, ex(noisy)), vm.fvd(p_real, pool(noisy)), vm.fvd(e_real, eps5(noisy))])
    table(
        f"3. feature choice: FVD(clips, clips + noise), {args.n} clips",
        ["noise sigma", "logits 400-d (FVD)", "pool 1024-d", "logits, BN eps 1e-5 (official UVA)"],
        rows,
    )
    results["features"] = rows

    # 4. short clips -------------------------------------------------------------------------
    rows = []
    for t, variants in ((4, ((4, "official: x4 -> 16"),)), (8, ((4, "official: x4 -> 32"), (2, "x2 -> 16")))):
        c = synthetic_clips(args.n, t=t, size=128, seed=3)
        noisy = add_noise(c, 0.05)
        for rep, name in variants:
            e = vm.I3DFeatures(batch_size=bs, short_clip_repeat=rep)
            rows.append([f"{t} frames", name, vm.fvd(e(c), e(noisy))])
        if t == 8:
            e = vm.I3DFeatures(batch_size=bs, short_clip_repeat=1)
            try:
                e(c)
                rows.append([f"{t} frames", "no repeat", "ran"])
            except ValueError as err:
                rows.append([f"{t} frames", "no repeat", f"ValueError: {str(err)[:60]}..."])
    table(f"4. short clips: FVD(clips, clips + noise 0.05), {args.n} clips, 128x128", ["clip", "rule", "FVD"], rows)
    results["short_clips"] = rows

    # 5. clip count --------------------------------------------------------------------------
    rows = []
    nmax = max(counts)
    a_clips = synthetic_clips(nmax, t=4, size=128, seed=10)
    b_clips = synthetic_clips(nmax, t=4, size=128, seed=11)
    bb_clips = blur(b_clips, 1.5)
    ex(a_clips[:bs])  # compile for this shape
    t0 = time.perf_counter()
    fa, fb, fbb = ex(a_clips), ex(b_clips), ex(bb_clips)
    feat_s = time.perf_counter() - t0
    for n in counts:
        same, (lo, hi) = vm.fvd_with_interval(fa[:n], fb[:n], n_boot=args.n_boot, seed=n)
        deg, (dlo, dhi) = vm.fvd_with_interval(fa[:n], fbb[:n], n_boot=args.n_boot, seed=n)
        # spread over disjoint re-draws at this count (as many as fit in nmax)
        k = max(1, min(8, nmax // n))
        redraw = [vm.fvd(fa[i * n : (i + 1) * n], fb[i * n : (i + 1) * n]) for i in range(k)] if k > 1 else []
        rows.append(
            [
                n,
                f"{same:.1f} [{lo:.1f}, {hi:.1f}]",
                f"{np.mean(redraw):.1f} +- {np.std(redraw):.1f} ({k})" if redraw else "-",
                f"{deg:.1f} [{dlo:.1f}, {dhi:.1f}]",
            ]
        )
    table(
        f"5. clip count (4-frame clips x4; {args.n_boot} bootstrap draws, 95%)",
        ["clips", "FVD(A, B), same distribution [95%]", "disjoint re-draws mean +- sd (k)", "FVD(A, blurred B) [95%]"],
        rows,
    )
    results["counts"] = rows
    n_feat = 3 * nmax
    print(f"\nI3D features for section 5: {n_feat} clips (16 frames) in {feat_s:.1f} s = {n_feat / feat_s:.1f} clips/s")
    print(f"total {time.perf_counter() - t_start:.0f} s")
    results["clips_per_s"] = n_feat / feat_s
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1, default=str)


if __name__ == "__main__":
    main()
