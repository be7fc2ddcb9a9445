"""Thin wrapper: ``python launch/convert.py official --ckpt latest.ckpt --out DIR`` (= ``uva-convert``)."""

from uva_jax.cli.convert import main

if __name__ == "__main__":
    raise SystemExit(main())
