"""Metric writers (process 0 only): JSONL always, TensorBoard when ``tensorboardX`` is installed,
wandb when enabled in config (off by default). Plus the MFU helper."""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import jax

log = logging.getLogger("uva_jax.training")

# dense bf16 peak FLOP/s per chip (no sparsity); fp32 work is counted against the same peak
PEAK_FLOPS = {
    "H100": 989e12,
    "H200": 989e12,
    "A100": 312e12,
    "TPU v4": 275e12,
    "TPU v5 lite": 197e12,
    "TPU v5p": 459e12,
    "TPU v6 lite": 918e12,
}


# HBM bandwidth per chip, bytes/s (SXM parts)
PEAK_HBM = {
    "H100": 3.35e12,
    "H200": 4.8e12,
    "A100": 2.04e12,
    "TPU v4": 1.2e12,
    "TPU v5 lite": 0.82e12,
    "TPU v5p": 2.76e12,
    "TPU v6 lite": 1.64e12,
}


def _by_kind(table: dict[str, float], device: Any | None) -> float | None:
    kind = device if isinstance(device, str) else getattr(device or jax.devices()[0], "device_kind", "")
    for name, value in table.items():
        if name.lower() in kind.lower():
            return value
    return None


def peak_flops(device: Any | None = None) -> float | None:
    """Dense bf16 peak FLOP/s of ``device`` (a jax device or a device-kind string; default: the
    first local device); None for unknown kinds."""
    return _by_kind(PEAK_FLOPS, device)


def peak_hbm_bandwidth(device: Any | None = None) -> float | None:
    """HBM bytes/s of ``device`` (as :func:`peak_flops`); None for unknown kinds."""
    return _by_kind(PEAK_HBM, device)


def roofline_ms(flops: float, nbytes: float, device: Any | None = None) -> float | None:
    """The roofline floor of a program in ms: ``max(flops / peak FLOP/s, bytes / HBM bytes/s)``
    on ``device``; None for unknown kinds. Kernel-launch latency is not in it."""
    f, b = peak_flops(device), peak_hbm_bandwidth(device)
    if f is None or b is None:
        return None
    return 1e3 * max(flops / f, nbytes / b)


def step_flops(compiled: Any) -> float | None:
    """FLOPs of one compiled (or lowered) step from XLA's cost analysis (None where unavailable)."""
    try:
        cost = compiled.cost_analysis()
        if isinstance(cost, list | tuple):
            cost = cost[0]
        f = float(cost.get("flops", 0.0))
        return f if f > 0 else None
    except Exception:  # noqa: BLE001 - backend without cost analysis
        return None


def model_flops(model: Any, batch_size: int) -> float | None:
    """Analytic FLOPs of one training step of a UVA model (forward + backward = 3x forward) over
    the trainable part: every weight matrix of the trunk once per token (``2 * kernel params *
    seq_len``), self-attention scores and mixing (``4 * seq_len^2 * width`` per block), the video
    head once per token (x ``batch_mul``; policy / inverse modes skip it in the official code: it
    is counted as if always run), the action head once per action. The frozen VAE encoder is not
    counted. XLA's cost analysis undercounts steps whose matmuls become cuBLAS calls on GPUs
    (13.0 vs 48.5 TFLOP for the paper step at B=32), so MFU uses this count. None for other models."""
    cfg = getattr(model, "config", None)
    if cfg is None or not hasattr(cfg, "seq_len") or not hasattr(model, "abstract_params"):
        return None
    p = model.abstract_params()

    def kernels(tree: Any) -> int:
        return sum(int(x.size) for x in jax.tree.leaves(tree) if len(x.shape) == 2)

    s, d = cfg.seq_len + (cfg.text_tokens if cfg.text_dim else 0), cfg.trunk.width
    blocks = cfg.trunk.encoder_depth + cfg.trunk.decoder_depth
    fwd = 2 * kernels(p.get("trunk", {})) * s + 4 * s * s * d * blocks
    if "video_head" in p:
        fwd += 2 * kernels(p["video_head"]) * cfg.seq_len * cfg.video_head.batch_mul
    if "action_head" in p:
        fwd += 2 * kernels(p["action_head"]) * cfg.n_actions * cfg.action_head.batch_mul
    return float(3 * fwd * batch_size)


class MetricWriter:
    def __init__(self, workdir: str | Path, *, tensorboard: bool = True, wandb: dict | None = None):
        self.active = jax.process_index() == 0
        self.dir = Path(workdir)
        self._jsonl = None
        self._tb = None
        self._wandb = None
        if not self.active:
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        self._jsonl = open(self.dir / "metrics.jsonl", "a", buffering=1)  # noqa: SIM115
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter

                self._tb = SummaryWriter(str(self.dir / "tb"))
            except ImportError:
                log.info("tensorboardX not installed: TensorBoard metrics off")
        if wandb and wandb.get("enabled"):
            import wandb as wb  # optional dependency

            name = wandb.get("name") or None
            self._wandb = wb.init(project=wandb.get("project", "uva_jax"), name=name, dir=str(self.dir), resume="allow")

    def write(self, step: int, metrics: dict[str, Any], prefix: str = "train") -> None:
        if not self.active:
            return
        clean = {}
        for k, v in metrics.items():
            try:
                fv = float(v)
            except (TypeError, ValueError):
                continue
            clean[k] = fv if math.isfinite(fv) else str(fv)
        rec = {"step": int(step), "split": prefix, "time": round(time.time(), 3), **clean}
        self._jsonl.write(json.dumps(rec) + "\n")
        if self._tb is not None:
            for k, v in clean.items():
                if isinstance(v, float):
                    self._tb.add_scalar(f"{prefix}/{k}", v, int(step))
        if self._wandb is not None:
            self._wandb.log({f"{prefix}/{k}": v for k, v in clean.items()}, step=int(step))

    def close(self) -> None:
        if self._jsonl is not None:
            self._jsonl.close()
        if self._tb is not None:
            self._tb.close()
        if self._wandb is not None:
            self._wandb.finish()
