"""Importers: each format is written with its own library (zarr, pyarrow + PyAV mp4, h5py, TFDS ArrayRecord) from
deterministic synthetic data, read back, and compared with the source arrays."""

from __future__ import annotations

import json
import logging
import os
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # data_pipelines: not installed

from data_pipelines.importers import IMPORTERS, import_episodes  # noqa: E402
from uva_jax.data.episodes import DataError  # noqa: E402

LENGTHS = (10, 8, 12)
H = W = 16


def synth(n_eps: int = 3, act_dim: int = 2, state_dim: int = 5, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    eps = []
    for i, t in enumerate(LENGTHS[:n_eps]):
        eps.append(
            {
                "frames": rng.integers(0, 256, (t, H, W, 3), dtype=np.uint8),
                "actions": rng.normal(size=(t, act_dim)).astype(np.float32),
                "state": rng.normal(size=(t, state_dim)).astype(np.float32),
                "language": f"task number {i}",
            }
        )
    return eps


# ---------------------------------------------------------------- zarr


def write_zarr(path: Path, eps: list[dict], float_img: bool = False, with_action: bool = True) -> None:
    import zarr

    root = zarr.open_group(str(path), mode="w")
    img = np.concatenate([e["frames"] for e in eps])
    root.create_dataset("data/img", data=img.astype(np.float32) if float_img else img, chunks=(4, H, W, 3))
    root.create_dataset("data/state", data=np.concatenate([e["state"] for e in eps]))
    if with_action:
        root.create_dataset("data/action", data=np.concatenate([e["actions"] for e in eps]))
    root.create_dataset("meta/episode_ends", data=np.cumsum([len(e["frames"]) for e in eps]).astype(np.int64))


@pytest.mark.parametrize("float_img", [False, True])
def test_zarr_roundtrip(tmp_path: Path, float_img: bool) -> None:
    eps = synth()
    p = tmp_path / "pusht.zarr"
    write_zarr(p, eps, float_img=float_img)
    got = list(import_episodes("zarr", p, language="push the T"))
    assert [g["episode_id"] for g in got] == ["0", "1", "2"]
    for g, e in zip(got, eps, strict=True):
        assert g["length"] == len(e["frames"]) and g["frames"].dtype == np.uint8
        np.testing.assert_array_equal(g["frames"], e["frames"])
        np.testing.assert_array_equal(g["actions"], e["actions"])
        np.testing.assert_array_equal(g["state"], e["state"])
        np.testing.assert_array_equal(g["agent_pos"], e["state"][:, :2])
        assert g["language"] == "push the T"


def test_zarr_zip_and_action_free(tmp_path: Path) -> None:
    import zarr

    eps = synth(2)
    zp = tmp_path / "replay.zarr.zip"
    store = zarr.ZipStore(str(zp), mode="w")
    root = zarr.group(store=store)
    root.create_dataset("data/img", data=np.concatenate([e["frames"] for e in eps]))
    root.create_dataset("data/action", data=np.concatenate([e["actions"] for e in eps]))
    root.create_dataset("meta/episode_ends", data=np.cumsum([len(e["frames"]) for e in eps]))
    store.close()
    got = list(IMPORTERS["zarr"](zp))
    assert len(got) == 2 and "state" not in got[0]
    np.testing.assert_array_equal(got[1]["actions"], eps[1]["actions"])
    free = list(IMPORTERS["zarr"](zp, drop_actions=True))
    assert all("actions" not in g and not g["has_actions"] for g in free)
    write_zarr(tmp_path / "noact.zarr", eps, with_action=False)
    got = list(IMPORTERS["zarr"](tmp_path / "noact.zarr"))
    assert all(not g["has_actions"] for g in got)


def test_zarr_bad_inputs(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    import zarr

    with pytest.raises(DataError, match="<file>"):
        list(import_episodes("zarr", tmp_path / "missing.zarr"))
    eps = synth()
    p = tmp_path / "a.zarr"
    write_zarr(p, eps)
    with pytest.raises(DataError, match="'frames'"):
        list(import_episodes("zarr", p, image_key="camera"))
    root = zarr.open_group(str(p), mode="a")
    root["meta/episode_ends"][-1] = 5
    with pytest.raises(DataError, match="'episode_ends'"):
        list(import_episodes("zarr", p))
    root["meta/episode_ends"][-1] = sum(LENGTHS)
    root["data/action"][12] = np.nan  # step 2 of episode 1
    with pytest.raises(DataError, match=r"episode 1: field 'actions': non-finite value at step 2") as ei:
        list(import_episodes("zarr", p))
    assert ei.value.source == str(p) and ei.value.field == "actions"
    with caplog.at_level(logging.WARNING):
        got = list(import_episodes("zarr", p, skip_bad=True))
    assert [g["episode_id"] for g in got] == ["0", "2"] and "skipped 1 bad episode" in caplog.text
    bad = tmp_path / "shape.zarr"
    z = zarr.open_group(str(bad), mode="w")
    z.create_dataset("data/img", data=np.zeros((4, H, W), np.uint8))
    z.create_dataset("meta/episode_ends", data=np.array([4]))
    with pytest.raises(DataError, match="'frames': expected"):
        list(import_episodes("zarr", bad))


# ---------------------------------------------------------------- hdf5


def write_hdf5(path: Path, eps: list[dict], problem_info: dict | None = None, with_actions: bool = True) -> None:
    import h5py

    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if problem_info is not None:
            data.attrs["problem_info"] = json.dumps(problem_info)
        for k, e in enumerate(eps):
            # create out of numeric order to check demo_10 sorts after demo_2
            g = data.create_group(f"demo_{[10, 2, 0][k]}")
            if with_actions:
                g.create_dataset("actions", data=e["actions"].astype(np.float64))
            g.create_dataset("obs/agentview_rgb", data=e["frames"])
            g.create_dataset("obs/ee_pos", data=e["state"][:, :3])
            g.create_dataset("obs/ee_ori", data=e["state"][:, 3:4])
            g.create_dataset("obs/gripper_states", data=e["state"][:, 4:])


def test_hdf5_libero_roundtrip(tmp_path: Path) -> None:
    eps = synth()
    p = tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"
    write_hdf5(p, eps)
    got = list(import_episodes("hdf5", p, libero_orient=False))
    assert [g["episode_id"] for g in got] == ["demo_0", "demo_2", "demo_10"]
    for g, e in zip(got, eps[::-1], strict=True):  # demo_0 holds eps[2]
        np.testing.assert_array_equal(g["frames"], e["frames"])
        np.testing.assert_array_equal(g["actions"], e["actions"])
        np.testing.assert_array_equal(g["state"], e["state"])
        assert g["language"] == "turn on the stove"
    official = list(import_episodes("hdf5", p, official_language=True))
    assert {g["language"] for g in official} == {"KITCHEN SCENE3 turn on the stove"}  # as the official CLIP input
    # LIBERO frames (agentview_rgb) are stored upside down: by default flipped as the official dataset
    flipped = list(import_episodes("hdf5", p))
    np.testing.assert_array_equal(flipped[0]["frames"], np.rot90(eps[2]["frames"], 2, axes=(1, 2))[:, :, ::-1])
    np.testing.assert_array_equal(flipped[0]["frames"], eps[2]["frames"][:, ::-1])  # = a vertical flip
    own = list(import_episodes("hdf5", p, flip_w=True))  # an orientation of the caller's own wins
    np.testing.assert_array_equal(own[0]["frames"], eps[2]["frames"][:, :, ::-1])
    with pytest.raises(DataError, match="abs_rot6d=True needs absolute actions.*LIBERO"):
        list(import_episodes("hdf5", p, abs_rot6d=True))
    p2 = tmp_path / "other.hdf5"
    write_hdf5(p2, eps[:2], problem_info={"language_instruction": "open the drawer"}, with_actions=False)
    got = list(import_episodes("hdf5", p2, state_keys=["ee_pos"]))
    assert all(not g["has_actions"] and g["language"] == "open the drawer" for g in got)
    assert got[0]["state"].shape == (LENGTHS[1], 3)
    assert all("actions" not in g for g in import_episodes("hdf5", p, drop_actions=True))


def test_hdf5_default_camera_is_not_the_wrist(tmp_path: Path) -> None:
    """ToolHang files have no agentview: the default is the side view (the official camera), never
    the alphabetically first ``robot0_eye_in_hand_image``; robomimic frames are not re-oriented."""
    import h5py

    eps = synth()
    p = tmp_path / "tool_hang.hdf5"
    with h5py.File(p, "w") as f:
        for k, e in enumerate(eps):
            g = f.create_group(f"data/demo_{k}")
            g.create_dataset("actions", data=e["actions"])
            g.create_dataset("obs/robot0_eye_in_hand_image", data=e["frames"][:, ::-1])
            g.create_dataset("obs/sideview_image", data=e["frames"])
    got = list(import_episodes("hdf5", p))
    np.testing.assert_array_equal(got[0]["frames"], eps[0]["frames"])
    with h5py.File(p, "a") as f:
        for k in range(len(eps)):
            f[f"data/demo_{k}/obs/shoulder_cam"] = f[f"data/demo_{k}/obs/sideview_image"]
            del f[f"data/demo_{k}/obs/sideview_image"]
    np.testing.assert_array_equal(next(iter(import_episodes("hdf5", p)))["frames"], eps[0]["frames"])


def test_hdf5_absolute_actions_to_rot6d(tmp_path: Path) -> None:
    """robomimic ``*_abs`` actions [pos, axis-angle, gripper] -> the official 10-d [pos, rot6d, gripper]."""
    import h5py

    from uva_jax.data.rotations import abs_actions_to_rot6d

    eps = synth()
    rng = np.random.default_rng(1)
    p = tmp_path / "abs.hdf5"
    acts = [rng.uniform(-1, 1, (len(e["frames"]), 7)) for e in eps]
    with h5py.File(p, "w") as f:
        for k, e in enumerate(eps):
            f.create_dataset(f"data/demo_{k}/actions", data=acts[k])
            f.create_dataset(f"data/demo_{k}/obs/agentview_image", data=e["frames"])
    got = list(import_episodes("hdf5", p, abs_rot6d=True))
    assert got[0]["actions"].shape == (len(eps[0]["frames"]), 10)
    np.testing.assert_allclose(got[1]["actions"], abs_actions_to_rot6d(acts[1]), rtol=1e-6)
    with h5py.File(p, "a") as f:
        del f["data/demo_0/actions"]
        f.create_dataset("data/demo_0/actions", data=acts[0][:, :6])
    with pytest.raises(DataError, match="episode demo_0: field 'actions': absolute actions must be 7-d"):
        list(import_episodes("hdf5", p, abs_rot6d=True))
    with h5py.File(p, "a") as f:  # robomimic's env_args name a delta controller
        f["data"].attrs["env_args"] = json.dumps({"env_kwargs": {"controller_configs": {"control_delta": True}}})
    with pytest.raises(DataError, match="control_delta is true"):
        list(import_episodes("hdf5", p, abs_rot6d=True))


def test_hdf5_bad_inputs(tmp_path: Path) -> None:
    import h5py

    with pytest.raises(DataError, match="<file>"):
        list(import_episodes("hdf5", tmp_path / "nope.hdf5"))
    eps = synth()
    p = tmp_path / "demo.hdf5"
    write_hdf5(p, eps)
    trunc = tmp_path / "trunc.hdf5"
    trunc.write_bytes(p.read_bytes()[:700])
    with pytest.raises(DataError, match="<file>"):
        list(import_episodes("hdf5", trunc))
    with h5py.File(p, "a") as f:
        del f["data/demo_2/actions"]
        a = eps[2]["actions"].copy()
        a[3, 1] = np.nan
        f["data/demo_0/actions"][...] = a
    with pytest.raises(DataError, match="episode demo_0: field 'actions': non-finite value at step 3"):
        list(import_episodes("hdf5", p))
    with pytest.raises(DataError, match="episode demo_2: field 'actions'"):
        list(import_episodes("hdf5", p, demos=["demo_2"]))
    got = list(import_episodes("hdf5", p, skip_bad=True))
    assert [g["episode_id"] for g in got] == ["demo_10"]
    with h5py.File(p, "a") as f:
        del f["data/demo_10/obs/agentview_rgb"]
        f.create_dataset("data/demo_10/obs/agentview_rgb", data=np.zeros((LENGTHS[0], H, W), np.uint8))
    with pytest.raises(DataError, match="episode demo_10: field 'frames': expected"):
        list(import_episodes("hdf5", p, demos=["demo_10"]))


# ---------------------------------------------------------------- LeRobot


def write_mp4(path: Path, frames: np.ndarray, fps: int) -> None:
    """Lossless H.264 in RGB (libx264rgb, qp=0), so decoded frames equal the source exactly."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264rgb", rate=fps, options={"qp": "0", "preset": "ultrafast"})
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "rgb24"
        s.time_base = Fraction(1, fps)
        for i, fr in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(fr, format="rgb24")
            vf.pts = i
            for pkt in s.encode(vf):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


FPS = 10


def lerobot_features(with_action: bool) -> dict:
    feats = {
        "observation.image": {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channel"]},
        "observation.state": {"dtype": "float32", "shape": [5], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1]},
        "frame_index": {"dtype": "int64", "shape": [1]},
        "episode_index": {"dtype": "int64", "shape": [1]},
        "index": {"dtype": "int64", "shape": [1]},
        "task_index": {"dtype": "int64", "shape": [1]},
    }
    if with_action:
        feats["action"] = {"dtype": "float32", "shape": [2], "names": None}
    return feats


def frame_table(eps: list[dict], ids: list[int], with_action: bool, start: int = 0):
    import pyarrow as pa

    cols: dict[str, list] = {k: [] for k in ("observation.state", "timestamp", "frame_index", "episode_index")}
    cols.update({"index": [], "task_index": []} | ({"action": []} if with_action else {}))
    g = start
    for i, e in zip(ids, eps, strict=True):
        for t in range(len(e["frames"])):
            cols["observation.state"].append(e["state"][t].tolist())
            cols["timestamp"].append(t / FPS)
            cols["frame_index"].append(t)
            cols["episode_index"].append(i)
            cols["index"].append(g)
            cols["task_index"].append(i)
            if with_action:
                cols["action"].append(e["actions"][t].tolist())
            g += 1
    types = {
        "timestamp": pa.float32(),
        "observation.state": pa.list_(pa.float32(), 5),
        "action": pa.list_(pa.float32(), 2),
    }
    return pa.table({k: pa.array(v, type=types.get(k, pa.int64())) for k, v in cols.items()})


def write_lerobot_v21(root: Path, eps: list[dict], with_action: bool = True) -> None:
    import pyarrow.parquet as pq

    (root / "meta").mkdir(parents=True)
    info = {
        "codebase_version": "v2.1", "fps": FPS, "chunks_size": 1000, "total_episodes": len(eps),
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": lerobot_features(with_action),
    }  # fmt: skip
    (root / "meta/info.json").write_text(json.dumps(info))
    with open(root / "meta/tasks.jsonl", "w") as f:
        for i, e in enumerate(eps):
            f.write(json.dumps({"task_index": i, "task": e["language"]}) + "\n")
    with open(root / "meta/episodes.jsonl", "w") as f:
        for i, e in enumerate(eps):
            f.write(json.dumps({"episode_index": i, "tasks": [e["language"]], "length": len(e["frames"])}) + "\n")
    start = 0
    for i, e in enumerate(eps):
        d = root / "data/chunk-000"
        d.mkdir(parents=True, exist_ok=True)
        pq.write_table(frame_table([e], [i], with_action, start), d / f"episode_{i:06d}.parquet")
        write_mp4(root / f"videos/chunk-000/observation.image/episode_{i:06d}.mp4", e["frames"], FPS)
        start += len(e["frames"])


def write_lerobot_v3(root: Path, eps: list[dict], with_action: bool = True) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    info = {
        "codebase_version": "v3.0", "fps": FPS, "chunks_size": 1000, "total_episodes": len(eps),
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": lerobot_features(with_action),
    }  # fmt: skip
    (root / "meta/info.json").write_text(json.dumps(info))
    # like pandas.DataFrame({"task_index": ...}, index=tasks).to_parquet(): tasks in the index column
    pq.write_table(
        pa.table({"task_index": list(range(len(eps))), "__index_level_0__": [e["language"] for e in eps]}),
        root / "meta/tasks.parquet",
    )
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(frame_table(eps, list(range(len(eps))), with_action), root / "data/chunk-000/file-000.parquet")
    write_mp4(root / "videos/observation.image/chunk-000/file-000.mp4", np.concatenate([e["frames"] for e in eps]), FPS)
    rows, start = [], 0
    for i, e in enumerate(eps):
        n = len(e["frames"])
        rows.append({
            "episode_index": i, "tasks": [e["language"]], "length": n,
            "data/chunk_index": 0, "data/file_index": 0, "dataset_from_index": start, "dataset_to_index": start + n,
            "videos/observation.image/chunk_index": 0, "videos/observation.image/file_index": 0,
            "videos/observation.image/from_timestamp": start / FPS,
            "videos/observation.image/to_timestamp": (start + n) / FPS,
        })  # fmt: skip
        start += n
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")


@pytest.mark.parametrize("writer", [write_lerobot_v21, write_lerobot_v3], ids=["v2.1", "v3.0"])
def test_lerobot_roundtrip(tmp_path: Path, writer) -> None:
    eps = synth()
    writer(tmp_path / "ds", eps)
    got = list(import_episodes("lerobot", tmp_path / "ds"))
    assert [g["episode_id"] for g in got] == ["0", "1", "2"]
    for g, e in zip(got, eps, strict=True):
        assert g["length"] == len(e["frames"])
        np.testing.assert_array_equal(g["frames"], e["frames"])  # lossless libx264rgb
        np.testing.assert_array_equal(g["actions"], e["actions"])
        np.testing.assert_array_equal(g["state"], e["state"])
        np.testing.assert_array_equal(g["agent_pos"], e["state"])
        assert g["language"] == e["language"]
    free = list(import_episodes("lerobot", tmp_path / "ds", drop_actions=True, episodes=[1]))
    assert len(free) == 1 and "actions" not in free[0]
    writer(tmp_path / "noact", eps[:2], with_action=False)
    got = list(import_episodes("lerobot", tmp_path / "noact"))
    assert len(got) == 2 and all(not g["has_actions"] for g in got)
    np.testing.assert_array_equal(got[1]["frames"], eps[1]["frames"])


def test_lerobot_bad_inputs(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    with pytest.raises(DataError, match="<meta>"):
        list(import_episodes("lerobot", tmp_path))
    eps = synth()
    root = tmp_path / "ds"
    write_lerobot_v21(root, eps)
    (root / "videos/chunk-000/observation.image/episode_000001.mp4").unlink()
    with pytest.raises(DataError, match="episode 1: field 'frames': video .* not found"):
        list(import_episodes("lerobot", root))
    assert [g["episode_id"] for g in import_episodes("lerobot", root, skip_bad=True)] == ["0", "2"]
    vid = root / "videos/chunk-000/observation.image/episode_000002.mp4"
    vid.write_bytes(vid.read_bytes()[:300])  # truncated
    with pytest.raises(DataError, match="episode 2: field 'frames'"):
        list(import_episodes("lerobot", root, episodes=[2]))
    p0 = root / "data/chunk-000/episode_000000.parquet"
    t = pq.read_table(p0)
    acts = t.column("action").to_pylist()
    acts[4][0] = float("nan")
    t = t.set_column(t.column_names.index("action"), "action", [acts])
    pq.write_table(t, p0)
    with pytest.raises(DataError, match="episode 0: field 'actions': non-finite value at step 4"):
        list(import_episodes("lerobot", root, episodes=[0]))
    p0.unlink()
    with pytest.raises(DataError, match="episode 0: field '<data>'"):
        list(import_episodes("lerobot", root, episodes=[0]))
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["action"]["shape"] = [3]
    (root / "meta/info.json").write_text(json.dumps(info))
    write_lerobot_v21(tmp_path / "ds2", eps[:1])
    (tmp_path / "ds2/meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DataError, match="episode 0: field 'actions': rows have shape"):
        list(import_episodes("lerobot", tmp_path / "ds2"))


# ---------------------------------------------------------------- RLDS


def rlds_episodes(eps: list[dict], with_action: bool = True) -> list[dict]:
    out = []
    for e in eps:
        n = len(e["frames"])
        steps = [
            {
                "observation": {"image": e["frames"][t], "state": e["state"][t]},
                **({"action": e["actions"][t]} if with_action else {}),
                "language_instruction": e["language"].encode(),
                "is_first": t == 0,
                "is_last": t == n - 1,
            }
            for t in range(n)
        ]
        out.append({"steps": steps})
    return out


def test_rlds_in_memory(tmp_path: Path) -> None:
    eps = synth()
    got = list(import_episodes("rlds", rlds_episodes(eps)))
    assert [g["episode_id"] for g in got] == ["0", "1", "2"]
    for g, e in zip(got, eps, strict=True):
        np.testing.assert_array_equal(g["frames"], e["frames"])
        np.testing.assert_array_equal(g["actions"], e["actions"])
        np.testing.assert_array_equal(g["state"], e["state"])
        assert g["language"] == e["language"]
    # stacked-steps form and dict actions
    stacked = [
        {
            "steps": {
                "observation": {"image": e["frames"]},
                "action": {"b": e["actions"][:, 1:], "a": e["actions"][:, :1]},
            }
        }
        for e in eps
    ]  # noqa: E501
    got = list(import_episodes("rlds", stacked))
    np.testing.assert_array_equal(got[2]["actions"], eps[2]["actions"])
    assert all(not g["has_actions"] for g in import_episodes("rlds", rlds_episodes(eps, with_action=False)))
    assert all("actions" not in g for g in import_episodes("rlds", rlds_episodes(eps), drop_actions=True))
    bad = rlds_episodes(eps)
    bad[1]["steps"][5]["action"] = np.array([np.nan, 0], np.float32)
    with pytest.raises(DataError, match="<memory>: episode 1: field 'actions': non-finite value at step 5"):
        list(import_episodes("rlds", bad))
    bad = rlds_episodes(eps)
    del bad[2]["steps"][3]["action"]
    with pytest.raises(DataError, match="episode 2: field 'steps'"):
        list(import_episodes("rlds", bad))
    bad = rlds_episodes(eps)
    bad[0]["steps"][4]["is_first"] = True
    with pytest.raises(DataError, match="episode 0: field 'is_first'"):
        list(import_episodes("rlds", bad))
    assert [g["episode_id"] for g in import_episodes("rlds", bad, skip_bad=True)] == ["1", "2"]
    with pytest.raises(DataError, match="field 'frames'"):
        list(import_episodes("rlds", rlds_episodes(eps), image_key="wrist"))


def test_rlds_tfds_array_record_dir(tmp_path: Path) -> None:
    """Build a real TFDS ArrayRecord RLDS dataset without TensorFlow (images passed as PNG bytes)."""
    tfds = pytest.importorskip("tensorflow_datasets")
    import io

    from PIL import Image

    eps = synth(2)

    class SynthRlds(tfds.core.GeneratorBasedBuilder):
        VERSION = tfds.core.Version("1.0.0")

        def _info(self):
            return tfds.core.DatasetInfo(
                builder=self,
                features=tfds.features.FeaturesDict(
                    {
                        "steps": tfds.features.Dataset(
                            {
                                "observation": tfds.features.FeaturesDict(
                                    {
                                        "image": tfds.features.Image(shape=(H, W, 3), dtype=np.uint8),
                                        "state": tfds.features.Tensor(shape=(5,), dtype=np.float32),
                                    }
                                ),
                                "action": tfds.features.Tensor(shape=(2,), dtype=np.float32),
                                "language_instruction": tfds.features.Text(),
                                "is_first": np.bool_,
                                "is_last": np.bool_,
                            }
                        ),
                    }
                ),
            )

        def _split_generators(self, dl_manager):
            return {"train": self._generate_examples()}

        def _generate_examples(self):
            for i, ep in enumerate(rlds_episodes(eps)):
                for s in ep["steps"]:
                    buf = io.BytesIO()
                    Image.fromarray(s["observation"]["image"]).save(buf, format="PNG")
                    s["observation"]["image"] = buf.getvalue()
                yield i, ep

    b = SynthRlds(data_dir=str(tmp_path / "tfds"), file_format="array_record")
    b.download_and_prepare()
    got = list(import_episodes("rlds", tmp_path / "tfds" / "synth_rlds"))
    assert len(got) == 2
    by_len = {g["length"]: g for g in got}  # TFDS may reorder examples
    for e in eps:
        g = by_len[len(e["frames"])]
        np.testing.assert_array_equal(g["frames"], e["frames"])
        np.testing.assert_array_equal(g["actions"], e["actions"])
        np.testing.assert_array_equal(g["state"], e["state"])
        assert g["language"] == e["language"]
    with pytest.raises(DataError, match="<file>"):
        list(import_episodes("rlds", tmp_path / "nothing_here"))


def test_unknown_format() -> None:
    with pytest.raises(ValueError, match="unknown dataset format"):
        import_episodes("csv", "x")


# ---------------------------------------------------------------- windows equal across formats


@pytest.mark.parametrize("fmt", ["zarr", "hdf5", "lerobot"])
def test_importers_give_the_native_windows(tmp_path: Path, fmt: str) -> None:
    from uva_jax.data.windows import WindowSpec, extract_window, window_starts

    eps = synth()
    if fmt == "zarr":
        path = tmp_path / "replay.zarr"
        write_zarr(path, eps)
    elif fmt == "hdf5":
        path = tmp_path / "demo.hdf5"
        write_hdf5(path, eps)
    else:
        path = tmp_path / "lerobot"
        write_lerobot_v21(path, eps)
    imported = list(import_episodes(fmt, str(path), **({"libero_orient": False} if fmt == "hdf5" else {})))
    if fmt == "hdf5":
        imported = imported[::-1]  # the test file stores eps[k] as demo_{10, 2, 0}[k]; demos import in numeric order
    spec = WindowSpec(
        horizon=8, pad_before=1, pad_after=3, frame_stride=2, frame_offset=1, n_history=2, n_future=2, n_actions=4
    )
    native = [{"frames": e["frames"], "actions": e["actions"], "length": len(e["frames"])} for e in eps]
    idx = window_starts([e["length"] for e in native], spec)
    assert np.array_equal(idx, window_starts([e["length"] for e in imported], spec))
    for e, s in idx:
        a, b = extract_window(native[e], s, spec), extract_window(imported[e], s, spec)
        for k in ("history_frames", "future_frames", "actions"):
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{fmt} window ({e}, {s}) {k}")
