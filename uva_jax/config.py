"""Typed, frozen model configuration.

Library code only ever sees these dataclasses; ml_collections ``ConfigDict`` files in ``configs/``
are converted at the boundary by :func:`uva_config_from_dict` (see ``uva_jax.configs_io``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

AGG_ACTIVATIONS = ("relu", "gelu", "silu", "leaky_relu")  # ModelConfig.action_agg_act
AGG_INITS = ("torch", "he")  # action aggregation init (models.action_head.ActionAggregator)

TASK_MODES = (
    "policy",
    "video",
    "forward_dynamics",
    "inverse_dynamics",
    "policy_planner",
)
"""The five UVA task modes, in a fixed order (index = mode id).

Official code names: ``policy_model``, ``video_model``, ``dynamic_model``, ``inverse_model``,
``full_dynamic_model``.
"""

OFFICIAL_MODE_NAMES = {
    "policy_model": "policy",
    "video_model": "video",
    "dynamic_model": "forward_dynamics",
    "inverse_model": "inverse_dynamics",
    "full_dynamic_model": "policy_planner",
}


def canonical_mode(name: str) -> str:
    """Map an official or our mode name to our canonical name; raise a clear error otherwise."""
    name = OFFICIAL_MODE_NAMES.get(name, name)
    if name not in TASK_MODES:
        raise ValueError(
            f"unknown task mode {name!r}; expected one of {TASK_MODES} (or official names {tuple(OFFICIAL_MODE_NAMES)})"
        )
    return name


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """KL autoencoder (LDM/MAR KL-f16 layout)."""

    resolution: int = 256  # frames are bilinearly resized to this square size before encoding
    in_channels: int = 3
    ch: int = 128
    ch_mult: tuple[int, ...] = (1, 1, 2, 2, 4)
    num_res_blocks: int = 2
    attn_resolutions: tuple[int, ...] = (16,)  # encoder only; the decoder has none (official)
    z_channels: int = 16
    norm_groups: int = 32
    # GroupNorm statistics in one read of x (layers.GroupNorm; same values); None: where the model is
    # traced for a GPU (faster there: issue 24 runs 7 and 8; slower on a CPU)
    norm_one_pass: bool | None = None
    # convolutions whose output has at most this many rows (N x H x W) run as one matmul over their
    # patches (models/patch_conv.py: inside XLA's CUDA graphs, not host-launched cuDNN calls); 0: never.
    # At B=1 on an H100 it cuts the device span (7.54 -> 6.60 ms) but the call's wall time grows
    # (9.93 -> 10.90 ms; docs/RESULTS.md run 12), so it is off by default.
    conv_matmul_rows: int = 0
    dropout: float = 0.0
    scale_factor: float = 0.2325
    sample_posterior: bool = True  # official: posterior.sample(), also at inference
    logvar_clip: tuple[float, float] = (-30.0, 20.0)

    @property
    def stride(self) -> int:
        return 2 ** (len(self.ch_mult) - 1)

    @property
    def latent_size(self) -> int:
        return self.resolution // self.stride


@dataclasses.dataclass(frozen=True)
class TrunkConfig:
    """MAR-style bidirectional encoder/decoder transformer."""

    width: int = 768
    encoder_depth: int = 12
    decoder_depth: int = 12
    num_heads: int = 12
    mlp_ratio: float = 4.0
    ln_eps: float = 1e-6
    attn_dropout: float = 0.1
    proj_dropout: float = 0.1
    remat: bool = False  # jax.checkpoint per block (official `grad_checkpointing`)
    # Attention kernel: "auto" = cuDNN flash attention on GPUs in bf16/fp16 where no attention
    # dropout is applied (inference, or attn_dropout=0), XLA otherwise (training with attention
    # dropout keeps the official semantics, with the score matrix rematerialised); "cudnn" = flash
    # attention also in training, WITHOUT attention-probability dropout (a speed option, listed in
    # docs/FIDELITY.md); "pallas" = training with attention dropout runs our Pallas flash kernels
    # with the dropout inside (official semantics; uva_jax.models.flash_attention; masks from a
    # counter hash, identical on any mesh), the rest as "auto" (off GPU the kernels run through
    # Pallas' interpreter: slow, for tests); "cudnn_dropout" = training with attention dropout runs
    # cuDNN's flash kernel with cuDNN's own dropout (a static seed per layer; the masks do not follow
    # the JAX key, so a resumed run draws other masks; data-parallel shards share a pattern; not with
    # remat; docs/FIDELITY.md), the rest as "auto"; "xla" = always XLA. Off GPU, and in fp32, "auto",
    # "cudnn" and "cudnn_dropout" run on XLA (cudnn_dropout: XLA's keyed dropout).
    attention: str = "auto"
    # PRNG behind the blocks' dropout masks: "threefry" (JAX's default; identical on any mesh) or
    # "rbg" (XLA's RngBitGenerator, Philox on GPUs: far fewer integer ops per random bit, a speed
    # option; masks differ from threefry's, and may differ between shardings) or "hash" (a counter
    # hash of each element's index, uva_jax.models.hash_prng: ~12 integer ops per word, fused into
    # the mask's consumer; identical on any mesh; a speed option).
    dropout_rng: str = "threefry"


@dataclasses.dataclass(frozen=True)
class DiffusionHeadConfig:
    """SimpleMLPAdaLN denoiser + Gaussian diffusion (IDDPM/DiT) settings for one head."""

    width: int = 1024
    depth: int = 6
    train_steps: int = 1000
    sample_steps: str = "100"  # respacing spec, as in the official code ("100", "16", "ddim25", ...)
    noise_schedule: str = "cosine"
    temperature: float = 0.95
    clip_denoised: bool = False  # True for actions, False for video tokens (official)
    # > 0: clip the x0 prediction to [-x0_clip, x0_clip] while sampling (latents have unit std).
    # Not official (0 = off). With the cosine schedule x0 = (x_t - sqrt(1-a) eps) / sqrt(a) and
    # sqrt(1/a) ~ 2e4 at t = 999: an eps error that a short run leaves (~20 %) turns the first
    # sampling step into noise of std ~50. The short-run configs (small, tiny) set 5.
    x0_clip: float = 0.0
    batch_mul: int = 1  # MAR's diffusion_batch_mul (ignored by the official UVA code; honoured here)
    # Unroll factor of the sampling loop (lax.fori_loop ``unroll``; 0 = fully unrolled). Samples are
    # identical for any value; unrolling trades compile time for fewer loop iterations on device
    # (on GPUs each while-loop iteration costs a predicate round trip and kernel launches).
    sample_unroll: int = 1
    # Sampling without CFG: compute every step's adaLN modulations (they depend on t and z only) in
    # one batched matmul per block before the loop, when they take at most this many MiB (0 = never).
    # Same network, same samples (up to float rounding); per step the loop then reads only the MLP
    # weights (on a GPU at B=1 the step is bound by reading weights, ~3/5 of them adaLN's).
    sample_precompute_mib: int = 512
    # Sampling loops: each residual block as two Pallas (Triton) kernels instead of XLA's six
    # (models.fused_resblock; the same values to bf16 rounding). For GPUs: elsewhere
    # the kernels run in Pallas' interpreter (slow). Rows that are no multiple of 16 keep XLA's path.
    # Slower than XLA's blocks on H100 and H200 (B=1 policy 8.01 vs 7.29 ms; docs/RESULTS.md runs 11-13).
    fused_blocks: bool = False


@dataclasses.dataclass(frozen=True)
class UVAConfig:
    """Everything the model needs. Shapes are derived from these numbers, never hard-coded."""

    vae: VAEConfig = VAEConfig()
    trunk: TrunkConfig = TrunkConfig()
    video_head: DiffusionHeadConfig = DiffusionHeadConfig()
    action_head: DiffusionHeadConfig = DiffusionHeadConfig(clip_denoised=True)
    image_size: int = 96  # input frame size (square) before the resize to vae.resolution
    n_history: int = 4  # history frames (conditioning)
    n_future: int = 4  # future frames (targets); the token sequence is n_future * tokens_per_frame
    actions_per_frame: int = 4
    act_dim: int = 2
    patch_size: int = 1
    mask_ratio_min: float = 0.7
    mask_ratio_std: float = 0.25
    predict_action: bool = True  # stage 2 (False = stage-1 video-only model without action head)
    predict_video: bool = True
    action_agg_pool: int = 4  # action head: adaptive average pool of each frame's token grid
    # action head: the aggregator's activations. "relu" is the official conv_fc; with it a short
    # from-scratch run can kill every conv unit (docs/FIDELITY.md "Dead aggregator"), after which the
    # action head's condition is a constant and no action-loss gradient reaches the trunk.
    action_agg_act: str = "relu"
    # The aggregator's init: "torch" (official, PyTorch's defaults) or "he" (variance-preserving
    # weights, zero biases: the condition varies across windows from the first step; docs/FIDELITY.md
    # "Aggregator init").
    action_agg_init: str = "torch"
    # Optional inputs (all off for PushT).
    text_dim: int = 0  # 512 for CLIP ViT-B/32 text features; 0 disables language tokens
    text_tokens: int = 64
    label_drop_prob: float = 0.1
    proprio_dim: int = 0  # proprioception input width (UMI: 16); 0 disables
    proprio_steps: int = 0  # proprioception time steps given to the model
    proprio_pred_dim: int = 0  # extra diffusion head predicting proprioception (UMI: 6); 0 disables
    # The env's low-dim observation of each history frame (PushT: the agent's xy, normalised as the
    # loader normalises it), projected and concatenated channel-wise with that frame's tokens. Not in
    # the official PushT model (images only; 0 keeps it so); Diffusion Policy's PushT-image policy
    # reads it (docs/FIDELITY.md "Agent position input").
    agent_pos_dim: int = 0
    use_history_action: bool = False
    n_history_actions: int = 16
    history_action_mask_ratio: float = 0.5
    # Training-mode selection.
    modes: tuple[str, ...] = TASK_MODES
    per_example_modes: bool = False
    # How a per-batch random mode is dispatched: "switch" (lax.switch, one branch per mode: only the
    # mode's heads run) or "masked" (one program through the per-example masks: both heads always
    # run, ~len(modes)x smaller program -> much faster compiles). Same losses and gradients.
    mode_dispatch: str = "switch"
    # Inference defaults.
    video_num_iters: int = 1
    cfg: float = 1.0
    cfg_schedule: str = "linear"
    action_cfg: float = 1.0
    # Numerics.
    compute_dtype: str = "float32"  # "bfloat16" for mixed precision (params stay float32)
    vae_dtype: str = "float32"  # VAE encode/decode compute dtype (official fp16 autocast covers the VAE too)

    def __post_init__(self) -> None:
        object.__setattr__(self, "modes", tuple(canonical_mode(m) for m in self.modes))
        self.validate()

    # ---- derived shapes -------------------------------------------------------------------
    @property
    def grid(self) -> int:
        """Tokens per side of a frame's latent grid."""
        return self.vae.latent_size // self.patch_size

    @property
    def tokens_per_frame(self) -> int:
        return self.grid * self.grid

    @property
    def seq_len(self) -> int:
        return self.n_future * self.tokens_per_frame

    @property
    def token_dim(self) -> int:
        return self.vae.z_channels * self.patch_size**2

    @property
    def n_actions(self) -> int:
        return self.n_future * self.actions_per_frame

    @property
    def action_repeat(self) -> int:
        """How many token slots each action covers (official ``buffer_size_action`` = 64)."""
        return self.seq_len // self.n_actions

    @property
    def history_group(self) -> tuple[int, int]:
        """(frames concatenated per slot, slot repeat) mapping history frames onto future slots."""
        if self.n_history >= self.n_future:
            return self.n_history // self.n_future, 1
        return 1, self.n_future // self.n_history

    @property
    def concat_parts(self) -> int:
        """Number of width-D streams concatenated channel-wise before ``proj_cond_x_layer``."""
        k = 3  # future tokens, history tokens, action tokens
        if self.use_history_action:
            k += 1
        if self.proprio_dim:
            k += 1
        if self.agent_pos_dim:
            k += 1
        return k

    def validate(self) -> None:
        def err(field: str, msg: str) -> None:
            raise ValueError(f"UVAConfig.{field}: {msg}")

        if self.vae.resolution % self.vae.stride:
            err("vae.resolution", f"{self.vae.resolution} not divisible by stride {self.vae.stride}")
        if self.vae.latent_size % self.patch_size:
            err("patch_size", f"latent size {self.vae.latent_size} not divisible by {self.patch_size}")
        if self.seq_len % self.n_actions:
            err("actions_per_frame", f"seq_len {self.seq_len} not divisible by n_actions {self.n_actions}")
        hg = max(self.n_history, self.n_future) % min(self.n_history, self.n_future)
        if hg:
            err("n_history", f"{self.n_history} history frames cannot be aligned to {self.n_future} future frames")
        if self.action_agg_act not in AGG_ACTIVATIONS:
            err("action_agg_act", f"{self.action_agg_act!r} is not one of {', '.join(AGG_ACTIVATIONS)}")
        if self.action_agg_init not in AGG_INITS:
            err("action_agg_init", f"{self.action_agg_init!r} is not one of {', '.join(AGG_INITS)}")
        if self.grid % self.action_agg_pool:
            err("action_agg_pool", f"token grid {self.grid} not divisible by pool {self.action_agg_pool}")
        if self.trunk.width % self.trunk.num_heads:
            err("trunk.num_heads", f"width {self.trunk.width} not divisible by {self.trunk.num_heads} heads")
        if self.vae.ch % self.vae.norm_groups:
            err("vae.norm_groups", f"ch {self.vae.ch} not divisible by {self.vae.norm_groups} groups")
        if self.proprio_dim and (self.proprio_steps <= 0 or self.seq_len % self.proprio_steps):
            err("proprio_steps", f"must divide seq_len {self.seq_len} (got {self.proprio_steps})")
        if self.agent_pos_dim < 0:
            err("agent_pos_dim", f"must be >= 0, got {self.agent_pos_dim}")
        if self.use_history_action and self.seq_len % self.n_history_actions:
            err("n_history_actions", f"must divide seq_len {self.seq_len}")
        if not self.modes:
            err("modes", "at least one training mode is required")
        if not self.predict_action:
            bad = [m for m in self.modes if m in ("policy", "inverse_dynamics", "policy_planner")]
            if bad:
                err("modes", f"{bad} need an action head but predict_action=False")
        if not self.predict_video:
            bad = [m for m in self.modes if m in ("video", "forward_dynamics", "policy_planner")]
            if bad:
                err("modes", f"{bad} need a video head but predict_video=False")
        if self.trunk.attention not in ("auto", "cudnn", "cudnn_dropout", "pallas", "xla"):
            kinds = "auto | cudnn | cudnn_dropout | pallas | xla"
            err("trunk.attention", f"unsupported {self.trunk.attention!r} ({kinds})")
        if self.trunk.attention == "cudnn_dropout" and self.trunk.remat:
            # the rematerialised forward would be another cuDNN execution: another mask than the
            # forward's, so the gradient would not be the forward's
            err("trunk.attention", "cudnn_dropout cannot run with trunk.remat (cuDNN redraws the mask on recompute)")
        for name, h in (("video_head", self.video_head), ("action_head", self.action_head)):
            if h.x0_clip < 0:
                err(f"{name}.x0_clip", f"must be >= 0 (0 = off), got {h.x0_clip}")
            if h.sample_precompute_mib < 0:
                err(f"{name}.sample_precompute_mib", f"must be >= 0 (0 = never), got {h.sample_precompute_mib}")
            if h.sample_unroll < 0:
                err(f"{name}.sample_unroll", f"must be >= 0 (0 = fully unrolled), got {h.sample_unroll}")
        if self.trunk.dropout_rng not in ("threefry", "rbg", "hash"):
            err("trunk.dropout_rng", f"unsupported {self.trunk.dropout_rng!r} (threefry | rbg | hash)")
        if self.compute_dtype not in ("float32", "bfloat16", "float16"):
            err("compute_dtype", f"unsupported {self.compute_dtype!r}")
        if self.mode_dispatch not in ("switch", "masked"):
            err("mode_dispatch", f"unsupported {self.mode_dispatch!r} (switch | masked)")
        if self.vae_dtype not in ("float32", "bfloat16", "float16"):
            err("vae_dtype", f"unsupported {self.vae_dtype!r}")
        if self.cfg_schedule not in ("linear", "constant"):
            err("cfg_schedule", f"unsupported {self.cfg_schedule!r}")


_SUB = {
    "vae": VAEConfig,
    "trunk": TrunkConfig,
    "video_head": DiffusionHeadConfig,
    "action_head": DiffusionHeadConfig,
}


def _build(cls: type, values: Mapping[str, Any], where: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(values) - set(fields)
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {sorted(unknown)}; known: {sorted(fields)}")
    kwargs = {}
    for name, value in values.items():
        if cls is UVAConfig and name in _SUB:
            kwargs[name] = _build(_SUB[name], value, f"{where}.{name}")
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def uva_config_from_dict(d: Mapping[str, Any]) -> UVAConfig:
    """Build a :class:`UVAConfig` from a (nested) plain mapping, e.g. ``ConfigDict.to_dict()``."""
    return _build(UVAConfig, _plain(d), "model")


def _plain(d: Any) -> Any:
    if hasattr(d, "to_dict"):
        d = d.to_dict()
    if isinstance(d, Mapping):
        return {k: _plain(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_plain(v) for v in d]
    return d


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Inverse of :func:`uva_config_from_dict` (JSON-friendly)."""
    return dataclasses.asdict(cfg)
