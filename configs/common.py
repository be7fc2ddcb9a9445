"""Shared building blocks for ml_collections config files (big_vision style ``get_config(arg)``)."""

from __future__ import annotations

import ml_collections as mlc

MAR_SIZES = {
    # name: (width, encoder_depth, decoder_depth, heads)  -- official mar_* factories
    "mar_tiny": (768, 3, 3, 6),
    "mar_small": (768, 6, 6, 6),
    "mar_base": (768, 12, 12, 12),
    "mar_large": (1024, 16, 16, 16),
    "mar_huge": (1280, 20, 20, 16),
}


def parse_arg(arg: str | None, **defaults):
    """``"paper,steps=10"`` -> ConfigDict(variant="paper", steps=10). The first bare word is the variant."""
    out = dict(defaults)
    variant = None
    for part in (arg or "").split(","):
        part = part.strip()
        if not part:
            continue
        if "=" in part:
            k, v = part.split("=", 1)
            default = out.get(k)
            if isinstance(default, bool):
                out[k] = v.lower() in ("1", "true", "yes")
            elif isinstance(default, int):
                out[k] = int(v)
            elif isinstance(default, float):
                out[k] = float(v)
            else:
                out[k] = v
        elif variant is None:
            variant = part
        else:
            raise ValueError(f"config arg {arg!r}: more than one variant ({variant!r}, {part!r})")
    unknown = sorted(set(out) - set(defaults))
    if unknown:
        accepted = ", ".join(["VARIANT", *(f"{k}=" for k in defaults)])
        raise ValueError(f"config arg {arg!r}: unknown key(s) {unknown} (accepted: {accepted})")
    out["variant"] = variant
    return mlc.ConfigDict(out)


def vae(resolution: int = 256, ch: int = 128, ch_mult=(1, 1, 2, 2, 4), **kw) -> mlc.ConfigDict:
    d = dict(
        resolution=resolution,
        in_channels=3,
        ch=ch,
        ch_mult=tuple(ch_mult),
        num_res_blocks=2,
        attn_resolutions=(resolution // 2 ** (len(ch_mult) - 1),),
        z_channels=16,
        norm_groups=32,
        norm_one_pass=None,  # one-pass GroupNorm statistics on a GPU (VAEConfig.norm_one_pass)
        conv_matmul_rows=0,  # convs with outputs of <= this many rows as patch matmuls (VAEConfig)
        dropout=0.0,
        scale_factor=0.2325,
        sample_posterior=True,
        logvar_clip=(-30.0, 20.0),
    )
    d.update(kw)
    return mlc.ConfigDict(d)


def trunk(size: str = "mar_base", **kw) -> mlc.ConfigDict:
    width, enc, dec, heads = MAR_SIZES[size]
    d = dict(
        width=width,
        encoder_depth=enc,
        decoder_depth=dec,
        num_heads=heads,
        mlp_ratio=4.0,
        ln_eps=1e-6,
        attn_dropout=0.1,
        proj_dropout=0.1,
        remat=False,
        attention="auto",
        dropout_rng="threefry",  # threefry | rbg (faster dropout masks on GPUs; other random bits)
    )
    d.update(kw)
    return mlc.ConfigDict(d)


def head(clip_denoised: bool, width: int = 1024, depth: int = 6, **kw) -> mlc.ConfigDict:
    d = dict(
        width=width,
        depth=depth,
        train_steps=1000,
        sample_steps="100",
        noise_schedule="cosine",
        temperature=0.95,
        clip_denoised=clip_denoised,
        batch_mul=1,
        x0_clip=0.0,  # official: no clip of the video x0 prediction (see DiffusionHeadConfig.x0_clip)
        sample_unroll=1,  # sampling-loop unroll factor (0 = full); samples do not depend on it
        sample_precompute_mib=512,  # adaLN modulations of all steps before the loop, up to this size
        fused_blocks=False,  # sampling loops: each residual block as two Pallas kernels (GPUs)
    )
    d.update(kw)
    return mlc.ConfigDict(d)


ALL_MODES = ("policy", "video", "forward_dynamics", "inverse_dynamics", "policy_planner")


def model(**kw) -> mlc.ConfigDict:
    """The official PushT stage-2 model (``config/model/uva.yaml`` + ``task/pusht.yaml``)."""
    d = dict(
        vae=vae(),
        trunk=trunk("mar_base"),
        video_head=head(clip_denoised=False),
        action_head=head(clip_denoised=True),
        image_size=96,
        n_history=4,
        n_future=4,
        actions_per_frame=4,
        act_dim=2,
        patch_size=1,
        mask_ratio_min=0.7,
        mask_ratio_std=0.25,
        predict_action=True,
        predict_video=True,
        action_agg_pool=4,
        action_agg_act="relu",  # the official conv_fc; docs/FIDELITY.md "Dead aggregator"
        action_agg_init="torch",  # the official (PyTorch defaults); "he": docs/FIDELITY.md "Aggregator init"
        text_dim=0,
        text_tokens=64,
        label_drop_prob=0.1,
        proprio_dim=0,
        proprio_steps=0,
        proprio_pred_dim=0,
        agent_pos_dim=0,  # 2: the agent's xy per history frame as an input (docs/FIDELITY.md "Agent position input")
        use_history_action=False,
        n_history_actions=16,
        history_action_mask_ratio=0.5,
        modes=ALL_MODES,
        per_example_modes=False,
        mode_dispatch="switch",
        video_num_iters=1,
        cfg=1.0,
        cfg_schedule="linear",
        action_cfg=1.0,
        compute_dtype="float32",
        vae_dtype="float32",
    )
    d.update(kw)
    return mlc.ConfigDict(d)


def data(**kw) -> mlc.ConfigDict:
    """Window layout of the official sampler (PushT): horizon 32, frames every 4 steps; where the
    data lives (``path``: a dataset from ``data_pipelines.generate``, or ``sources``: a tuple of
    ``(path, weight[, latent_cache_dir])`` mixed by weight) and the per-clip augmentation."""
    d = dict(
        horizon=32,
        pad_before=1,
        pad_after=7,
        frame_stride=4,
        frame_offset=3,
        n_obs_steps=16,
        n_action_steps=8,
        shift_action=True,
        path="",
        sources=(),
        latent_cache="",
        val_split="val",
        val_latent_cache="",
        # action dims min-max normalised (None = all; the others pass through): the official
        # robomimic / LIBERO absolute-action normaliser is position only (0, 1, 2), UMI's none ()
        action_norm_dims=None,
        # language-conditioned models: .npz / .json of {instruction: (text_dim,) feature}
        text_features="",
        # DP's max_train_episodes: train on a seeded subset of the train split (0 = all episodes)
        max_train_episodes=0,
        train_subset_seed=42,
        # decoded episodes each loader keeps in memory (LRU; a dataset that fits is decoded once)
        episode_cache_mb=512.0,
        augment=dict(
            enabled=True,
            crop=91,
            crop_p=0.5,
            blur_kernel=5,
            blur_sigma=(0.1, 2.0),
            blur_p=0.5,
            color_jitter=(0.0, 0.0, 0.0, 0.0),
            color_jitter_p=1.0,
        ),
    )
    if "augment" in kw:  # a task's augmentation overrides the fields it names (all stay overridable)
        kw = dict(kw, augment={**d["augment"], **kw["augment"]})
    d.update(kw)
    return mlc.ConfigDict(d)


def train(**kw) -> mlc.ConfigDict:
    """Trainer settings; optimizer and EMA defaults are the official ones (AdamW 1e-4, betas
    (0.9, 0.95), wd 0.02, cosine with 1000 warmup steps; EMA power 0.75, max 0.9999)."""
    d = dict(
        # global: the official runs launch 8 processes x 32 (scripts/training/*.sh); on fewer GPUs
        # keep it with train.grad_accum (micro-batches share the batch's mode and mask ratio)
        batch_size=256,
        num_steps=100_000,
        optim=dict(
            lr=1e-4,
            b1=0.9,
            b2=0.95,
            eps=1e-8,
            weight_decay=0.02,
            warmup_steps=1000,
            total_steps=-1,  # -1: num_steps
            schedule="cosine",
            grad_clip=0.0,
        ),
        ema=dict(enabled=True, power=0.75, inv_gamma=1.0, min_value=0.0, max_value=0.9999, update_after_step=0),
        grad_accum=1,
        mesh=dict(data=-1, fsdp=1, num_devices=-1),  # num_devices: use the first N (-1: all)
        shard_min_bytes=4 << 20,
        shard_rules=(),  # ((regex, "replicate" | "fsdp" | (axis|None, ...)), ...)
        nonfinite="raise",  # raise | skip
        time_limit_s=0.0,  # wall-clock budget of one run: save and exit after it (resume continues); 0 = none
        log_every=50,
        ckpt_every=1000,
        keep_last=2,
        keep_every=0,
        async_ckpt=True,
        val_every=1000,
        val_batches=2,
        val_modes=(),  # modes validated (each one compiled program); () = all the model trains
        sample_every=0,
        sample_count=4,
        sample_iters=1,
        eval_every=0,
        eval_episodes=16,
        eval_max_steps=300,
        eval_action_steps="100",
        init_on="host",  # host: eager init on the CPU, then placed; device: jitted sharded init
        init_from="",  # stage 2: a stage-1 workdir/checkpoint (EMA params, name+shape matching)
        vae_checkpoint="",  # a uva-train-vae workdir/checkpoint (frozen VAE)
        # latent scale: "auto" = 1/std of that VAE's latents (its latent_stats.json, LDM's rule) when
        # recorded, else model.vae.scale_factor (0.2325: the official KL-16's); "config" = always the latter
        vae_scale_factor="auto",
        tensorboard=True,
        wandb=dict(enabled=False, project="uva_jax", name=""),
        progress=True,
    )
    d.update(kw)
    return mlc.ConfigDict(d)


def apply_stage(cfg: mlc.ConfigDict, stage: int) -> mlc.ConfigDict:
    """The official two-stage recipe: 1 = video only (no action head, ``video`` mode); 2 = joint,
    initialised from stage 1's EMA (set ``train.init_from``); 0 = single stage (all modes)."""
    if stage == 1:
        cfg.model.predict_action = False
        cfg.model.modes = ("video",)
    elif stage not in (0, 2):
        raise ValueError(f"stage must be 0, 1 or 2, got {stage}")
    return cfg


def set_history(cfg: mlc.ConfigDict, n_history: int) -> mlc.ConfigDict:
    """``n_history`` history frames at the config's frame spacing, the current observation last:
    history frames ``offset + stride * k`` (k < H) with ``offset = stride - 1``, the future frames
    right after, ``n_obs_steps = stride * H`` and ``horizon = stride * (H + n_future)``."""
    h = int(n_history)
    if h < 1:
        raise ValueError(f"history={h}: need at least one history frame")
    nf = int(cfg.model.n_future)
    if max(h, nf) % min(h, nf):
        raise ValueError(f"history={h}: must divide or be a multiple of n_future={nf} (e.g. 2, 4, 8 for 4)")
    stride = int(cfg.data.frame_stride)
    cfg.model.n_history = h
    cfg.data.frame_offset = stride - 1
    cfg.data.n_obs_steps = stride * h
    cfg.data.horizon = stride * (h + nf)
    return cfg


def action_only(cfg: mlc.ConfigDict) -> mlc.ConfigDict:
    """UVA-action: no video head, policy mode only (video loss and video modes off)."""
    cfg.model.predict_video = False
    cfg.model.modes = ("policy",)
    cfg.train.sample_every = 0
    return cfg


def tiny_model(**kw) -> mlc.ConfigDict:
    """A CPU-test sized model: 32x32 frames, 4x4 token grid, 2+2 blocks of width 32."""
    m = model(
        vae=vae(resolution=32, ch=16, ch_mult=(1, 2, 2, 4), norm_groups=8),
        trunk=trunk("mar_base", width=32, encoder_depth=2, decoder_depth=2, num_heads=4),
        video_head=head(clip_denoised=False, width=32, depth=2, sample_steps="8", x0_clip=5.0),
        action_head=head(clip_denoised=True, width=32, depth=2, sample_steps="8"),
        image_size=32,
        n_history=2,
        n_future=2,
        actions_per_frame=2,
        action_agg_pool=2,
    )
    m.update(kw)
    return m


def experiment(
    name: str,
    task: str,
    arg: str | None,
    variants: dict,
    default: str = "paper",
    stage1_model: dict | None = None,
    **data_kw,
):
    """Top-level config: ``task``, ``variant``, ``seed``, ``data`` and ``model = variants[variant]()``.

    Arg: ``VARIANT[,stage=0|1|2]`` (the official two-stage recipe, :func:`apply_stage`; ``stage1_model``
    holds model fields that stage 1 also resets, e.g. UMI's proprioception). Other keys are refused
    (:func:`parse_arg`).
    """
    a = parse_arg(arg, stage=0)
    variant = a.variant or default
    if variant not in variants:
        raise ValueError(f"{name}: unknown variant {variant!r} ({'|'.join(variants)})")
    cfg = mlc.ConfigDict()
    cfg.task = task
    cfg.variant = variant
    cfg.seed = 42
    cfg.data = data(**data_kw)
    cfg.model = variants[variant]()
    cfg.train = train()
    if int(a.stage) == 1 and stage1_model:
        cfg.model.update(stage1_model)
    return apply_stage(cfg, int(a.stage))
