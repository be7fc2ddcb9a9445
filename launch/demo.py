"""Thin wrapper: ``python launch/demo.py --out demo_out`` (= ``make demo``)."""

from uva_jax.cli.demo import main

if __name__ == "__main__":
    raise SystemExit(main())
