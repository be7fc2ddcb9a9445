"""Run a uva_jax CLI as N cooperating processes on this machine (the multi-host code path, on one host).

    python launch/multiprocess.py --num-processes 4 -- uva-train --config configs/uva_pusht.py:small \
        --workdir runs/mp --config.data.path=data/pusht

Each process gets ``--coordinator 127.0.0.1:PORT --num-processes N --process-id I`` appended.
Devices: ``--gpus-per-process G`` (default 1 when GPUs are visible) gives process I the GPUs
``I*G .. I*G+G-1`` through ``CUDA_VISIBLE_DEVICES``; ``--cpu-devices K`` instead runs every process
on K simulated CPU devices (gloo collectives), which is how CI exercises this path. Output of
process I goes to ``--logdir/process_I.log``; process 0's is printed here when all succeed, the
last lines of each when one fails. If one process fails, the others are stopped and the exit
status is the first failure's.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

MODULES = {"uva-train": "uva_jax.cli.train", "uva-train-vae": "uva_jax.cli.train_vae"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def visible_gpus() -> list[str]:
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [g for g in env.split(",") if g.strip()]
    if shutil.which("nvidia-smi") is None:
        return []
    out = subprocess.run(["nvidia-smi", "--query-gpu=index", "--format=csv,noheader"], capture_output=True, text=True)
    return [line.strip() for line in out.stdout.splitlines() if line.strip()] if out.returncode == 0 else []


def process_envs(n: int, cpu_devices: int | None, gpus_per_process: int | None) -> list[dict[str, str]]:
    """The environment of each process: its GPUs, or K CPU devices."""
    base = dict(os.environ, PYTHONUNBUFFERED="1")
    if cpu_devices is not None:
        flags = [f for f in base.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
        flags.append(f"--xla_force_host_platform_device_count={cpu_devices}")
        return [dict(base, JAX_PLATFORMS="cpu", XLA_FLAGS=" ".join(flags)) for _ in range(n)]
    gpus = visible_gpus()
    g = gpus_per_process or 1
    if len(gpus) < n * g:
        raise SystemExit(
            f"multiprocess: {n} processes x {g} GPUs need {n * g} GPUs, {len(gpus)} are visible "
            "(pass --cpu-devices K to run on CPU devices)"
        )
    return [dict(base, CUDA_VISIBLE_DEVICES=",".join(gpus[i * g : (i + 1) * g])) for i in range(n)]


def command(cli: Sequence[str]) -> list[str]:
    if not cli:
        raise SystemExit("multiprocess: give the command after --, e.g. -- uva-train --config ... --workdir ...")
    head, rest = cli[0], list(cli[1:])
    if head in MODULES:
        return [sys.executable, "-m", MODULES[head], *rest]
    if head.endswith(".py"):
        return [sys.executable, head, *rest]
    return [head, *rest]


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cli: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, cli = argv[:i], argv[i + 1 :]
    p = argparse.ArgumentParser(
        prog="launch/multiprocess.py", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("--num-processes", "-n", type=int, required=True)
    p.add_argument("--cpu-devices", type=int, default=None, help="run on K simulated CPU devices per process")
    p.add_argument("--gpus-per-process", type=int, default=None)
    p.add_argument("--port", type=int, default=None, help="coordinator port (default: a free one)")
    p.add_argument("--logdir", default=None, help="per-process logs (default: WORKDIR/processes or ./processes)")
    p.add_argument("--timeout", type=float, default=0, help="stop all processes after this many seconds (0: none)")
    args = p.parse_args(argv)
    if args.num_processes < 1:
        p.error("--num-processes must be >= 1")
    cmd = command(cli)
    envs = process_envs(args.num_processes, args.cpu_devices, args.gpus_per_process)
    port = args.port or free_port()
    logdir = Path(args.logdir) if args.logdir else None
    if logdir is None:
        wd = next((cli[j + 1] for j, a in enumerate(cli[:-1]) if a == "--workdir"), None)
        logdir = Path(wd) / "processes" if wd else Path("processes")
    logdir.mkdir(parents=True, exist_ok=True)
    procs: list[subprocess.Popen] = []
    logs = []
    for i, env in enumerate(envs):
        full = [
            *cmd,
            "--coordinator",
            f"127.0.0.1:{port}",
            "--num-processes",
            str(args.num_processes),
            "--process-id",
            str(i),
        ]
        f = open(logdir / f"process_{i}.log", "w")
        logs.append(f)
        procs.append(subprocess.Popen(full, env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True))
    print(f"multiprocess: {args.num_processes} processes, coordinator 127.0.0.1:{port}, logs in {logdir}", flush=True)
    t0 = time.time()
    rc = 0
    try:
        while True:
            codes = [q.poll() for q in procs]
            failed = [(i, c) for i, c in enumerate(codes) if c not in (None, 0)]
            if failed:
                i, rc = failed[0]
                print(f"multiprocess: process {i} exited with {rc}; stopping the others", file=sys.stderr, flush=True)
                break
            if all(c == 0 for c in codes):
                break
            if args.timeout and time.time() - t0 > args.timeout:
                print(f"multiprocess: --timeout {args.timeout:g} s reached; stopping", file=sys.stderr, flush=True)
                rc = 124
                break
            time.sleep(0.2)
    except KeyboardInterrupt:
        rc = 130
    finally:
        for q in procs:
            if q.poll() is None:
                os.killpg(q.pid, signal.SIGTERM)
        for q in procs:
            try:
                q.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(q.pid, signal.SIGKILL)
                q.wait()
        for f in logs:
            f.close()
    if rc:
        for i in range(len(procs)):
            tail = (logdir / f"process_{i}.log").read_text(errors="replace").splitlines()[-15:]
            print(f"--- process {i} (last lines) ---", *tail, sep="\n", file=sys.stderr)
    else:
        sys.stdout.write((logdir / "process_0.log").read_text(errors="replace"))
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
