"""Image preprocessing shared by training and inference.

``resize_bilinear`` reproduces ``F.interpolate(mode="bilinear", align_corners=False)`` without
antialias (the official ``resize_image``) exactly, as two small matrix products, which are cheap
and exact on every backend.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


@functools.lru_cache(maxsize=32)
def bilinear_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) interpolation weights, half-pixel centres, edge clamp (PyTorch semantics)."""
    scale = n_in / n_out
    w = np.zeros((n_out, n_in), dtype=np.float64)
    for o in range(n_out):
        src = max((o + 0.5) * scale - 0.5, 0.0)
        i0 = min(int(np.floor(src)), n_in - 1)
        i1 = min(i0 + 1, n_in - 1)
        lam = src - i0
        w[o, i0] += 1.0 - lam
        w[o, i1] += lam
    return w


def resize_bilinear(x: Array, size: int) -> Array:
    """(..., H, W, C) -> (..., size, size, C)."""
    h, w = x.shape[-3], x.shape[-2]
    if (h, w) == (size, size):
        return x
    wh = jnp.asarray(bilinear_matrix(h, size), x.dtype)
    ww = jnp.asarray(bilinear_matrix(w, size), x.dtype)
    return jnp.einsum("oh,...hwc,pw->...opc", wh, x, ww)


def to_model_range(frames: Array) -> Array:
    """uint8 [0, 255] or float [0, 1] frames -> float32 in [-1, 1] (``x*255/127.5 - 1``)."""
    if frames.dtype == jnp.uint8:
        return frames.astype(jnp.float32) / 127.5 - 1.0
    return frames.astype(jnp.float32) * 2.0 - 1.0


def to_unit_range(images: Array) -> Array:
    """Decoded images in [-1, 1] -> float32 [0, 1], clipped."""
    return jnp.clip((images.astype(jnp.float32) + 1.0) / 2.0, 0.0, 1.0)
