"""UVA on PushT. Variants: ``paper`` (default; the official PushT model), ``small`` (one-GPU
training run), ``tiny`` (CPU tests), ``pusht_m`` (multi-goal PushT, official model size).

Arg: ``VARIANT[,stage=0|1|2][,history=H][,action_only=1]``

* ``stage``: 1 = video-only model, 2 = joint model initialised from stage 1's EMA via
  ``train.init_from``; 0 (default) = one stage, all five modes.
* ``history=H``: H history frames instead of the variant's (the paper's history-length sweep: 2,
  4, 8 on PushT-M). Frames keep their spacing (every 4 env steps; every 2 for ``tiny``) and the
  current observation stays the last history frame, so the window grows to ``stride * (H +
  n_future)`` steps and the policy sees ``n_obs_steps = stride * H`` observations.
* ``action_only=1``: the paper's UVA-action ablation ("video generation part is excluded, and the
  model is trained solely as a policy model"): the same model without the video head, trained in
  policy mode only. The official code has no such config: ``selected_training_mode=policy_model``
  trains it (with ``predict_video=False`` it trains but cannot sample, and with
  ``predict_video=True`` it keeps an untrained video head); ours builds no video head and samples
  actions as the full model does.

Usage: ``configs/uva_pusht.py:small,stage=1`` plus dotted overrides, e.g.
``--config.model.trunk.width=384 --config.data.path=data/pusht``;
``configs/uva_pusht.py:pusht_m,history=8``; ``configs/uva_pusht.py:small,action_only=1``.
"""

from __future__ import annotations

from configs import common


def get_config(arg: str | None = None):
    a = common.parse_arg(arg, stage=0, history=0, action_only=False)
    variant = a.variant or "paper"
    if variant not in ("paper", "small", "tiny", "pusht_m"):
        raise ValueError(f"uva_pusht: unknown variant {variant!r} (paper|small|tiny|pusht_m)")
    cfg = common.mlc.ConfigDict()
    cfg.task = "pusht_m" if variant == "pusht_m" else "pusht"
    cfg.variant = variant
    cfg.seed = 42
    cfg.data = common.data()
    if variant in ("paper", "pusht_m"):
        cfg.model = common.model()
    elif variant == "small":
        # 96x96 frames -> 128x128 -> 8x8 tokens per frame (256 tokens for 4 future frames); ~7 M
        # trainable parameters so params + EMA + Adam moments stay under 128 MiB in fp32.
        cfg.model = common.model(
            vae=common.vae(resolution=128, ch=32),
            trunk=common.trunk("mar_base", width=192, encoder_depth=4, decoder_depth=4, num_heads=6),
            # x0_clip: a short run's eps error at t~999 would otherwise blow up video sampling
            video_head=common.head(clip_denoised=False, width=256, depth=3, x0_clip=5.0),
            action_head=common.head(clip_denoised=True, width=256, depth=3),
            action_agg_pool=2,  # 8x8 grid pooled to 2x2: each cell 4x4 tokens, as in the paper model
            # variance-preserving aggregator init: the condition varies across windows from step 0; on one
            # H200 (2026-12-24) a lower policy loss at every validation than the official init (0.094 vs
            # 0.102 at 7k steps), docs/FIDELITY.md "Aggregator init"
            action_agg_init="he",
        )
    else:
        cfg.model = common.tiny_model()
        cfg.data = common.data(
            horizon=8, pad_before=1, pad_after=1, frame_stride=2, frame_offset=1, n_obs_steps=4, n_action_steps=2
        )
    cfg.train = common.train()
    if variant == "small":
        cfg.train.update(batch_size=32, num_steps=30_000, ckpt_every=1000, sample_every=5000, eval_every=5000)
        # short from-scratch runs learn the observation far sooner at a larger lr than the official
        # 1e-4 (tuned for batch 256 from MAR-B weights); docs/FIDELITY.md "Short-run recipe"
        cfg.train.optim.update(lr=5e-4, warmup_steps=500, grad_clip=1.0)
    elif variant == "tiny":
        cfg.train.update(
            batch_size=8, num_steps=200, log_every=10, ckpt_every=50, val_every=50, val_batches=1, eval_episodes=4
        )
        cfg.train.optim.update(lr=1e-3, warmup_steps=10)
    if a.history:
        common.set_history(cfg, int(a.history))
    if a.action_only:
        if a.stage:
            raise ValueError(
                f"uva_pusht: action_only=1 is the single-stage UVA-action ablation; stage={a.stage} would "
                "train or start from a video model"
            )
        common.action_only(cfg)
    return common.apply_stage(cfg, a.stage)
