"""Thin wrapper: ``python launch/info.py --config configs/uva_pusht.py:paper`` (= ``uva-info``)."""

from uva_jax.cli.info import main

if __name__ == "__main__":
    raise SystemExit(main())
