"""Diffusion Policy, CNN variant (DP-C; Chi et al., RSS 2023): the baseline of the UVA paper.

Our own NNX implementation of the architecture and behaviour of real-stanford/diffusion_policy's
image policies (``ConditionalUnet1D`` + a ResNet-18 observation encoder + ``DDPMScheduler``),
with the same pure functional model contract as :class:`uva_jax.models.uva.UVA` so that the
trainer, checkpoints, serving policy and evaluation runner take it unchanged:

- ``init(key) -> params`` (nested dict; no frozen part), ``abstract_params()``
- ``compute_loss(params, batch, key, *, mode=None, train=True, batch_key=None) -> (loss, metrics)``
- ``sample_actions(params, obs, key, *, num_steps=None) -> (B, horizon, act_dim)`` normalised
  actions (the whole predicted horizon; the executable chunk starts at ``config.action_offset``
  = ``n_obs_steps - 1``, DP's ``action_pred[:, To - 1:]``).

Inputs (``batch`` / ``obs``): ``history_frames`` (B, To, H, W, 3) uint8 [0, 255] or float [0, 1]
(the ``n_obs_steps`` = To most recent frames, oldest first), ``agent_pos`` (B, To, 2) and
``actions`` (B, horizon, act_dim), both normalised to [-1, 1] by the data pipeline's
min-max normalizers; optional ``has_actions`` (B,) bool (action-free rows get zero weight).

Observation encoder (per frame, each of the B*To images independently):
  uint8 -> [0, 1] -> [-1, 1] (DP's image range normaliser) -> crop (random at train, centre at
  eval: DP's ``CropRandomizer``) -> [ImageNet normalisation, only ``imagenet_norm``] -> ResNet-18
  trunk (random init, BatchNorm replaced by GroupNorm with channels // 16 groups) -> pool:
  ``spatial_softmax``: robomimic ``VisualCore`` as DP's *hybrid* policy builds it (the paper's
  PushT-image run): 1x1 conv to 32 keypoints, spatial soft-argmax -> (x, y) per keypoint,
  Linear(64, 64), ReLU (robomimic's feature activation);
  ``avg``: torchvision's global average pool (fc = Identity, 512-d), DP's ``MultiImageObsEncoder``.
The per-frame image feature and ``agent_pos`` are concatenated and the To frames flattened into
the global condition (``obs_as_global_cond``).

Denoiser: ``ConditionalUnet1D`` over the action horizon (channels last here): sinusoidal step
embedding -> MLP (Mish), FiLM (per-channel scale and bias) in every residual block, Conv1d ->
GroupNorm -> Mish blocks, strided-conv downsampling / transposed-conv upsampling.

Diffusion: diffusers' ``DDPMScheduler``: ``squaredcos_cap_v2`` betas over ``num_train_timesteps``
(100), epsilon prediction, MSE loss; sampling runs ``num_inference_steps`` "leading" timesteps
``(N-1)r, ..., r, 0`` with ``r = T // N`` (diffusers >= 0.13; T = N = 100, DP's setting: every
step, where DP's pinned 0.11.1 is identical), x0 clipped to [-1, 1], posterior mean plus
``fixed_small`` noise. The whole loop is one
``lax.fori_loop`` inside the caller's ``jit``; the schedules are the shared float64 ones of
:mod:`uva_jax.models.diffusion` (squaredcos_cap_v2 is its ``cosine`` alpha-bar formula).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from uva_jax.models import diffusion as gd
from uva_jax.models.layers import floating_cast, torch_default_bias_init, torch_default_kernel_init, torch_linear
from uva_jax.models.spec import check_inputs

Array = jax.Array
Params = dict[str, Any]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
BETA_SCHEDULES = ("squaredcos_cap_v2", "linear", "scaled_linear")
IMAGE_POOLS = ("spatial_softmax", "avg")


# ---- configuration -------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class DPConfig:
    """DP-C hyper-parameters (defaults: the paper's PushT-image run, ~262.7 M parameters)."""

    name: str = "dp_cnn"
    # observations
    image_size: int = 96  # input frames are image_size x image_size
    in_channels: int = 3
    n_obs_steps: int = 2  # To: frames (and agent_pos) in the global condition
    agent_pos_dim: int = 2  # low-dim observation width; 0 = images only
    crop: int = 84  # crop side (random at train, centre at eval); 0 = no crop
    imagenet_norm: bool = False  # MultiImageObsEncoder's optional ImageNet normalisation (after [-1, 1])
    resnet_widths: tuple[int, ...] = (64, 128, 256, 512)  # one stage per entry; ResNet-18: 4 stages
    resnet_blocks: tuple[int, ...] = (2, 2, 2, 2)  # BasicBlocks per stage
    gn_group_size: int = 16  # GroupNorm replacing BatchNorm: num_groups = channels // 16 (DP)
    image_pool: str = "spatial_softmax"  # spatial_softmax (robomimic, hybrid policy) | avg (torchvision)
    num_keypoints: int = 32  # spatial softmax keypoints
    image_feature_dim: int = 64  # robomimic VisualCore Linear after the spatial softmax; 0 = none
    # action diffusion
    act_dim: int = 2
    horizon: int = 16
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128
    cond_predict_scale: bool = True  # FiLM scale and bias (False: bias only)
    num_train_timesteps: int = 100
    num_inference_steps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 1e-4  # linear schedules only
    beta_end: float = 0.02
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    prediction_type: str = "epsilon"  # epsilon | sample
    compute_dtype: str = "float32"  # "bfloat16": params cast for the forward pass, stay float32

    def __post_init__(self) -> None:
        for f in ("resnet_widths", "resnet_blocks", "down_dims"):
            object.__setattr__(self, f, tuple(int(v) for v in getattr(self, f)))
        self.validate()

    # ---- the harness's view (same names as UVAConfig where the trainer / serving read them) ----
    @property
    def n_history(self) -> int:
        """Frames the model sees (the data window's history frames)."""
        return self.n_obs_steps

    @property
    def n_future(self) -> int:
        return 0

    @property
    def n_actions(self) -> int:
        """Actions per window and per ``sample_actions`` call: the whole horizon."""
        return self.horizon

    @property
    def action_offset(self) -> int:
        """Index of the current step's action in the horizon (DP executes from ``To - 1``)."""
        return self.n_obs_steps - 1

    @property
    def predict_action(self) -> bool:
        return True

    @property
    def predict_video(self) -> bool:
        return False

    @property
    def modes(self) -> tuple[str, ...]:
        return ("policy",)

    @property
    def crop_size(self) -> int:
        return self.crop or self.image_size

    @property
    def image_feature_size(self) -> int:
        if self.image_pool == "avg":
            return self.resnet_widths[-1]
        return self.image_feature_dim or 2 * self.num_keypoints

    @property
    def obs_feature_dim(self) -> int:
        return self.image_feature_size + self.agent_pos_dim

    @property
    def global_cond_dim(self) -> int:
        return self.obs_feature_dim * self.n_obs_steps

    def validate(self) -> None:
        def err(field: str, msg: str) -> None:
            raise ValueError(f"DPConfig.{field}: {msg}")

        if self.name != "dp_cnn":
            err("name", f"must be 'dp_cnn', got {self.name!r}")
        for f in ("image_size", "in_channels", "n_obs_steps", "act_dim", "horizon", "kernel_size", "n_groups"):
            if int(getattr(self, f)) < 1:
                err(f, f"must be >= 1, got {getattr(self, f)}")
        if self.agent_pos_dim < 0:
            err("agent_pos_dim", f"must be >= 0, got {self.agent_pos_dim}")
        if self.crop and not 0 < self.crop < self.image_size:
            err("crop", f"must be 0 (off) or in (0, image_size={self.image_size}), got {self.crop}")
        if not self.resnet_widths or len(self.resnet_widths) != len(self.resnet_blocks):
            err("resnet_blocks", f"needs one entry per stage of resnet_widths {self.resnet_widths}")
        if any(b < 1 for b in self.resnet_blocks):
            err("resnet_blocks", f"every stage needs >= 1 block, got {self.resnet_blocks}")
        for w in self.resnet_widths:
            if w < self.gn_group_size or w % self.gn_group_size:
                err("gn_group_size", f"resnet width {w} is not a positive multiple of {self.gn_group_size}")
        if self.image_pool not in IMAGE_POOLS:
            err("image_pool", f"unsupported {self.image_pool!r} ({' | '.join(IMAGE_POOLS)})")
        if self.image_pool == "spatial_softmax" and self.num_keypoints < 1:
            err("num_keypoints", f"must be >= 1, got {self.num_keypoints}")
        if self.image_feature_dim < 0:
            err("image_feature_dim", f"must be >= 0, got {self.image_feature_dim}")
        if not self.down_dims:
            err("down_dims", "at least one UNet level is required")
        for d in self.down_dims:
            if d % self.n_groups:
                err("n_groups", f"UNet width {d} is not divisible by {self.n_groups} groups")
        levels = 2 ** (len(self.down_dims) - 1)
        if self.horizon % levels:
            err("horizon", f"{self.horizon} is not divisible by {levels} ({len(self.down_dims)} UNet levels)")
        if self.horizon < self.n_obs_steps:
            err("horizon", f"{self.horizon} is shorter than n_obs_steps={self.n_obs_steps}")
        if self.diffusion_step_embed_dim < 4 or self.diffusion_step_embed_dim % 2:
            err("diffusion_step_embed_dim", f"must be even and >= 4, got {self.diffusion_step_embed_dim}")
        if self.num_train_timesteps < 1:
            err("num_train_timesteps", f"must be >= 1, got {self.num_train_timesteps}")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            err("num_inference_steps", f"must be in [1, num_train_timesteps={self.num_train_timesteps}]")
        if self.beta_schedule not in BETA_SCHEDULES:
            err("beta_schedule", f"unsupported {self.beta_schedule!r} ({' | '.join(BETA_SCHEDULES)})")
        if self.prediction_type not in ("epsilon", "sample"):
            err("prediction_type", f"unsupported {self.prediction_type!r} (epsilon | sample)")
        if self.compute_dtype not in ("float32", "bfloat16", "float16"):
            err("compute_dtype", f"unsupported {self.compute_dtype!r}")


def dp_config_from_dict(d: Mapping[str, Any]) -> DPConfig:
    """A :class:`DPConfig` from a plain mapping (``ConfigDict.to_dict()`` or checkpoint meta)."""
    fields = {f.name for f in dataclasses.fields(DPConfig)}
    d = dict(d)
    unknown = set(d) - fields
    if unknown:
        raise ValueError(f"model (dp_cnn): unknown field(s) {sorted(unknown)}; known: {sorted(fields)}")
    return DPConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


# ---- noise schedule ------------------------------------------------------------------------------
def ddpm_betas(cfg: DPConfig) -> np.ndarray:
    """diffusers' ``DDPMScheduler`` betas (float64) for ``cfg.beta_schedule``."""
    n = cfg.num_train_timesteps
    if cfg.beta_schedule == "squaredcos_cap_v2":
        # betas_for_alpha_bar(n, cos((t + 0.008) / 1.008 * pi / 2) ** 2, max_beta=0.999): the same
        # formula as the IDDPM "cosine" schedule of uva_jax.models.diffusion
        return gd.named_beta_schedule("cosine", n)
    if cfg.beta_schedule == "linear":
        return np.linspace(cfg.beta_start, cfg.beta_end, n, dtype=np.float64)
    return np.linspace(cfg.beta_start**0.5, cfg.beta_end**0.5, n, dtype=np.float64) ** 2  # scaled_linear


def inference_timesteps(num_train_timesteps: int, num_steps: int) -> np.ndarray:
    """``DDPMScheduler.set_timesteps`` ("leading", diffusers >= 0.13): ``arange(N) * (T // N)`` reversed.

    (diffusers 0.11.1, DP's pin, steps ``arange(0, T, T // N)`` with one-step posteriors ``t -> t - 1``;
    the two agree for N = T, DP's 100 of 100.)"""
    if not 1 <= num_steps <= num_train_timesteps:
        raise ValueError(f"num_steps must be in [1, {num_train_timesteps}], got {num_steps}")
    ratio = num_train_timesteps // num_steps
    return (np.arange(num_steps) * ratio)[::-1].astype(np.int64)


def ddpm_process(cfg: DPConfig, num_steps: int | None = None) -> gd.Diffusion:
    """The DDPM chain over the (sub-sampled) timesteps: ``num_steps`` None = all training steps.

    Sub-sampling recomputes the betas from alpha-bar between the kept steps, which is exactly
    diffusers' step rule (``alpha_t = abar_t / abar_prev``, ``prev = t - T // N``); the posterior
    variance is its ``fixed_small`` variance; ``timestep_map`` holds the original steps."""
    base = ddpm_betas(cfg)
    n = cfg.num_train_timesteps if num_steps is None else int(num_steps)
    keep = set(inference_timesteps(cfg.num_train_timesteps, n).tolist())
    betas, tmap = gd.respaced_betas(base, keep)
    arrs = gd.schedule_arrays(betas)
    return gd.Diffusion(
        **{k: np.asarray(v, np.float32) for k, v in arrs.items()}, timestep_map=np.asarray(tmap, np.int32)
    )


# ---- building blocks -----------------------------------------------------------------------------
def mish(x: Array) -> Array:
    return x * jnp.tanh(jax.nn.softplus(x))


def sinusoidal_embedding(t: Array, dim: int) -> Array:
    """DP's ``SinusoidalPosEmb``: [sin(t f), cos(t f)], f_k = 10000^(-k / (dim/2 - 1))."""
    half = dim // 2
    freqs = jnp.exp(jnp.arange(half, dtype=jnp.float32) * -(math.log(10000.0) / (half - 1)))
    arg = jnp.asarray(t, jnp.float32)[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


# torchvision ResNet init: kaiming_normal_(mode="fan_out", nonlinearity="relu")
_kaiming_fan_out = jax.nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def _group_norm(c: int, groups: int, rngs: nnx.Rngs) -> nnx.GroupNorm:
    return nnx.GroupNorm(c, num_groups=groups, epsilon=1e-5, use_fast_variance=False, rngs=rngs)


def _torch_conv(cin: int, cout: int, k: int, *, stride: int = 1, pad: int = 0, ndim: int = 1, rngs: nnx.Rngs):
    """A Conv initialised like torch's default (U(+-1/sqrt(fan_in)) for kernel and bias)."""
    return nnx.Conv(
        cin,
        cout,
        (k,) * ndim,
        strides=(stride,) * ndim,
        padding=((pad, pad),) * ndim,
        kernel_init=torch_default_kernel_init,
        bias_init=torch_default_bias_init(cin * k**ndim),
        rngs=rngs,
    )


def _resnet_conv(cin: int, cout: int, k: int, stride: int, rngs: nnx.Rngs) -> nnx.Conv:
    p = k // 2
    return nnx.Conv(
        cin,
        cout,
        (k, k),
        strides=(stride, stride),
        padding=((p, p), (p, p)),
        use_bias=False,
        kernel_init=_kaiming_fan_out,
        rngs=rngs,
    )


class BasicBlock(nnx.Module):
    """torchvision ``BasicBlock`` with GroupNorm."""

    def __init__(self, cin: int, cout: int, stride: int, group_size: int, *, rngs: nnx.Rngs):
        self.conv1 = _resnet_conv(cin, cout, 3, stride, rngs)
        self.norm1 = _group_norm(cout, cout // group_size, rngs)
        self.conv2 = _resnet_conv(cout, cout, 3, 1, rngs)
        self.norm2 = _group_norm(cout, cout // group_size, rngs)
        self.has_down = stride != 1 or cin != cout
        if self.has_down:
            self.down_conv = _resnet_conv(cin, cout, 1, stride, rngs)
            self.down_norm = _group_norm(cout, cout // group_size, rngs)

    def __call__(self, x: Array) -> Array:
        y = jax.nn.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        skip = self.down_norm(self.down_conv(x)) if self.has_down else x
        return jax.nn.relu(y + skip)


class ImageEncoder(nnx.Module):
    """ResNet trunk (7x7/2 stem, 3x3/2 max-pool, BasicBlock stages) + spatial-softmax or average pool."""

    def __init__(self, cfg: DPConfig, *, rngs: nnx.Rngs):
        gs = cfg.gn_group_size
        w0 = cfg.resnet_widths[0]
        self.pool = cfg.image_pool
        self.stem_conv = _resnet_conv(cfg.in_channels, w0, 7, 2, rngs)
        self.stem_norm = _group_norm(w0, w0 // gs, rngs)
        stages, cin = [], w0
        for i, (c, n) in enumerate(zip(cfg.resnet_widths, cfg.resnet_blocks, strict=True)):
            blocks = []
            for j in range(n):
                stride = 2 if (i > 0 and j == 0) else 1
                blocks.append(BasicBlock(cin, c, stride, gs, rngs=rngs))
                cin = c
            stages.append(nnx.List(blocks))
        self.stages = nnx.List(stages)
        self.has_proj = False
        if self.pool == "spatial_softmax":
            self.keypoints = _torch_conv(cin, cfg.num_keypoints, 1, ndim=2, rngs=rngs)
            if cfg.image_feature_dim:
                self.has_proj = True
                self.proj = torch_linear(2 * cfg.num_keypoints, cfg.image_feature_dim, rngs=rngs)

    def __call__(self, x: Array) -> Array:
        """(N, h, w, C) preprocessed images -> (N, F) features."""
        x = jax.nn.relu(self.stem_norm(self.stem_conv(x)))
        x = nnx.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        for stage in self.stages:
            for block in stage:
                x = block(x)
        if self.pool == "avg":
            return jnp.mean(x.astype(jnp.float32), axis=(1, 2))
        return self._spatial_softmax(x)

    def _spatial_softmax(self, x: Array) -> Array:
        """robomimic ``SpatialSoftmax`` (temperature 1, no noise) -> [x0, y0, x1, y1, ...] -> Linear -> ReLU."""
        f = self.keypoints(x).astype(jnp.float32)  # (N, h, w, K)
        n, h, w, k = f.shape
        att = jax.nn.softmax(f.reshape(n, h * w, k), axis=1)
        pos_x, pos_y = np.meshgrid(np.linspace(-1.0, 1.0, w), np.linspace(-1.0, 1.0, h))
        ex = jnp.einsum("npk,p->nk", att, jnp.asarray(pos_x.reshape(-1), jnp.float32))
        ey = jnp.einsum("npk,p->nk", att, jnp.asarray(pos_y.reshape(-1), jnp.float32))
        out = jnp.stack([ex, ey], axis=-1).reshape(n, 2 * k)
        if self.has_proj:
            out = self.proj(out.astype(self.proj.kernel[...].dtype)).astype(jnp.float32)
        return jax.nn.relu(out)  # robomimic ObservationEncoder feature_activation


class Conv1dBlock(nnx.Module):
    """Conv1d -> GroupNorm -> Mish (channels last)."""

    def __init__(self, cin: int, cout: int, k: int, n_groups: int, *, rngs: nnx.Rngs):
        self.conv = _torch_conv(cin, cout, k, pad=k // 2, rngs=rngs)
        self.norm = _group_norm(cout, n_groups, rngs)

    def __call__(self, x: Array) -> Array:
        return mish(self.norm(self.conv(x)))


class ConvTranspose1d(nnx.Module):
    """``torch.nn.ConvTranspose1d`` (channels last); kernel stored (k, in, out), torch's (in, out, k)."""

    def __init__(self, cin: int, cout: int, k: int, stride: int, pad: int, *, rngs: nnx.Rngs):
        # torch computes a transposed conv's fan-in from weight.size(1) * k = out * k
        bound = 1.0 / math.sqrt(cout * k)
        self.kernel = nnx.Param(jax.random.uniform(rngs.params(), (k, cin, cout), jnp.float32, -bound, bound))
        self.bias = nnx.Param(jax.random.uniform(rngs.params(), (cout,), jnp.float32, -bound, bound))
        self.k, self.stride, self.pad = k, stride, pad

    def __call__(self, x: Array) -> Array:
        q = self.k - 1 - self.pad
        y = jax.lax.conv_general_dilated(
            x,
            self.kernel[...][::-1],
            window_strides=(1,),
            padding=[(q, q)],
            lhs_dilation=(self.stride,),
            dimension_numbers=("NWC", "WIO", "NWC"),
        )
        return y + self.bias[...]


class CondResBlock(nnx.Module):
    """``ConditionalResidualBlock1D``: two Conv1dBlocks, FiLM from the condition after the first."""

    def __init__(self, cin: int, cout: int, cond_dim: int, cfg: DPConfig, *, rngs: nnx.Rngs):
        k, g = cfg.kernel_size, cfg.n_groups
        self.block1 = Conv1dBlock(cin, cout, k, g, rngs=rngs)
        self.block2 = Conv1dBlock(cout, cout, k, g, rngs=rngs)
        self.predict_scale = cfg.cond_predict_scale
        self.cout = cout
        self.cond = torch_linear(cond_dim, 2 * cout if self.predict_scale else cout, rngs=rngs)
        self.has_residual_conv = cin != cout
        if self.has_residual_conv:
            self.residual = _torch_conv(cin, cout, 1, rngs=rngs)

    def __call__(self, x: Array, cond: Array) -> Array:
        out = self.block1(x)
        e = self.cond(mish(cond))[:, None, :]  # (B, 1, C or 2C)
        if self.predict_scale:
            out = e[..., : self.cout] * out + e[..., self.cout :]
        else:
            out = out + e
        out = self.block2(out)
        return out + (self.residual(x) if self.has_residual_conv else x)


class DownLevel(nnx.Module):
    def __init__(self, cin: int, cout: int, cond_dim: int, cfg: DPConfig, last: bool, *, rngs: nnx.Rngs):
        self.res1 = CondResBlock(cin, cout, cond_dim, cfg, rngs=rngs)
        self.res2 = CondResBlock(cout, cout, cond_dim, cfg, rngs=rngs)
        self.has_down = not last
        if self.has_down:  # Downsample1d: Conv1d(dim, dim, 3, stride 2, padding 1)
            self.down = _torch_conv(cout, cout, 3, stride=2, pad=1, rngs=rngs)


class UpLevel(nnx.Module):
    def __init__(self, cin: int, cout: int, cond_dim: int, cfg: DPConfig, *, rngs: nnx.Rngs):
        self.res1 = CondResBlock(cin, cout, cond_dim, cfg, rngs=rngs)
        self.res2 = CondResBlock(cout, cout, cond_dim, cfg, rngs=rngs)
        self.up = ConvTranspose1d(cout, cout, 4, 2, 1, rngs=rngs)  # Upsample1d


class ConditionalUnet1D(nnx.Module):
    """DP's ``ConditionalUnet1D`` with a global condition (no local condition)."""

    def __init__(self, cfg: DPConfig, *, rngs: nnx.Rngs):
        d = cfg.diffusion_step_embed_dim
        self.embed_dim = d
        self.step_fc1 = torch_linear(d, 4 * d, rngs=rngs)
        self.step_fc2 = torch_linear(4 * d, d, rngs=rngs)
        cond_dim = d + cfg.global_cond_dim
        dims = [cfg.act_dim, *cfg.down_dims]
        in_out = list(zip(dims[:-1], dims[1:], strict=True))
        self.down = nnx.List(
            [DownLevel(a, b, cond_dim, cfg, i == len(in_out) - 1, rngs=rngs) for i, (a, b) in enumerate(in_out)]
        )
        mid = dims[-1]
        self.mid = nnx.List([CondResBlock(mid, mid, cond_dim, cfg, rngs=rngs) for _ in range(2)])
        self.up = nnx.List([UpLevel(2 * b, a, cond_dim, cfg, rngs=rngs) for a, b in reversed(in_out[1:])])
        self.final_block = Conv1dBlock(dims[1], dims[1], cfg.kernel_size, cfg.n_groups, rngs=rngs)
        self.final_conv = _torch_conv(dims[1], cfg.act_dim, 1, rngs=rngs)

    def __call__(self, x: Array, t: Array, global_cond: Array) -> Array:
        """x (B, horizon, act_dim), t (B,) original timesteps, global_cond (B, G) -> (B, horizon, act_dim)."""
        dt = x.dtype
        emb = sinusoidal_embedding(t, self.embed_dim).astype(dt)
        emb = self.step_fc2(mish(self.step_fc1(emb)))
        cond = jnp.concatenate([emb, global_cond.astype(dt)], axis=-1)
        skips = []
        for lvl in self.down:
            x = lvl.res2(lvl.res1(x, cond), cond)
            skips.append(x)
            if lvl.has_down:
                x = lvl.down(x)
        for m in self.mid:
            x = m(x, cond)
        for lvl in self.up:  # the first level's skip is never used (as in DP)
            x = jnp.concatenate([x, skips.pop()], axis=-1)
            x = lvl.up(lvl.res2(lvl.res1(x, cond), cond))
        return self.final_conv(self.final_block(x))


class DPNet(nnx.Module):
    """All parameters: ``obs_encoder`` (ResNet + pool) and ``unet``."""

    def __init__(self, cfg: DPConfig, *, rngs: nnx.Rngs):
        self.obs_encoder = ImageEncoder(cfg, rngs=rngs)
        self.unet = ConditionalUnet1D(cfg, rngs=rngs)


# ---- the model -----------------------------------------------------------------------------------
class DiffusionPolicyCNN:
    """Static model description + pure functions over explicit ``params`` (the UVA contract)."""

    def __init__(self, config: DPConfig):
        self.config = config
        abstract = nnx.eval_shape(lambda: DPNet(config, rngs=nnx.Rngs(0)))
        self.graphdef, _ = nnx.split(abstract)
        self.train_diffusion = ddpm_process(config)
        self._sample_cache: dict[int, gd.Diffusion] = {}

    # ---- parameters ---------------------------------------------------------------------------
    def init(self, key: Array) -> Params:
        net = DPNet(self.config, rngs=nnx.Rngs(params=key))
        return nnx.to_pure_dict(nnx.state(net))

    def abstract_params(self) -> Params:
        return jax.eval_shape(self.init, jax.random.key(0))

    def _net(self, params: Params) -> DPNet:
        dt = jnp.dtype(self.config.compute_dtype)
        if dt != jnp.float32:
            params = floating_cast(params, dt)
        return nnx.merge(self.graphdef, params)

    def sample_diffusion(self, num_steps: int | str | None = None) -> gd.Diffusion:
        n = int(num_steps) if num_steps is not None else self.config.num_inference_steps
        if n not in self._sample_cache:
            self._sample_cache[n] = ddpm_process(self.config, n)
        return self._sample_cache[n]

    # ---- observations -------------------------------------------------------------------------
    def preprocess_images(self, frames: Array, crop_key: Array | None) -> Array:
        """(N, H, W, C) uint8 / [0, 1] -> cropped, normalised float32 (N, c, c, C).

        ``crop_key``: random crop (offsets uniform in [0, H - c), as DP's ``CropRandomizer``);
        None: the centre crop (torchvision ``center_crop``)."""
        cfg = self.config
        x = frames.astype(jnp.float32)
        if frames.dtype == jnp.uint8:
            x = x / 255.0
        x = 2.0 * x - 1.0  # DP's image range normaliser [0, 1] -> [-1, 1]
        if cfg.crop:
            c, (h, w) = cfg.crop, x.shape[1:3]
            if crop_key is None:
                i, j = int(round((h - c) / 2.0)), int(round((w - c) / 2.0))
                x = x[:, i : i + c, j : j + c]
            else:
                ki, kj = jax.random.split(crop_key)
                ii = jax.random.randint(ki, (x.shape[0],), 0, h - c)
                jj = jax.random.randint(kj, (x.shape[0],), 0, w - c)
                x = jax.vmap(lambda im, a, b: jax.lax.dynamic_slice(im, (a, b, 0), (c, c, im.shape[-1])))(x, ii, jj)
        if cfg.imagenet_norm:  # MultiImageObsEncoder: applied to the already [-1, 1] images, as DP does
            x = (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
        return x

    def global_cond(self, params: Params, obs: Mapping[str, Array], crop_key: Array | None = None) -> Array:
        """Observation features of the To frames (+ agent_pos), flattened: (B, global_cond_dim)."""
        return self._global_cond(self._net(params), obs, crop_key)

    def _global_cond(self, net: DPNet, obs: Mapping[str, Array], crop_key: Array | None) -> Array:
        cfg = self.config
        if "history_frames" not in obs:
            raise KeyError(f"dp_cnn input needs 'history_frames' (B, {cfg.n_obs_steps}, H, W, 3); got {sorted(obs)}")
        frames = obs["history_frames"]
        want = (cfg.n_obs_steps, cfg.image_size, cfg.image_size, cfg.in_channels)
        if frames.ndim != 5 or tuple(frames.shape[1:]) != want:
            raise ValueError(f"history_frames must be (B, {', '.join(map(str, want))}), got {tuple(frames.shape)}")
        b = frames.shape[0]
        x = self.preprocess_images(frames.reshape((b * cfg.n_obs_steps,) + frames.shape[2:]), crop_key)
        dt = jnp.dtype(cfg.compute_dtype)
        feats = net.obs_encoder(x.astype(dt)).astype(jnp.float32).reshape(b, cfg.n_obs_steps, -1)
        if cfg.agent_pos_dim:
            if "agent_pos" not in obs:
                raise KeyError(f"dp_cnn input needs 'agent_pos' (B, {cfg.n_obs_steps}, {cfg.agent_pos_dim})")
            ap = obs["agent_pos"]
            if tuple(ap.shape) != (b, cfg.n_obs_steps, cfg.agent_pos_dim):
                raise ValueError(
                    f"agent_pos must be (B, {cfg.n_obs_steps}, {cfg.agent_pos_dim}), got {tuple(ap.shape)}"
                )
            feats = jnp.concatenate([feats, ap.astype(jnp.float32)], axis=-1)
        return feats.reshape(b, -1)

    # ---- training -----------------------------------------------------------------------------
    def compute_loss(
        self,
        params: Params,
        batch: Mapping[str, Array],
        key: Array,
        *,
        mode: str | None = None,
        train: bool = True,
        batch_key: Array | None = None,
    ) -> tuple[Array, dict[str, Array]]:
        """DP's ``compute_loss``: noise the action horizon at a random step, MSE of the prediction
        (epsilon or x0) over all elements. ``train`` picks the random (True) or centre crop.
        ``batch_key`` (the contract's per-batch key under gradient accumulation) is unused: every
        draw here is per example."""
        del batch_key
        cfg = self.config
        if mode not in (None, "policy"):
            raise ValueError(f"dp_cnn has only the 'policy' mode, got mode={mode!r}")
        if "actions" not in batch:
            raise KeyError(f"dp_cnn loss needs 'actions' (B, {cfg.horizon}, {cfg.act_dim}); got {sorted(batch)}")
        check_inputs(cfg, batch, "batch")
        a = batch["actions"].astype(jnp.float32)
        if a.ndim != 3 or tuple(a.shape[1:]) != (cfg.horizon, cfg.act_dim):
            raise ValueError(f"actions must be (B, {cfg.horizon}, {cfg.act_dim}), got {tuple(a.shape)}")
        k_crop, k_t, k_n = jax.random.split(key, 3)
        net = self._net(params)
        cond = self._global_cond(net, batch, k_crop if train else None)
        b = a.shape[0]
        d = self.train_diffusion
        t = jax.random.randint(k_t, (b,), 0, cfg.num_train_timesteps)
        noise = jax.random.normal(k_n, a.shape, jnp.float32)
        xt = gd.q_sample(d, a, t, noise)
        pred = net.unet(xt.astype(cfg.compute_dtype), t, cond).astype(jnp.float32)
        target = noise if cfg.prediction_type == "epsilon" else a
        per = jnp.mean((pred - target) ** 2, axis=(1, 2))
        w = batch.get("has_actions")
        w = jnp.ones((b,), jnp.float32) if w is None else jnp.asarray(w).astype(jnp.float32)
        loss = jnp.sum(per * w) / jnp.maximum(jnp.sum(w), 1.0)
        return loss, {"loss": loss, "action_loss": loss, "mode": jnp.asarray(0, jnp.int32)}  # 0 = "policy"

    # ---- inference ----------------------------------------------------------------------------
    def denoise_step(self, d: gd.Diffusion, model_out: Array, x: Array, i: Array | int, noise: Array) -> Array:
        """One ``DDPMScheduler.step`` at chain index ``i`` (0 = last): x0 from the prediction,
        clipped, posterior mean, plus ``sqrt(fixed_small variance) * noise`` unless ``i == 0``."""
        cfg = self.config
        rows = jnp.full(x.shape[:1], i, jnp.int32)
        if cfg.prediction_type == "epsilon":
            x0 = gd.predict_xstart_from_eps(d, x, rows, model_out)
        else:
            x0 = model_out
        if cfg.clip_sample:
            x0 = jnp.clip(x0, -cfg.clip_sample_range, cfg.clip_sample_range)
        mean, var, _ = gd.q_posterior_mean_variance(d, x0, x, rows)
        return mean + (jnp.asarray(i) > 0).astype(x.dtype) * jnp.sqrt(var) * noise

    def sample_actions(
        self,
        params: Params,
        obs: Mapping[str, Array],
        key: Array,
        *,
        num_steps: int | str | None = None,
        temperature: float | None = None,
    ) -> Array:
        """DDPM sampling of the action horizon (one ``fori_loop``): normalised (B, horizon, act_dim).

        ``num_steps``: inference steps (None: ``config.num_inference_steps``); ``temperature``
        scales the per-step noise (None / 1.0: DDPM)."""
        cfg = self.config
        check_inputs(cfg, obs, "obs")
        net = self._net(params)
        cond = self._global_cond(net, obs, None)
        d = self.sample_diffusion(num_steps)
        n = d.num_steps
        tmap = jnp.asarray(d.timestep_map)
        temp = 1.0 if temperature is None else temperature
        k0, k1 = jax.random.split(key)
        x = jax.random.normal(k0, (cond.shape[0], cfg.horizon, cfg.act_dim), jnp.float32)

        def body(j: int, carry: tuple[Array, Array]) -> tuple[Array, Array]:
            x, k = carry
            k, sub = jax.random.split(k)
            i = n - 1 - j
            t = jnp.full(x.shape[:1], tmap[i], jnp.int32)
            out = net.unet(x.astype(cfg.compute_dtype), t, cond).astype(jnp.float32)
            z = jax.random.normal(sub, x.shape, jnp.float32) * temp
            return self.denoise_step(d, out, x, i, z), k

        x, _ = jax.lax.fori_loop(0, n, body, (x, k1))
        return x
