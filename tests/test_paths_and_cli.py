"""A new user's first hour: relative paths work everywhere (checkpoints, config fields, CLI flags),
the project's configs load from any directory, bad arguments get one clean line (with "did you
mean"), a missing dataset leaves no empty workdir, progress bars say "compiling" instead of an ETA
while the first step compiles, the noise of mujoco-mjx / orbax is filtered, and the mean score's
95 % interval stays inside [0, 1]."""

from __future__ import annotations

import io
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from uva_jax.configs_io import ConfigError, apply_override, load_config
from uva_jax.utils.paths import absolute


@pytest.fixture
def outside(tmp_path, monkeypatch):
    """The current directory: an empty one outside the repository."""
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    assert ROOT not in work.resolve().parents
    return work


def test_absolute_keeps_urls_and_unset_paths(outside):
    assert absolute("runs/x") == str(outside / "runs" / "x")
    assert absolute("gs://bucket/runs/x") == "gs://bucket/runs/x"
    assert absolute("") == ""
    assert absolute("~/x") == os.path.join(os.path.expanduser("~"), "x")


def test_checkpoints_accept_relative_paths(outside):
    from uva_jax.utils import checkpoints

    with checkpoints.CheckpointManager("runs/ck", save_every=1, async_save=False) as mgr:
        mgr.save(3, state={"a": np.arange(3.0)}, params={"b": np.ones(2)}, meta={"x": 1}, force=True)
    assert (outside / "runs/ck/3").is_dir()
    assert checkpoints.list_steps("runs/ck") == [3]
    np.testing.assert_array_equal(checkpoints.restore_params("runs/ck")["b"], np.ones(2))
    assert checkpoints.read_meta("runs/ck/3") == {"x": 1}


def test_orbax_read_only_notes_are_filtered(outside, caplog):
    from uva_jax.utils import checkpoints

    with checkpoints.CheckpointManager("ck", save_every=1, async_save=False) as mgr:
        mgr.save(1, state={"a": np.zeros(2)}, force=True)
    with caplog.at_level(logging.WARNING):
        checkpoints.list_steps("ck")
        checkpoints.read_meta("ck")
    assert not [r for r in caplog.records if "read only" in r.getMessage() or "read_only" in r.getMessage()]


def test_project_configs_load_from_any_directory(outside):
    for spec in ("configs/uva_pusht.py:tiny", "uva_pusht.py:tiny", "uva_pusht:tiny"):
        cfg = load_config(spec, ["--config.data.path=data/pusht", "--config.train.vae_checkpoint=runs/vae"])
        assert cfg.variant == "tiny"
        assert cfg.data.path == str(outside / "data/pusht")  # path fields: absolute, against the cwd
        assert cfg.train.vae_checkpoint == str(outside / "runs/vae")
        assert cfg.train.init_from == ""  # unset stays unset
    assert load_config("configs/vae_pusht.py:tiny").variant == "tiny"
    from uva_jax.cli.convert import DEFAULT_CONFIG

    assert load_config(DEFAULT_CONFIG).variant == "paper"  # uva-convert's default --config
    with pytest.raises(FileNotFoundError, match=r"did you mean configs/uva_pusht.py\?"):
        load_config("configs/uva_push.py:tiny")


def test_a_users_own_config_file_still_loads(outside):
    """A path to the user's own file wins over the project's configs; it may build on configs.common."""
    mine = outside / "exp" / "uva_pusht.py"
    mine.parent.mkdir()
    mine.write_text(
        "from configs import common\n\n\ndef get_config(arg=None):\n"
        "    cfg = common.mlc.ConfigDict()\n    cfg.variant = 'mine:' + str(arg)\n"
        "    cfg.data = common.data(path='mydata')\n    return cfg\n"
    )
    cfg = load_config("exp/uva_pusht.py:x")
    assert cfg.variant == "mine:x" and cfg.data.path == str(outside / "mydata")


def test_data_sources_are_made_absolute(outside):
    cfg = load_config("uva_pusht:tiny", ["--config.data.sources=(('a', 1.0), ('b', 2.0, 'cache_b'))"])
    assert cfg.data.sources == ((str(outside / "a"), 1.0), (str(outside / "b"), 2.0, str(outside / "cache_b")))


def test_misspelled_override_suggests_the_field():
    cfg = load_config("uva_pusht:tiny")
    with pytest.raises(ConfigError, match=r"no field 'train.batch_sise'; did you mean train.batch_size\?"):
        apply_override(cfg, "--config.train.batch_sise=3")
    with pytest.raises(KeyError, match=r"did you mean train\?"):  # ConfigError is a KeyError
        apply_override(cfg, "trian.batch_size=3")


def _one_line_error(capsys, prog):
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"{prog}: error: ") and "Traceback" not in err, err
    return err


def test_bad_arguments_give_one_clean_line(outside, capsys):
    from uva_jax.cli import cache, convert, eval, export, info, serve, train, train_vae

    assert info.main(["--config", "configs/nope.py:tiny"]) == 1
    assert "not found" in _one_line_error(capsys, "uva-info")
    with pytest.raises(SystemExit) as e:
        info.main(["--config", "uva_pusht:tiny", "--jsn"])
    assert e.value.code == 2 and "did you mean --json?" in _one_line_error(capsys, "uva-info")
    rc = train.main(["--config", "uva_pusht:tiny", "--workdir", "runs/x", "--config.train.batch_sise=3"])
    assert rc == 1 and "did you mean train.batch_size?" in _one_line_error(capsys, "uva-train")
    assert not (outside / "runs").exists()
    assert eval.main(["policy", "--checkpoint", "runs/missing", "--no-progress"]) == 1
    assert str(outside / "runs/missing") in _one_line_error(capsys, "uva-eval policy")
    with pytest.raises(SystemExit) as e:
        eval.main(["policy", "--checkpoint", "x", "--episods", "2"])
    assert e.value.code == 2 and "did you mean --episodes?" in _one_line_error(capsys, "uva-eval")
    assert export.main(["--checkpoint", "runs/missing", "--out", "exp"]) == 1
    assert "does not exist" in _one_line_error(capsys, "uva-export")
    assert serve.main(["--checkpoint", "runs/missing"]) == 1
    _one_line_error(capsys, "uva-serve")
    assert cache.main(["--vae", "runs/vae", "--data", "data/missing", "--out", "cache", "--no-progress"]) == 1
    assert "dataset directory does not exist" in _one_line_error(capsys, "uva-cache")
    assert convert.main(["vae", "--ckpt", "missing.pt", "--out", "conv", "--quiet"]) == 1
    _one_line_error(capsys, "uva-convert vae")
    rc = train_vae.main(["--config", "vae_pusht:tiny", "--data", "data/missing", "--workdir", "runs/v"])
    assert rc == 1 and "episode ?" not in _one_line_error(capsys, "uva-train-vae")
    assert not (outside / "runs").exists()


def test_missing_dataset_names_the_path_and_writes_nothing(outside, capsys):
    from uva_jax.cli import train

    argv = ["--config", "configs/uva_pusht.py:tiny", "--workdir", "runs/uva", "--config.data.path=data/pusht"]
    assert train.main(argv) == 1
    err = _one_line_error(capsys, "uva-train")
    assert f"{outside / 'data/pusht'}: dataset directory does not exist" in err and "episode ?" not in err
    assert not (outside / "runs").exists()  # no empty workdir left behind


def test_traceback_on_request(outside, monkeypatch):
    from uva_jax.cli import info

    monkeypatch.setenv("UVA_TRACEBACK", "1")
    with pytest.raises(FileNotFoundError):
        info.main(["--config", "configs/nope.py:tiny"])


def test_progress_bar_says_compiling_and_times_only_compiled_steps():
    from uva_jax.utils.progress import StepBar

    out = io.StringIO()
    bar = StepBar(total=1000, desc="train", file=out, mininterval=0, ncols=120)
    assert bar.compiling and "compiling" in out.getvalue()
    time.sleep(0.5)  # the first step "compiles"
    bar.update(1)
    assert "compiled in" in out.getvalue().splitlines()[-1].split("\r")[-1]
    for _ in range(3):
        time.sleep(0.01)
        bar.update(1)
    bar.close()
    last = out.getvalue().split("\r")[-1]
    # ~0.01 s per compiled step: the ETA of the remaining 996 steps is seconds, not 996 x 0.5 s
    eta = last.split("<")[1].split(",")[0]
    assert eta.count(":") == 1 and int(eta.split(":")[0]) == 0, last


def test_mean_score_interval_is_bounded():
    from uva_jax.evaluation.runner import EvalResult, bootstrap_mean_interval

    scores = np.array([0.0] * 9 + [0.3], np.float32)  # mean - 1.96 SEM < 0 here
    res = EvalResult(list(range(10)), scores, np.zeros(10, bool), np.zeros(10, np.int32), [])
    lo, hi = res.summary()["mean_score_ci95"]
    assert 0.0 <= lo <= scores.mean() <= hi <= 1.0
    assert (lo, hi) == bootstrap_mean_interval(scores)  # seeded: the same every time
    assert bootstrap_mean_interval(np.ones(20)) == (1.0, 1.0)
    assert bootstrap_mean_interval(np.array([0.4])) == (0.0, 1.0)  # one episode: no spread known
    x = np.random.default_rng(0).uniform(0, 1, 400)
    lo, hi = bootstrap_mean_interval(x)  # ~ mean +- 1.96 SEM where that is inside [0, 1]
    assert lo < x.mean() < hi and abs((hi - lo) - 2 * 1.96 * x.std() / 20) < 0.006


def test_mjx_import_does_not_print_warp_notes(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run(
        [sys.executable, "-c", "import uva_jax.envs.pusht, uva_jax.envs.two_block; print('ok')"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == "ok" and "warp" not in out.stdout + out.stderr


def test_console_script_finds_configs_from_another_directory(tmp_path):
    exe = Path(sys.executable).parent / "uva-info"
    if not exe.exists():
        pytest.skip("uva-info console script not installed in this environment")
    out = subprocess.run(
        [str(exe), "--config", "configs/uva_pusht.py:tiny", "--json"], cwd=tmp_path, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert '"trainable"' in out.stdout


def test_training_on_a_random_vae_warns_loudly(caplog):
    import jax

    from uva_jax.training.trainer import Setup, _apply_inits

    cfg = load_config("uva_pusht:tiny")
    cfg.train.mesh.num_devices = 1
    setup = Setup(cfg)
    with caplog.at_level(logging.WARNING, logger="uva_jax.training"):
        _apply_inits(setup, setup.init(jax.random.key(0)))
    assert any("RANDOM frozen VAE" in r.getMessage() and "vae_checkpoint" in r.getMessage() for r in caplog.records)
