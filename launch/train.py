"""Thin wrapper: ``python launch/train.py --config configs/uva_pusht.py:small --workdir runs/x`` (= ``uva-train``)."""

from uva_jax.cli.train import main

if __name__ == "__main__":
    raise SystemExit(main())
