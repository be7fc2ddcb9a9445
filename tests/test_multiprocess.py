"""The multi-host code path for real: ``uva-train`` as 2 cooperating processes (``jax.distributed``,
gloo collectives, 2 CPU devices each) trains exactly like one process on 4 devices, and its
checkpoints move between process counts (2 -> 1 -> 2) with state, EMA and data position intact.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT
from test_training import _flat, tiny_dataset  # noqa: F401  (fixture)

STEPS = 4
FLAGS = [
    "--config",
    "configs/uva_pusht.py:tiny",
    "--config.data.augment.crop=30",
    "--config.model.modes=('policy_planner',)",
    f"--config.train.num_steps={STEPS}",
    "--config.train.log_every=1",
    "--config.train.ckpt_every=1",
    "--config.train.keep_last=8",
    "--config.train.progress=False",
    "--config.train.tensorboard=False",
    "--config.train.val_every=0",
    "--config.train.batch_size=8",
    "--config.train.shard_min_bytes=0",
    "--config.train.mesh.fsdp=2",
    "--config.train.optim.lr=1e-3",  # updates of ~1e-3 per step: far above the tolerance below
    "--config.train.optim.warmup_steps=1",  # (2, 2) mesh: data and FSDP both cross the process boundary
]


def _env() -> dict[str, str]:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = " ".join(
        f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f
    )
    return env


def _single(dataset, wd, stop_at: int) -> None:
    env = _env()
    env["XLA_FLAGS"] += " --xla_force_host_platform_device_count=4"
    cmd = [sys.executable, "-m", "uva_jax.cli.train", *FLAGS, "--no-eval", f"--config.data.path={dataset}"]
    cmd += ["--workdir", str(wd)]
    r = subprocess.run([*cmd, "--stop-at", str(stop_at)], cwd=ROOT, env=env, capture_output=True, timeout=600)
    assert r.returncode == 0, r.stderr.decode()[-3000:]


def _multi(dataset, wd, stop_at: int, extra: tuple[str, ...] = ("--no-eval",)) -> str:
    cmd = [sys.executable, "launch/multiprocess.py", "-n", "2", "--cpu-devices", "2", "--timeout", "500"]
    cmd += ["--", "uva-train", *FLAGS, *extra, f"--config.data.path={dataset}", "--workdir", str(wd)]
    cmd += ["--stop-at", str(stop_at)]
    r = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, timeout=600)
    assert r.returncode == 0, (r.stdout.decode()[-2000:], r.stderr.decode()[-4000:])
    return r.stdout.decode() + r.stderr.decode()


def _step(wd, step: int, item: str = "state"):
    from uva_jax.utils import checkpoints

    return _flat(checkpoints.restore_params(wd / "checkpoints" / str(step), item=item))


@pytest.mark.slow
def test_two_processes_train_like_one_and_checkpoints_cross_process_counts(tiny_dataset, tmp_path):  # noqa: F811
    ref, mp = tmp_path / "one_process", tmp_path / "two_processes"
    _single(tiny_dataset, ref, STEPS)
    _multi(tiny_dataset, mp, 2)  # 2 processes: steps 0-2
    ck = sorted(int(p.name) for p in (mp / "checkpoints").iterdir() if p.name.isdigit())
    assert ck == [1, 2], ck
    files = sorted(p.name for p in (mp / "checkpoints" / "2" / "data_iter").iterdir() if p.suffix == ".json")
    assert files == ["process_0-of-2.json", "process_1-of-2.json"], files  # one iterator state per host
    _single(tiny_dataset, mp, 3)  # 1 process resumes the 2-process checkpoint
    # and 2 processes resume the 1-process one, with an MJX rollout evaluation at the end (process 0)
    evals = (f"--config.train.eval_every={STEPS}", "--config.train.eval_episodes=2", "--config.train.eval_max_steps=4")
    _multi(tiny_dataset, mp, STEPS, evals)
    for step in (2, 3, STEPS):
        for item in ("state", "params"):
            a, b = _step(ref, step, item), _step(mp, step, item)
            assert a.keys() == b.keys()
            for k in a:
                # the same global batches, keys and mesh; only the collectives' reduction order may differ
                np.testing.assert_allclose(b[k], a[k], rtol=2e-5, atol=2e-6, err_msg=f"step {step} {item} {k}")
    assert int(_step(mp, STEPS)["step"]) == STEPS
    assert not np.allclose(
        _step(ref, 2)["params/trunk/decoder_blocks/0/attn/qkv/kernel"],
        _step(ref, STEPS)["params/trunk/decoder_blocks/0/attn/qkv/kernel"],
    )
    losses = {}
    for name, wd in (("ref", ref), ("mp", mp)):
        recs = [json.loads(line) for line in (wd / "metrics.jsonl").read_text().splitlines()]
        losses[name] = {r["step"]: r["loss"] for r in recs if r["split"] == "train"}  # process 0 writes
    assert sorted(losses["mp"]) == list(range(1, STEPS + 1))
    ev = [r for r in map(json.loads, (mp / "metrics.jsonl").read_text().splitlines()) if r["split"] == "eval"]
    assert [r["step"] for r in ev] == [STEPS] and 0.0 <= ev[0]["mean_score"] <= 1.0
    for s in losses["ref"]:
        assert abs(losses["mp"][s] - losses["ref"][s]) <= 1e-5 * abs(losses["ref"][s]), (s, losses)


def test_iterator_states_of_other_process_counts(tmp_path):
    """A checkpoint's per-process iterator states restore into any process count when they agree
    (they count global batches); when they differ the error names the files and states."""
    from uva_jax.utils import checkpoints

    d = tmp_path / "data_iter"
    d.mkdir()
    for i in range(2):
        (d / f"process_{i}-of-2.json").write_text(json.dumps({"next_index": 7}))
    assert checkpoints._shared_iter_state(d) == {"next_index": 7}
    (d / "process_1-of-2.json").write_text(json.dumps({"next_index": 6}))
    with pytest.raises(checkpoints.CheckpointError, match=r"process_1-of-2.json: \{'next_index': 6\}"):
        checkpoints._shared_iter_state(d)


def test_launcher_and_initialize_refuse_incomplete_arguments(capsys):
    sys.path.insert(0, str(ROOT / "launch"))
    import multiprocess

    from uva_jax.cli.train import parse
    from uva_jax.training.distributed import initialize

    with pytest.raises(SystemExit, match="give the command after --"):
        multiprocess.main(["-n", "2", "--cpu-devices", "1"])
    with pytest.raises(SystemExit, match="need 4 GPUs"):
        os.environ["CUDA_VISIBLE_DEVICES"], old = "0,1", os.environ.get("CUDA_VISIBLE_DEVICES")
        try:
            multiprocess.process_envs(2, None, 2)
        finally:
            os.environ.pop("CUDA_VISIBLE_DEVICES") if old is None else os.environ.update(CUDA_VISIBLE_DEVICES=old)
    envs = multiprocess.process_envs(2, 3, None)
    assert all(e["JAX_PLATFORMS"] == "cpu" and "device_count=3" in e["XLA_FLAGS"] for e in envs)
    with pytest.raises(SystemExit):
        parse(["--config", "c.py", "--workdir", "w", "--coordinator", "127.0.0.1:1"])
    assert "needs --num-processes" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse(
            ["--config", "c.py", "--workdir", "w", "--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"]
        )
    assert "not in [0, 2)" in capsys.readouterr().err
    with pytest.raises(ValueError, match="together"):
        initialize("127.0.0.1:1", None, 0)


def test_vae_trainer_on_two_processes_trains_like_one(tmp_path):
    """``uva-train-vae`` as 2 processes x 1 CPU device equals 1 process x 2 devices (same global
    batches, same mesh); a 1-process run resumes the 2-process checkpoint and ends equal too."""
    import shutil

    sys.path.insert(0, str(ROOT))
    from test_vae_trainer import MICRO_VAE, _episodes

    from data_pipelines.writer import write_dataset
    from uva_jax.utils import checkpoints

    data = tmp_path / "ds"
    write_dataset(_episodes(), data, metadata={"task": "synthetic"}, val_ratio=0.25)
    flags = ["--config", "configs/vae_pusht.py:tiny", "--data", str(data)]
    flags += [f"--config.vae.{k}={v}" for k, v in MICRO_VAE.items()]
    flags += ["--config.uva_config=", "--config.optim.lr=2e-3", "--config.train.batch_size=8"]
    flags += ["--config.train.steps=4", "--config.train.save_every=2", "--config.train.keep_last=4"]
    flags += ["--config.train.eval_every=0", "--config.train.eval_frames=16", "--config.train.eval_batch=8"]
    flags += ["--config.train.n_samples=2", "--config.train.progress=False", "--config.train.log_every=1"]

    def single(wd) -> None:
        env = _env()
        env["XLA_FLAGS"] += " --xla_force_host_platform_device_count=2"
        cmd = [sys.executable, "-m", "uva_jax.cli.train_vae", *flags, "--workdir", str(wd)]
        r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, timeout=300)
        assert r.returncode == 0, r.stderr.decode()[-3000:]

    ref, mp = tmp_path / "one", tmp_path / "two"
    single(ref)
    cmd = [sys.executable, "launch/multiprocess.py", "-n", "2", "--cpu-devices", "1", "--timeout", "300", "--"]
    r = subprocess.run(
        [*cmd, "uva-train-vae", *flags, "--workdir", str(mp)], cwd=ROOT, env=_env(), capture_output=True, timeout=360
    )
    assert r.returncode == 0, (r.stdout.decode()[-2000:], r.stderr.decode()[-4000:])

    def params(wd, step):
        return _flat(checkpoints.restore_params(wd / "checkpoints" / str(step), item="params"))

    def train_losses(wd):
        recs = [json.loads(line) for line in (wd / "metrics.jsonl").read_text().splitlines()]
        return {x["step"]: x["loss"] for x in recs if x["kind"] == "train"}

    for step in (2, 4):
        a, b = params(ref, step), params(mp, step)
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_allclose(b[k], a[k], rtol=2e-5, atol=2e-6, err_msg=f"step {step} {k}")
    la, lb = train_losses(ref), train_losses(mp)
    assert sorted(lb) == [1, 2, 3, 4] and all(abs(lb[s] - la[s]) <= 1e-5 * abs(la[s]) for s in la), (la, lb)
    assert (mp / "samples").is_dir() and (mp / "latent_stats.json").exists()  # process 0 wrote them

    shutil.rmtree(mp / "checkpoints" / "4")  # 1 process resumes the 2-process step-2 checkpoint
    single(mp)
    a, b = params(ref, 4), params(mp, 4)
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=2e-5, atol=2e-6, err_msg=f"resumed step 4 {k}")
