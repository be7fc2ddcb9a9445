"""``uva-cache --vae RUN/vae --data DIR --out DIR [--variants 4]``: encode a dataset with a trained
VAE into a latent cache, so ``uva-train`` skips the encoder (and the per-window augmentation):

    uva-train ... --config.data.latent_cache=DIR/train --config.data.val_latent_cache=DIR/val

The train split gets the clean frames plus ``--variants`` augmented copies of every episode (the
config's ``data.augment``, one draw per episode and copy); other splits are encoded clean. Train with
the same VAE (``--config.train.vae_checkpoint=RUN/vae``): the checkpoint keeps it for inference.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

from uva_jax.cli.common import ArgumentParser, cli_path, run


def main(argv: Sequence[str] | None = None) -> int:
    p = ArgumentParser(prog="uva-cache", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--vae", required=True, type=cli_path, help="a uva-train-vae workdir (or its checkpoints/)")
    p.add_argument(
        "--data", required=True, type=cli_path, help="dataset directory (data_pipelines.generate / importers)"
    )
    p.add_argument("--out", required=True, type=cli_path, help="cache directory (train/ and val/ are written under it)")
    p.add_argument("--variants", type=int, default=4, help="augmented copies per train episode")
    p.add_argument("--config", default="configs/uva_pusht.py:small", help="the UVA config whose data.augment to use")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.variants < 0:
        p.error(f"--variants must be >= 0, got {args.variants}")
    return run("uva-cache", lambda: _cache(args))


def _cache(args: argparse.Namespace) -> int:
    from uva_jax.configs_io import load_config
    from uva_jax.training.cache_latents import build_cache
    from uva_jax.training.inputs import augment_config

    aug = augment_config(load_config(args.config).data)
    out = build_cache(
        args.vae, args.data, args.out, variants=args.variants, augment=aug, seed=args.seed,
        progress=not args.no_progress,
    )  # fmt: skip
    print(json.dumps({"latent_cache": out.get("train"), "val_latent_cache": out.get("val")}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
