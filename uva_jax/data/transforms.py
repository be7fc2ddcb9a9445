"""numpy transforms shared by training and serving: min-max normalisation and clip augmentation.

``MinMaxNormalizer`` is Diffusion Policy's ``LinearNormalizer`` in ``limits`` mode (per dimension to
[-1, 1], ``range_eps`` 1e-4; constant dimensions are centred instead of scaled). Augmentations draw
**one set of random parameters per clip** and apply it to every frame (official PushT: random
crop 91 -> resize 96 with p 0.5, Gaussian blur k 5 sigma in [0.1, 2] with p 0.5).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class MinMaxNormalizer:
    scale: np.ndarray
    offset: np.ndarray
    input_min: np.ndarray
    input_max: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray, range_eps: float = 1e-4) -> MinMaxNormalizer:
        x = np.asarray(x, np.float64).reshape(-1, np.shape(x)[-1])
        return cls.from_min_max(x.min(0), x.max(0), range_eps)

    @classmethod
    def from_min_max(cls, lo: Any, hi: Any, range_eps: float = 1e-4) -> MinMaxNormalizer:
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        rng = hi - lo
        ignore = rng < range_eps
        rng = np.where(ignore, 2.0, rng)
        scale = 2.0 / rng
        offset = np.where(ignore, -lo, -1.0 - scale * lo)
        return cls(scale.astype(np.float32), offset.astype(np.float32), lo.astype(np.float32), hi.astype(np.float32))

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, np.float32) * self.scale + self.offset).astype(np.float32)

    def unnormalize(self, y: np.ndarray) -> np.ndarray:
        return ((np.asarray(y, np.float32) - self.offset) / self.scale).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {k: np.asarray(getattr(self, k)).tolist() for k in ("scale", "offset", "input_min", "input_max")}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MinMaxNormalizer:
        return cls(*(np.asarray(d[k], np.float32) for k in ("scale", "offset", "input_min", "input_max")))

    def dumps(self) -> str:
        return json.dumps(self.to_dict())


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    crop: int = 91  # random crop side (official 91 of 96); 0 disables
    crop_p: float = 0.5
    blur_kernel: int = 5
    blur_sigma: tuple[float, float] = (0.1, 2.0)
    blur_p: float = 0.5
    color_jitter: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # brightness, contrast, saturation, hue
    color_jitter_p: float = 1.0  # probability of the jitter per clip (UMI's kornia pipeline: 0.8)


def _resize_bilinear(x: np.ndarray, h: int, w: int) -> np.ndarray:
    """(..., H0, W0, C) float -> (..., h, w, C), half-pixel bilinear (upsampling: = antialiased)."""

    def mat(n_in: int, n_out: int) -> np.ndarray:
        src = np.maximum((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0.0)
        i0 = np.minimum(np.floor(src).astype(int), n_in - 1)
        i1 = np.minimum(i0 + 1, n_in - 1)
        lam = src - i0
        m = np.zeros((n_out, n_in))
        np.add.at(m, (np.arange(n_out), i0), 1 - lam)
        np.add.at(m, (np.arange(n_out), i1), lam)
        return m

    return np.einsum("oh,...hwc,pw->...opc", mat(x.shape[-3], h), x, mat(x.shape[-2], w), optimize=True)


def _gaussian_blur(x: np.ndarray, k: int, sigma: float) -> np.ndarray:
    """Separable Gaussian blur with reflect padding (torchvision semantics) over (..., H, W, C)."""
    r = k // 2
    t = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * (t / sigma) ** 2)
    g /= g.sum()
    pad = [(0, 0)] * (x.ndim - 3) + [(r, r), (r, r), (0, 0)]
    xp = np.pad(x, pad, mode="reflect")
    h, w = x.shape[-3], x.shape[-2]
    y = sum(g[i] * xp[..., i : i + h, :, :] for i in range(k))
    return sum(g[i] * y[..., :, i : i + w, :] for i in range(k))


def _grayscale(x: np.ndarray) -> np.ndarray:
    return (0.2989 * x[..., 0] + 0.587 * x[..., 1] + 0.114 * x[..., 2])[..., None]


def _hue_shift(x: np.ndarray, shift: float) -> np.ndarray:
    """Rotate hue by ``shift`` (fraction of a turn) in HSV space; x in [0, 1]."""
    mx, mn = x.max(-1), x.min(-1)
    d = mx - mn
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    safe = np.where(d > 0, d, 1.0)
    h = np.where(mx == r, ((g - b) / safe) % 6, np.where(mx == g, (b - r) / safe + 2, (r - g) / safe + 4)) / 6.0
    h = np.where(d > 0, (h + shift) % 1.0, 0.0)
    s = np.where(mx > 0, d / np.where(mx > 0, mx, 1.0), 0.0)
    v = mx
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    sel = [np.stack(c, -1) for c in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))]
    out = np.zeros_like(x)
    for k in range(6):
        out = np.where((i == k)[..., None], sel[k], out)
    return out


def augment_clip(frames: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig = AugmentConfig()) -> np.ndarray:
    """Augment a clip (T, H, W, 3) uint8 with one set of random parameters for all its frames."""
    x = frames.astype(np.float32) / 255.0
    t, h, w, _ = x.shape
    if cfg.crop and cfg.crop < min(h, w) and rng.random() < cfg.crop_p:
        i, j = rng.integers(0, h - cfg.crop + 1), rng.integers(0, w - cfg.crop + 1)
        x = _resize_bilinear(x[:, i : i + cfg.crop, j : j + cfg.crop], h, w)
    if cfg.blur_kernel and rng.random() < cfg.blur_p:
        x = _gaussian_blur(x, cfg.blur_kernel, float(rng.uniform(*cfg.blur_sigma)))
    b, c, s, hue = cfg.color_jitter
    # the extra draw only when p < 1, so the streams of configs without it stay as they were
    if any(cfg.color_jitter) and (cfg.color_jitter_p >= 1.0 or rng.random() < cfg.color_jitter_p):
        for op in rng.permutation(4):
            if op == 0 and b:
                x = x * rng.uniform(max(0.0, 1 - b), 1 + b)
            elif op == 1 and c:
                m = _grayscale(x).mean(axis=(1, 2, 3), keepdims=True)
                x = (x - m) * rng.uniform(max(0.0, 1 - c), 1 + c) + m
            elif op == 2 and s:
                gray = _grayscale(x)
                x = (x - gray) * rng.uniform(max(0.0, 1 - s), 1 + s) + gray
            elif op == 3 and hue:
                x = _hue_shift(np.clip(x, 0, 1), float(rng.uniform(-hue, hue)))
            x = np.clip(x, 0.0, 1.0)
    return np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)


def as_normalizer(n: Any) -> MinMaxNormalizer:
    """A MinMaxNormalizer, or its ``to_dict()`` form (checkpoint meta / normalizers.json)."""
    return n if isinstance(n, MinMaxNormalizer) else MinMaxNormalizer.from_dict(n)
