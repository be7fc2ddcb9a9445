"""Checkpoint conversion (torch-free): key mapping against the committed manifests of the official
modules, tensor layouts, the torch-free ``torch.save`` reader on committed fixtures, and the
``uva-convert`` round trip into a checkpoint directory."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import jax
import numpy as np
import pytest

from uva_jax.convert import load_manifest, manifest_shapes
from uva_jax.convert import official as conv
from uva_jax.convert.torch_io import CheckpointReadError, Stub, load_state_dict, materialize, read_torch_file

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "convert"

# Everything the official PushT checkpoint holds that is not a model parameter (explicit drop list).
PUSHT_DROPPED = (
    {"_dummy_variable"}
    | {
        f"normalizer.params_dict.{n}.{f}"
        for n in ("action", "agent_pos")
        for f in ("input_stats.mean", "input_stats.std")
    }
    | {
        f"normalizer.params_dict.image.{f}"
        for f in ("scale", "offset", "input_stats.min", "input_stats.max", "input_stats.mean", "input_stats.std")
    }
)
# The official MAR loader copies exactly these (name + shape match): docs of load_pretrained_model.
MAR_COPIED_PREFIXES = (
    "z_proj.",
    "z_proj_ln.",
    "encoder_blocks.",
    "encoder_norm.",
    "decoder_embed.",
    "decoder_blocks.",
    "decoder_norm.",
    "diffloss.net.",
)


@pytest.fixture(scope="module")
def paper():
    from uva_jax.configs_io import load_config, model_config
    from uva_jax.models.uva import UVA

    model = UVA(model_config(load_config(str(Path(__file__).resolve().parent.parent / "configs/uva_pusht.py:paper"))))
    return model.abstract_params()


def _random_params(model, seed=0):
    """Random values with the model's param structure (numpy; much faster than ``model.init``)."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda s: rng.normal(size=s.shape).astype(s.dtype), model.abstract_params())


def _zeros_like_shapes(shapes):
    """Zero-stride stand-ins (no memory) with the manifest shapes."""
    return {k: np.broadcast_to(np.float32(0), s) for k, s in shapes.items()}


# ---- the mapping against the manifests -----------------------------------------------------------
def test_manifest_is_the_official_pusht_state_dict():
    m = load_manifest("uva_pusht_official")
    assert m["count"] == len(m["keys"]) == 775
    assert all(v["dtype"] == "float32" for v in m["keys"].values())


def test_pusht_manifest_maps_one_to_one(paper):
    src = manifest_shapes("uva_pusht_official")
    tgt = conv.target_shapes(paper)
    plan = conv.plan_conversion(src, tgt, "official")
    assert not plan.unknown and not plan.shape_mismatch and not plan.missing
    assert set(plan.dropped) == PUSHT_DROPPED and all(plan.dropped.values())
    targets = [e.target for e in plan.entries]
    assert len(targets) == len(set(targets)) == len(tgt) == 756  # every param of ours exactly once
    for e in plan.entries:  # the (transposed) shape is ours
        assert conv.TRANSFORMS[e.transform](src[e.source]) == tgt[e.target]
    used = {e.source for e in plan.entries} | set(plan.dropped)
    used |= {k for f in plan.normalizers.values() for k in f.values()}
    assert used == set(src)  # every source key used or dropped
    assert {k: set(v) for k, v in plan.normalizers.items()} == {
        "action": {"scale", "offset", "input_min", "input_max"},
        "agent_pos": {"scale", "offset", "input_min", "input_max"},
    }
    by_target = {e.target: e for e in plan.entries}
    assert by_target["action_head.agg.fc_0.kernel"].transform == "fc0_chw_to_hwc"
    assert by_target["vae.encoder.mid.attn_1.q.kernel"].transform == "conv1x1_dense"
    assert by_target["vae.quant_conv.kernel"].transform == "conv1x1_dense"
    assert (
        by_target["vae.encoder.down.0.resample.conv.kernel"].source == "vae_model.encoder.down.0.downsample.conv.weight"
    )
    assert by_target["vae.decoder.up.1.resample.conv.kernel"].source == "vae_model.decoder.up.1.upsample.conv.weight"
    assert by_target["video_head.res_blocks.5.adaLN_modulation.kernel"].source == (
        "model.diffloss.net.res_blocks.5.adaLN_modulation.1.weight"
    )
    assert by_target["trunk.encoder_blocks.11.norm2.scale"].source == "model.encoder_blocks.11.norm2.weight"


def test_synthetic_round_trip_has_the_abstract_shapes(paper):
    sd = _zeros_like_shapes(manifest_shapes("uva_pusht_official"))
    params, plan = conv.convert(sd, paper, "official")
    got = jax.tree_util.tree_structure(params)
    assert got == jax.tree_util.tree_structure(paper)  # same nesting and key types (ints for lists)
    for (p, a), b in zip(jax.tree_util.tree_flatten_with_path(params)[0], jax.tree.leaves(paper), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype, p


def test_to_official_reproduces_the_manifest(paper):
    fake = jax.tree.map(lambda s: np.broadcast_to(np.float32(0), s.shape), paper)
    sd = conv.to_official(fake)
    man = manifest_shapes("uva_pusht_official")
    params_only = {k: v for k, v in man.items() if k not in PUSHT_DROPPED and not k.startswith("normalizer.")}
    assert {k: v.shape for k, v in sd.items()} == params_only


def test_mar_manifest_follows_the_official_loader(paper):
    src = manifest_shapes("mar_base_official")
    plan = conv.plan_conversion(src, conv.target_shapes(paper), "mar")
    copied = {e.source for e in plan.entries}
    assert copied == {k for k in src if k.startswith(MAR_COPIED_PREFIXES)} and len(copied) == 358
    assert set(plan.dropped) == {
        "class_emb.weight",
        "mask_token",
        "fake_latent",
        "encoder_pos_embed_learned",
        "decoder_pos_embed_learned",
        "diffusion_pos_embed_learned",
    }
    assert not plan.unknown and not plan.shape_mismatch
    kept = set(plan.missing)
    assert {"trunk.z_proj_cond.kernel", "trunk.proj_cond_x_layer.kernel", "trunk.spatial_pos_embed"} <= kept
    assert not any(k.startswith("video_head.") for k in kept)
    assert all(k.startswith(("vae.", "action_head.", "trunk.")) for k in kept)


def test_kl16_manifest_fills_the_vae(paper):
    plan = conv.plan_conversion(manifest_shapes("kl16_official"), conv.target_shapes({"vae": paper["vae"]}), "vae")
    assert not (plan.unknown or plan.shape_mismatch or plan.missing or plan.dropped)
    assert len(plan.entries) == 312
    # the LDM training loss, if the file has it, is dropped with a reason
    plan = conv.plan_conversion({"loss.logvar": ()}, {}, "vae")
    assert plan.dropped == {"loss.logvar": conv.VAE_LOSS_REASON}


# ---- errors name the keys ------------------------------------------------------------------------
def test_shape_mismatch_and_unknown_keys_are_named(paper):
    src = dict(manifest_shapes("uva_pusht_official"))
    src["model.action_proj_cond.weight"] = (768, 10)  # a Libero (act_dim 10) checkpoint
    src["model.z_proj_wrist.weight"] = (768, 16)
    with pytest.raises(conv.ConversionError) as e:
        conv.convert(_zeros_like_shapes(src), paper, "official")
    msg = str(e.value)
    assert "model.action_proj_cond.weight: torch shape (768, 10) -> trunk.action_proj_cond.kernel" in msg
    assert "model.z_proj_wrist.weight" in msg and "act_dim" in msg


def test_missing_keys_need_partial(paper):
    src = {k: v for k, v in manifest_shapes("uva_pusht_official").items() if "diffactloss" not in k}
    with pytest.raises(conv.ConversionError, match="action_head.agg.fc_0.kernel"):
        conv.convert(_zeros_like_shapes(src), paper, "official")
    params, plan = conv.convert(_zeros_like_shapes(src), paper, "official", allow_missing=True)
    assert "action_head" not in params and all(k.startswith("action_head.") for k in plan.missing)


# ---- tensor layouts --------------------------------------------------------------------------------
def test_transforms_match_torch_semantics():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 3)).astype(np.float32)
    w = rng.normal(size=(4, 3)).astype(np.float32)  # Linear(3, 4)
    np.testing.assert_allclose(x @ conv.apply_transform("linear", w), x @ w.T, rtol=1e-6)
    w1 = rng.normal(size=(4, 3, 1, 1)).astype(np.float32)  # 1x1 conv as Dense
    np.testing.assert_allclose(x @ conv.apply_transform("conv1x1_dense", w1), x @ w1[:, :, 0, 0].T, rtol=1e-6)
    assert conv.apply_transform("conv", rng.normal(size=(4, 3, 3, 2))).shape == (3, 2, 3, 4)
    # fc.0: official rows = (c, w, h) flatten of the NCHW pooled map; ours (w, h, c) of NHWC
    c, p = 6, 4
    pooled = rng.normal(size=(2, p, p, c)).astype(np.float32)  # ours: (N, w, h, c)
    w_fc = rng.normal(size=(c, c * p * p)).astype(np.float32)  # Linear(c*p*p, c)
    official = pooled.transpose(0, 3, 1, 2).reshape(2, -1) @ w_fc.T  # rearrange "b c w h -> b (c w h)"
    ours = pooled.reshape(2, -1) @ conv.apply_transform("fc0_chw_to_hwc", w_fc)
    np.testing.assert_allclose(ours, official, rtol=1e-5, atol=1e-6)


def test_round_trip_values_tiny():
    from tests.conftest import tiny_model_config
    from uva_jax.models.uva import UVA

    params = _random_params(UVA(tiny_model_config()))
    sd = conv.to_official(params)
    back, plan = conv.convert(sd, params, "official")
    assert not plan.missing and not plan.dropped
    jax.tree.map(np.testing.assert_array_equal, back, params)


# ---- the torch-free reader -------------------------------------------------------------------------
def _check_fixture_values(sd):
    base = np.arange(24, dtype=np.float32).reshape(4, 6) / 4
    np.testing.assert_array_equal(sd["a.weight"], base)
    np.testing.assert_array_equal(sd["a.bias"], [1.5, -2.0])
    assert sd["half"].dtype == np.float16 and sd["half"].tolist() == [0.5, 1.0, -3.0]
    assert sd["bf16"].dtype == np.float32 and sd["bf16"].tolist() == [1.0, -2.5, 3.0]
    assert sd["long"].dtype == np.int64 and sd["long"].tolist() == [[1, 2], [3, -4]]
    assert sd["flag"].tolist() == [True, False]
    np.testing.assert_array_equal(sd["transposed"], base.T)
    np.testing.assert_array_equal(sd["shared"], base[1:3, 2:5])
    assert sd["scalar"].shape == () and float(sd["scalar"]) == 7.25
    assert sd["empty"].shape == (0,)
    np.testing.assert_array_equal(sd["param"], np.full((2, 2), 3.0))


@pytest.mark.parametrize("name", ["torch_zip.pt", "torch_legacy.pt"])
def test_torch_free_reader(name):
    path = FIXTURES / name
    assert path.stat().st_size < 50_000
    sd, info = load_state_dict(path, "state_dicts.ema_model", reader="pickle")
    assert info["reader"] == "pickle" and info["format"] == ("torch-zip" if "zip" in name else "torch-legacy")
    _check_fixture_values(sd)
    tree = read_torch_file(path)
    assert isinstance(tree["cfg"], Stub) and tree["cfg"].state == {"lr": 1e-4, "name": "fixture"}
    assert tree["pickles"] == {"global_step": 5, "epoch": 1}
    opt = materialize(tree["state_dicts"]["optimizer"])
    np.testing.assert_array_equal(opt["state"][0]["exp_avg"], np.ones(3, np.float32))
    with pytest.raises(CheckpointReadError, match="no key 'state_dicts.model'"):
        load_state_dict(path, "state_dicts.model", reader="pickle")


def test_pickle_reader_is_inert_and_reads_numpy():
    import io
    import pickle

    from uva_jax.convert.torch_io import _Unpickler

    data = pickle.dumps({"a": np.arange(3), "s": np.float32(2.5), "obj": Path("/x"), "f": print})
    out = _Unpickler(io.BytesIO(data), None).load()
    np.testing.assert_array_equal(out["a"], np.arange(3))
    assert out["s"] == np.float32(2.5)
    assert isinstance(out["obj"], Stub) and issubclass(out["f"], Stub)  # nothing imported or called


def test_npz_and_safetensors(tmp_path):
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    np.savez(tmp_path / "sd.npz", **{"x.weight": a})
    sd, info = load_state_dict(tmp_path / "sd.npz")
    assert info["format"] == "npz"
    np.testing.assert_array_equal(sd["x.weight"], a)
    header = json.dumps({"x.weight": {"dtype": "F32", "shape": [2, 3], "data_offsets": [0, 24]}}).encode()
    (tmp_path / "sd.safetensors").write_bytes(struct.pack("<Q", len(header)) + header + a.tobytes())
    sd, info = load_state_dict(tmp_path / "sd.safetensors")
    np.testing.assert_array_equal(sd["x.weight"], a)


# ---- uva-convert into a checkpoint directory -------------------------------------------------------
def _official_npz(tmp_path, params):
    sd = conv.to_official(params)
    sd["_dummy_variable"] = np.zeros((0,), np.float32)
    for name, lo, hi in (("action", [10.0, 20.0], [500.0, 480.0]), ("agent_pos", [0.0, 1.0], [510.0, 511.0])):
        lo, hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
        scale = 2.0 / (hi - lo)
        pre = f"normalizer.params_dict.{name}."
        sd[pre + "scale"], sd[pre + "offset"] = scale, -1.0 - scale * lo
        sd[pre + "input_stats.min"], sd[pre + "input_stats.max"] = lo, hi
        sd[pre + "input_stats.mean"], sd[pre + "input_stats.std"] = (lo + hi) / 2, hi - lo
    sd["module.normalizer.params_dict.image.scale"] = np.asarray([2.0], np.float32)  # DDP prefix is stripped
    path = tmp_path / "official.npz"
    np.savez(path, **sd)
    return path


def test_cli_official_vae_mar(tmp_path, root):
    from tests.conftest import tiny_model_config
    from uva_jax.cli.convert import main
    from uva_jax.data.transforms import MinMaxNormalizer
    from uva_jax.models.uva import UVA
    from uva_jax.training import init_from
    from uva_jax.training.vae_trainer import load_vae_params
    from uva_jax.utils.checkpoints import read_meta, restore_params

    config = str(root / "configs/uva_pusht.py:tiny")
    model = UVA(tiny_model_config())
    params = _random_params(model, 1)
    npz = _official_npz(tmp_path, params)

    out = tmp_path / "conv"
    assert main(["official", "--ckpt", str(npz), "--out", str(out), "--config", config, "--quiet"]) == 0
    restored = restore_params(out, target=model.abstract_params())
    jax.tree.map(np.testing.assert_array_equal, restored, params)
    meta = read_meta(out)
    assert meta["kind"] == "uva" and meta["model"]["act_dim"] == 2 and meta["source"]["format"] == "npz"
    norm = MinMaxNormalizer.from_dict(meta["normalizers"]["action"])
    np.testing.assert_allclose(norm.normalize(np.array([[10.0, 20.0], [500.0, 480.0]])), [[-1, -1], [1, 1]], atol=1e-6)
    assert set(meta["normalizers"]) == {"action", "agent_pos"}
    report = json.loads((out / "conversion_report.json").read_text())
    assert report["n_copied"] == len(jax.tree.leaves(params)) and "_dummy_variable" in report["dropped"]
    assert "normalizer.params_dict.image.scale" in report["dropped"]
    # usable as train.init_from: everything copied
    merged, rep = init_from.merge_matching(params, restore_params(out))
    assert not rep["missing"] and not rep["shape_mismatch"]
    assert main(["official", "--ckpt", str(npz), "--out", str(out), "--config", config]) == 1  # no overwrite

    # the VAE alone (kl16 layout: no vae_model. prefix, key "model")
    vae_sd = {k[len("vae_model.") :]: v for k, v in conv.to_official(params).items() if k.startswith("vae_model.")}
    np.savez(tmp_path / "kl16.npz", **vae_sd)
    vout = tmp_path / "vae"
    assert main(["vae", "--ckpt", str(tmp_path / "kl16.npz"), "--out", str(vout), "--config", config, "--quiet"]) == 0
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(load_vae_params(vout)), params["vae"])
    vout2 = tmp_path / "vae2"  # target from a VAE training config (the same tiny VAE)
    vae_config = str(root / "configs/vae_pusht.py:tiny")
    assert main(["vae", "--ckpt", str(tmp_path / "kl16.npz"), "--out", str(vout2), "--config", vae_config]) == 0
    assert read_meta(vout2)["config"] == read_meta(vout)["config"]

    # MAR: only name+shape matches are written; the rest is reported as kept initialised
    mar_sd = {k[len("model.") :]: v for k, v in conv.to_official(params).items() if k.startswith("model.")}
    mar_sd = {k: v for k, v in mar_sd.items() if "diffactloss" not in k}
    mar_sd = {k: v for k, v in mar_sd.items() if not k.startswith(("z_proj_cond", "proj_cond_x", "action_proj"))}
    mar_sd["mask_token"] = np.zeros((1, 1, 8), np.float32)
    np.savez(tmp_path / "mar.npz", **mar_sd)
    mout = tmp_path / "mar"
    assert main(["mar", "--ckpt", str(tmp_path / "mar.npz"), "--out", str(mout), "--config", config, "--quiet"]) == 0
    part = restore_params(mout)
    assert set(part) == {"trunk", "video_head"}
    rep = json.loads((mout / "conversion_report.json").read_text())
    assert "trunk.z_proj_cond.kernel" in rep["kept_initialised"] and "mask_token" in rep["dropped"]
    merged, mrep = init_from.merge_matching(params, part)
    assert "trunk.z_proj_cond.kernel" in [m.replace("/", ".") for m in mrep["missing"]]


def test_inspect_cli(capsys):
    from uva_jax.cli.convert import main

    assert main(["inspect", "--ckpt", str(FIXTURES / "torch_zip.pt"), "--key", "state_dicts.ema_model"]) == 0
    out = capsys.readouterr().out
    assert "a.weight" in out and "11 tensors" in out
