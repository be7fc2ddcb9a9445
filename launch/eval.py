"""Thin wrapper: ``python launch/eval.py policy --checkpoint DIR`` (= ``uva-eval``)."""

from uva_jax.cli.eval import main

if __name__ == "__main__":
    raise SystemExit(main())
