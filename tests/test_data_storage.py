"""Episode dataset storage: writer -> ArrayRecord -> reader round trip, bad inputs, generator assembly."""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # data_pipelines is not installed

from data_pipelines.generate import assemble_episodes
from data_pipelines.writer import write_dataset
from uva_jax.data.episodes import DataError, validate_episode
from uva_jax.data.storage import open_dataset, shard_paths


def _episodes(n: int = 10, seed: int = 0, size: int = 16) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        t = 3 + i % 4
        out.append(
            {
                "frames": rng.integers(0, 256, (t, size, size, 3), dtype=np.uint8),
                "actions": rng.uniform(0, 512, (t, 2)).astype(np.float32),
                "agent_pos": rng.uniform(0, 512, (t, 2)).astype(np.float32),
                "state": rng.normal(size=(t, 5)).astype(np.float32),
                "goal_pose": np.array([256.0, 256.0, 0.78], np.float32),
                "success": bool(i % 2),
                "episode_id": f"ep{i:03d}",
                "language": f"push the T {i}",
            }
        )
    return out


@pytest.fixture
def written(tmp_path):
    eps = _episodes()
    out = tmp_path / "ds"
    meta = write_dataset(eps, out, metadata={"task": "pusht", "generator_version": "test"}, val_ratio=0.3, shard_size=3)
    return eps, out, meta


def _assert_same(a: dict, b: dict) -> None:
    assert set(a) == set(b), (sorted(a), sorted(b))
    for k in a:
        if isinstance(a[k], np.ndarray):
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            assert a[k] == b[k], k


def test_round_trip(written):
    eps, out, meta = written
    train, val = open_dataset(out, "train"), open_dataset(out, "val")
    assert len(train) + len(val) == len(eps) and len(val) == 3
    assert meta["counts"] == {"train": 7, "val": 3} and len(meta["shards"]["train"]) == 3
    want = {e["episode_id"]: validate_episode(e) for e in eps}
    got = {}
    for src in (train, val):
        for ep in src:
            assert ep["frames"].dtype == np.uint8
            got[ep["episode_id"]] = ep
            _assert_same(ep, want[ep["episode_id"]])
    assert set(got) == set(want)
    ids_train = {e["episode_id"] for e in train}
    ids_val = {e["episode_id"] for e in val}
    assert not ids_train & ids_val  # split by episode, no overlap
    assert train[-1]["episode_id"] == train[len(train) - 1]["episode_id"]
    with pytest.raises(IndexError):
        train[len(train)]

    m = train.metadata
    assert m["task"] == "pusht" and m["fps"] == 10 and m["generator_version"] == "test"
    assert m["frame_shape"] == [16, 16, 3] and m["has_actions"] == {"train": True, "val": True}
    assert {"frames", "actions", "agent_pos", "state", "goal_pose", "language"} <= set(m["fields"])
    assert m["splits"]["train"]["steps"] == sum(len(e["actions"]) for e in train)

    # norm stats: every episode, validation included (the official normaliser sees the whole buffer)
    acts = np.concatenate([e["actions"] for e in eps]).astype(np.float64)
    ns = train.norm_stats
    np.testing.assert_allclose(ns["actions"]["min"], acts.min(0), rtol=1e-6)
    np.testing.assert_allclose(ns["actions"]["max"], acts.max(0), rtol=1e-6)
    np.testing.assert_allclose(ns["actions"]["mean"], acts.mean(0), rtol=1e-6)
    np.testing.assert_allclose(ns["actions"]["std"], acts.std(0), rtol=1e-5)
    pos = np.concatenate([e["agent_pos"] for e in eps]).astype(np.float64)
    np.testing.assert_allclose(ns["agent_pos"]["mean"], pos.mean(0), rtol=1e-6)
    train_acts = np.concatenate([want[i]["actions"] for i in ids_train]).astype(np.float64)
    assert not np.allclose(ns["actions"]["mean"], train_acts.mean(0)) and ns["split"] == "all"


def test_split_is_the_official_val_mask():
    """DP / UVA ``get_val_mask``: ``default_rng(seed).choice(n, max(1, round(n r)), replace=False)``,
    at most n - 1; the official PushT config (val_ratio 0.02, seed 42) on DP's 206 demos holds out
    episodes 18, 90, 134 and 157 (the official runs' split)."""
    from data_pipelines.writer import _split_indices

    assert np.flatnonzero(_split_indices(206, 0.02, 42)).tolist() == [18, 90, 134, 157]
    for n, r in ((10, 0.3), (50, 0.02), (7, 0.5), (3, 0.01)):
        want = np.zeros(n, bool)
        want[np.random.default_rng(5).choice(n, size=min(max(1, round(n * r)), n - 1), replace=False)] = True
        np.testing.assert_array_equal(_split_indices(n, r, 5), want)
    assert not _split_indices(1, 0.5, 0).any() and not _split_indices(10, 0.0, 0).any()


def test_split_deterministic_given_seed(tmp_path):
    def val_ids(name, seed):
        write_dataset(_episodes(), tmp_path / name, metadata={}, val_ratio=0.3, seed=seed)
        return [e["episode_id"] for e in open_dataset(tmp_path / name, "val")]

    ref = val_ids("a", 1)
    assert ref == val_ids("b", 1)
    assert any(val_ids(f"c{s}", s) != ref for s in (2, 3, 4))


def test_other_readers_without_tensorflow(written):
    import grain
    import tensorflow_datasets as tfds

    _, out, _ = written
    train = open_dataset(out, "train")
    raw = grain.sources.ArrayRecordDataSource(shard_paths(out, "train"))
    assert len(raw) == len(train)
    _assert_same(train.decode(raw[4]), train[4])
    ds = tfds.builder_from_directory(os.fspath(out)).as_data_source(split="train")
    assert len(ds) == len(train)
    np.testing.assert_array_equal(ds[2]["frames"], train[2]["frames"])
    assert ds[2]["episode_id"].decode() == train[2]["episode_id"]
    # grain pipeline directly on the EpisodeSource (pickleable for worker processes)
    lens = list(grain.MapDataset.source(train).map(lambda e: e["length"]))
    assert lens == [e["length"] for e in train]
    assert "tensorflow" not in sys.modules


def test_action_free_episodes(tmp_path):
    eps = _episodes(4)
    for e in eps[:2]:
        e["actions"] = None
    write_dataset(eps, tmp_path / "d", metadata={}, val_ratio=0.0)
    src = open_dataset(tmp_path / "d")
    got = {e["episode_id"]: e for e in src}
    assert "actions" not in got["ep000"] and not got["ep000"]["has_actions"]
    np.testing.assert_array_equal(got["ep003"]["actions"], eps[3]["actions"])
    assert src.metadata["episodes_with_actions"]["train"] == 2 and len(open_dataset(tmp_path / "d", "val")) == 0


def test_truncated_shard_names_file(written):
    _, out, meta = written
    fn = os.path.join(out, meta["shards"]["train"][1]["file"])
    data = open(fn, "rb").read()
    with open(fn, "wb") as f:
        f.write(data[: len(data) // 2])
    with pytest.raises(DataError, match=os.path.basename(fn)):
        open_dataset(out, "train")
    assert len(open_dataset(out, "val")) == 3  # the other split is unaffected
    os.remove(fn)
    with pytest.raises(DataError, match="missing"):
        open_dataset(out, "train")


def test_missing_or_corrupt_metadata(written):
    _, out, _ = written
    os.remove(out / "norm_stats.json")
    with pytest.raises(DataError, match="norm_stats.json"):
        open_dataset(out)
    (out / "metadata.json").write_text("{not json")
    with pytest.raises(DataError, match="metadata.json"):
        open_dataset(out)
    os.remove(out / "metadata.json")
    with pytest.raises(DataError, match="metadata.json.*missing"):
        open_dataset(out)
    with pytest.raises(DataError, match="does not exist"):
        open_dataset(out / "nope")
    write_dataset(_episodes(2), out.parent / "x", metadata={})
    with pytest.raises(DataError, match="split"):
        open_dataset(out.parent / "x", "test")


@pytest.mark.parametrize(
    "field, bad, match",
    [
        ("actions", "nan", "non-finite"),
        ("frames", "shape", r"\(T, H, W, 3\)"),
        ("agent_pos", "length", "length"),
    ],
)
def test_bad_episode_raises_and_leaves_nothing(tmp_path, field, bad, match):
    eps = _episodes(5)
    if bad == "nan":
        eps[3]["actions"][1, 0] = np.nan
    elif bad == "shape":
        eps[3]["frames"] = eps[3]["frames"][..., 0]
    else:
        eps[3]["agent_pos"] = eps[3]["agent_pos"][:-1]
    with pytest.raises(DataError, match=match) as e:
        write_dataset(eps, tmp_path / "d", metadata={}, source="unit.zarr")
    msg = str(e.value)
    assert "unit.zarr" in msg and "ep003" in msg and repr(field) in msg
    assert os.listdir(tmp_path) == []  # atomic: no partial dataset, no temp dir


def test_inconsistent_or_duplicate_episodes(tmp_path):
    eps = _episodes(4)
    eps[2]["state"] = eps[2]["state"][:, :3]
    with pytest.raises(DataError, match="'state'"):
        write_dataset(eps, tmp_path / "a", metadata={})
    eps = _episodes(4)
    del eps[1]["goal_pose"]
    with pytest.raises(DataError, match="ep001.*goal_pose"):
        write_dataset(eps, tmp_path / "b", metadata={})
    eps = _episodes(4)
    eps[3]["episode_id"] = "ep000"
    with pytest.raises(DataError, match="duplicate"):
        write_dataset(eps, tmp_path / "c", metadata={})


def test_overwrite_is_explicit(written):
    _, out, _ = written
    with pytest.raises(FileExistsError):
        write_dataset(_episodes(3), out, metadata={})
    write_dataset(_episodes(3), out, metadata={"task": "new"}, overwrite=True, val_ratio=0.0)
    src = open_dataset(out)
    assert len(src) == 3 and src.metadata["task"] == "new"
    assert json.loads((out / "norm_stats.json").read_text())["split"] == "all"
    assert [p for p in os.listdir(out.parent) if p.startswith(".")] == []


def _fake_rollouts(n: int = 4, t: int = 12, two_block: bool = False) -> dict:
    rng = np.random.default_rng(0)
    b = {
        "pixels": rng.integers(0, 256, (n, t + 1, 96, 96, 3), dtype=np.uint8),
        "actions": rng.uniform(0, 512, (n, t, 2)).astype(np.float32),
        "agent_pos": rng.uniform(0, 512, (n, t + 1, 2)).astype(np.float32),
        "state": rng.uniform(0, 512, (n, t + 1, 6 if two_block else 5)).astype(np.float32),
        "success": np.array([True, False, True, True][:n]),
        "steps": np.array([4, t, 9, 12][:n]),
    }
    if two_block:
        b["assignment"] = np.array([[0, 1], [1, 0], [0, 1], [1, 0]][:n])
        b["targets"] = rng.uniform(0, 512, (n, 2, 2)).astype(np.float32)
    else:
        b["goals"] = np.tile(np.array([256.0, 256.0, np.pi / 4], np.float32), (n, 1))
    return b


def test_assemble_episodes_truncates_and_drops(tmp_path):
    b = _fake_rollouts()
    ids = [f"pusht-{i}" for i in range(4)]
    eps, dropped = assemble_episodes(b, task="pusht", ids=ids)
    assert dropped == 1 and [e["episode_id"] for e in eps] == ["pusht-0", "pusht-2", "pusht-3"]
    # by default an episode ends as DP's human demos: the last pair is the observation before
    # success and the action that reached it (frames[steps] is the first success state)
    assert [len(e["actions"]) for e in eps] == [4, 9, 12]
    np.testing.assert_array_equal(eps[1]["actions"], b["actions"][2, :9])
    np.testing.assert_array_equal(eps[1]["frames"], b["pixels"][2, :9])
    eps, dropped = assemble_episodes(b, task="pusht", ids=ids, tail=5)
    assert [len(e["actions"]) for e in eps] == [9, 12, 12]  # min(steps + tail, T)
    e0 = eps[0]
    np.testing.assert_array_equal(e0["frames"], b["pixels"][0, :9])  # frames[t] precedes actions[t]
    np.testing.assert_array_equal(e0["actions"][:4], b["actions"][0, :4])  # executed
    np.testing.assert_array_equal(e0["actions"][4:], b["agent_pos"][0, 4:9])  # frozen tail: hold
    np.testing.assert_array_equal(e0["state"], b["state"][0, :9])
    assert e0["goal_pose"].shape == (3,) and e0["success"] is True
    with pytest.raises(ValueError, match="tail"):
        assemble_episodes(b, task="pusht", ids=ids, tail=-1)
    kept, dropped = assemble_episodes(b, task="pusht", ids=ids, keep_failures=True)
    assert dropped == 0 and len(kept[1]["actions"]) == 12 and kept[1]["success"] is False
    # the assembled episodes are valid and round-trip through the writer
    write_dataset(kept, tmp_path / "d", metadata={"task": "pusht"}, val_ratio=0.25)
    got = {e["episode_id"]: e for s in ("train", "val") for e in open_dataset(tmp_path / "d", s)}
    _assert_same(got["pusht-1"], validate_episode(kept[1]))

    tb, _ = assemble_episodes(_fake_rollouts(two_block=True), task="two_block", ids=ids, keep_failures=True)
    assert "goal_pose" not in tb[0] and tb[1]["assignment"].tolist() == [1, 0] and tb[0]["state"].shape[1] == 6
    assert tb[0]["targets"].shape == (2, 2)


@pytest.mark.slow
def test_generate_cli_tiny_pusht(tmp_path):
    """Real MJX run (compile dominated, ~1 min on 2 CPU cores)."""
    from data_pipelines.generate import main

    out = tmp_path / "gen"
    rc = main(["--task", "pusht", "--episodes", "2", "--batch", "2", "--max-steps", "20", "--keep-failures",
               "--out", os.fspath(out), "--val-ratio", "0"])  # fmt: skip
    assert rc == 0
    src = open_dataset(out)
    assert len(src) == 2 and src[0]["frames"].shape[1:] == (96, 96, 3)
    assert src.metadata["generation_stats"]["rollouts"] == 2 and src.metadata["task"] == "pusht"


def test_trainer_adopts_the_datasets_frame_size(tmp_path):
    """model.image_size is what the policy is served; training on frames of another size takes
    the dataset's size (no param shape depends on it), so the checkpoint serves what envs render."""
    from uva_jax.configs_io import load_config
    from uva_jax.training.inputs import dataset_frame_size
    from uva_jax.training.trainer import adopt_frame_size

    write_dataset(_episodes(4, size=24), tmp_path / "d", metadata={}, val_ratio=0.0)
    cfg = load_config("configs/uva_pusht.py:tiny", [f"data.path={tmp_path / 'd'}"])
    assert dataset_frame_size(cfg.data) == 24 and cfg.model.image_size == 32
    out = adopt_frame_size(cfg)
    assert out.model.image_size == 24 and cfg.model.image_size == 32  # a copy
    cfg.data.path = ""
    assert dataset_frame_size(cfg.data) is None and adopt_frame_size(cfg) is cfg
