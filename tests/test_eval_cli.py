"""``uva-eval policy``: a checkpoint evaluated in vectorised MJX envs (with a visual disturbance),
summary / per-seed JSON / videos written; the disturbance presets change the rendering."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
from conftest import ROOT, tiny_model_config

from uva_jax.configs_io import load_config
from uva_jax.data.transforms import MinMaxNormalizer
from uva_jax.models.uva import UVA
from uva_jax.utils.checkpoints import CheckpointManager


def test_disturbance_presets_change_pixels():
    from uva_jax.envs import render
    from uva_jax.evaluation.disturbances import PRESETS, render_options

    agent, block, goal = np.array([100.0, 100.0]), np.array([300.0, 300.0, 0.5]), np.array([256.0, 256.0, np.pi / 4])
    base = np.asarray(render.render(agent, block, goal, render_options("none")))
    for name in ("background", "distractors", "goal_color"):
        img = np.asarray(render.render(agent, block, goal, PRESETS[name]))
        assert img.shape == base.shape and np.abs(img.astype(int) - base).sum() > 0, name


def _tiny_checkpoint(path):
    """A random-weight tiny UVA (96x96 inputs) saved as a training checkpoint; returns its config."""
    cfg = tiny_model_config(image_size=96)
    params = UVA(cfg).init(jax.random.key(0))
    exp = load_config(str(ROOT / "configs/uva_pusht.py:tiny"))
    meta = {
        "model": dataclasses.asdict(cfg),
        "normalizers": {"action": MinMaxNormalizer.from_min_max([0.0, 0.0], [512.0, 512.0]).to_dict()},
        "config": json.loads(exp.to_json_best_effort()),
    }
    ck = CheckpointManager(path, save_every=1, async_save=False)
    ck.save(1, state={"step": np.zeros((), np.int32)}, params=params, meta=meta, force=True)
    ck.close()
    return cfg


def test_eval_policy_command(tmp_path):
    from uva_jax.cli.eval import main

    _tiny_checkpoint(tmp_path / "ckpt")
    out = tmp_path / "eval"
    argv = ["policy", "--checkpoint", str(tmp_path / "ckpt"), "--episodes", "2", "--max-steps", "4"]
    argv += ["--num-steps", "2", "--disturbance", "distractors", "--videos", "1", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["n_episodes"] == 2 and 0.0 <= s["mean_score"] <= 1.0 and s["disturbance"] == "distractors"
    per = json.loads((out / "per_seed.json").read_text())
    assert [r["seed"] for r in per] == [100000, 100001]
    assert list(out.glob("*.gif")) or list(out.glob("*.mp4"))


def test_eval_policy_cross_simulator_gym_backend(tmp_path):
    """The cross-simulator check: the same checkpoint and seeds through gym-pusht 0.1.8 (CPU)."""
    from uva_jax.cli.eval import main

    cfg = _tiny_checkpoint(tmp_path / "ckpt")
    runs = {}
    for backend in ("mjx", "gym"):
        out = tmp_path / backend
        argv = ["policy", "--checkpoint", str(tmp_path / "ckpt"), "--episodes", "2", "--max-steps", "4"]
        argv += ["--num-steps", "2", "--backend", backend, "--videos", "0", "--out", str(out), "--no-progress"]
        assert main(argv) == 0
        runs[backend] = json.loads((out / "summary.json").read_text())
    assert runs["gym"]["backend"] == "gym" and runs["gym"]["seeds"] == runs["mjx"]["seeds"]
    assert runs["gym"]["method"] == "UVA" and runs["gym"]["n_history"] == cfg.n_history
    # 4 steps of an untrained policy barely move the T: both simulators score the initial coverage
    assert abs(runs["gym"]["mean_score"] - runs["mjx"]["mean_score"]) < 0.05
