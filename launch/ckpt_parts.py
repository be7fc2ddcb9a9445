"""Move a run directory through size-limited file transfers (e.g. a GPU call that returns at most
8 files of 16 MiB): pack it into a tar cut into numbered parts, and join / unpack them again.

    python launch/ckpt_parts.py pack RUN_DIR OUT_DIR [--part-mib 15] [--max-parts 8] [--latest-only]
    python launch/ckpt_parts.py unpack PARTS_DIR DEST_DIR

``--latest-only`` keeps only the newest step of every ``checkpoints/`` directory (what a resume
needs); ``--serving-only`` also drops each step's ``state`` item (params, EMA and optimizer moments)
where the step has its own EMA ``params`` item: what evaluation and export read, a quarter of the size.
Parts are ``run.tar.part000``, ``run.tar.part001``, ... plus ``run.tar.sha256``; unpack
checks the checksum and refuses incomplete sets with a message naming the missing part.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import sys
import tarfile
from pathlib import Path

PREFIX = "run.tar.part"


def _step_dirs(ckpt: Path) -> list[Path]:
    return sorted((p for p in ckpt.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))


def pack(
    run_dir: str | Path,
    out_dir: str | Path,
    *,
    part_mib: float = 15,
    max_parts: int = 8,
    latest_only: bool = False,
    serving_only: bool = False,
) -> list[Path]:
    run, out = Path(run_dir), Path(out_dir)
    if not run.is_dir():
        raise SystemExit(f"ckpt_parts: {run} is not a directory")
    skip: set[Path] = set()
    if latest_only:
        for ck in run.rglob("checkpoints"):
            if ck.is_dir():
                skip.update(_step_dirs(ck)[:-1])
    if serving_only:  # evaluation / export need the EMA ``params`` and ``meta`` items, not the train state
        for ck in run.rglob("checkpoints"):
            if ck.is_dir():
                skip.update(d / "state" for d in _step_dirs(ck) if (d / "state").exists() and (d / "params").exists())
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        tar.add(run, arcname=".", filter=lambda ti: None if any((run / ti.name).resolve() == s.resolve() or
                                                               s.resolve() in (run / ti.name).resolve().parents
                                                               for s in skip) else ti)  # fmt: skip
    data = buf.getvalue()
    size = int(part_mib * (1 << 20))
    n = max(1, -(-len(data) // size))
    if n > max_parts:
        raise SystemExit(
            f"ckpt_parts: {run} packs to {len(data) / (1 << 20):.1f} MiB = {n} parts of {part_mib:g} MiB "
            f"(limit {max_parts}); keep fewer checkpoints (--latest-only) or shrink the model"
        )
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        p = out / f"{PREFIX}{i:03d}"
        p.write_bytes(data[i * size : (i + 1) * size])
        paths.append(p)
    (out / "run.tar.sha256").write_text(f"{hashlib.sha256(data).hexdigest()} {n}\n")
    return paths


def unpack(parts_dir: str | Path, dest: str | Path) -> Path:
    src, dest = Path(parts_dir), Path(dest)
    meta = src / "run.tar.sha256"
    if not meta.exists():
        raise SystemExit(f"ckpt_parts: {meta} missing (not a packed run?)")
    digest, n = meta.read_text().split()
    chunks = []
    for i in range(int(n)):
        p = src / f"{PREFIX}{i:03d}"
        if not p.exists():
            raise SystemExit(f"ckpt_parts: part {p} missing ({n} expected)")
        chunks.append(p.read_bytes())
    data = b"".join(chunks)
    if hashlib.sha256(data).hexdigest() != digest:
        raise SystemExit(f"ckpt_parts: checksum mismatch for the parts in {src} (truncated transfer?)")
    dest.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
        tar.extractall(dest, filter="data")
    return dest


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("pack")
    a.add_argument("run_dir")
    a.add_argument("out_dir")
    a.add_argument("--part-mib", type=float, default=15)
    a.add_argument("--max-parts", type=int, default=8)
    a.add_argument("--latest-only", action="store_true")
    a.add_argument(
        "--serving-only", action="store_true", help="drop each step's train-state item where it has a params item"
    )
    b = sub.add_parser("unpack")
    b.add_argument("parts_dir")
    b.add_argument("dest_dir")
    args = p.parse_args(argv)
    if args.cmd == "pack":
        paths = pack(args.run_dir, args.out_dir, part_mib=args.part_mib, max_parts=args.max_parts,
                     latest_only=args.latest_only, serving_only=args.serving_only)  # fmt: skip
        print(f"packed {args.run_dir} into {len(paths)} part(s) in {args.out_dir}")
    else:
        print(f"unpacked into {unpack(args.parts_dir, args.dest_dir)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
