"""Thin wrapper: ``python launch/train_vae.py --config configs/vae_pusht.py:small --data DIR --workdir WD``."""

from uva_jax.cli.train_vae import main

if __name__ == "__main__":
    raise SystemExit(main())
