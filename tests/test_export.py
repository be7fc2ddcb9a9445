"""jax.export of the policy (tiny config, CPU): export directory contents, the standalone loader in
a subprocess (no Flax / model code imported) equal to the in-process Policy, symbolic batch (B=1
and B=3 from one export), bad-input errors, and ``uva-export`` from a training checkpoint."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from conftest import ROOT, perturb_heads, tiny_model_config

from uva_jax.data.transforms import MinMaxNormalizer
from uva_jax.serving import exported as rt
from uva_jax.serving.export import export_policy
from uva_jax.serving.policy import Policy

NORM = MinMaxNormalizer.from_min_max([0.0, 0.0], [512.0, 512.0])
WINDOW = {"n_obs_steps": 4, "frame_stride": 2, "frame_offset": 1, "n_action_steps": 2}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from uva_jax.models.uva import UVA

    cfg = tiny_model_config()
    model = UVA(cfg)
    params = perturb_heads(model.init(jax.random.key(0)), jax.random.key(1))
    out = tmp_path_factory.mktemp("export") / "policy"
    md = export_policy(model, params, {"action": NORM}, out, **WINDOW, experiment_config={"task": "pusht"})
    pol = Policy(model, params, {"action": NORM}, **WINDOW)
    return model, params, pol, out, md


def frames(shape, seed=0):
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def close(a, b, tol=1e-5):
    np.testing.assert_allclose(NORM.normalize(a), NORM.normalize(b), atol=tol, rtol=0)


def test_export_directory_and_metadata(setup):
    model, _, _, out, md = setup
    cfg = model.config
    for f in (rt.EXPORT_FILE, rt.PARAMS_FILE, rt.METADATA_FILE, rt.NORMALIZERS_FILE, rt.CONFIG_FILE):
        assert (out / f).is_file(), f
    assert json.loads((out / rt.METADATA_FILE).read_text()) == md
    assert md["program"]["platforms"] == ["cpu", "cuda"]  # lowered for CUDA on a CPU-only machine
    assert md["inputs"]["pixels"] == {"shape": ["B", "T", 32, 32, 3], "T": [4, 2], "dtype": "uint8"}
    assert md["program"]["obs"] == {"history_frames": {"shape": ["b", 2, 32, 32, 3], "dtype": "uint8"}}
    assert md["program"]["key_data"] == {"shape": [2], "dtype": "uint32", "impl": "threefry2x32"}
    assert md["history_indices"] == [1, 3] and md["n_action_steps"] == 2
    assert (md["n_actions"], md["action_dim"], md["num_steps"]) == (cfg.n_actions, cfg.act_dim, "8")
    assert md["versions"]["jax"] == jax.__version__
    assert json.loads((out / rt.NORMALIZERS_FILE).read_text()) == {"action": NORM.to_dict()}
    config = json.loads((out / rt.CONFIG_FILE).read_text())
    assert config["model"] == json.loads(json.dumps(dataclasses.asdict(cfg))) and config["experiment"] == {
        "task": "pusht"
    }
    # params are arguments (not constants) and pruned to what the policy reads
    with np.load(out / rt.PARAMS_FILE) as npz:
        names = set(npz.files)
    assert any(n.startswith("vae/encoder/") for n in names) and any(n.startswith("trunk/") for n in names)
    assert not any(n.startswith(("vae/decoder/", "video_head/")) for n in names)
    assert md["params"]["leaves"] == len(names) < md["params"]["leaves_total"]
    assert md["program"]["bytes"] < 2_000_000  # no multi-MB weight constants in the module
    with pytest.raises(FileExistsError):
        export_policy(model, {}, {"action": NORM}, out, **WINDOW)


LOADER = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from uva_jax.serving.exported import load_export

    export_dir, inp, outp = sys.argv[1:4]
    pol = load_export(export_dir)
    x = np.load(inp)["pixels"]
    res = {f"b{b}": pol.infer_batch({"pixels": x[:b]}, seed=11)["actions"] for b in (1, 3)}
    res["single"] = pol.infer({"pixels": x[0]}, seed=11)["actions"]
    try:
        pol.infer_batch({"pixels": x[:, :3]}, seed=0)
        error = ""
    except ValueError as e:
        error = str(e)
    np.savez(outp, **res)
    heavy = [m for m in sys.modules if m.split(".")[0] in ("flax", "optax", "orbax", "grain", "ml_collections")]
    ours = sorted(m for m in sys.modules if m.split(".")[0] == "uva_jax")
    print(json.dumps({"heavy": heavy, "ours": ours, "error": error, "platforms": list(pol.exported.platforms)}))
    """
)


def test_standalone_loader_in_subprocess_equals_in_process_policy(setup, tmp_path):
    _, _, pol, out, _ = setup
    x = frames((3, 4, 32, 32, 3), seed=5)
    np.savez(tmp_path / "in.npz", pixels=x)
    (tmp_path / "loader.py").write_text(LOADER)
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": path}
    r = subprocess.run(
        [sys.executable, str(tmp_path / "loader.py"), str(out), str(tmp_path / "in.npz"), str(tmp_path / "out.npz")],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    info = json.loads(r.stdout.strip().splitlines()[-1])
    assert info["heavy"] == [], info["heavy"]
    assert info["ours"] == ["uva_jax", "uva_jax.serving", "uva_jax.serving.exported"], info["ours"]
    assert "obs['pixels']" in info["error"] and "(3, 3, 32, 32, 3)" in info["error"]
    got = np.load(tmp_path / "out.npz")
    ref = pol.infer({"pixels": x}, key=11)["actions"]  # same seed -> same key data
    assert got["b3"].shape == ref.shape
    close(got["b3"], ref)
    close(got["b1"], pol.infer({"pixels": x[:1]}, key=11)["actions"])  # symbolic batch: B=1 from one export
    close(got["single"], got["b1"][0], 1e-6)


def test_loader_in_process_errors(setup):
    _, _, _, out, _ = setup
    ep = rt.load_export(out)
    x = frames((2, 4, 32, 32, 3))
    with pytest.raises(ValueError, match=r"infer_batch expects a batch"):
        ep.infer_batch({"pixels": x[0]}, seed=0)
    with pytest.raises(ValueError, match=r"obs\['pixels'\]: expected dtype uint8"):
        ep.infer_batch({"pixels": x.astype(np.float32)}, seed=0)
    with pytest.raises(ValueError, match=r"missing 'pixels'"):
        ep.infer_batch({}, seed=0)
    res = ep.infer({"pixels": x[:, [1, 3]]})  # pre-selected history, random seed
    assert res["actions"].shape == (2, 4, 2) and "seed" in res["timing"]
    np.testing.assert_array_equal(
        ep.infer_batch({"pixels": x[:, [1, 3]]}, seed=res["timing"]["seed"])["actions"], res["actions"]
    )


def test_uva_export_cli_from_checkpoint(setup, tmp_path):
    from uva_jax.cli.export import main
    from uva_jax.utils.checkpoints import CheckpointManager

    model, params, pol, _, _ = setup
    meta = {
        "config": {"data": {**WINDOW, "horizon": 8}, "task": "pusht"},
        "normalizers": {"action": NORM.to_dict()},
        "model": dataclasses.asdict(model.config),
    }
    with CheckpointManager(tmp_path / "checkpoints", save_every=1, async_save=False) as m:
        m.save(3, state={"dummy": np.zeros(1)}, params=params, meta=meta, force=True)
    from_ckpt = Policy.from_checkpoint(tmp_path / "checkpoints")
    x = frames((2, 4, 32, 32, 3), seed=9)
    np.testing.assert_array_equal(
        from_ckpt.infer({"pixels": x}, key=4)["actions"], pol.infer({"pixels": x}, key=4)["actions"]
    )
    assert from_ckpt.metadata["n_action_steps"] == 2

    out = tmp_path / "exp"
    assert main(["--checkpoint", str(tmp_path / "checkpoints"), "--out", str(out), "--platforms", "cpu"]) == 0
    ep = rt.load_export(out)
    assert ep.metadata["program"]["platforms"] == ["cpu"]
    assert json.loads((out / rt.CONFIG_FILE).read_text())["experiment"]["task"] == "pusht"
    close(ep.infer_batch({"pixels": x}, seed=4)["actions"], pol.infer({"pixels": x}, key=4)["actions"])
    assert main(["--checkpoint", str(tmp_path / "checkpoints"), "--out", str(out)]) == 2  # exists, no --overwrite
