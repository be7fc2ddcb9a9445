"""Checkpoint content checksums (issue 26): same-size corruption is detected on restore and falls back to the
previous step with one warning line; every step corrupt gives one clean error line; older steps without a manifest
load with a warning; TensorStore reprs are kept out of messages."""

import json
import logging
import os

import pytest

from tests.test_checkpoints import LOGGER, abstract, assert_bitwise_equal, make_state, single
from uva_jax.cli.common import run
from uva_jax.utils import checkpoints as ckpt
from uva_jax.utils.checkpoints import CheckpointError, CheckpointManager, restore_params
from uva_jax.utils.ckpt_checksums import MANIFEST, ChecksumMismatch, verify_manifest


def _largest_file(step_dir) -> str:
    files = [os.path.join(r, f) for r, _, fs in os.walk(step_dir) for f in fs if f != MANIFEST]
    return max(files, key=os.path.getsize)


def _flip(path: str, n: int = 256) -> None:
    """Flip ``n`` bytes in the middle of ``path`` in place (its size is unchanged)."""
    size = os.path.getsize(path)
    offset = max(0, size // 2 - n // 2)
    with open(path, "r+b") as f:
        f.seek(offset)
        chunk = f.read(n)
        f.seek(offset)
        f.write(bytes(b ^ 0xFF for b in chunk))
    assert os.path.getsize(path) == size


def _save_two(tmp_path, async_save=True):
    s1, s2 = make_state(1.0), make_state(2.0)
    with CheckpointManager(tmp_path, save_every=1, keep_last=5, async_save=async_save) as m:
        m.save(1, state=s1, params=s1["params"], meta={"step": 1})
        m.save(2, state=s2, params=s2["params"], meta={"step": 2})
    return s1, s2


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_same_size_corruption_falls_back_with_one_warning_line(tmp_path, caplog):
    s1, _ = _save_two(tmp_path)  # async saves: the manifest is written once each commit finished
    for step in ("1", "2"):
        manifest = json.loads((tmp_path / step / MANIFEST).read_text())
        assert manifest["algorithm"] == "sha256" and any(k.startswith("state/") for k in manifest["files"])
        assert verify_manifest(tmp_path / step)
    victim = _largest_file(tmp_path / "2" / "state")
    _flip(victim)
    rel = os.path.relpath(victim, tmp_path / "2")
    with pytest.raises(ChecksumMismatch, match="same size, different content"):
        verify_manifest(tmp_path / "2")
    with caplog.at_level(logging.WARNING, logger=LOGGER), CheckpointManager(tmp_path, save_every=1) as m:
        r = m.restore(state=abstract(s1, single))
        assert r.step == 1 and r.meta == {"step": 1}
        assert_bitwise_equal(r.state, s1)
        with pytest.raises(CheckpointError, match="does not match its checksum"):
            m.restore(2, state=abstract(s1, single))
    warned = _warnings(caplog)
    assert len(warned) == 1 and "\n" not in warned[0], warned
    assert "checkpoint step 2" in warned[0] and rel in warned[0], warned
    # restore_params (the serving path) checks the same manifest: the newest step's state is corrupt -> step 1's
    assert_bitwise_equal(restore_params(tmp_path, item="state"), restore_params(tmp_path / "1", item="state"))


def test_every_step_corrupt_is_one_clean_error_line(tmp_path, capsys):
    s1, _ = _save_two(tmp_path, async_save=False)
    for step in ("1", "2"):
        _flip(_largest_file(tmp_path / step / "state"))
    target = abstract(s1, single)
    with CheckpointManager(tmp_path, save_every=1) as m:
        status = run("uva-train", lambda: m.restore(state=target) and 0)
    err = capsys.readouterr().err
    assert status == 1 and err.count("\n") == 1 and err.startswith("uva-train: error: no checkpoint in"), err
    assert str(tmp_path / "2") in err and str(tmp_path / "1") in err and "checksum" in err
    assert "Traceback" not in err


def test_step_without_manifest_loads_with_a_warning(tmp_path, caplog):
    s1, s2 = _save_two(tmp_path, async_save=False)
    (tmp_path / "2" / MANIFEST).unlink()  # as written before checksums existed
    with caplog.at_level(logging.WARNING, logger=LOGGER), CheckpointManager(tmp_path, save_every=1) as m:
        r = m.restore(state=abstract(s1, single))
    assert r.step == 2
    assert_bitwise_equal(r.state, s2)
    warned = _warnings(caplog)
    assert len(warned) == 1 and "no checksum manifest" in warned[0] and str(tmp_path / "2") in warned[0]
    # a params-only restore (serving) of the corrupt newest step falls back too
    _flip(_largest_file(tmp_path / "1" / "params"))
    (tmp_path / "2" / "params" / "_METADATA").unlink()
    with pytest.raises(CheckpointError, match="usable 'params'"):
        restore_params(tmp_path)


def test_describe_drops_tensorstore_reprs():
    e = ValueError(
        'DATA_LOSS: Error reading local file "/ckpt/60/state/d/abc": Unexpected end of data '
        "[source locations='tensorstore/kvstore/ocdbt/io.cc:123\ntensorstore/util/x.cc:4'] "
        '[tensorstore_spec=\'{"driver":"zarr3","kvstore":{"driver":"ocdbt"}}\']\nsecond line'
    )
    s = ckpt._describe(e)
    assert s == 'ValueError: DATA_LOSS: Error reading local file "/ckpt/60/state/d/abc": Unexpected end of data', s
    assert len(ckpt._describe(ValueError("x" * 5000))) < 300
