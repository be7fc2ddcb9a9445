"""Multi-process start-up: ``jax.distributed.initialize`` with the CPU collectives it needs.

On GPUs and TPUs the runtime brings its own collectives (NCCL / ICI). A CPU backend has none by
default, so multi-process CPU runs (CI, and the one-host tests of the multi-host path) select gloo
before the runtime starts. Called once, before any other jax work.
"""

from __future__ import annotations

import argparse
import logging

import jax

log = logging.getLogger(__name__)


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None) -> None:
    """Join the cluster. All three arguments None: let jax read it from SLURM / TPU / Open MPI /
    its env variables; otherwise all three name it explicitly."""
    given = [a is not None for a in (coordinator, num_processes, process_id)]
    if any(given) and not all(given):
        raise ValueError("distributed: give coordinator, num_processes and process_id together, or none of them")
    platforms = str(jax.config.jax_platforms or "")
    if platforms == "cpu" or platforms.startswith("cpu,"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        # A CPU program with cross-process (gloo) collectives that is loaded back from the
        # persistent compilation cache deadlocks in its first collective (jax 0.12.1: a second
        # 2-process run of the same step hung until killed; compiled afresh it runs). GPU / TPU
        # runs keep the cache.
        if jax.config.jax_enable_compilation_cache and (num_processes is None or num_processes > 1):
            log.warning("multi-process CPU run: the persistent compilation cache is off (cached gloo programs hang)")
            jax.config.update("jax_enable_compilation_cache", False)
    if all(given):
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
    else:
        jax.distributed.initialize()
    log.info(
        "process %d of %d: %d local / %d global devices",
        jax.process_index(),
        jax.process_count(),
        jax.local_device_count(),
        jax.device_count(),
    )


def add_cli_args(p: argparse.ArgumentParser) -> None:
    """``--distributed`` / ``--coordinator HOST:PORT --num-processes N --process-id I`` (the flags
    ``launch/multiprocess.py`` appends), shared by ``uva-train`` and ``uva-train-vae``."""
    p.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() first")
    p.add_argument("--coordinator", default=None, help="HOST:PORT of process 0 (implies --distributed)")
    p.add_argument("--num-processes", type=int, default=None, help="with --coordinator: how many processes")
    p.add_argument("--process-id", type=int, default=None, help="with --coordinator: this process's index")


def check_cli_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse an incomplete explicit cluster (``p.error``); ``--coordinator`` implies ``--distributed``."""
    if args.coordinator is not None:
        if args.num_processes is None or args.process_id is None:
            p.error("--coordinator needs --num-processes and --process-id")
        if not 0 <= args.process_id < args.num_processes:
            p.error(f"--process-id {args.process_id} is not in [0, {args.num_processes})")
        args.distributed = True
    elif args.num_processes is not None or args.process_id is not None:
        p.error("--num-processes / --process-id need --coordinator HOST:PORT")


def initialize_from_args(args: argparse.Namespace) -> None:
    """``initialize`` when the command line asked for a cluster (before any other jax work)."""
    if args.distributed:
        initialize(args.coordinator, args.num_processes, args.process_id)
