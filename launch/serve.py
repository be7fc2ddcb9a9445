"""Thin wrapper: ``python launch/serve.py --export EXPORT_DIR --port 8000`` (= ``uva-serve``)."""

from uva_jax.cli.serve import main

if __name__ == "__main__":
    raise SystemExit(main())
