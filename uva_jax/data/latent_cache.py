"""Latent cache: VAE posterior moments (mean, logvar) of every frame, for the clean frames and for
K augmented variants of each episode, so training samples latents exactly as the frozen VAE would
(``posterior.sample() * scale``) without running the encoder.

Augmentation parameters are drawn once per (episode, variant) and applied to all its frames, so
every window cut from a variant is consistently augmented (the official per-clip semantics); a
window draws one of the K+1 variants at random (variant 0 = no augmentation).

Layout: ``DIR/cache.json`` (shape, dtype, K, encoder config digest) and one ``ep_{i:06d}.npy``
per episode of shape (K+1, T, h, w, 2z), float16 by default; written atomically.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from uva_jax.data.episodes import DataError
from uva_jax.data.transforms import AugmentConfig, augment_clip
from uva_jax.utils.progress import StepBar

EncodeFn = Callable[[np.ndarray], np.ndarray]  # frames (N, H, W, 3) uint8 -> moments (N, h, w, 2z)


def build_latent_cache(
    episodes: Any,
    encode: EncodeFn,
    out_dir: str | Path,
    *,
    variants: int = 0,
    augment: AugmentConfig | None = None,
    seed: int = 0,
    dtype: str = "float16",
    chunk: int = 256,
    progress: bool = True,
    info: Mapping[str, Any] | None = None,
) -> Path:
    """Encode every frame of every episode (and ``variants`` augmented copies) into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bar = StepBar(  # "compiling" while the encoder compiles for the first chunk
        total=len(episodes), desc="latent cache", unit="ep", disable=not progress
    )
    shape = None
    for i in range(len(episodes)):
        ep = episodes[i]
        frames = np.asarray(ep["frames"])
        rng = np.random.default_rng([seed, i])
        clips = [frames] + [augment_clip(frames, rng, augment or AugmentConfig()) for _ in range(variants)]
        mom = []
        for clip in clips:
            parts = [np.asarray(encode(clip[j : j + chunk])) for j in range(0, len(clip), chunk)]
            mom.append(np.concatenate(parts).astype(dtype))
        arr = np.stack(mom)
        shape = arr.shape[2:]
        tmp = out / f".ep_{i:06d}.npy.tmp"
        with open(tmp, "wb") as f:
            np.save(f, arr)
        os.replace(tmp, out / f"ep_{i:06d}.npy")
        bar.update(1)
    bar.close()
    meta = {"episodes": len(episodes), "variants": variants, "dtype": dtype, "moment_shape": list(shape or ())}
    meta.update(info or {})
    tmp = out / ".cache.json.tmp"
    tmp.write_text(json.dumps(meta, indent=2))
    os.replace(tmp, out / "cache.json")
    return out


class LatentCache:
    """Read side: ``cache[i]`` -> (K+1, T, h, w, 2z) moments of episode ``i`` (memory-mapped)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        meta_file = self.path / "cache.json"
        if not meta_file.is_file():
            raise DataError(
                "latent cache metadata missing (incomplete build?)", source=str(meta_file), field="cache.json"
            )
        self.meta = json.loads(meta_file.read_text())

    def __len__(self) -> int:
        return int(self.meta["episodes"])

    def __getitem__(self, i: int) -> np.ndarray:
        f = self.path / f"ep_{i:06d}.npy"
        try:
            return np.load(f, mmap_mode="r")
        except (OSError, ValueError) as e:
            raise DataError(f"cannot read cached moments ({e})", source=str(f), episode=i, field="moments") from e


class CachedEpisodes:
    """Episodes whose ``frames`` are replaced by cached moments of one random variant per access.

    Wraps an episode source so :class:`uva_jax.data.loader.WindowSource` yields
    ``history_moments`` / ``future_moments`` instead of frames (see ``extract_window``)."""

    def __init__(self, episodes: Any, cache: LatentCache, seed: int = 0):
        if len(cache) != len(episodes):
            raise DataError(
                f"cache has {len(cache)} episodes, dataset has {len(episodes)}",
                source=str(cache.path),
                field="episodes",
            )
        self.episodes, self.cache = episodes, cache
        self.rng = np.random.default_rng(seed)
        if hasattr(episodes, "lengths"):
            self.lengths = list(episodes.lengths)
        # each episode's fields other than its frames (actions, states: small), decoded once: the
        # frames the cache replaces are the costly part of a decode and are never needed again
        self._fields: dict[int, dict[str, Any]] = {}

    def __getstate__(self) -> dict[str, Any]:  # worker processes decode their own
        return {**self.__dict__, "_fields": {}}

    def __len__(self) -> int:
        return len(self.episodes)

    def __getitem__(self, i: int) -> dict[str, Any]:
        fields = self._fields.get(i)
        if fields is None:
            fields = {k: v for k, v in self.episodes[i].items() if k != "frames"}
            self._fields[i] = fields
        ep = dict(fields)
        mom = self.cache[i]
        ep["moments"] = mom
        ep.setdefault("length", mom.shape[1])
        return ep
