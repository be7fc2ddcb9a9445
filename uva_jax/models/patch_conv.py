"""A 2-D convolution that runs as one matmul over its input patches when its output is small
(``VAEConfig.conv_matmul_rows``).

Why: on a GPU, XLA runs each convolution as a cuDNN call that it launches from the host on its
own, outside the CUDA graphs (command buffers) that hold the fusions and matmuls around it. At
B = 1 the VAE's low-resolution convolutions take 10-40 µs of GPU time each, but the host needs
20-50 µs to launch each one, so the encoder is paced by the host (an H100 trace of the B = 1
policy, 2026-12-25: 2.1 ms idle in a 4.3 ms encode; docs/RESULTS.md, run 11). As a matmul
(explicit zero padding, the k x k shifted views concatenated channel-wise, one ``dot`` with the
kernel reshaped to (k·k·Cin, Cout)) the convolution joins the graphs. The patches cost k² x the
input's memory, so only outputs of at most ``matmul_rows`` rows (N x H_out x W_out) take this path;
larger ones stay cuDNN convolutions.

The parameters (``kernel`` (k, k, Cin, Cout), ``bias``) and values are ``nnx.Conv``'s (to the
matmul's summation order), so checkpoints and conversion do not change.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

Array = jax.Array


def conv_pads(
    shape: tuple[int, ...], kernel: tuple[int, int], strides: tuple[int, int], padding
) -> list[tuple[int, int]]:
    """The (lo, hi) zero padding of H and W that ``lax.conv_general_dilated`` applies for ``padding``
    (a string such as "SAME" / "VALID", or explicit pairs)."""
    if isinstance(padding, str):
        return [tuple(p) for p in jax.lax.padtype_to_pads(shape[1:3], kernel, strides, padding)]
    if isinstance(padding, int):
        return [(padding, padding)] * 2
    return [(p, p) if isinstance(p, int) else tuple(p) for p in padding]


def conv_out_hw(shape: tuple[int, ...], kernel: tuple[int, int], strides: tuple[int, int], padding) -> tuple[int, int]:
    """(H_out, W_out) of the convolution of an NHWC ``shape``."""
    (plo, phi), (qlo, qhi) = conv_pads(shape, kernel, strides, padding)
    return (
        (shape[1] + plo + phi - kernel[0]) // strides[0] + 1,
        (shape[2] + qlo + qhi - kernel[1]) // strides[1] + 1,
    )


def patch_matmul_conv(x: Array, kernel: Array, bias: Array | None, strides: tuple[int, int], padding) -> Array:
    """``lax.conv_general_dilated`` (NHWC x HWIO, no dilation or groups) + bias, as one matmul over
    the k x k patches of ``x``."""
    kh, kw, cin, cout = kernel.shape
    if x.ndim != 4 or x.shape[-1] != cin:
        raise ValueError(f"patch_matmul_conv: x {x.shape} is not NHWC with {cin} channels (kernel {kernel.shape})")
    (plo, phi), (qlo, qhi) = conv_pads(x.shape, (kh, kw), strides, padding)
    xp = jnp.pad(x, ((0, 0), (plo, phi), (qlo, qhi), (0, 0)))
    sh, sw = strides
    ho, wo = conv_out_hw(x.shape, (kh, kw), strides, padding)
    views = [
        xp[:, dy : dy + sh * (ho - 1) + 1 : sh, dx : dx + sw * (wo - 1) + 1 : sw, :]
        for dy in range(kh)
        for dx in range(kw)
    ]
    patches = views[0] if len(views) == 1 else jnp.concatenate(views, axis=-1)
    y = jnp.dot(patches, kernel.reshape(kh * kw * cin, cout))
    return y if bias is None else y + bias


def _ones(d) -> bool:
    return d is None or (d == 1 if isinstance(d, int) else all(v == 1 for v in d))


class PatchConv(nnx.Conv):
    """``nnx.Conv`` (2-D, NHWC) that computes outputs of at most ``matmul_rows`` rows
    (N x H_out x W_out) with :func:`patch_matmul_conv`; 0: never (always ``nnx.Conv``)."""

    def __init__(self, *args, matmul_rows: int = 0, **kwargs):
        super().__init__(*args, **kwargs)
        self.matmul_rows = int(matmul_rows)

    def __call__(self, inputs: Array, out_sharding=None) -> Array:
        if not self._as_matmul(inputs):
            return super().__call__(inputs, out_sharding=out_sharding)
        bias = self.bias[...] if self.bias is not None else None
        x, kernel, bias = self.promote_dtype((inputs, self.kernel[...], bias), dtype=self.dtype)
        return patch_matmul_conv(x, kernel, bias, self._strides(), self.padding)

    def _strides(self) -> tuple[int, int]:
        s = self.strides if self.strides is not None else 1
        return (s, s) if isinstance(s, int) else tuple(s)

    def _as_matmul(self, x: Array) -> bool:
        if self.matmul_rows <= 0 or x.ndim != 4 or len(self.kernel_size) != 2 or self.mask is not None:
            return False
        plain = all(_ones(d) for d in (self.input_dilation, self.kernel_dilation))
        if not plain or self.feature_group_count != 1 or self.padding in ("CIRCULAR", "REFLECT", "CAUSAL"):
            return False
        ho, wo = conv_out_hw(x.shape, self.kernel_size, self._strides(), self.padding)
        return x.shape[0] * ho * wo <= self.matmul_rows
