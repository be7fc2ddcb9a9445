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


def test_eval_policy_all_checkpoints(tmp_path, monkeypatch):
    """``--all-checkpoints``: every kept step through one compiled policy with its params swapped
    (its actions are that step's policy's); each step's score equals evaluating that step dir
    alone; last and best are reported."""
    from conftest import perturb_heads

    from uva_jax.cli.eval import main
    from uva_jax.evaluation import runner
    from uva_jax.serving.policy import Policy
    from uva_jax.utils import checkpoints

    cfg = _tiny_checkpoint(tmp_path / "ckpt")
    meta = checkpoints.read_meta(tmp_path / "ckpt")
    ck = CheckpointManager(tmp_path / "ckpt", save_every=1, async_save=False)
    params = perturb_heads(UVA(cfg).init(jax.random.key(0)), jax.random.key(5), scale=0.5)
    ck.save(2, state={"step": np.ones((), np.int32)}, params=params, meta=meta, force=True)
    ck.close()
    obs = {"pixels": np.random.default_rng(0).integers(0, 256, (2, 4, 96, 96, 3), dtype=np.uint8)}
    seen, real = [], runner.evaluate

    def spy(backend, policy, *a, **kw):
        seen.append(np.asarray(policy(None, obs, jax.random.key(3))))
        return real(backend, policy, *a, **kw)

    monkeypatch.setattr(runner, "evaluate", spy)
    base = ["--episodes", "2", "--max-steps", "6", "--num-steps", "2", "--videos", "0", "--no-progress"]
    out = tmp_path / "all"
    assert main(["policy", "--checkpoint", str(tmp_path / "ckpt"), "--all-checkpoints", "--out", str(out), *base]) == 0
    s = json.loads((out / "checkpoints.json").read_text())
    assert [r["step"] for r in s["steps"]] == [1, 2] and s["last"]["step"] == 2
    assert s["best_on_test_seeds"]["mean_score"] == max(r["mean_score"] for r in s["steps"])
    assert len(seen) == 2 and not np.allclose(seen[0], seen[1])  # the params were swapped
    for i, r in enumerate(s["steps"]):
        step_dir = tmp_path / "ckpt" / str(r["step"])
        alone_pol = Policy.from_checkpoint(step_dir, num_steps="2")
        np.testing.assert_allclose(seen[i], alone_pol.runner_policy()(None, obs, jax.random.key(3)), atol=1e-5)
        one = tmp_path / f"one{r['step']}"
        assert main(["policy", "--checkpoint", str(step_dir), "--out", str(one), *base]) == 0
        alone = json.loads((one / "summary.json").read_text())
        np.testing.assert_allclose(alone["mean_score"], r["mean_score"], rtol=1e-6)


def test_eval_policy_hold_still_baseline(tmp_path):
    """``--hold-still`` scores the trivial baseline without a checkpoint, on the same seeds and goals:
    the agent stays put, so each episode scores its initial coverage of the (random, PushT-M) goal."""
    import pytest

    from uva_jax.cli.eval import main
    from uva_jax.envs import samplers
    from uva_jax.envs.pusht import make_pusht

    out = tmp_path / "hold"
    argv = ["policy", "--hold-still", "--task", "pusht_m", "--episodes", "3", "--max-steps", "8", "--videos", "0"]
    assert main([*argv, "--out", str(out), "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["method"] == "hold still" and s["checkpoint"] is None and s["task"] == "pusht_m"
    seeds = list(range(100000, 100003))
    env = make_pusht("pusht_m")
    init, goals = samplers.states_for_seeds(seeds), samplers.goals_for_episodes(100000, 3)
    cov = [float(env.reset_to_state(x, g).info["coverage"]) for x, g in zip(init, goals, strict=True)]
    per = json.loads((out / "per_seed.json").read_text())
    assert [r["seed"] for r in per] == seeds
    np.testing.assert_allclose([r["max_reward"] for r in per], np.clip(np.array(cov) / 0.95, 0, 1), atol=0.01)
    with pytest.raises(SystemExit, match="--hold-still takes no --checkpoint"):
        main([*argv, "--checkpoint", str(tmp_path), "--out", str(out)])
    with pytest.raises(SystemExit, match="--checkpoint DIR is required"):
        main(["policy", "--out", str(out)])


def test_eval_policy_under_inference_delay(tmp_path):
    """``--delay D --delay-scheme rtc``: the delayed runner with the RTC wrapper; the summary says so."""
    from uva_jax.cli.eval import main

    _tiny_checkpoint(tmp_path / "ckpt")
    out = tmp_path / "eval"
    argv = ["policy", "--checkpoint", str(tmp_path / "ckpt"), "--episodes", "2", "--max-steps", "6", "--num-steps"]
    argv += ["2", "--videos", "0", "--delay", "1", "--delay-scheme", "rtc", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["delay"] == 1 and s["scheme"] == "rtc" and s["period"] == 2 and s["boundary_jump_px"] >= 0
    assert s["n_episodes"] == 2 and 0.0 <= s["mean_score"] <= 1.0
