"""Content checksums of checkpoint steps: corruption that keeps every file's size is caught on restore.

After a step's (async) write has committed, :func:`write_manifest` records the size and sha256 of every file of the
step directory in ``<step>/uva_checksums.json`` (written to a temporary name, then renamed, so a manifest is either
complete or absent). :func:`verify_manifest` re-hashes the files (all of them, or those of one item) and raises
:class:`ChecksumMismatch` naming the first file that differs; it returns False for a step without a manifest
(written before checksums existed, or by a run killed between the commit and the manifest).
"""

from __future__ import annotations

import hashlib
import json
import os

from etils import epath

__all__ = ["MANIFEST", "ChecksumMismatch", "step_files", "verify_manifest", "write_manifest"]

MANIFEST = "uva_checksums.json"
_CHUNK = 8 * 2**20


class ChecksumMismatch(OSError):
    """A file of a checkpoint step is missing or its content differs from the manifest."""


def _sha256(path: epath.Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def step_files(step_dir: epath.Path) -> list[str]:
    """Paths (relative, ``/``-separated) of every file in ``step_dir`` but the manifest, sorted."""
    out, todo = [], [(step_dir, "")]
    while todo:  # epath has no recursive glob on every backend: walk by hand
        d, prefix = todo.pop()
        for p in d.iterdir():
            rel = f"{prefix}{p.name}"
            if p.is_dir():
                todo.append((p, f"{rel}/"))
            elif not rel.startswith(MANIFEST):
                out.append(rel)
    return sorted(out)


def write_manifest(step_dir: str | os.PathLike) -> dict:
    """Hash every file of a committed step directory and write its manifest atomically; return the manifest."""
    step_dir = epath.Path(step_dir)
    files = {}
    for rel in step_files(step_dir):
        p = step_dir / rel
        files[rel] = {"size": p.stat().length, "sha256": _sha256(p)}
    manifest = {"algorithm": "sha256", "files": files}
    tmp = step_dir / f"{MANIFEST}.tmp"
    tmp.write_text(json.dumps(manifest, indent=0, sort_keys=True))
    tmp.rename(step_dir / MANIFEST)
    return manifest


def verify_manifest(step_dir: str | os.PathLike, item: str | None = None) -> bool:
    """Check the files of ``step_dir`` (only those under ``item`` when given) against its manifest.

    Returns False when the step has no manifest, True when every listed file matches; raises
    :class:`ChecksumMismatch` (naming the file) otherwise."""
    step_dir = epath.Path(step_dir)
    path = step_dir / MANIFEST
    if not path.exists():
        return False
    try:
        files = json.loads(path.read_text())["files"]
    except (ValueError, KeyError, TypeError) as e:
        raise ChecksumMismatch(f"unreadable checksum manifest {path} ({type(e).__name__})") from None
    for rel, want in sorted(files.items()):
        if item is not None and not rel.startswith(f"{item}/"):
            continue
        p = step_dir / rel
        if not p.exists():
            raise ChecksumMismatch(f"file {rel} is missing")
        size = p.stat().length
        if size != want["size"]:
            raise ChecksumMismatch(f"file {rel} has {size} bytes, {want['size']} when saved")
        if _sha256(p) != want["sha256"]:
            raise ChecksumMismatch(f"file {rel} does not match its checksum (same size, different content)")
    return True
