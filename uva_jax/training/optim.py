"""The official optimizer recipe: AdamW (lr 1e-4, betas (0.9, 0.95), wd 0.02; no decay on 1-D
params and biases), the diffusers ``cosine`` schedule with linear warmup, optional grad clipping,
and the EMA of the weights with the official warmup (``EMAModel``: power 0.75, max 0.9999)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import optax


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-4
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 0.02
    warmup_steps: int = 1000
    total_steps: int = 100_000  # cosine reaches 0 here (the official len(loader) * epochs)
    schedule: str = "cosine"  # cosine | constant (after warmup) | linear
    grad_clip: float = 0.0  # global-norm clip; 0 = off (official)

    @classmethod
    def from_dict(cls, d: Any) -> OptimConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in dict(d).items() if k in names})


def lr_schedule(cfg: OptimConfig) -> optax.Schedule:
    """``lr * step / warmup`` during warmup, then half-cosine to 0 at ``total_steps`` (diffusers'
    ``get_cosine_schedule_with_warmup``; the first optimizer step uses lr 0, as there)."""
    warm = max(1, cfg.warmup_steps)
    span = max(1, cfg.total_steps - cfg.warmup_steps)

    def fn(step):
        step = jnp.asarray(step, jnp.float32)
        w = step / warm
        progress = (step - cfg.warmup_steps) / span
        if cfg.schedule == "cosine":
            after = jnp.maximum(0.0, 0.5 * (1.0 + jnp.cos(math.pi * progress)))
        elif cfg.schedule == "linear":
            after = jnp.maximum(0.0, 1.0 - progress)
        elif cfg.schedule == "constant":
            after = jnp.ones_like(step)
        else:
            raise ValueError(f"optim.schedule: unknown {cfg.schedule!r} (cosine|linear|constant)")
        return cfg.lr * jnp.where(step < cfg.warmup_steps, w, after)

    return fn


def decay_mask(params: Any) -> Any:
    """True where weight decay applies: arrays of >= 2 dims whose name is not ``bias`` (the
    official ``ndim == 1 or name.endswith('.bias')`` exclusion; pos-embeds and fake latents decay)."""

    def one(path, x):
        last = path[-1]
        name = str(getattr(last, "key", getattr(last, "name", last)))
        return bool(x.ndim >= 2 and name != "bias")

    return jax.tree_util.tree_map_with_path(one, params)


def make_optimizer(cfg: OptimConfig) -> optax.GradientTransformation:
    parts = []
    if cfg.grad_clip and cfg.grad_clip > 0:
        parts.append(optax.clip_by_global_norm(cfg.grad_clip))
    parts.append(
        optax.adamw(lr_schedule(cfg), b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay, mask=decay_mask)
    )
    return optax.chain(*parts)


@dataclasses.dataclass(frozen=True)
class EMAConfig:
    power: float = 0.75
    inv_gamma: float = 1.0
    min_value: float = 0.0
    max_value: float = 0.9999
    update_after_step: int = 0

    @classmethod
    def from_dict(cls, d: Any) -> EMAConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in dict(d).items() if k in names})


def ema_decay(cfg: EMAConfig, n_updates: jax.Array | int) -> jax.Array:
    """Decay used by the ``n_updates``-th EMA update (0-based): official ``EMAModel.get_decay``,
    ``s = max(0, n - after - 1)``, ``0`` if ``s == 0`` else ``clip(1 - (1 + s/inv_gamma)^-power)``."""
    s = jnp.maximum(0.0, jnp.asarray(n_updates, jnp.float32) - cfg.update_after_step - 1)
    value = 1.0 - (1.0 + s / cfg.inv_gamma) ** (-cfg.power)
    value = jnp.clip(value, cfg.min_value, cfg.max_value)
    return jnp.where(s <= 0, 0.0, value)


def ema_update(ema: Any, params: Any, decay: jax.Array) -> Any:
    return jax.tree.map(lambda e, p: (e * decay + p.astype(e.dtype) * (1.0 - decay)).astype(e.dtype), ema, params)
