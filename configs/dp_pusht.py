"""Diffusion Policy, CNN variant (DP-C, ``model.name = "dp_cnn"``) on PushT: the UVA paper's baseline,
trained and evaluated in our harness (same datasets, trainer, runner and seeds as UVA).

Arg: ``VARIANT[,history=N][,task=pusht|pusht_m]``.

- ``paper`` (default): DP's published PushT-image CNN run (``image/pusht/diffusion_policy_cnn``:
  ``train_diffusion_unet_hybrid_workspace`` + ``task/pusht_image``): ResNet-18 (random init,
  GroupNorm) + spatial softmax (32 keypoints) -> Linear 64 per frame, + agent_pos, 2 frames as the
  global condition; ConditionalUnet1D down_dims (512, 1024, 2048), kernel 5, 8 groups, step embed
  128, FiLM scale+bias; DDPM 100 steps squaredcos_cap_v2, epsilon, clip_sample, 100 inference
  steps; crop 84 of 96. 262,709,026 parameters (11,197,088 encoder + 251,511,938 UNet; the paper
  quotes 262.69 M). Optimizer / EMA: DP's own defaults (AdamW lr 1e-4, betas (0.95, 0.999),
  wd 1e-6, cosine with 500 warmup steps; EMA power 0.75, max 0.9999), batch 64; ``num_steps``
  is common.train()'s 100k (DP trained 3050 epochs over <= 90 episodes). Data: DP's
  ``max_train_episodes=90``, the seeded subset of the training episodes DP draws
  (``data.max_train_episodes``; 0 trains on all of them, as UVA's config and ``small`` do).
- ``small``: a one-GPU budget comparable to ``uva_pusht.py:small`` (6.96 M trainable): ResNet widths
  halved (32..256), UNet down_dims (64, 128, 256); 7,700,546 parameters (2,811,264 encoder +
  4,889,282 UNet). DP's optimizer / EMA as ``paper``; batch 32 and 30k steps as ``uva_pusht.py:small``.
- ``tiny``: CPU tests (32x32 frames, crop 28, 2-stage ResNet of width 16/32, UNet (16, 32), horizon
  8, 10 inference steps); 80,874 parameters.

``task=pusht_m``: multi-goal PushT (the UVA paper's DP-C PushT-M row and its history sweep, which
the UVA authors trained themselves: all training episodes, no DP episode cap); evaluate with
``uva-eval policy --task pusht_m``.

``history=N`` (history-length sweep): n_obs_steps = N frames (and agent_pos) in the condition; the
horizon grows to fit the executed chunk when needed (``max(16, ceil((N - 1 + 8) / 4) * 4)``). The
data window is DP's: ``horizon`` consecutive steps, pad_before N - 1, pad_after n_action_steps - 1,
the N observation frames at window steps 0..N-1, actions at every step (``action_offset=0``); the
policy executes ``action_pred[N - 1 : N - 1 + n_action_steps]``. No clip-level augmentation: DP's
only image augmentation is the random crop inside the model.
"""

from __future__ import annotations

import math

from configs import common

N_ACTION_STEPS = 8


def model(**kw) -> common.mlc.ConfigDict:
    """DPConfig fields (``uva_jax.models.dp_cnn``); defaults = the paper's PushT-image model."""
    d = dict(
        name="dp_cnn",
        image_size=96,
        in_channels=3,
        n_obs_steps=2,
        agent_pos_dim=2,
        crop=84,
        imagenet_norm=False,
        resnet_widths=(64, 128, 256, 512),
        resnet_blocks=(2, 2, 2, 2),
        gn_group_size=16,
        image_pool="spatial_softmax",
        num_keypoints=32,
        image_feature_dim=64,
        act_dim=2,
        horizon=16,
        down_dims=(512, 1024, 2048),
        kernel_size=5,
        n_groups=8,
        diffusion_step_embed_dim=128,
        cond_predict_scale=True,
        num_train_timesteps=100,
        num_inference_steps=100,
        beta_schedule="squaredcos_cap_v2",
        beta_start=1e-4,
        beta_end=0.02,
        clip_sample=True,
        clip_sample_range=1.0,
        prediction_type="epsilon",
        compute_dtype="float32",
    )
    d.update(kw)
    return common.mlc.ConfigDict(d)


def _data(horizon: int, n_obs: int, n_action_steps: int) -> common.mlc.ConfigDict:
    return common.data(
        horizon=horizon,
        pad_before=n_obs - 1,
        pad_after=n_action_steps - 1,
        frame_stride=1,
        frame_offset=0,
        n_obs_steps=n_obs,
        n_action_steps=n_action_steps,
        shift_action=False,
        action_offset=0,
        augment=dict(enabled=False),
    )


def get_config(arg: str | None = None):
    a = common.parse_arg(arg, history=2, task="pusht")
    variant = a.variant or "paper"
    if variant not in ("paper", "small", "tiny"):
        raise ValueError(f"dp_pusht: unknown variant {variant!r} (paper|small|tiny)")
    n_obs = int(a.history)
    if n_obs < 1:
        raise ValueError(f"dp_pusht: history must be >= 1, got {n_obs}")
    cfg = common.mlc.ConfigDict()
    if a.task not in ("pusht", "pusht_m"):
        raise ValueError(f"dp_pusht: unknown task {a.task!r} (pusht|pusht_m)")
    cfg.task = a.task
    cfg.variant = variant
    cfg.seed = 42
    if variant == "tiny":
        n_act = 4
        horizon = max(8, 2 * math.ceil((n_obs - 1 + n_act) / 2))
        cfg.model = model(
            image_size=32,
            crop=28,
            resnet_widths=(16, 32),
            resnet_blocks=(1, 1),
            num_keypoints=8,
            image_feature_dim=16,
            horizon=horizon,
            down_dims=(16, 32),
            kernel_size=3,
            n_groups=4,
            diffusion_step_embed_dim=16,
            num_inference_steps=10,
            n_obs_steps=n_obs,
        )
    else:
        n_act = N_ACTION_STEPS
        horizon = max(16, 4 * math.ceil((n_obs - 1 + n_act) / 4))
        cfg.model = model(horizon=horizon, n_obs_steps=n_obs)
        if variant == "small":
            cfg.model.update(resnet_widths=(32, 64, 128, 256), down_dims=(64, 128, 256))
    cfg.data = _data(horizon, n_obs, n_act)
    if variant == "paper" and a.task == "pusht":  # DP's task/pusht_image: 90 training episodes (seed 42)
        cfg.data.max_train_episodes = 90
    cfg.train = common.train()
    if variant in ("paper", "small"):  # DP's own optimizer / EMA (train_diffusion_unet_hybrid_workspace.yaml)
        cfg.train.batch_size = 64
        cfg.train.optim.update(lr=1e-4, b1=0.95, b2=0.999, eps=1e-8, weight_decay=1e-6, warmup_steps=500)
        cfg.train.ema.update(power=0.75, inv_gamma=1.0, min_value=0.0, max_value=0.9999, update_after_step=0)
    if variant == "small":  # the batch and step budget of uva_pusht.py:small
        cfg.train.update(batch_size=32, num_steps=30_000, ckpt_every=1000, eval_every=5000)
    elif variant == "tiny":
        cfg.train.update(
            batch_size=8, num_steps=200, log_every=10, ckpt_every=50, val_every=50, val_batches=1, eval_episodes=4
        )
        cfg.train.optim.warmup_steps = 10
    cfg.train.sample_every = 0  # no video to sample
    return cfg
