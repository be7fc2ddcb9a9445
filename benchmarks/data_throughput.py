"""Input-pipeline throughput: training windows/s at batch 32 on this machine's CPU, from frames
(with and without augmentation) and from a latent cache (VAE moments of K augmented variants).

    python benchmarks/data_throughput.py [--episodes 40] [--length 150] [--batches 30] [--dataset DIR]

Without ``--dataset`` the episodes are synthetic 96x96 PushT-sized clips held in memory; with it
they are read from a dataset written by ``data_pipelines.generate`` (``uva_jax.data.storage``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from uva_jax.data.latent_cache import CachedEpisodes, LatentCache, build_latent_cache
from uva_jax.data.loader import LoaderConfig, WindowSource, make_loader
from uva_jax.data.transforms import AugmentConfig, MinMaxNormalizer
from uva_jax.data.windows import WindowSpec


def synthetic(n: int, length: int) -> list[dict]:
    rng = np.random.default_rng(0)
    return [
        {
            "frames": rng.integers(0, 256, (length, 96, 96, 3), dtype=np.uint8),
            "actions": rng.uniform(0, 512, (length, 2)).astype(np.float32),
            "length": length,
        }
        for _ in range(n)
    ]


def rate(source: WindowSource, cfg: LoaderConfig, batches: int) -> float:
    it = iter(make_loader(source, cfg))
    next(it)
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches * cfg.batch_size / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--length", type=int, default=150)
    p.add_argument("--batches", type=int, default=30)
    p.add_argument("--variants", type=int, default=4)
    p.add_argument("--dataset", default=None)
    args = p.parse_args()
    if args.dataset:
        from uva_jax.data.storage import open_dataset

        eps = open_dataset(args.dataset, "train")
    else:
        eps = synthetic(args.episodes, args.length)
    spec = WindowSpec()
    acts = np.concatenate([eps[i]["actions"] for i in range(min(len(eps), 20))])
    norms = {"action": MinMaxNormalizer.fit(acts)}
    src = WindowSource(eps, spec, norms, act_dim=2)
    rows = [
        ("frames, no augmentation", rate(src, LoaderConfig(batch_size=32, augment=None), args.batches)),
        (
            "frames, crop + blur augmentation",
            rate(src, LoaderConfig(batch_size=32, augment=AugmentConfig()), args.batches),
        ),
    ]
    with tempfile.TemporaryDirectory() as d:
        # moments of a KL-16 VAE on 256^2 inputs: 16x16x32 per frame (a stand-in encoder here)
        fake = lambda f: np.zeros((len(f), 16, 16, 32), np.float32)  # noqa: E731
        build_latent_cache(eps, fake, d, variants=args.variants, progress=False)
        csrc = WindowSource(CachedEpisodes(eps, LatentCache(d)), spec, norms, act_dim=2)
        rows.append(
            (
                f"latent cache ({args.variants} aug. variants)",
                rate(csrc, LoaderConfig(batch_size=32, augment=AugmentConfig()), args.batches),
            )
        )
    print(f"device: cpu ({os.cpu_count()} cores) | batch 32 | {len(eps)} episodes")
    print(f"{'pipeline':<40}{'windows/s':>12}")
    for name, r in rows:
        print(f"{name:<40}{r:>12,.0f}")


if __name__ == "__main__":
    main()
