"""Train the KL autoencoder (``AutoencoderKL``) on a dataset's frames: the latent-diffusion
objective without the perceptual term (no LPIPS weights here).

Loss (LDM ``LPIPSWithDiscriminator`` conventions, images in [-1, 1], at the VAE resolution):

- ``rec = l1_weight * |x - x'| + l2_weight * (x - x')^2`` per pixel and channel;
- ``nll = sum(rec / exp(logvar) + logvar) / batch`` with one scalar ``logvar`` (learned when
  ``loss.learn_logvar``; LDM's own optimizer leaves it out, so it stays at ``logvar_init`` there);
- ``kl = sum(KL(q(z|x) || N(0, I))) / batch`` (``DiagonalGaussianDistribution.kl``);
- ``loss = nll + kl_weight * kl``; with ``disc_weight > 0`` and ``step >= disc_start`` also
  ``+ d_weight * disc_factor * g_loss``, ``g_loss = -mean(D(x'))``, the adaptive weight
  ``d_weight = disc_weight * clip(|grad_W nll| / (|grad_W g_loss| + 1e-4), 0, 1e4)`` over the
  decoder's last conv kernel ``W``, and the PatchGAN (``NLayerDiscriminator``, batch-statistics
  BatchNorm) trained with the hinge loss ``0.5 * (mean(relu(1 - D(x))) + mean(relu(1 + D(x'))))``.
  Before ``disc_start`` the discriminator is neither used nor updated (LDM multiplies both terms by
  ``disc_factor = 0`` there, which leaves the Adam parameters unchanged as well).

Frames are sampled uniformly over all frames of the train split (batch of step ``s`` = a function of
``(seed, s)`` only, so resuming reproduces the data order exactly), preprocessed exactly as
``UVA.encode_frames`` does (``to_model_range`` + ``resize_bilinear`` to ``vae.resolution``). The
train step is one jitted pure function of ``(state, frames)``; the batch is sharded over a 1-D
``("data",)`` mesh of all devices, the state is replicated.

PSNR (dB, mean over images of the per-image PSNR, peak 255, recon clipped to [-1, 1]):
``psnr`` = at the model resolution against the resized input; ``psnr_orig`` = the recon resized
back (bilinear, as ``F.interpolate``) to the frame size against the original uint8 frames; for
reference, ``psnr_orig_resize_only`` is that round trip without the autoencoder. The eval
reconstructs from the posterior mean; the train metric uses the sampled posterior.

Workdir: ``config.json``, ``metrics.jsonl`` (``kind`` = ``train`` | ``eval``), ``samples/*.png``
(rows of real | recon at the model resolution), ``checkpoints/`` (:class:`CheckpointManager`;
item ``params`` = the VAE params, the layout of UVA ``params["vae"]``).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import logging
import math
import os
import time
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import AxisType, NamedSharding
from jax.sharding import PartitionSpec as P

from uva_jax.config import VAEConfig, config_to_dict
from uva_jax.data.episodes import DataError
from uva_jax.data.storage import open_dataset
from uva_jax.data.transforms import AugmentConfig, augment_clip
from uva_jax.models.preprocess import bilinear_matrix, resize_bilinear, to_model_range
from uva_jax.models.vae import AutoencoderKL, sample_posterior
from uva_jax.utils.paths import absolute

log = logging.getLogger("uva_jax.vae")

Array = jax.Array
Params = dict[str, Any]

CHECKPOINT_DIR = "checkpoints"
METRICS_FILE = "metrics.jsonl"


# ---- configuration ----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class LossConfig:
    l1_weight: float = 1.0
    l2_weight: float = 0.0
    kl_weight: float = 1e-6
    logvar_init: float = 0.0
    learn_logvar: bool = True
    disc_weight: float = 0.0  # 0 disables the discriminator
    disc_start: int = 50001
    disc_factor: float = 1.0
    disc_layers: int = 3
    disc_ndf: int = 64
    # weight of each pixel's reconstruction error: 1 + fg_weight * |x - batch mean|, channel mean. 0 =
    # off (LDM). Short from-scratch runs on scenes with a static background otherwise learn the mean
    # frame first and the small things that move (the agent, the block) last, or never
    fg_weight: float = 0.0

    @property
    def use_disc(self) -> bool:
        return self.disc_weight > 0 and self.disc_factor > 0


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-4
    b1: float = 0.5
    b2: float = 0.9
    eps: float = 1e-8
    weight_decay: float = 0.0
    warmup_steps: int = 0
    schedule: str = "constant"  # constant | cosine (to 0 at total_steps)
    grad_clip: float = 0.0
    disc_lr: float = 0.0  # 0 = lr
    total_steps: int = 0  # set from train.steps


@dataclasses.dataclass(frozen=True)
class DataConfig:
    train_split: str = "train"
    eval_split: str = "val"
    holdout_fraction: float = 0.05
    frame_stride: int = 1
    max_episodes: int = 0
    max_memory_gb: float = 32.0
    flip_p: float = 0.0
    crop: int = 0
    crop_p: float = 0.5


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 16
    steps: int = 20_000
    log_every: int = 50
    eval_every: int = 1000
    eval_frames: int = 256
    eval_batch: int = 32
    n_samples: int = 8
    save_every: int = 2000
    keep_last: int = 2
    keep_every: int = 0
    async_save: bool = True
    progress: bool = True
    prefetch: int = 2
    time_limit_s: float = 0.0  # wall-clock budget of one run: save and stop after it (0 = none)


@dataclasses.dataclass(frozen=True)
class VAETrainConfig:
    vae: VAEConfig
    loss: LossConfig
    optim: OptimConfig
    data: DataConfig
    train: TrainConfig
    seed: int = 42
    uva_config: str = ""


def _plain(d: Any) -> Any:
    if hasattr(d, "to_dict"):
        d = d.to_dict()
    if isinstance(d, Mapping):
        return {k: _plain(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_plain(v) for v in d]
    return d


def _build(cls: type, values: Mapping[str, Any] | None, where: str) -> Any:
    values = dict(values or {})
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - fields
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {sorted(unknown)}; known: {sorted(fields)}")
    return cls(**{k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in values.items()})


def parse_config(config: Any) -> VAETrainConfig:
    """ConfigDict / nested mapping (``configs/vae_pusht.py``) -> :class:`VAETrainConfig` (validated)."""
    if isinstance(config, VAETrainConfig):
        return config
    d = _plain(config)
    if "vae" not in d:
        raise KeyError("VAE training config has no 'vae' section (see configs/vae_pusht.py)")
    train = _build(TrainConfig, d.get("train"), "train")
    optim = _build(OptimConfig, {**d.get("optim", {}), "total_steps": train.steps}, "optim")
    out = VAETrainConfig(
        vae=_build(VAEConfig, d["vae"], "vae"),
        loss=_build(LossConfig, d.get("loss"), "loss"),
        optim=optim,
        data=_build(DataConfig, d.get("data"), "data"),
        train=train,
        seed=int(d.get("seed", 42)),
        uva_config=str(d.get("uva_config", "") or ""),
    )
    v = out.vae
    if v.resolution % v.stride:
        raise ValueError(f"vae.resolution {v.resolution} is not divisible by the stride {v.stride}")
    if v.ch % v.norm_groups:
        raise ValueError(f"vae.ch {v.ch} is not divisible by vae.norm_groups {v.norm_groups}")
    if optim.schedule not in ("constant", "cosine"):
        raise ValueError(f"optim.schedule: unknown {optim.schedule!r} (constant|cosine)")
    if train.batch_size < 1 or train.steps < 0:
        raise ValueError(f"train.batch_size must be >= 1 and train.steps >= 0 (got {train.batch_size}, {train.steps})")
    if out.data.frame_stride < 1:
        raise ValueError(f"data.frame_stride must be >= 1, got {out.data.frame_stride}")
    return out


def check_uva_compat(vae: VAEConfig, uva_spec: str) -> None:
    """Raise if the VAE config differs from ``model.vae`` of the UVA config ``uva_spec``."""
    from uva_jax.configs_io import load_config, model_config

    want = model_config(load_config(uva_spec)).vae
    if want != vae:
        diff = {
            f.name: (getattr(vae, f.name), getattr(want, f.name))
            for f in dataclasses.fields(VAEConfig)
            if getattr(vae, f.name) != getattr(want, f.name)
        }
        lines = ", ".join(f"{k}: {a!r} here vs {b!r}" for k, (a, b) in diff.items())
        raise ValueError(
            f"the VAE config does not match model.vae of the UVA config {uva_spec!r} ({lines}); "
            "its params would not load into that model (set uva_config='' to skip this check)"
        )


# ---- metrics ----------------------------------------------------------------------------------
def psnr(a: Any, b: Any, *, max_val: float = 255.0) -> Any:
    """Per-image PSNR (dB) of images ``(..., H, W, C)``: ``10 log10(max_val^2 / MSE)`` with the MSE
    over (H, W, C); shape ``(...)`` (a scalar for one image). numpy in -> numpy out, jax -> jax."""
    xp = jnp if isinstance(a, jax.Array) or isinstance(b, jax.Array) else np
    a = xp.asarray(a, xp.float32)
    b = xp.asarray(b, xp.float32)
    if a.shape != b.shape or a.ndim < 3:
        raise ValueError(f"psnr: need two images (..., H, W, C) of one shape, got {a.shape} and {b.shape}")
    mse = xp.mean(xp.square(a - b), axis=(-3, -2, -1))
    return 10.0 * xp.log10(max_val**2 / xp.maximum(mse, 1e-10))


def _to_255(x: Array) -> Array:
    return (jnp.clip(x, -1.0, 1.0) + 1.0) * 127.5


def _resize_hw(x: Array, h: int, w: int) -> Array:
    """(..., H0, W0, C) -> (..., h, w, C), the same bilinear (no antialias) as ``resize_bilinear``."""
    if x.shape[-3:-1] == (h, w):
        return x
    wh = jnp.asarray(bilinear_matrix(x.shape[-3], h), x.dtype)
    ww = jnp.asarray(bilinear_matrix(x.shape[-2], w), x.dtype)
    return jnp.einsum("oh,...hwc,pw->...opc", wh, x, ww)


# ---- loss -------------------------------------------------------------------------------------
def kl_divergence(mean: Array, logvar: Array) -> Array:
    """KL(N(mean, exp(logvar)) || N(0, I)) per example, summed over (h, w, z)."""
    return 0.5 * jnp.sum(jnp.square(mean) + jnp.exp(logvar) - 1.0 - logvar, axis=(1, 2, 3))


def vae_loss(
    x: Array,
    recon: Array,
    mean: Array,
    logvar: Array,
    nll_logvar: Array,
    cfg: LossConfig = LossConfig(),
) -> tuple[Array, dict[str, Array]]:
    """LDM's autoencoder objective without perceptual and GAN terms.

    Args:
        x, recon: (B, H, W, C) images in [-1, 1].
        mean, logvar: posterior moments (B, h, w, z).
        nll_logvar: the scalar learned log-variance of the NLL.
    Returns:
        ``(nll + kl_weight * kl, metrics)``; ``nll``/``kl`` are sums over pixels/latents divided by
        the batch size (LDM), ``rec`` the mean per-pixel reconstruction loss, ``l1`` the mean |x - x'|.
    """
    x = x.astype(jnp.float32)
    d = x - recon.astype(jnp.float32)
    rec = cfg.l1_weight * jnp.abs(d)
    if cfg.l2_weight:
        rec = rec + cfg.l2_weight * jnp.square(d)
    if cfg.fg_weight:
        rec = rec * foreground_weights(x, cfg.fg_weight)
    b = x.shape[0]
    nll = jnp.sum(rec / jnp.exp(nll_logvar) + nll_logvar) / b
    kl = jnp.sum(kl_divergence(mean, logvar)) / b
    loss = nll + cfg.kl_weight * kl
    return loss, {"loss": loss, "nll": nll, "kl": kl, "rec": jnp.mean(rec), "l1": jnp.mean(jnp.abs(d))}


def foreground_weights(x: Array, fg_weight: float) -> Array:
    """Per-pixel loss weights (B, H, W, 1): ``1 + fg_weight * mean_c |x - mean_batch(x)|`` for images
    in [-1, 1]. Pixels that match the batch's average scene (background, a fixed goal marker) keep
    weight 1; pixels of what moves between frames (PushT's agent and block) weigh up to
    ``1 + 2 fg_weight``. Constant (no gradient)."""
    dev = jnp.mean(jnp.abs(x - jnp.mean(x, axis=0, keepdims=True)), axis=-1, keepdims=True)
    return jax.lax.stop_gradient(1.0 + fg_weight * dev)


# ---- PatchGAN discriminator (pix2pix NLayerDiscriminator, as in LDM / taming) ------------------
def _disc_layout(cfg: LossConfig, in_ch: int = 3) -> list[tuple[int, int, int, bool]]:
    """(cin, cout, stride, batchnorm) per 4x4 conv (padding 1)."""
    ndf, n = cfg.disc_ndf, cfg.disc_layers
    out = [(in_ch, ndf, 2, False)]
    mult = 1
    for i in range(1, n):
        prev, mult = mult, min(2**i, 8)
        out.append((ndf * prev, ndf * mult, 2, True))
    prev, mult = mult, min(2**n, 8)
    out.append((ndf * prev, ndf * mult, 1, True))
    out.append((ndf * mult, 1, 1, False))
    return out


def disc_init(key: Array, cfg: LossConfig, in_ch: int = 3) -> Params:
    """LDM ``weights_init``: conv N(0, 0.02), BatchNorm scale N(1, 0.02) and bias 0 (conv biases 0)."""
    params = {}
    for i, (cin, cout, _, bn) in enumerate(_disc_layout(cfg, in_ch)):
        key, kw, kb = jax.random.split(key, 3)
        p = {"kernel": 0.02 * jax.random.normal(kw, (4, 4, cin, cout), jnp.float32)}
        if bn:
            p["scale"] = 1.0 + 0.02 * jax.random.normal(kb, (cout,), jnp.float32)
        p["bias"] = jnp.zeros((cout,), jnp.float32)
        params[f"layer_{i}"] = p
    return params


def disc_apply(params: Params, x: Array, cfg: LossConfig) -> Array:
    """Patch logits (B, h', w', 1); BatchNorm always uses the batch statistics (training mode)."""
    layout = _disc_layout(cfg, x.shape[-1])
    h = x
    for i, (_, _, stride, bn) in enumerate(layout):
        p = params[f"layer_{i}"]
        h = jax.lax.conv_general_dilated(
            h, p["kernel"], (stride, stride), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC")
        )
        if bn:
            mu = jnp.mean(h, axis=(0, 1, 2))
            var = jnp.mean(jnp.square(h - mu), axis=(0, 1, 2))
            h = (h - mu) * jax.lax.rsqrt(var + 1e-5) * p["scale"] + p["bias"]
        else:
            h = h + p["bias"]
        if i < len(layout) - 1:
            h = jax.nn.leaky_relu(h, 0.2)
    return h


def hinge_d_loss(logits_real: Array, logits_fake: Array) -> Array:
    return 0.5 * (jnp.mean(jax.nn.relu(1.0 - logits_real)) + jnp.mean(jax.nn.relu(1.0 + logits_fake)))


# ---- optimizer --------------------------------------------------------------------------------
def lr_schedule(cfg: OptimConfig, lr: float | None = None) -> optax.Schedule:
    """Linear warmup ``lr * (step + 1) / warmup`` then constant, or half-cosine to 0 at total_steps."""
    base = cfg.lr if lr is None else lr
    warm = max(1, cfg.warmup_steps)
    span = max(1, cfg.total_steps - cfg.warmup_steps)

    def fn(step):
        step = jnp.asarray(step, jnp.float32)
        w = jnp.minimum(1.0, (step + 1.0) / warm)
        if cfg.schedule == "cosine":
            prog = jnp.clip((step - cfg.warmup_steps) / span, 0.0, 1.0)
            return base * w * 0.5 * (1.0 + jnp.cos(math.pi * prog))
        return base * w

    return fn


def make_optimizer(cfg: OptimConfig, lr: float | None = None, clip: bool = True) -> optax.GradientTransformation:
    parts = []
    if clip and cfg.grad_clip > 0:
        parts.append(optax.clip_by_global_norm(cfg.grad_clip))
    parts.append(optax.adamw(lr_schedule(cfg, lr), b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay))
    return optax.chain(*parts)


# ---- jitted functions -------------------------------------------------------------------------
def vae_graphdef(vae: VAEConfig):
    return nnx.split(nnx.eval_shape(lambda: AutoencoderKL(vae, rngs=nnx.Rngs(0))))[0]


def init_vae_params(vae: VAEConfig, key: Array) -> Params:
    """Fresh VAE params as a pure dict (the layout of UVA ``params["vae"]``)."""
    return nnx.to_pure_dict(nnx.state(AutoencoderKL(vae, rngs=nnx.Rngs(params=key))))


def preprocess(frames: Array, resolution: int) -> Array:
    """uint8 (B, H, W, 3) -> [-1, 1] at the VAE resolution, exactly as ``UVA.encode_frames``."""
    return resize_bilinear(to_model_range(frames), resolution)


class _Fns:
    """The jitted init / train / eval functions of one (vae, loss, optim, mesh) combination."""

    def __init__(self, vae: VAEConfig, loss: LossConfig, optim: OptimConfig, devices: tuple):
        self.vae_cfg, self.loss_cfg, self.optim_cfg = vae, loss, optim
        self.mesh = jax.make_mesh((len(devices),), ("data",), axis_types=(AxisType.Auto,), devices=devices)
        self.repl = NamedSharding(self.mesh, P())
        self.data = NamedSharding(self.mesh, P("data"))
        self.graphdef = vae_graphdef(vae)
        self.tx = make_optimizer(optim)
        self.disc_tx = make_optimizer(optim, lr=optim.disc_lr or optim.lr, clip=False)
        self.schedule = lr_schedule(optim)
        self.train_step = {
            gan: jax.jit(functools.partial(self._train_step, gan=gan), out_shardings=(self.repl, self.repl))
            for gan in (False, True)
        }
        self.eval_step = jax.jit(self._eval_step, out_shardings=self.repl)

    def init(self, seed: int, logvar_init: float) -> dict[str, Any]:
        """The initial train state, replicated. Built eagerly on one device: XLA compiles the ~300
        separate random initialisers slowly (10+ s on CPU), op-by-op dispatch is quicker."""
        local = [d for d in self.mesh.devices.flat if d.process_index == jax.process_index()]
        with jax.default_device(local[0]):
            state = self._init(seed, jnp.float32(logvar_init))
        if jax.process_count() > 1:  # the same host values on every process -> one global array
            state = jax.device_get(state)
        return jax.device_put(state, self.repl)

    def put_batch(self, frames: np.ndarray) -> Array:
        """The global batch (identical on every process) -> an array sharded over ``data``."""
        return jax.make_array_from_callback(frames.shape, self.data, lambda idx: frames[idx])

    # state = {step, params (VAE pure dict), logvar, opt_state, key (uint32 key data)[, disc_params, disc_opt_state]}
    def _init(self, seed: int, logvar_init: Array) -> dict[str, Any]:
        k_vae, k_disc, k_train = jax.random.split(jax.random.key(seed), 3)
        params = init_vae_params(self.vae_cfg, k_vae)
        logvar = jnp.asarray(logvar_init, jnp.float32)
        state = {
            "step": jnp.zeros((), jnp.int32),
            "params": params,
            "logvar": logvar,
            "opt_state": self.tx.init({"vae": params, "logvar": logvar}),
            "key": jax.random.key_data(k_train),
        }
        if self.loss_cfg.use_disc:
            dp = disc_init(k_disc, self.loss_cfg, self.vae_cfg.in_channels)
            state["disc_params"] = dp
            state["disc_opt_state"] = self.disc_tx.init(dp)
        return state

    def _ae(self, params: Params, x: Array, key: Array) -> tuple[Array, Array, Array]:
        vae = nnx.merge(self.graphdef, params)
        k_drop, k_post = jax.random.split(key)
        mean, logvar = vae.moments(x, k_drop if self.vae_cfg.dropout > 0 else None)
        return vae.decode(sample_posterior(mean, logvar, k_post)), mean, logvar

    def _train_step(self, state: dict[str, Any], frames: Array, *, gan: bool) -> tuple[dict[str, Any], dict]:
        lc = self.loss_cfg
        key, k_fwd = jax.random.split(jax.random.wrap_key_data(state["key"]))
        x = preprocess(frames, self.vae_cfg.resolution)
        (recon, mean, lv), vjp = jax.vjp(lambda p: self._ae(p, x, k_fwd), state["params"])
        (loss, metrics), (g_rec, g_mean, g_lv, g_logvar) = jax.value_and_grad(
            lambda r, m, v, s: vae_loss(x, r, m, v, s, lc), argnums=(0, 1, 2, 3), has_aux=True
        )(recon, mean, lv, state["logvar"])
        new = dict(state)
        if gan:
            dp = state["disc_params"]
            g_loss, g_rec_g = jax.value_and_grad(lambda r: -jnp.mean(disc_apply(dp, r, lc)))(recon)
            zeros = (jnp.zeros_like(mean), jnp.zeros_like(lv))

            def last(cot: Array) -> Array:  # grad w.r.t. the decoder's last conv kernel (XLA drops the rest)
                return vjp((cot, *zeros))[0]["decoder"]["conv_out"]["kernel"]

            ratio = jnp.linalg.norm(last(g_rec)) / (jnp.linalg.norm(last(g_rec_g)) + 1e-4)
            d_weight = jax.lax.stop_gradient(jnp.clip(ratio, 0.0, 1e4) * lc.disc_weight)
            coef = lc.disc_factor * d_weight
            g_rec = g_rec + coef * g_rec_g
            loss = loss + coef * g_loss

            def d_loss_fn(p):
                real, fake = disc_apply(p, x, lc), disc_apply(p, jax.lax.stop_gradient(recon), lc)
                return lc.disc_factor * hinge_d_loss(real, fake), (jnp.mean(real), jnp.mean(fake))

            (d_loss, (lr_, lf_)), g_disc = jax.value_and_grad(d_loss_fn, has_aux=True)(dp)
            upd, new["disc_opt_state"] = self.disc_tx.update(g_disc, state["disc_opt_state"], dp)
            new["disc_params"] = optax.apply_updates(dp, upd)
            metrics.update(g_loss=g_loss, d_loss=d_loss, d_weight=d_weight, logits_real=lr_, logits_fake=lf_)
        g_vae = vjp((g_rec, g_mean, g_lv))[0]
        if not lc.learn_logvar:
            g_logvar = jnp.zeros_like(g_logvar)
        trainable = {"vae": state["params"], "logvar": state["logvar"]}
        grads = {"vae": g_vae, "logvar": g_logvar}
        upd, new["opt_state"] = self.tx.update(grads, state["opt_state"], trainable)
        trainable = optax.apply_updates(trainable, upd)
        new.update(params=trainable["vae"], logvar=trainable["logvar"], step=state["step"] + 1)
        new["key"] = jax.random.key_data(key)
        metrics.update(
            loss=loss,
            logvar=state["logvar"],
            grad_norm=optax.tree.norm(g_vae),
            psnr=jnp.mean(psnr(_to_255(x), _to_255(recon))),
        )
        return new, metrics

    def _eval_step(self, params: Params, frames: Array) -> dict[str, Array]:
        vae = nnx.merge(self.graphdef, params)
        x = preprocess(frames, self.vae_cfg.resolution)
        mean, logvar = vae.moments(x)
        recon = jnp.clip(vae.decode(mean), -1.0, 1.0)
        h, w = frames.shape[1:3]
        post = mean.astype(jnp.float32), jnp.exp(logvar.astype(jnp.float32))
        orig = frames.astype(jnp.float32)
        real255, rec255 = _to_255(x), _to_255(recon)
        return {
            "psnr": psnr(real255, rec255),
            "psnr_orig": psnr(orig, _to_255(_resize_hw(recon, h, w))),
            # the resize round trip alone (frame size -> resolution -> frame size): psnr_orig's ceiling
            "psnr_orig_resize_only": psnr(orig, _to_255(_resize_hw(x, h, w))),
            "l1": jnp.mean(jnp.abs(x - recon), axis=(1, 2, 3)),
            # per-frame moments of a posterior sample z (for the latent scale factor, LDM-style)
            "z_mean": jnp.mean(post[0], axis=(1, 2, 3)),
            "z_sq": jnp.mean(post[0] ** 2 + post[1], axis=(1, 2, 3)),
            "real": jnp.round(real255).astype(jnp.uint8),
            "recon": jnp.round(rec255).astype(jnp.uint8),
        }


@functools.lru_cache(maxsize=8)
def _fns(vae: VAEConfig, loss: LossConfig, optim: OptimConfig, devices: tuple) -> _Fns:
    return _Fns(vae, loss, optim, devices)


def get_fns(cfg: VAETrainConfig, devices: tuple | None = None) -> _Fns:
    # logvar_init is an argument of init (not baked into the compiled steps): keep it out of the cache key
    # (and total_steps unless the schedule uses it), so runs differing only in those share compilations
    loss = dataclasses.replace(cfg.loss, logvar_init=0.0)
    optim = cfg.optim if cfg.optim.schedule == "cosine" else dataclasses.replace(cfg.optim, total_steps=0)
    return _fns(cfg.vae, loss, optim, tuple(jax.devices() if devices is None else devices))


# ---- data -------------------------------------------------------------------------------------
class FramePool:
    """All frames of some episodes of one split, in host memory: ``frames`` (N, H, W, 3) uint8."""

    def __init__(self, frames: np.ndarray, episodes: list[int], split: str):
        self.frames, self.episodes, self.split = frames, episodes, split

    def __len__(self) -> int:
        return len(self.frames)


def _load_pool(src, episodes: list[int], stride: int, desc: str, progress: bool) -> FramePool:
    parts = []
    it = episodes
    if progress:
        from tqdm import tqdm

        it = tqdm(episodes, desc=desc, leave=False)
    for i in it:
        parts.append(np.ascontiguousarray(np.asarray(src[i]["frames"], np.uint8)[::stride]))
    frames = np.concatenate(parts) if parts else np.zeros((0, 1, 1, 3), np.uint8)
    return FramePool(frames, list(episodes), src.split)


def load_frame_pools(data_dir: str, cfg: DataConfig, *, progress: bool = True) -> tuple[FramePool, FramePool]:
    """(train pool, eval pool). Eval = ``cfg.eval_split`` when the dataset has episodes there, else the
    last ``holdout_fraction`` of the train episodes (at least 1), which are then left out of training."""
    src = open_dataset(data_dir, cfg.train_split)
    spec = src.schema.get("frames")
    if spec is None:
        raise DataError(
            f"the dataset has no 'frames' field (fields: {sorted(src.schema)}); the VAE trains on frames",
            source=data_dir,
            field="frames",
        )
    if len(src) == 0:
        raise DataError(f"split {cfg.train_split!r} has no episodes", source=data_dir, field="frames")
    n = len(src) if cfg.max_episodes <= 0 else min(len(src), cfg.max_episodes)
    train_eps = list(range(n))
    counts = src.metadata.get("counts", {})
    eval_src, eval_eps = None, []
    if cfg.eval_split and counts.get(cfg.eval_split, 0) > 0:
        eval_src = open_dataset(data_dir, cfg.eval_split)
        eval_eps = list(range(len(eval_src)))
    elif n >= 2:
        k = max(1, int(round(n * cfg.holdout_fraction)))
        train_eps, eval_eps, eval_src = train_eps[:-k], train_eps[-k:], src
    else:
        eval_src, eval_eps = src, train_eps  # a single episode: evaluate on it
    frame_bytes = int(np.prod(spec["shape"][1:]))
    steps = src.metadata.get("splits", {}).get(cfg.train_split, {}).get("steps", 0)
    est = steps * frame_bytes * n / max(1, len(src)) / cfg.frame_stride / 2**30
    if est > cfg.max_memory_gb:
        raise DataError(
            f"the train frames need ~{est:.1f} GiB of host memory, more than data.max_memory_gb="
            f"{cfg.max_memory_gb}; raise it, or keep fewer frames with data.frame_stride / data.max_episodes",
            source=data_dir,
            field="frames",
        )
    train = _load_pool(src, train_eps, cfg.frame_stride, "load train frames", progress)
    ev = _load_pool(eval_src, eval_eps, cfg.frame_stride, "load eval frames", progress)
    if len(train) == 0:
        raise DataError("no train frames", source=data_dir, field="frames")
    return train, ev


def sample_batch(pool: FramePool, step: int, batch: int, seed: int, cfg: DataConfig) -> np.ndarray:
    """The training frames of ``step``: uniform over all frames, a function of (seed, step) only."""
    rng = np.random.default_rng([seed, 0x5EED, step])
    out = pool.frames[rng.integers(0, len(pool), batch)]
    if cfg.flip_p > 0 or cfg.crop > 0:
        out = out.copy()
        aug = AugmentConfig(crop=cfg.crop, crop_p=cfg.crop_p, blur_kernel=0, blur_p=0.0)
        for i in range(batch):
            if cfg.crop > 0:
                out[i] = augment_clip(out[i : i + 1], rng, aug)[0]
            if cfg.flip_p > 0 and rng.random() < cfg.flip_p:
                out[i] = out[i, :, ::-1]
    return out


def eval_indices(pool: FramePool, n: int, seed: int) -> np.ndarray:
    """A fixed, sorted subset of ``min(n, len(pool))`` eval frames."""
    rng = np.random.default_rng([seed, 0xE7A1])
    return np.sort(rng.choice(len(pool), size=min(n, len(pool)), replace=False))


class _Prefetch:
    """Batches of steps start, start+1, ... computed ``depth`` ahead in a worker thread."""

    def __init__(self, fn, start: int, end: int, depth: int):
        self.fn, self.next, self.end = fn, start, end
        self.pool = concurrent.futures.ThreadPoolExecutor(1)
        self.q: list[concurrent.futures.Future] = []
        for _ in range(max(1, depth)):
            self._submit()

    def _submit(self) -> None:
        if self.next < self.end:
            self.q.append(self.pool.submit(self.fn, self.next))
            self.next += 1

    def get(self) -> np.ndarray:
        out = self.q.pop(0).result()
        self._submit()
        return out

    def close(self) -> None:
        for f in self.q:
            f.cancel()
        self.pool.shutdown(wait=True)


# ---- checkpoints ------------------------------------------------------------------------------
def _ckpt_dir(path: str) -> str:
    sub = os.path.join(os.fspath(path), CHECKPOINT_DIR)
    return sub if os.path.isdir(sub) else os.fspath(path)


def read_vae_config(path: str | os.PathLike) -> VAEConfig:
    """The :class:`VAEConfig` a VAE checkpoint was trained with (workdir, checkpoints/ or step dir)."""
    from uva_jax.utils import checkpoints

    path = _ckpt_dir(os.fspath(path))
    meta = checkpoints.read_meta(path)
    if meta.get("kind") != "vae":
        raise ValueError(f"{path}: not a VAE checkpoint (meta kind {meta.get('kind')!r})")
    return _build(VAEConfig, meta["config"], "meta.config")


def load_vae_params(path: str | os.PathLike) -> Params:
    """The trained VAE params (pure dict, the layout of UVA ``params["vae"]``) from a VAE workdir, its
    ``checkpoints/`` directory (latest step) or one step's checkpoint directory."""
    from uva_jax.utils import checkpoints

    vae = read_vae_config(path)
    path = _ckpt_dir(os.fspath(path))
    target = jax.eval_shape(lambda: init_vae_params(vae, jax.random.key(0)))
    return checkpoints.restore_params(path, target=target, item="params")


def _host(tree: Any) -> Any:
    return jax.tree.map(lambda a: np.asarray(a).item() if np.ndim(a) == 0 else np.asarray(a), jax.device_get(tree))


def _write_grid(fn: str, real: np.ndarray, recon: np.ndarray) -> None:
    import imageio.v3 as iio

    gap = np.full((real.shape[1], 2, 3), 255, np.uint8)
    rows = [np.concatenate([r, gap, c], axis=1) for r, c in zip(real, recon, strict=True)]
    sep = np.full((2, rows[0].shape[1], 3), 255, np.uint8)
    grid = np.concatenate([x for row in rows for x in (row, sep)][:-1], axis=0)
    os.makedirs(os.path.dirname(fn), exist_ok=True)
    iio.imwrite(fn, grid)


# ---- the loop ---------------------------------------------------------------------------------
def train_vae(config: Any, data_dir: str | os.PathLike, workdir: str | os.PathLike) -> dict[str, Any]:
    """Train (or resume from the latest checkpoint in ``workdir``) and return the final metrics:
    ``step``, ``psnr`` / ``psnr_orig`` (eval, dB), ``eval_l1``, ``train`` (the last logged train
    metrics), ``checkpoint`` (the checkpoint directory) and ``resumed_from`` (step or None)."""
    from uva_jax.utils.checkpoints import CheckpointManager, read_meta
    from uva_jax.utils.progress import StepBar

    cfg = parse_config(config)
    tc = cfg.train
    data_dir, workdir = absolute(data_dir), absolute(workdir)  # relative: against the current directory
    if cfg.uva_config:
        check_uva_compat(cfg.vae, cfg.uva_config)
    fns = get_fns(cfg)
    n_dev = fns.mesh.size
    if tc.batch_size % n_dev:
        raise ValueError(f"train.batch_size {tc.batch_size} is not divisible by the {n_dev} devices")
    train_pool, eval_pool = load_frame_pools(data_dir, cfg.data, progress=tc.progress)
    h, w = train_pool.frames.shape[1:3]

    os.makedirs(workdir, exist_ok=True)
    full_cfg = _plain(config) if not isinstance(config, VAETrainConfig) else dataclasses.asdict(config)
    if _is_main():
        with open(os.path.join(workdir, "config.json"), "w") as f:
            json.dump({"config": full_cfg, "data_dir": os.path.abspath(data_dir)}, f, indent=1, default=str)
    ckpt_dir = os.path.join(workdir, CHECKPOINT_DIR)
    mgr = CheckpointManager(
        ckpt_dir,
        save_every=max(1, tc.save_every),
        keep_last=tc.keep_last,
        keep_every=tc.keep_every or None,
        async_save=tc.async_save,
    )
    vae_dict = config_to_dict(cfg.vae)
    metrics_fn = os.path.join(workdir, METRICS_FILE)
    prefetch = None
    try:
        # the fresh state is also the restore target (shapes, dtypes, replicated shardings)
        state = fns.init(cfg.seed, cfg.loss.logvar_init)
        resumed_from = None
        start = 0
        if mgr.latest_step() is not None:
            saved_cfg = read_meta(ckpt_dir).get("config")
            if saved_cfg is not None and _build(VAEConfig, saved_cfg, "meta.config") != cfg.vae:
                raise ValueError(
                    f"cannot resume from {ckpt_dir}: its VAE config {saved_cfg} differs from this config's "
                    f"{vae_dict} (use a new workdir)"
                )
            restored = mgr.restore(None, state=state)  # the newest readable step
            state, resumed_from = restored.state, restored.step
            start = int(jax.device_get(state["step"]))
            _truncate_metrics(metrics_fn, start)
        elif _is_main() and os.path.exists(metrics_fn):
            os.remove(metrics_fn)

        ev_idx = eval_indices(eval_pool, tc.eval_frames, cfg.seed)
        eb = max(n_dev, -(-min(tc.eval_batch, max(1, len(ev_idx))) // n_dev) * n_dev)
        # the trivial autoencoder: every eval frame "reconstructed" as the mean training frame. A VAE
        # that does not beat it clearly encodes the static scene only (no block, no agent)
        mean_psnr = mean_frame_psnr(train_pool.frames, eval_pool.frames[ev_idx], seed=cfg.seed)

        def evaluate(step: int, params: Params) -> dict[str, float]:
            sums = {"psnr": 0.0, "psnr_orig": 0.0, "psnr_orig_resize_only": 0.0, "l1": 0.0, "z_mean": 0.0, "z_sq": 0.0}

            def run(idx: np.ndarray) -> dict[str, Array]:
                frames = eval_pool.frames[np.pad(idx, (0, eb - len(idx)), mode="edge")]
                return fns.eval_step(params, fns.put_batch(frames))

            for j in range(0, len(ev_idx), eb):
                idx = ev_idx[j : j + eb]
                vals = jax.device_get({k: v for k, v in run(idx).items() if k in sums})
                for k in sums:
                    sums[k] += float(np.sum(vals[k][: len(idx)]))
            if tc.n_samples > 0:  # evenly spread over the eval frames; every process runs the program
                k = min(tc.n_samples, len(ev_idx), eb)
                out = run(ev_idx[np.linspace(0, len(ev_idx) - 1, k).round().astype(int)])
                real, rec = jax.device_get((out["real"][:k], out["recon"][:k]))
                if _is_main():
                    _write_grid(os.path.join(workdir, "samples", f"recon_{step:07d}.png"), real, rec)
            res = {k: v / len(ev_idx) for k, v in sums.items()}
            res["psnr_orig_mean_frame"] = mean_psnr
            res["latent_std"] = float(np.sqrt(max(res.pop("z_sq") - res.pop("z_mean") ** 2, 1e-12)))
            _append(metrics_fn, {"kind": "eval", "step": step, **res, "frames": len(ev_idx), "split": eval_pool.split})
            return {"step": step, **res}

        pending: list[tuple[int, dict]] = []
        last_train: dict[str, Any] = {}
        last_eval: dict[str, float] = {}
        t_last, n_last = time.perf_counter(), start

        def flush(step: int) -> None:
            nonlocal t_last, n_last, last_train
            if not pending:
                return
            got = _host([m for _, m in pending])
            for (s, _), m in zip(pending, got, strict=True):
                if not all(math.isfinite(v) for k, v in m.items() if k in ("loss", "nll", "kl")):
                    bad = {k: m[k] for k in ("loss", "nll", "kl", "rec")}
                    raise FloatingPointError(
                        f"VAE training: non-finite loss at step {s} ({bad}); last checkpoint: "
                        f"{mgr.latest_step()} in {ckpt_dir}"
                    )
            now = time.perf_counter()
            mean = {k: float(np.mean([m[k] for m in got])) for k in got[-1]}
            sps = (step - n_last) / max(now - t_last, 1e-9)
            t_last, n_last = now, step
            last_train = {"step": step, **mean, "lr": float(fns.schedule(step - 1)), "steps_per_s": sps}
            _append(metrics_fn, {"kind": "train", **last_train})
            pending.clear()
            bar.set_postfix(loss=f"{mean['loss']:.4g}", psnr=f"{mean['psnr']:.2f}", refresh=False)

        def save(step: int, force: bool) -> None:
            meta = {
                "kind": "vae",
                "config": vae_dict,
                "step": step,
                "image_size": [int(h), int(w)],
                "psnr": last_eval.get("psnr"),
                "psnr_orig": last_eval.get("psnr_orig"),
                "eval_step": last_eval.get("step"),
                "psnr_note": "eval PSNR (dB) at eval_step: psnr at vae.resolution, psnr_orig at the frame size",
            }
            mgr.save(step, state=state, params=state["params"], meta=meta, force=force)

        bar = StepBar(total=tc.steps, initial=start, disable=not tc.progress, desc="vae", dynamic_ncols=True)
        prefetch = _Prefetch(
            lambda s: sample_batch(train_pool, s, tc.batch_size, cfg.seed, cfg.data), start, tc.steps, tc.prefetch
        )
        step = start
        disc_on = cfg.loss.use_disc
        t_loop = time.perf_counter()
        while step < tc.steps:
            frames = fns.put_batch(prefetch.get())
            gan = disc_on and step >= cfg.loss.disc_start
            state, m = fns.train_step[gan](state, frames)
            step += 1
            pending.append((step, m))
            bar.update(1)
            if step % max(1, tc.log_every) == 0 or step == tc.steps:
                flush(step)
            if tc.eval_every > 0 and (step % tc.eval_every == 0 or step == tc.steps):
                flush(step)
                last_eval = evaluate(step, state["params"])
            if step % max(1, tc.save_every) == 0 and step < tc.steps:
                flush(step)
                save(step, force=False)
            if tc.time_limit_s > 0 and time.perf_counter() - t_loop > tc.time_limit_s and step < tc.steps:
                print(
                    f"train.time_limit_s={tc.time_limit_s:g} reached at step {step}: saving, resume continues",
                    flush=True,
                )
                break
        bar.close()
        flush(step)
        if not last_eval or last_eval.get("step") != step:  # also after a time limit: the final params
            last_eval = evaluate(step, state["params"])
        if mgr.latest_step() != step:
            save(step, force=True)
        mgr.wait()
    finally:
        if prefetch is not None:
            prefetch.close()
        mgr.close()
    std = float(last_eval["latent_std"])
    if _is_main():  # the UVA trainer scales latents by 1 / std (train.vae_scale_factor="auto")
        with open(os.path.join(workdir, LATENT_STATS_FILE), "w") as f:
            json.dump({"step": step, "latent_std": std, "scale_factor": 1.0 / std, "split": eval_pool.split}, f)
    result = {
        "step": step,
        "latent_std": std,
        "scale_factor": 1.0 / std,
        "psnr": last_eval["psnr"],
        "psnr_orig": last_eval["psnr_orig"],
        "psnr_orig_resize_only": last_eval["psnr_orig_resize_only"],
        "psnr_orig_mean_frame": last_eval["psnr_orig_mean_frame"],
        "eval_l1": last_eval["l1"],
        "eval_frames": int(len(ev_idx)),
        "eval_split": eval_pool.split,
        "train": last_train,
        "checkpoint": ckpt_dir,
        "resumed_from": resumed_from,
    }
    r = cfg.vae.resolution
    print(
        f"VAE training done at step {step}: eval PSNR {result['psnr']:.2f} dB at {r}x{r} (model resolution), "
        f"{result['psnr_orig']:.2f} dB at {h}x{w} (original frames; the resize round trip alone gives "
        f"{result['psnr_orig_resize_only']:.2f} dB; the mean training frame gives "
        f"{result['psnr_orig_mean_frame']:.2f} dB), over {result['eval_frames']} "
        f"{eval_pool.split} frames; checkpoints in {ckpt_dir}",
        flush=True,
    )
    if result["psnr_orig"] < result["psnr_orig_mean_frame"] + MEAN_FRAME_MARGIN_DB:
        log.warning(
            "VAE reconstruction (%.2f dB) is not %.0f dB above the mean training frame (%.2f dB): it has not "
            "learnt what moves (the block, the agent), and a policy on its latents cannot see them; train "
            "longer, with a larger lr or an L2 term (loss.l2_weight)",
            result["psnr_orig"],
            MEAN_FRAME_MARGIN_DB,
            result["psnr_orig_mean_frame"],
        )
    return result


MEAN_FRAME_MARGIN_DB = 1.0


def mean_frame_psnr(train_frames: np.ndarray, eval_frames: np.ndarray, *, seed: int = 0, n: int = 4096) -> float:
    """PSNR (dB, mean over ``eval_frames``) of predicting every frame as the mean of (up to ``n``
    random) ``train_frames``, uint8 (N, H, W, C): the floor a useful autoencoder must beat."""
    idx = np.random.default_rng(seed).choice(len(train_frames), min(n, len(train_frames)), replace=False)
    mean = np.mean(np.asarray(train_frames[np.sort(idx)], np.float32), axis=0)
    err = np.mean((np.asarray(eval_frames, np.float32) - mean) ** 2, axis=(1, 2, 3))
    return float(np.mean(10.0 * np.log10(255.0**2 / np.maximum(err, 1e-10))))


LATENT_STATS_FILE = "latent_stats.json"


def latent_scale_factor(workdir: str | os.PathLike) -> float | None:
    """``1 / std`` of the trained VAE's posterior latents on its eval frames (LDM's scale-factor
    rule), from a ``uva-train-vae`` workdir or its checkpoints dir; None if not recorded."""
    for d in (os.fspath(workdir), os.path.dirname(os.path.normpath(os.fspath(workdir)))):
        fn = os.path.join(d, LATENT_STATS_FILE)
        if os.path.exists(fn):
            with open(fn) as f:
                return float(json.load(f)["scale_factor"])
    return None


def _is_main() -> bool:
    """Only process 0 writes metrics, samples and config.json (checkpoints: every process, via orbax)."""
    return jax.process_index() == 0


def _append(fn: str, record: Mapping[str, Any]) -> None:
    if not _is_main():
        return
    with open(fn, "a") as f:
        f.write(json.dumps(record) + "\n")


def _truncate_metrics(fn: str, step: int) -> None:
    """Drop metric records past ``step`` (written after the checkpoint we resume from)."""
    if not _is_main() or not os.path.exists(fn):
        return
    with open(fn) as f:
        lines = [ln for ln in f if ln.strip()]
    keep = [ln for ln in lines if json.loads(ln).get("step", 0) <= step]
    with open(fn, "w") as f:
        f.writelines(keep)
