"""KL autoencoder training on PushT frames (``uva-train-vae``). Variants:

- ``paper`` (default): the LDM / MAR KL-16 layout of ``common.vae()`` (256x256, ch 128, z 16);
- ``small``: 128x128, ch 32 -- the VAE of ``configs/uva_pusht.py:small``;
- ``tiny``: the VAE of ``common.tiny_model()`` (32x32, ch 16), for CPU tests.

``uva_config`` names the UVA config whose ``model.vae`` the trained VAE must equal (checked before
training, so the checkpoint's params drop into that model's ``params["vae"]``); ``""`` skips it.

Loss (LDM ``LPIPSWithDiscriminator`` without the perceptual term): per-pixel
``rec = l1_weight*|x - x'| + l2_weight*(x - x')^2`` over pixels in [-1, 1],
``nll = sum(rec / exp(logvar) + logvar) / batch`` with a scalar ``logvar``, ``kl = sum(KL) / batch``,
``loss = nll + kl_weight * kl`` (+ ``d_weight * disc_factor * g_loss`` with the PatchGAN hinge
discriminator once ``step >= disc_start``, only when ``disc_weight > 0``).

Usage: ``uva-train-vae --config configs/vae_pusht.py:small --data DIR --workdir WD --config.train.steps=5000``.
"""

from __future__ import annotations

import os

from configs import common

_HERE = os.path.dirname(os.path.abspath(__file__))
VARIANTS = ("paper", "small", "tiny")


def get_config(arg: str | None = None):
    a = common.parse_arg(arg)
    variant = a.variant or "paper"
    if variant not in VARIANTS:
        raise ValueError(f"vae_pusht: unknown variant {variant!r} ({'|'.join(VARIANTS)})")
    cfg = common.mlc.ConfigDict()
    cfg.task = "pusht"
    cfg.variant = variant
    cfg.seed = 42
    if variant == "paper":
        cfg.vae = common.vae()
    elif variant == "small":
        cfg.vae = common.vae(resolution=128, ch=32)
    else:
        cfg.vae = common.tiny_model().vae
    cfg.uva_config = os.path.join(_HERE, f"uva_pusht.py:{variant}")

    cfg.loss = common.mlc.ConfigDict(
        dict(
            l1_weight=1.0,
            l2_weight=0.0,
            kl_weight=1e-6,  # LDM kl-f16
            logvar_init=0.0,
            learn_logvar=True,  # LDM's optimizer leaves logvar out (stays at logvar_init); sgm learns it
            disc_weight=0.0,  # 0 = no discriminator (LDM kl-f16: 0.5)
            disc_start=50001,  # LDM kl-f16
            disc_factor=1.0,
            disc_layers=3,
            disc_ndf=64,
            fg_weight=0.0,  # 1 + fg_weight * |x - batch mean| per pixel (0: LDM's unweighted loss)
        )
    )
    cfg.optim = common.mlc.ConfigDict(
        dict(
            lr=1e-4,  # ~ LDM's 4.5e-6 x batch (4.5e-6 x 16 = 7.2e-5)
            b1=0.5,
            b2=0.9,
            eps=1e-8,
            weight_decay=0.0,
            warmup_steps=0,
            schedule="constant",  # constant | cosine (to 0 at train.steps)
            grad_clip=0.0,  # global-norm clip of the autoencoder grads; 0 = off
            disc_lr=0.0,  # 0 = lr
        )
    )
    cfg.data = common.mlc.ConfigDict(
        dict(
            train_split="train",
            eval_split="val",  # if the dataset has no such split: the last episodes of train are held out
            holdout_fraction=0.05,
            frame_stride=1,  # keep every k-th frame of each episode in memory
            max_episodes=0,  # 0 = all
            max_memory_gb=32.0,  # frames are held in host memory as uint8; refuse larger splits
            flip_p=0.0,  # horizontal flip probability (augmentation off by default)
            crop=0,  # random crop side before the resize back to the frame size; 0 = off
            crop_p=0.5,
        )
    )
    cfg.train = common.mlc.ConfigDict(
        dict(
            batch_size=16,
            steps=50_000 if variant == "paper" else 20_000,
            log_every=50,
            eval_every=1000,
            eval_frames=256,
            eval_batch=32,
            n_samples=8,  # rows of the real|recon PNG grid written at every eval
            save_every=5000 if variant == "paper" else 2000,
            keep_last=2,
            keep_every=0,  # 0 = none kept permanently besides the last keep_last
            async_save=True,
            progress=True,
            prefetch=2,
            time_limit_s=0.0,  # wall-clock budget of one run (save and stop; resume continues)
        )
    )
    if variant in ("small", "tiny"):
        # short from-scratch runs (docs/FIDELITY.md "Short-run recipe"): L1 alone learns the median
        # frame -- background and goal, no block, no agent -- for hundreds of steps; L2 learns what
        # moves from the first steps. The paper VAE is the official LDM KL-16 (L1), converted
        cfg.loss.update(l1_weight=0.0, l2_weight=1.0)
        cfg.optim.lr = 1e-3 if variant == "tiny" else 5e-4
    if variant == "tiny":
        cfg.train.update(
            dict(batch_size=8, steps=200, log_every=10, eval_every=50, eval_frames=64, eval_batch=16, save_every=100)
        )
    return cfg
