"""``uva-train --config configs/uva_pusht.py:small --workdir DIR [--config.x=y ...]``

Trains (or resumes from the latest checkpoint in DIR) on a ``("data", "fsdp")`` mesh of all
devices (``--config.train.mesh.fsdp=N`` for FSDP). Multi-host: pass ``--distributed`` (calls
``jax.distributed.initialize()``, which reads the cluster from SLURM / TPU / env variables); every
host runs the same command and reads its own shard of the data. Without a cluster manager, name it:
``--coordinator HOST:PORT --num-processes N --process-id I`` (``launch/multiprocess.py`` starts N
such processes on one machine, one per GPU, or on CPU devices with gloo collectives).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence

from uva_jax.cli.common import ArgumentParser, cli_path, run, split_overrides
from uva_jax.training import distributed


def parse(argv: Sequence[str] | None):
    p = ArgumentParser(prog="uva-train", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--config", required=True, help="configs/FILE.py[:ARG] (the project's configs: from any directory)")
    p.add_argument("--workdir", required=True, type=cli_path, help="checkpoints, metrics, config.json (resumes)")
    distributed.add_cli_args(p)
    p.add_argument("--stop-at", type=int, default=None, help="stop at this step (checkpointed) before num_steps")
    p.add_argument("--no-eval", action="store_true", help="no MJX rollout evaluation during training")
    args, rest = p.parse_known_args(argv)
    distributed.check_cli_args(p, args)
    return args, split_overrides(p, rest)


def main(argv: Sequence[str] | None = None) -> int:
    args, overrides = parse(argv)
    return run("uva-train", lambda: _train(args, overrides))


def _train(args: argparse.Namespace, overrides: Sequence[str]) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    import jax

    distributed.initialize_from_args(args)

    from uva_jax.configs_io import load_config, model_config
    from uva_jax.models.registry import build_model
    from uva_jax.training.trainer import adopt_frame_size, train

    cfg = adopt_frame_size(load_config(args.config, overrides))  # the in-training evaluator's model too
    evaluators = []
    t = cfg.train
    rollouts = cfg.model.get("predict_action", True) and cfg.task in ("pusht", "pusht_m")
    if int(t.get("eval_every", 0)) and not args.no_eval and rollouts:
        from uva_jax.evaluation.policies import rollout_evaluator

        evaluators.append(
            rollout_evaluator(
                build_model(model_config(cfg)),
                cfg.data,
                task=cfg.task,
                episodes=int(t.eval_episodes),
                max_steps=int(t.eval_max_steps),
                num_steps=t.get("eval_action_steps", None),
                out_dir=f"{args.workdir}/eval",
            )
        )
    summary = train(cfg, args.workdir, evaluators=evaluators, stop_at=args.stop_at)
    if jax.process_index() == 0:
        print(json.dumps(summary, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
