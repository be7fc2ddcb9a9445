"""Trainer: optimizer/EMA recipe values, FSDP shardings, mesh equivalence of one step, non-finite
handling, stage-2 init by name+shape, end-to-end train + resume (SIGKILL) and cross-mesh restore."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ROOT

from uva_jax.training import sharding
from uva_jax.training.optim import EMAConfig, OptimConfig, decay_mask, ema_decay, lr_schedule

# ---- recipe values ------------------------------------------------------------------------------


def test_lr_schedule_matches_diffusers_cosine():
    cfg = OptimConfig(lr=1e-4, warmup_steps=10, total_steps=110)
    f = lr_schedule(cfg)

    def ref(s):  # diffusers get_cosine_schedule_with_warmup (num_cycles=0.5)
        if s < 10:
            return 1e-4 * s / 10
        p = (s - 10) / 100
        return 1e-4 * max(0.0, 0.5 * (1 + np.cos(np.pi * 2 * 0.5 * p)))

    for s in [0, 1, 5, 9, 10, 11, 50, 100, 109, 110, 200]:
        np.testing.assert_allclose(float(f(s)), ref(s), rtol=1e-5, atol=1e-10)


def test_ema_decay_matches_official_warmup():
    cfg = EMAConfig()

    def ref(n):  # EMAModel.get_decay(optimization_step=n)
        step = max(0, n - 0 - 1)
        if step <= 0:
            return 0.0
        return max(0.0, min(1 - (1 + step) ** -0.75, 0.9999))

    for n in [0, 1, 2, 3, 10, 1000, 10**6]:
        np.testing.assert_allclose(float(ema_decay(cfg, n)), ref(n), rtol=1e-6)


def test_weight_decay_mask_official_exclusions():
    params = {
        "lin": {"kernel": jnp.ones((3, 4)), "bias": jnp.ones((4,))},
        "norm": {"scale": jnp.ones((4,)), "bias": jnp.ones((4,))},
        "pos_embed": jnp.ones((1, 5, 4)),
        "fake_latent": jnp.ones((1, 4)),
    }
    m = decay_mask(params)
    assert m["lin"]["kernel"] and not m["lin"]["bias"] and not m["norm"]["scale"] and not m["norm"]["bias"]
    assert m["pos_embed"] and m["fake_latent"]  # decayed in the official code too


def test_adamw_step_matches_torch_formula():
    """One decoupled-decay AdamW step against the closed form of torch.optim.AdamW."""
    from uva_jax.training.optim import make_optimizer

    cfg = OptimConfig(lr=1e-3, warmup_steps=0, schedule="constant", weight_decay=0.02)
    tx = make_optimizer(cfg)
    p = {"w": jnp.array([[1.0, -2.0], [0.5, 3.0]]), "bias": jnp.array([0.1, 0.2])}
    g = {"w": jnp.array([[0.1, 0.2], [-0.3, 0.4]]), "bias": jnp.array([1.0, -1.0])}
    st = tx.init(p)
    upd, st = tx.update(g, st, p)
    new = jax.tree.map(lambda a, b: a + b, p, upd)
    for k, wd in (("w", 0.02), ("bias", 0.0)):
        gg, pp = np.asarray(g[k], np.float64), np.asarray(p[k], np.float64)
        m, v = 0.1 * gg, 0.05 * gg**2
        mh, vh = m / (1 - 0.9), v / (1 - 0.95)
        ref = pp * (1 - 1e-3 * wd) - 1e-3 * mh / (np.sqrt(vh) + 1e-8)
        np.testing.assert_allclose(np.asarray(new[k]), ref, rtol=1e-5)


# ---- sharding rule ------------------------------------------------------------------------------


def test_fsdp_rule_and_overrides():
    mesh = sharding.make_mesh(2, 4)
    tree = {
        "big": jax.ShapeDtypeStruct((768, 3072), jnp.float32),
        "odd": jax.ShapeDtypeStruct((7, 9), jnp.float32),
        "vec": jax.ShapeDtypeStruct((4096,), jnp.float32),
        "small": jax.ShapeDtypeStruct((8, 8), jnp.float32),
        "vae": {"w": jax.ShapeDtypeStruct((1024, 1024), jnp.float32)},
    }
    sh = sharding.tree_shardings(tree, mesh, min_bytes=1024, overrides=[("vae/.*", "replicate")])
    P = jax.sharding.PartitionSpec
    assert sh["big"].spec == P(None, "fsdp")  # largest divisible dim
    assert sh["odd"].spec == P()  # nothing divides by 4
    assert sh["vec"].spec == P()  # 1-D replicated
    assert sh["small"].spec == P()  # under the size threshold
    assert sh["vae"]["w"].spec == P()  # regex override
    with pytest.raises(ValueError, match="does not divide"):
        sharding.make_mesh(-1, 3)


# ---- tiny end-to-end ----------------------------------------------------------------------------


def _square_episodes(n: int, length: int, size: int = 32, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        pos = rng.uniform(8, size - 8, 2)
        vel = rng.uniform(-1, 1, 2)
        frames = np.zeros((length, size, size, 3), np.uint8)
        frames[..., 2] = 40
        acts = np.zeros((length, 2), np.float32)
        for t in range(length):
            c = np.clip(pos + vel * t, 4, size - 5).astype(int)
            frames[t, c[1] - 3 : c[1] + 3, c[0] - 3 : c[0] + 3] = 255
            acts[t] = (pos + vel * (t + 1)) * 16
        eps.append({"frames": frames, "actions": acts, "agent_pos": acts.copy(), "episode_id": f"sq{i:03d}"})
    return eps


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    from data_pipelines.writer import write_dataset

    out = tmp_path_factory.mktemp("data") / "squares"
    write_dataset(_square_episodes(12, 16), out, metadata={"task": "squares"}, val_ratio=0.2, shard_size=4)
    return out


def tiny_cfg(dataset, modes=("policy_planner",), **train):
    from uva_jax.configs_io import load_config

    cfg = load_config(str(ROOT / "configs/uva_pusht.py:tiny"))
    cfg.model.modes = tuple(modes)
    cfg.data.path = str(dataset)
    cfg.data.augment.crop = 30
    cfg.train.update(dict(progress=False, tensorboard=False, val_every=0, async_ckpt=False))
    cfg.train.mesh.num_devices = 1  # one CPU device unless a test asks for a mesh
    cfg.train.update(train)
    return cfg


def _flat(tree):
    return {sharding.path_str(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def test_one_step_same_on_all_meshes(tiny_dataset):
    """One train step on meshes (1x1), (8,1), (2,4), (1,8): same loss and params; FSDP specs."""
    from uva_jax.training import inputs
    from uva_jax.training.train_step import init_state
    from uva_jax.training.trainer import Setup

    cfg = tiny_cfg(tiny_dataset, batch_size=8, shard_min_bytes=0)
    cfg.model.modes = ("policy_planner",)  # both heads; one mode keeps the four compiles short
    s1 = Setup(cfg, sharding.make_mesh(1, 1, jax.devices()[:1]))
    data = inputs.build_inputs(cfg, s1.model_cfg, global_batch=8, seed=0)
    batch, _ = inputs.device_batch(next(iter(data.loader)))
    host_state = jax.device_get(init_state(s1.model, s1.tx, jax.random.key(0)))
    results = {}
    for shape in [(1, 1), (8, 1), (2, 4), (1, 8)]:
        n = shape[0] * shape[1]
        mesh = sharding.make_mesh(*shape, devices=jax.devices()[:n])
        s = Setup(cfg, mesh)
        with jax.set_mesh(mesh):
            state = jax.device_put(host_state, s.state_sharding)
            state, m = s.jit_step(state, sharding.global_batch(batch, mesh))
        results[shape] = (float(m["loss"]), _flat(state.params))
        if shape[1] > 1:  # FSDP: some 2-D kernels are split over "fsdp"
            specs = [x.sharding.spec for x in jax.tree.leaves(state.params)]
            assert any("fsdp" in tuple(sp) for sp in specs)
            for x in jax.tree.leaves(state.params):
                if x.ndim < 2:
                    assert x.sharding.spec == jax.sharding.PartitionSpec() or all(a is None for a in x.sharding.spec)
    ref_loss, ref_p = results[(1, 1)]
    for shape, (loss, p) in results.items():
        np.testing.assert_allclose(loss, ref_loss, rtol=1e-5, err_msg=str(shape))
        for k in ref_p:
            np.testing.assert_allclose(p[k], ref_p[k], rtol=1e-4, atol=1e-6, err_msg=f"{shape} {k}")


def test_nonfinite_raises_with_step_mode_and_windows(tiny_dataset, tmp_path):
    from uva_jax.training.trainer import NonFiniteError, train

    cfg = tiny_cfg(tiny_dataset, num_steps=3, log_every=1, ckpt_every=100)
    cfg.train.optim.lr = float("inf")
    cfg.train.optim.warmup_steps = 0
    with pytest.raises(NonFiniteError, match=r"step \d+ \(mode \w+.*episode_index"):
        train(cfg, tmp_path / "wd")


def test_nonfinite_skip_counts(tiny_dataset, tmp_path):
    from uva_jax.training.trainer import train

    cfg = tiny_cfg(tiny_dataset, num_steps=3, log_every=3, ckpt_every=100, nonfinite="skip")
    cfg.train.optim.lr = float("inf")
    cfg.train.optim.warmup_steps = 0
    out = train(cfg, tmp_path / "wd")
    assert out["metrics"]["skipped_total"] >= 1


def test_stage2_init_from_stage1_ema(tiny_dataset, tmp_path):
    from uva_jax.configs_io import load_config
    from uva_jax.training.trainer import Setup, _apply_inits, train
    from uva_jax.utils import checkpoints

    s1 = tiny_cfg(tiny_dataset, num_steps=2, log_every=1, ckpt_every=2)
    s1.model.predict_action = False
    s1.model.modes = ("video",)
    train(s1, tmp_path / "stage1")
    ema1 = checkpoints.restore_params(tmp_path / "stage1" / "checkpoints")
    s2 = tiny_cfg(tiny_dataset, init_from=str(tmp_path / "stage1" / "checkpoints"))
    setup = Setup(s2, sharding.make_mesh(1, 1, jax.devices()[:1]))
    state = _apply_inits(setup, setup.init(jax.random.key(5)))
    fresh = _flat(setup.init(jax.random.key(5)).params)
    got, src = _flat(state.params), _flat({k: v for k, v in ema1.items() if k != "vae"})
    assert any(k.startswith("action_head") for k in got) and not any(k.startswith("action_head") for k in src)
    for k in got:
        if k in src:
            np.testing.assert_array_equal(got[k], src[k], err_msg=k)
        else:
            np.testing.assert_array_equal(got[k], fresh[k], err_msg=k)  # new action head: as initialised
    del load_config


def _train_cmd(dataset, workdir, steps, extra=()):
    code = (
        "import sys; sys.path.insert(0, 'tests'); import conftest; "
        "from test_training import tiny_cfg; from uva_jax.training.trainer import train; "
        f"cfg = tiny_cfg({str(dataset)!r}, num_steps={steps}, log_every=1, ckpt_every=1, keep_last=3, "
        "async_ckpt=True); " + "".join(f"cfg.train.{e}; " for e in extra) + f"train(cfg, {str(workdir)!r})"
    )
    return [sys.executable, "-c", code]


def test_sigkill_and_resume_is_bitwise_exact(tiny_dataset, tmp_path):
    from uva_jax.utils import checkpoints

    steps = 7
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    ref = subprocess.run(_train_cmd(tiny_dataset, tmp_path / "ref", steps), cwd=ROOT, env=env, capture_output=True)
    assert ref.returncode == 0, ref.stderr.decode()[-3000:]
    # run again, SIGKILL it once a random intermediate checkpoint exists, then resume to the end
    rng = np.random.default_rng(int(time.time()))
    kill_after = int(rng.integers(2, steps - 2))
    wd = tmp_path / "killed"
    proc = subprocess.Popen(_train_cmd(tiny_dataset, wd, steps), cwd=ROOT, env=env, stderr=subprocess.PIPE)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        done = [int(p.name) for p in (wd / "checkpoints").glob("[0-9]*") if p.name.isdigit()]
        if done and max(done) >= kill_after:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = checkpoints.CheckpointManager(wd / "checkpoints", save_every=1).latest_step()
    assert killed_at is not None and killed_at < steps, killed_at
    res = subprocess.run(_train_cmd(tiny_dataset, wd, steps), cwd=ROOT, env=env, capture_output=True)
    assert res.returncode == 0, res.stderr.decode()[-3000:]
    a = _flat(checkpoints.restore_params(tmp_path / "ref" / "checkpoints"))
    b = _flat(checkpoints.restore_params(wd / "checkpoints"))
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=f"{k} (killed after step {killed_at})")


def test_time_limit_saves_and_resume_continues(tiny_dataset, tmp_path):
    """train.time_limit_s: a run out of wall-clock budget checkpoints and exits; the same command
    resumes from there (what a 10-minute GPU call needs)."""
    from uva_jax.training.trainer import train
    from uva_jax.utils import checkpoints

    cfg = tiny_cfg(tiny_dataset, num_steps=6, log_every=1, ckpt_every=100, time_limit_s=1e-6)
    out = train(cfg, tmp_path / "wd")
    assert out["step"] == 1
    ck = checkpoints.CheckpointManager(tmp_path / "wd" / "checkpoints", save_every=100, async_save=False)
    assert ck.latest_step() == 1
    ck.close()
    cfg.train.time_limit_s = 0.0
    assert train(cfg, tmp_path / "wd")["step"] == 6


def test_resume_on_another_mesh(tiny_dataset, tmp_path):
    """A run checkpointed on an 8-device FSDP mesh resumes on 1 device (and continues)."""
    from uva_jax.training.trainer import train

    cfg = tiny_cfg(tiny_dataset, num_steps=2, log_every=1, ckpt_every=2, shard_min_bytes=0)
    cfg.train.mesh.data, cfg.train.mesh.fsdp, cfg.train.mesh.num_devices = 2, 4, 8
    train(cfg, tmp_path / "wd")
    cfg2 = tiny_cfg(tiny_dataset, num_steps=4, log_every=1, ckpt_every=2)
    out = train(cfg2, tmp_path / "wd", mesh=sharding.make_mesh(1, 1, jax.devices()[:1]))
    assert out["step"] == 4 and np.isfinite(out["metrics"]["loss"])


def test_bf16_vae_close_to_fp32_and_policy_adapter():
    """``vae_dtype=bfloat16`` moments match fp32 closely; the runner policy picks the configured
    history frames and returns env-unit actions."""
    from conftest import tiny_model_config

    from uva_jax.data.transforms import MinMaxNormalizer
    from uva_jax.evaluation.policies import history_indices, uva_policy
    from uva_jax.models.uva import UVA

    m32 = UVA(tiny_model_config())
    m16 = UVA(tiny_model_config(vae_dtype="bfloat16"))
    params = m32.init(jax.random.key(0))
    frames = jax.random.uniform(jax.random.key(1), (2, 2, 32, 32, 3))
    a, b = m32.encode_frames(params, frames), m16.encode_frames(params, frames)
    assert b.dtype == jnp.float32
    rel = float(jnp.linalg.norm(a - b) / jnp.linalg.norm(a))
    assert rel < 3e-2, rel

    assert history_indices(16, 4, 4, 3).tolist() == [3, 7, 11, 15]  # official eval frames
    with pytest.raises(ValueError, match="n_obs_steps"):
        history_indices(8, 4, 4, 3)
    norm = MinMaxNormalizer.from_min_max([0.0, 0.0], [512.0, 512.0])
    pol = uva_policy(m32, norm, n_obs_steps=4, frame_stride=2, frame_offset=1)
    pix = np.random.default_rng(0).integers(0, 256, (3, 4, 32, 32, 3), dtype=np.uint8)
    act = pol(params, {"pixels": pix}, jax.random.key(2))
    assert act.shape == (3, m32.config.n_actions, 2)
    assert np.all((act >= -1) & (act <= 513))  # clipped diffusion output [-1, 1] -> [0, 512] px
    # only frames 1 and 3 are seen: changing frames 0 and 2 does not change the actions
    pix2 = pix.copy()
    pix2[:, [0, 2]] = 0
    np.testing.assert_array_equal(act, pol(params, {"pixels": pix2}, jax.random.key(2)))


def test_observability_val_samples_rollouts_and_grad_accum(tiny_dataset, tmp_path):
    """A short run with gradient accumulation writes train/val/eval records (loss per mode, lr,
    grad norm, throughput), a generated-vs-real gif and MJX rollout scores."""
    import json

    from uva_jax.configs_io import model_config
    from uva_jax.evaluation.policies import rollout_evaluator
    from uva_jax.models.uva import UVA
    from uva_jax.training.trainer import train

    cfg = tiny_cfg(tiny_dataset, num_steps=2, log_every=1, ckpt_every=100, grad_accum=2)
    cfg.train.update(val_every=2, val_batches=1, sample_every=2, sample_count=2, eval_every=2)
    ev = rollout_evaluator(UVA(model_config(cfg)), cfg.data, episodes=2, max_steps=8, num_steps="4")
    train(cfg, tmp_path / "wd", evaluators=[ev])
    recs = [json.loads(line) for line in (tmp_path / "wd" / "metrics.jsonl").read_text().splitlines()]
    tr = [r for r in recs if r["split"] == "train"]
    assert len(tr) == 2 and all(k in tr[0] for k in ("loss", "lr", "grad_norm", "samples_per_s", "loss/policy_planner"))
    val = [r for r in recs if r["split"] == "val"]
    assert val and np.isfinite(val[0]["loss/policy_planner"])
    assert 0.0 < val[0]["agg_alive"] <= 1.0  # the action aggregator's conv units that fire (not dead)
    ev_rec = [r for r in recs if r["split"] == "eval"]
    assert ev_rec and 0.0 <= ev_rec[0]["mean_score"] <= 1.0
    assert list((tmp_path / "wd" / "samples").glob("step_*.gif"))


def test_val_modes_pick_the_validated_programs():
    """``train.val_modes``: the modes validated (each one compiled program); empty = all the model
    trains; a comma list from the CLI works; a mode the model does not train is refused by name."""
    from uva_jax.configs_io import load_config
    from uva_jax.training.trainer import val_modes

    modes = ("policy", "video", "forward_dynamics", "inverse_dynamics", "policy_planner")
    assert val_modes(load_config("configs/uva_pusht.py:tiny", []), modes) == modes
    cfg = load_config("configs/uva_pusht.py:tiny", ["train.val_modes=policy,video"])
    assert val_modes(cfg, modes) == ("policy", "video")
    with pytest.raises(ValueError, match=r"train.val_modes: \['planner'\]"):
        val_modes(load_config("configs/uva_pusht.py:tiny", ["train.val_modes=planner"]), modes)
