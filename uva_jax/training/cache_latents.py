"""Build a latent cache (:mod:`uva_jax.data.latent_cache`) with a trained VAE: every frame of a
dataset split encoded once (plus ``variants`` augmented copies of each episode), so UVA trains
from posterior moments without running the encoder in every step (``data.latent_cache``).

    build_cache(vae_workdir, data_dir, out_dir, variants=4)        # train/ and val/ under out_dir

Frames are encoded exactly as ``UVA.encode_frames`` does (uint8 -> [-1, 1] -> bilinear resize to
the VAE resolution -> ``moments``), in fixed-size chunks so one compiled program serves every
episode length.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from uva_jax.data.latent_cache import build_latent_cache
from uva_jax.data.storage import open_dataset
from uva_jax.data.transforms import AugmentConfig
from uva_jax.training.vae_trainer import load_vae_params, preprocess, read_vae_config, vae_graphdef
from uva_jax.utils.paths import absolute


def vae_encoder(vae_workdir: str | os.PathLike, chunk: int = 64) -> Callable[[np.ndarray], np.ndarray]:
    """``frames (N, H, W, 3) uint8 -> moments (N, h, w, 2z) float32`` of the VAE in ``vae_workdir``
    (a uva-train-vae workdir, its checkpoints/ or a step dir); one jitted program of ``chunk`` frames."""
    cfg = read_vae_config(vae_workdir)
    params = load_vae_params(vae_workdir)
    graphdef = vae_graphdef(cfg)

    @jax.jit
    def enc(p: Any, frames: jax.Array) -> jax.Array:
        mean, logvar = nnx.merge(graphdef, p).moments(preprocess(frames, cfg.resolution))
        return jnp.concatenate([mean, logvar], axis=-1)

    def encode(frames: np.ndarray) -> np.ndarray:
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != cfg.in_channels or frames.dtype != np.uint8:
            raise ValueError(f"frames must be uint8 (N, H, W, {cfg.in_channels}), got {frames.dtype} {frames.shape}")
        out = []
        for i in range(0, len(frames), chunk):
            part = frames[i : i + chunk]
            pad = np.pad(part, ((0, chunk - len(part)), (0, 0), (0, 0), (0, 0)), mode="edge")
            out.append(np.asarray(enc(params, pad))[: len(part)])
        return np.concatenate(out)

    return encode


def build_cache(
    vae_workdir: str | os.PathLike,
    data_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    variants: int = 4,
    augment: AugmentConfig | None = None,
    splits: tuple[str, ...] = ("train", "val"),
    seed: int = 0,
    progress: bool = True,
) -> dict[str, str]:
    """A latent cache per split under ``out_dir/<split>`` (train: clean + ``variants`` augmented
    copies per episode; the other splits clean only). Returns ``{split: path}`` for the data config
    (``data.latent_cache`` = train, ``data.val_latent_cache`` = val). Relative paths: against the
    current directory (the returned ones are absolute)."""
    vae_workdir, data_dir, out_dir = absolute(vae_workdir), absolute(data_dir), absolute(out_dir)
    have = open_dataset(data_dir, splits[0]).metadata.get("splits", {})  # a missing dataset fails here
    encode = vae_encoder(vae_workdir)
    info = {"vae": vae_workdir, "data": data_dir}
    out: dict[str, str] = {}
    for split in splits:
        if split not in have:  # e.g. a dataset without a val split
            continue
        eps = open_dataset(data_dir, split)
        path = Path(out_dir) / split
        k = variants if split == "train" else 0
        build_latent_cache(eps, encode, path, variants=k, augment=augment, seed=seed, progress=progress, info=info)
        out[split] = str(path)
    return out
