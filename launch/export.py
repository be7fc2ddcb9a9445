"""Thin wrapper: ``python launch/export.py --checkpoint DIR --out EXPORT_DIR`` (= ``uva-export``)."""

from uva_jax.cli.export import main

if __name__ == "__main__":
    raise SystemExit(main())
