"""``uva-train-vae --config configs/vae_pusht.py:small --data DIR --workdir WD [--config.x=y ...]``:
train the KL autoencoder on a dataset's frames (resumes from the latest checkpoint in WD).

The trained params (``WD/checkpoints``, item ``params``) have the layout of UVA ``params["vae"]``;
load them with ``uva_jax.training.vae_trainer.load_vae_params(WD)``.

Multi-host / multi-process: as ``uva-train`` (``--distributed``, or ``--coordinator HOST:PORT
--num-processes N --process-id I``; ``launch/multiprocess.py -n N -- uva-train-vae ...``). Every
process loads the frames and draws the same global batch (a function of seed and step), each feeds
its devices' slice; process 0 writes metrics and samples, all write the checkpoint (orbax).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from uva_jax.cli.common import ArgumentParser, cli_path, run, unknown_arguments
from uva_jax.training import distributed


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="uva-train-vae",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Overrides: --config.train.steps=5000 --config.optim.lr=2e-4 --config.loss.disc_weight=0.5 ...",
    )
    p.add_argument("--config", required=True, help="config spec, e.g. configs/vae_pusht.py:small")
    p.add_argument(
        "--data", required=True, type=cli_path, help="dataset directory (data_pipelines.generate / importers)"
    )
    p.add_argument(
        "--workdir", required=True, type=cli_path, help="output directory: checkpoints, metrics.jsonl, samples"
    )
    p.add_argument("--json", action="store_true", help="print the final metrics as JSON")
    distributed.add_cli_args(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, overrides = parser.parse_known_args(argv)
    bad = [o for o in overrides if not o.startswith("--config.")]
    if bad:
        print(f"uva-train-vae: error: {unknown_arguments(parser, bad)}", file=sys.stderr)
        return 2
    distributed.check_cli_args(parser, args)
    return run("uva-train-vae", lambda: _train_vae(args, overrides))


def _train_vae(args: argparse.Namespace, overrides: Sequence[str]) -> int:
    distributed.initialize_from_args(args)

    import jax

    from uva_jax.configs_io import load_config
    from uva_jax.training.vae_trainer import train_vae

    cfg = load_config(args.config, overrides)
    result = train_vae(cfg, args.data, args.workdir)
    if args.json and jax.process_index() == 0:
        print(json.dumps(result, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
