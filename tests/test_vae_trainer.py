"""VAE trainer: PSNR, learning on synthetic frames, exact resume, UVA-compatible params, errors.

The tests train a micro VAE (16x16, ch 8, two levels of one res block): the XLA CPU compile of a
train step takes ~10 s whatever the size, but its steps are ~9x quicker than the tiny config's on 8
simulated devices. All runs share one compiled step (same VAE / loss / optimizer config); the tiny
config's params layout is checked against the UVA tiny model abstractly.
"""

from __future__ import annotations

import json
import os
import shutil
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ROOT, tiny_model_config
from flax import nnx

sys.path.insert(0, str(ROOT))  # data_pipelines is not installed

from data_pipelines.writer import write_dataset
from uva_jax.configs_io import load_config, model_config
from uva_jax.data.episodes import DataError
from uva_jax.models.uva import UVA
from uva_jax.training import vae_trainer as vt
from uva_jax.training.sharding import path_str
from uva_jax.utils.checkpoints import read_meta, restore_params

MICRO_VAE = {
    "resolution": 16,
    "ch": 8,
    "ch_mult": (1, 2),
    "num_res_blocks": 1,
    "norm_groups": 4,
    "attn_resolutions": (),
    "z_channels": 4,
}
FRAME = 24


def _episodes(n: int = 8, t: int = 12, size: int = FRAME, seed: int = 0):
    """A coloured square drifting over a flat background (PushT-like, learnable in a few steps)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    for i in range(n):
        bg, fg = rng.integers(140, 256, 3), rng.integers(0, 110, 3)
        c0, v = rng.uniform(6, size - 6, 2), rng.uniform(-1, 1, 2)
        frames = np.empty((t, size, size, 3), np.uint8)
        for k in range(t):
            cx, cy = c0 + v * k
            inside = (np.abs(xx - cx) < 4) & (np.abs(yy - cy) < 4)
            frames[k] = np.where(inside[..., None], fg, bg)
        yield {"frames": frames, "actions": rng.uniform(0, 512, (t, 2)).astype(np.float32), "episode_id": f"e{i}"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("vae") / "ds"
    write_dataset(_episodes(), out, metadata={"task": "synthetic"}, val_ratio=0.25)
    return out


def micro_config(**train):
    cfg = load_config(str(ROOT / "configs/vae_pusht.py:tiny"))
    cfg.vae.update(MICRO_VAE)
    cfg.uva_config = ""
    cfg.optim.lr = 2e-3
    cfg.train.update(
        dict(batch_size=8, log_every=1, eval_every=0, eval_frames=16, eval_batch=8, n_samples=4, progress=False)
    )
    cfg.train.update(train)
    return cfg


def _records(wd, kind):
    with open(os.path.join(wd, "metrics.jsonl")) as f:
        return [r for r in map(json.loads, f) if r["kind"] == kind]


def test_psnr_matches_numpy_reference():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (3, 5, 6, 3)).astype(np.float64)
    b = np.clip(a + rng.normal(0, [[[[2.0]]], [[[10.0]]], [[[40.0]]]], a.shape), 0, 255)
    ref = [10 * np.log10(255.0**2 / np.mean((a[i] - b[i]) ** 2)) for i in range(3)]
    np.testing.assert_allclose(vt.psnr(a, b), ref, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(vt.psnr(jnp.asarray(a), jnp.asarray(b))), ref, rtol=1e-5)
    np.testing.assert_allclose(vt.psnr(a / 255, b / 255, max_val=1.0), ref, rtol=1e-5)
    assert np.ndim(vt.psnr(a[0], b[0])) == 0 and vt.psnr(a[0], a[0]) == pytest.approx(10 * np.log10(255.0**2 / 1e-10))
    with pytest.raises(ValueError, match="one shape"):
        vt.psnr(a, b[:, :4])


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    """40 steps of the micro VAE (shared by the learning, UVA-loading and CLI tests)."""
    wd = tmp_path_factory.mktemp("vae") / "wd"
    return wd, vt.train_vae(micro_config(steps=40, log_every=5, eval_every=5), dataset, wd)


def test_loss_decreases_and_psnr_increases(trained):
    wd, res = trained
    train, ev = _records(wd, "train"), _records(wd, "eval")
    assert [r["step"] for r in train] == list(range(5, 45, 5)) and [r["step"] for r in ev] == list(range(5, 45, 5))
    assert all(np.isfinite(r["loss"]) and r["steps_per_s"] > 0 and r["lr"] == pytest.approx(2e-3) for r in train)
    assert train[-1]["loss"] < 0.6 * train[0]["loss"], [r["loss"] for r in train]
    assert train[-1]["psnr"] > train[0]["psnr"] + 3, [r["psnr"] for r in train]
    # held-out PSNR (2 val episodes) after 40 steps vs after 5: +1.6 to +4.4 dB over four splits;
    # between neighbouring evals it can dip by ~1 dB at this learning rate, so compare the ends
    assert ev[-1]["psnr"] > ev[0]["psnr"] + 1 and ev[-1]["psnr_orig"] > ev[0]["psnr_orig"] + 1, ev
    assert res["step"] == 40 and res["psnr"] == pytest.approx(ev[-1]["psnr"]) and res["eval_split"] == "val"
    assert res["eval_frames"] == 16 and res["resumed_from"] is None
    import imageio.v3 as iio

    grid = iio.imread(wd / "samples" / "recon_0000040.png")
    assert grid.shape == (4 * 16 + 3 * 2, 2 * 16 + 2, 3)  # 4 rows of real | recon at 16x16
    meta = read_meta(wd / "checkpoints")
    assert meta["kind"] == "vae" and meta["step"] == 40 and meta["psnr"] == pytest.approx(res["psnr"])
    assert meta["config"]["resolution"] == 16 and meta["image_size"] == [FRAME, FRAME]


def _flat(tree):
    """{"a/0/kernel": leaf} (int and str dict keys alike: a tree restored without target has str keys)."""
    return {path_str(p): np.asarray(x) for p, x in jax.tree_util.tree_leaves_with_path(tree)}


def test_resume_is_exact(dataset, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    vt.train_vae(micro_config(steps=6, save_every=6), dataset, a)
    vt.train_vae(micro_config(steps=3, save_every=3), dataset, b)
    res = vt.train_vae(micro_config(steps=6, save_every=3), dataset, b)
    assert res["resumed_from"] == 3 and res["step"] == 6
    sa = restore_params(a / "checkpoints", item="state")
    sb = restore_params(b / "checkpoints", item="state")
    fa, fb = _flat(sa), _flat(sb)
    assert sorted(fa) == sorted(fb) and int(sa["step"]) == 6
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)
    pa, pb = _flat(vt.load_vae_params(a)), _flat(vt.load_vae_params(b))
    assert sorted(pa) == sorted(_flat(sa["params"]))
    for k in pa:
        np.testing.assert_array_equal(pa[k], pb[k], err_msg=k)
        np.testing.assert_array_equal(pa[k], _flat(sa["params"])[k], err_msg=k)
    assert [r["step"] for r in _records(b, "train")] == [1, 2, 3, 4, 5, 6]  # no duplicates after resume


def _zeros_like_abstract(tree):
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), tree)


def _same_structure(loaded, abstract):
    assert jax.tree.structure(loaded) == jax.tree.structure(abstract)
    for x, s in zip(jax.tree.leaves(loaded), jax.tree.leaves(abstract), strict=True):
        assert x.shape == s.shape and x.dtype == s.dtype


def test_trained_params_drop_into_uva(trained):
    # the trained micro VAE into a UVA tiny model whose VAE is that micro VAE
    loaded = vt.load_vae_params(trained[0])
    model = UVA(tiny_model_config(**{f"vae.{k}": v for k, v in MICRO_VAE.items()}))
    abstract = model.abstract_params()
    _same_structure(loaded, abstract["vae"])
    params = {**_zeros_like_abstract(abstract), "vae": loaded}
    frames = jnp.asarray(np.stack([next(_episodes(1, 3))["frames"]] * 2))  # (2, 3, 24, 24, 3) uint8
    m = jax.jit(model.encode_frames)(params, frames)
    assert m.shape == (2, 3, 8, 8, 8) and bool(jnp.all(jnp.isfinite(m)))
    x = vt.preprocess(frames.reshape(6, FRAME, FRAME, 3), 16)
    mean, _ = nnx.merge(vt.vae_graphdef(model.config.vae), loaded).moments(x)
    np.testing.assert_allclose(m[..., :4].reshape(mean.shape), mean, rtol=1e-5, atol=1e-5)

    # the `tiny` variant's params (what its checkpoints hold) have exactly the layout of
    # UVA(model_config(tiny)).init(key)["vae"]
    vae = vt.parse_config(load_config(str(ROOT / "configs/vae_pusht.py:tiny"))).vae
    tiny = UVA(model_config(load_config(str(ROOT / "configs/uva_pusht.py:tiny"))))
    ours = jax.eval_shape(lambda: vt.init_vae_params(vae, jax.random.key(0)))
    _same_structure(ours, tiny.abstract_params()["vae"])


def test_latent_scale_factor_recorded_and_used(trained):
    """latent_stats.json: std of posterior samples of the eval frames (LDM's 1/std rule); the UVA
    trainer takes it with train.vae_scale_factor="auto" (default) and ignores it with "config"."""
    import json as _json

    from uva_jax.training.trainer import _resolve_vae_scale

    wd, res = trained
    st = _json.loads((wd / vt.LATENT_STATS_FILE).read_text())
    assert st["latent_std"] == pytest.approx(res["latent_std"]) and st["scale_factor"] == pytest.approx(
        1 / st["latent_std"]
    )
    assert vt.latent_scale_factor(wd) == vt.latent_scale_factor(wd / "checkpoints") == pytest.approx(st["scale_factor"])
    cfg = load_config(str(ROOT / "configs/uva_pusht.py:tiny"), [f"train.vae_checkpoint={wd}"])
    assert _resolve_vae_scale(cfg).model.vae.scale_factor == pytest.approx(st["scale_factor"])
    assert cfg.model.vae.scale_factor == pytest.approx(0.2325)  # the caller's config is not mutated
    cfg.train.vae_scale_factor = "config"
    assert _resolve_vae_scale(cfg).model.vae.scale_factor == pytest.approx(0.2325)


def test_time_limit_saves_and_resume_continues(dataset, tmp_path):
    wd = tmp_path / "wd"
    assert vt.train_vae(micro_config(steps=5, save_every=100, time_limit_s=1e-9), dataset, wd)["step"] == 1
    res = vt.train_vae(micro_config(steps=5, save_every=100), dataset, wd)
    assert res["step"] == 5 and res["resumed_from"] == 1


def test_configs_match_their_uva_models():
    for variant in ("paper", "small", "tiny"):
        c = vt.parse_config(load_config(str(ROOT / f"configs/vae_pusht.py:{variant}")))
        vt.check_uva_compat(c.vae, c.uva_config)
    small = vt.parse_config(load_config(str(ROOT / "configs/vae_pusht.py:small")))
    assert small.vae.resolution == 128 and small.vae.ch == 32
    # short-run recipe (docs/FIDELITY.md): L2 reconstruction at a larger lr; LDM's Adam betas kept
    assert small.optim.lr == 5e-4 and (small.optim.b1, small.optim.b2) == (0.5, 0.9)
    assert (small.loss.l1_weight, small.loss.l2_weight) == (0.0, 1.0)
    paper = vt.parse_config(load_config(str(ROOT / "configs/vae_pusht.py:paper")))
    assert paper.optim.lr == 1e-4 and paper.loss.l1_weight > 0


def test_clear_errors(dataset, tmp_path):
    with pytest.raises(DataError, match="metadata.json"):
        vt.train_vae(micro_config(steps=1), tmp_path, tmp_path / "wd0")  # not a dataset

    nof = tmp_path / "noframes"
    os.makedirs(nof)
    for fn in os.listdir(dataset):
        if not os.path.isdir(os.path.join(dataset, fn)):
            with open(os.path.join(dataset, fn), "rb") as src, open(nof / fn, "wb") as dst:
                dst.write(src.read())
    meta = json.loads((nof / "metadata.json").read_text())
    meta["schema"].pop("frames")
    (nof / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match="no 'frames' field"):
        vt.train_vae(micro_config(steps=1), nof, tmp_path / "wd1")

    cfg = load_config(str(ROOT / "configs/vae_pusht.py:tiny"))
    cfg.uva_config = str(ROOT / "configs/uva_pusht.py:small")
    with pytest.raises(ValueError, match=r"does not match model.vae.*resolution: 32 here vs 128"):
        vt.train_vae(cfg, dataset, tmp_path / "wd2")

    with pytest.raises(ValueError, match="not divisible by the 8 devices"):
        vt.train_vae(micro_config(steps=1, batch_size=6), dataset, tmp_path / "wd3")

    cfg = micro_config(steps=3)
    cfg.loss.logvar_init = float("nan")
    with pytest.raises(FloatingPointError, match="non-finite loss at step 1"):
        vt.train_vae(cfg, dataset, tmp_path / "wd4")


def test_cli(trained, dataset, tmp_path, capsys):
    from uva_jax.cli.train_vae import main

    wd = tmp_path / "wd"
    shutil.copytree(trained[0], wd)  # finished: the CLI resumes at step 40, evaluates, prints the summary
    spec = str(ROOT / "configs/vae_pusht.py:tiny")
    micro = [f"--config.vae.{k}={v}" for k, v in MICRO_VAE.items()]
    train = ["--config.uva_config=", "--config.train.batch_size=8", "--config.train.steps=40"]
    train += ["--config.train.eval_frames=16", "--config.train.eval_batch=8", "--config.train.progress=false"]
    rc = main(["--config", spec, "--data", str(dataset), "--workdir", str(wd), "--json", *micro, *train])
    out = capsys.readouterr().out
    assert rc == 0 and "VAE training done at step 40" in out, out
    res = json.loads(out[out.index("{") :])
    assert res["resumed_from"] == 40 and res["psnr"] == pytest.approx(trained[1]["psnr"], abs=1e-4)
    assert main(["--config", spec, "--data", str(tmp_path), "--workdir", str(tmp_path / "x")]) == 1
    assert "uva-train-vae: error:" in capsys.readouterr().err
    assert main(["--config", spec, "--data", "d", "--workdir", "w", "--bogus"]) == 2


@pytest.mark.slow
def test_gan_step_matches_reference():
    """PatchGAN path (its own ~15 s compile): the adaptive weight and generator loss equal an explicit
    computation with gradients w.r.t. the decoder's last conv kernel."""
    cfg = micro_config(steps=1)
    cfg.loss.update(dict(disc_weight=0.5, disc_start=0, disc_ndf=8, disc_layers=2))
    c = vt.parse_config(cfg)
    fns = vt.get_fns(c)
    st = fns.init(c.seed, 0.0)
    frames = np.random.default_rng(0).integers(0, 256, (8, FRAME, FRAME, 3), dtype=np.uint8)
    new, m = fns.train_step[True](st, jax.device_put(frames, fns.data))

    _, k_fwd = jax.random.split(jax.random.wrap_key_data(st["key"]))
    x = vt.preprocess(jnp.asarray(frames), 16)

    def parts(kernel):
        p = jax.tree.map(lambda a: a, st["params"])
        p["decoder"]["conv_out"]["kernel"] = kernel
        r, mu, lv = fns._ae(p, x, k_fwd)
        loss, aux = vt.vae_loss(x, r, mu, lv, st["logvar"], c.loss)
        return aux["nll"], -jnp.mean(vt.disc_apply(st["disc_params"], r, c.loss)), loss

    k0 = st["params"]["decoder"]["conv_out"]["kernel"]
    g_nll = jax.grad(lambda k: parts(k)[0])(k0)
    g_gan = jax.grad(lambda k: parts(k)[1])(k0)
    d_weight = 0.5 * jnp.clip(jnp.linalg.norm(g_nll) / (jnp.linalg.norm(g_gan) + 1e-4), 0, 1e4)
    _, g_loss, base = parts(k0)
    np.testing.assert_allclose(m["d_weight"], d_weight, rtol=1e-4)
    np.testing.assert_allclose(m["loss"], base + d_weight * g_loss, rtol=1e-5)
    assert float(m["d_loss"]) > 0 and int(new["step"]) == 1
    # the discriminator took a step (its last bias has zero hinge gradient while all |logits| < 1)
    assert all(bool(jnp.any(new["disc_params"][k]["kernel"] != v["kernel"])) for k, v in st["disc_params"].items())
