"""launch/ckpt_parts.py: a run dir through numbered size-limited parts and back, byte-exact;
only the newest checkpoint step with --latest-only; clear refusals."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_script


def _mod():
    return load_script("launch/ckpt_parts.py")


def test_pack_unpack_roundtrip(tmp_path):
    cp = _mod()
    run = tmp_path / "run"
    rng = np.random.default_rng(0)
    files = {"metrics.jsonl": rng.bytes(1000), "checkpoints/10/state/a": rng.bytes(30_000),
             "checkpoints/20/state/a": rng.bytes(30_000), "checkpoints/20/meta": b"{}"}  # fmt: skip
    for name, data in files.items():
        (run / name).parent.mkdir(parents=True, exist_ok=True)
        (run / name).write_bytes(data)
    parts = cp.pack(run, tmp_path / "out", part_mib=16 / 1024, max_parts=8)  # 16 KiB parts
    assert len(parts) >= 4 and all(p.stat().st_size <= 16 << 10 for p in parts)
    dest = cp.unpack(tmp_path / "out", tmp_path / "back")
    for name, data in files.items():
        assert (dest / name).read_bytes() == data

    cp.pack(run, tmp_path / "out2", part_mib=16 / 1024, latest_only=True)
    back = cp.unpack(tmp_path / "out2", tmp_path / "back2")
    assert (
        not (back / "checkpoints/10").exists()
        and (back / "checkpoints/20/state/a").read_bytes() == files["checkpoints/20/state/a"]
    )

    (run / "checkpoints/20/params").mkdir()
    (run / "checkpoints/20/params/p").write_bytes(b"ema")
    cp.pack(run, tmp_path / "out4", part_mib=16 / 1024, latest_only=True, serving_only=True)
    back = cp.unpack(tmp_path / "out4", tmp_path / "back4")
    assert not (back / "checkpoints/20/state").exists()
    assert (back / "checkpoints/20/params/p").read_bytes() == b"ema" and (back / "checkpoints/20/meta").exists()

    with pytest.raises(SystemExit, match="limit 2"):
        cp.pack(run, tmp_path / "out3", part_mib=16 / 1024, max_parts=2)
    (tmp_path / "out" / "run.tar.part001").unlink()
    with pytest.raises(SystemExit, match="part .*part001 missing"):
        cp.unpack(tmp_path / "out", tmp_path / "back3")
