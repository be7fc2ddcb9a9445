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
        text_dim=0,
        text_tokens=64,
        label_drop_prob=0.1,
        proprio_dim=0,
        proprio_steps=0,
        proprio_pred_dim=0,
        use_history_action=False,
        n_history_actions=16,
        history_action_mask_ratio=0.5,
        modes=ALL_MODES,
        per_example_modes=False,
        video_num_iters=1,
        cfg=1.0,
        cfg_schedule="linear",
        action_cfg=1.0,
        compute_dtype="float32",
    )
    d.update(kw)
    return mlc.ConfigDict(d)


def data(**kw) -> mlc.ConfigDict:
    """Window layout of the official sampler (PushT): horizon 32, frames every 4 steps."""
    d = dict(
        horizon=32,
        pad_before=1,
        pad_after=7,
        frame_stride=4,
        frame_offset=3,
        n_obs_steps=16,
        n_action_steps=8,
        shift_action=True,
    )
    d.update(kw)
    return mlc.ConfigDict(d)


def tiny_model(**kw) -> mlc.ConfigDict:
    """A CPU-test sized model: 32x32 frames, 4x4 token grid, 2+2 blocks of width 32."""
    m = model(
        vae=vae(resolution=32, ch=16, ch_mult=(1, 2, 2, 4), norm_groups=8),
        trunk=trunk("mar_base", width=32, encoder_depth=2, decoder_depth=2, num_heads=4),
        video_head=head(clip_denoised=False, width=32, depth=2, sample_steps="8"),
        action_head=head(clip_denoised=True, width=32, depth=2, sample_steps="8"),
        image_size=32,
        n_history=2,
        n_future=2,
        actions_per_frame=2,
        action_agg_pool=2,
    )
    m.update(kw)
    return m


def experiment(name: str, task: str, arg: str | None, variants: dict, default: str = "paper", **data_kw):
    """Top-level config: ``task``, ``variant``, ``seed``, ``data`` and ``model = variants[variant]()``."""
    variant = parse_arg(arg).variant or default
    if variant not in variants:
        raise ValueError(f"{name}: unknown variant {variant!r} ({'|'.join(variants)})")
    cfg = mlc.ConfigDict()
    cfg.task = task
    cfg.variant = variant
    cfg.seed = 42
    cfg.data = data(**data_kw)
    cfg.model = variants[variant]()
    return cfg
