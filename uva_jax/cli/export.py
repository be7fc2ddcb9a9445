"""``uva-export --checkpoint DIR --out EXPORT_DIR [--num-steps 100] [--platforms cpu,cuda]``.

Writes a self-contained policy export (``jax.export`` program with a symbolic batch, params as
arguments in ``params.npz``, metadata / normalizers / config JSON) that
``uva_jax.serving.exported.load_export`` runs with only jax + numpy.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from uva_jax.cli.common import ArgumentParser, cli_path, run


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="uva-export", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument(
        "--checkpoint", required=True, type=cli_path, help="checkpoints/ dir (newest readable step) or one step dir"
    )
    p.add_argument("--out", required=True, type=cli_path, help="export directory to write")
    p.add_argument("--num-steps", default=None, help="action diffusion steps (default: the config's, 100 for PushT)")
    p.add_argument("--temperature", type=float, default=None, help="sampling temperature (default: the config's)")
    p.add_argument("--platforms", default="cpu,cuda", help="comma-separated jax.export platforms (cpu,cuda,rocm,tpu)")
    p.add_argument("--dtype", default=None, choices=["float32", "bfloat16", "float16"], help="compute dtype override")
    p.add_argument("--n-action-steps", type=int, default=None, help="override the meta config's n_action_steps")
    p.add_argument("--no-prune", action="store_true", help="keep all params (default: only those the policy reads)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing export in --out")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run("uva-export", lambda: _export(args))


def _export(args: argparse.Namespace) -> int:
    from uva_jax.serving.export import export_checkpoint

    kw = {}
    if args.n_action_steps is not None:
        kw["n_action_steps"] = args.n_action_steps
    num_steps = args.num_steps
    if num_steps is not None and num_steps.isdigit():
        num_steps = int(num_steps)
    try:
        md = export_checkpoint(
            args.checkpoint,
            args.out,
            dtype=args.dtype,
            num_steps=num_steps,
            temperature=args.temperature,
            platforms=tuple(p.strip() for p in args.platforms.split(",") if p.strip()),
            prune=not args.no_prune,
            overwrite=args.overwrite,
            **kw,
        )
    except FileExistsError as e:
        print(f"uva-export: error: {e}", file=sys.stderr)
        return 2
    summary = {
        "out": args.out,
        "platforms": md["program"]["platforms"],
        "program_bytes": md["program"]["bytes"],
        "params": f"{md['params']['count']:,} of {md['params']['count_total']:,}",
        "inputs": md["inputs"],
        "num_steps": md["num_steps"],
    }
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
