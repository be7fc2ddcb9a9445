"""Parameter counts equal the official model's; every preset builds with the right shapes."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from uva_jax.cli import info
from uva_jax.config import UVAConfig, canonical_mode
from uva_jax.configs_io import apply_override, load_config, model_config
from uva_jax.models.uva import UVA

ROOT = Path(__file__).resolve().parent.parent

# Official PushT stage-2 policy (state-dict shapes of ShuangLI59/unified_video_action, in M).
OFFICIAL_M = {
    "trunk.encoder_blocks": 85.05,
    "trunk.decoder_blocks": 85.05,
    "video_head": 35.75,
    "action_head": 52.23,
    "action_head.aggregation": 16.52,
    "trunk.projections_pos_embeds": 2.99,
    "trainable": 261.08,
    "vae.encoder": 28.27,
    "vae.decoder": 38.19,
    "vae": 66.46,
}
# Exact integers derived from the official tensor shapes (12 x 7,087,872 per block stack, ...).
OFFICIAL_EXACT = {
    "trunk.encoder_blocks": 85_054_464,
    "trunk.decoder_blocks": 85_054_464,
    "video_head": 35_749_920,
    "action_head.aggregation": 16_518_992,
    "action_head": 52_225_876,
    "trunk.projections_pos_embeds": 2_994_432,
    "trainable": 261_079_156,
}


def test_uva_info_paper_counts_match_official(capsys):
    assert info.main(["--config", str(ROOT / "configs/uva_pusht.py:paper"), "--json"]) == 0
    counts = json.loads(capsys.readouterr().out)["params"]
    for k, m in OFFICIAL_M.items():
        assert round(counts[k] / 1e6, 2) == m, k
    for k, n in OFFICIAL_EXACT.items():
        assert counts[k] == n, k


def test_uva_info_console_script_prints_table():
    exe = shutil.which("uva-info", path=os.path.dirname(sys.executable))
    if exe is None:
        pytest.skip("uva-info console script not installed in this environment")
    out = subprocess.run(
        [exe, "--config", "configs/uva_pusht.py:paper"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    for label, value in [("encoder blocks", "85.05"), ("trainable", "261.08"), ("VAE total (frozen)", "66.46")]:
        line = next(ln for ln in out.splitlines() if ln.startswith(label))
        assert line.split()[-1] == value


def _abstract(spec: str):
    cfg = model_config(load_config(str(ROOT / spec)))
    return cfg, UVA(cfg).abstract_params()


@pytest.mark.parametrize(
    "spec",
    [
        "configs/uva_pusht.py:small",
        "configs/uva_pusht.py:tiny",
        "configs/uva_pusht.py:pusht_m",
        "configs/uva_libero10.py:tiny",
        "configs/uva_toolhang.py:tiny",
        "configs/uva_umi.py:tiny",
    ],
)
def test_presets_build(spec):
    cfg, params = _abstract(spec)
    assert isinstance(cfg, UVAConfig)
    assert params["trunk"]["spatial_pos_embed"].shape == (1, cfg.tokens_per_frame, cfg.trunk.width)


def test_libero10_shapes():
    cfg, p = _abstract("configs/uva_libero10.py:paper")
    t = p["trunk"]
    assert cfg.image_size == 128 and cfg.seq_len == 1024
    assert t["action_proj_cond"]["kernel"].shape == (10, 768)
    assert t["text_proj_cond"]["kernel"].shape == (512, 768)
    assert t["text_pos_embed"].shape == (1, 64, 768) and t["decoder_text_pos_embed"].shape == (1, 64, 768)
    assert t["fake_latent"].shape == (1, 768)
    assert p["action_head"]["net"]["input_proj"]["kernel"].shape == (10, 1024)
    assert p["action_head"]["net"]["final_layer"]["linear"]["kernel"].shape == (1024, 20)


def test_umi_and_toolhang_shapes():
    cfg, p = _abstract("configs/uva_umi.py:paper")
    assert cfg.modes == ("policy", "policy_planner")
    assert p["trunk"]["proj_cond_x_layer"]["kernel"].shape == (4 * 768, 768)
    assert p["trunk"]["proprioception_proj_cond"]["kernel"].shape == (16, 768)
    assert p["proprio_head"]["net"]["input_proj"]["kernel"].shape == (6, 1024)
    assert cfg.seq_len // cfg.proprio_steps == 256  # official buffer with different_history_freq
    cfg, p = _abstract("configs/uva_toolhang.py:paper")
    assert cfg.image_size == 240 and p["trunk"]["action_proj_cond"]["kernel"].shape == (10, 768)


def test_overrides_and_errors():
    cfg = load_config(str(ROOT / "configs/uva_pusht.py:tiny"))
    apply_override(cfg, "--config.model.trunk.width=64")
    apply_override(cfg, "model.modes=('policy','inverse_model')")
    apply_override(cfg, "model.predict_video=false")
    m = model_config(cfg)
    assert m.trunk.width == 64 and m.modes == ("policy", "inverse_dynamics") and not m.predict_video
    with pytest.raises(KeyError, match="widht"):
        apply_override(cfg, "model.trunk.widht=3")
    apply_override(cfg, "model.trunk.num_heads=5")
    with pytest.raises(ValueError, match="trunk.num_heads"):
        model_config(cfg)
    with pytest.raises(ValueError, match="unknown task mode"):
        canonical_mode("teleport")
    with pytest.raises(FileNotFoundError, match="nope.py"):
        load_config("configs/nope.py:tiny")


def test_video_only_model_rejects_action_modes():
    cfg = load_config(str(ROOT / "configs/uva_pusht.py:tiny"))
    apply_override(cfg, "model.predict_action=false")
    with pytest.raises(ValueError, match="predict_action"):
        model_config(cfg)
    apply_override(cfg, "model.modes=('video',)")
    params = UVA(model_config(cfg)).abstract_params()
    assert "action_head" not in params


def test_config_is_frozen_and_shapes_are_derived():
    cfg = model_config(load_config(str(ROOT / "configs/uva_pusht.py:paper")))
    with pytest.raises(AttributeError):
        cfg.act_dim = 3  # type: ignore[misc]
    assert (cfg.grid, cfg.tokens_per_frame, cfg.n_actions, cfg.action_repeat) == (16, 256, 16, 64)
    assert jax.tree_util.tree_leaves(UVA(cfg).abstract_params())


@pytest.mark.parametrize("h", [1, 4])
def test_history_sweep_configs_train_and_sample(h):
    """configs/uva_pusht.py:VARIANT,history=H: H history frames at the variant's spacing, the current
    observation last; the model takes them (concatenated or repeated onto the future slots)."""
    import numpy as np

    from uva_jax.configs_io import load_config, model_config
    from uva_jax.data.windows import WindowSpec
    from uva_jax.models.uva import UVA

    for variant, stride in (("paper", 4), ("tiny", 2)):
        cfg = load_config(f"configs/uva_pusht.py:{variant},history={2 * h}")
        m = model_config(cfg)
        w = WindowSpec.from_configs(cfg.data, m)
        assert m.n_history == 2 * h and len(w.history_indices) == 2 * h
        assert w.history_indices[-1] == cfg.data.n_obs_steps - 1  # current frame = last history frame
        assert np.all(np.diff(w.frame_indices) == stride) and w.frame_indices[-1] == cfg.data.horizon - 1
    model = UVA(m)
    params = model.init(jax.random.key(0))
    b, r = 2, m.image_size
    rng = np.random.default_rng(0)
    batch = {
        "history_frames": rng.integers(0, 256, (b, m.n_history, r, r, 3), dtype=np.uint8),
        "future_frames": rng.integers(0, 256, (b, m.n_future, r, r, 3), dtype=np.uint8),
        "actions": rng.uniform(-1, 1, (b, m.n_actions, m.act_dim)).astype(np.float32),
    }
    for mode in ("policy", "video"):
        loss, _ = model.compute_loss(params, batch, jax.random.key(1), mode=mode)
        assert np.isfinite(float(loss))
    a = model.sample_actions(params, {"history_frames": batch["history_frames"]}, jax.random.key(2))
    assert a.shape == (b, m.n_actions, m.act_dim)


def test_history_sweep_rejects_misaligned_history():
    from uva_jax.configs_io import load_config

    with pytest.raises(ValueError, match="history=3"):
        load_config("configs/uva_pusht.py:paper,history=3")


def test_uva_action_config_has_no_video_head():
    """UVA-action (the paper's ablation): no video head, policy mode only."""
    from uva_jax.configs_io import load_config, model_config
    from uva_jax.models.uva import UVA

    cfg = load_config("configs/uva_pusht.py:tiny,action_only=1")
    m = model_config(cfg)
    assert not m.predict_video and m.modes == ("policy",)
    full = UVA(model_config(load_config("configs/uva_pusht.py:tiny"))).abstract_params()
    ablated = UVA(m).abstract_params()
    assert "video_head" in full and "video_head" not in ablated
    n = lambda t: sum(x.size for x in jax.tree.leaves(t))  # noqa: E731
    assert n(ablated) < n(full)
    with pytest.raises(ValueError, match="video head"):
        UVA(m).generate_video(None, {}, jax.random.key(0))
    for stage in (1, 2):  # UVA-action is never trained from (or as) a video model
        with pytest.raises(ValueError, match="action_only"):
            load_config(f"configs/uva_pusht.py:tiny,action_only=1,stage={stage}")


def test_dp_paper_trains_on_dps_subset_of_episodes(tmp_path):
    """DP's task/pusht_image trains on ``max_train_episodes=90`` of the training episodes, drawn by
    ``downsample_mask``: ``default_rng(42).choice(n_train, 90, replace=False)`` in episode order."""
    from data_pipelines.writer import write_dataset
    from uva_jax.configs_io import load_config, model_config
    from uva_jax.data.storage import EpisodeSubset, downsample_indices, open_dataset
    from uva_jax.training.inputs import build_inputs, select_train_episodes

    assert load_config("configs/dp_pusht.py:paper").data.max_train_episodes == 90
    assert load_config("configs/dp_pusht.py:small").data.max_train_episodes == 0
    pm = load_config("configs/dp_pusht.py:paper,task=pusht_m")
    assert pm.task == "pusht_m" and pm.data.max_train_episodes == 0
    with pytest.raises(ValueError, match="task"):
        load_config("configs/dp_pusht.py:paper,task=lift")
    assert load_config("configs/uva_pusht.py:paper").data.max_train_episodes == 0
    want = np.zeros(202, bool)
    want[np.random.default_rng(42).choice(202, size=90, replace=False)] = True
    np.testing.assert_array_equal(downsample_indices(202, 90, 42), np.flatnonzero(want))
    np.testing.assert_array_equal(downsample_indices(50, 90), np.arange(50))
    np.testing.assert_array_equal(downsample_indices(50, 0), np.arange(50))

    rng = np.random.default_rng(0)
    eps = [
        {
            "frames": rng.integers(0, 256, (20, 16, 16, 3), dtype=np.uint8),
            "actions": rng.uniform(0, 512, (20, 2)).astype(np.float32),
            "agent_pos": rng.uniform(0, 512, (20, 2)).astype(np.float32),
            "episode_id": f"ep{i:03d}",
        }
        for i in range(12)
    ]
    write_dataset(eps, tmp_path / "d", metadata={"task": "pusht"}, val_ratio=0.2)
    train = open_dataset(tmp_path / "d", "train")
    cfg = load_config("configs/dp_pusht.py:tiny")
    assert select_train_episodes(train, cfg.data) is train  # 0 = all
    cfg.data.max_train_episodes = 4
    sub = select_train_episodes(train, cfg.data)
    chosen = np.sort(np.random.default_rng(42).choice(len(train), 4, replace=False))
    assert isinstance(sub, EpisodeSubset) and len(sub) == 4
    assert [e["episode_id"] for e in sub] == [train[int(i)]["episode_id"] for i in chosen]
    cfg.data.path = str(tmp_path / "d")
    inputs = build_inputs(cfg, model_config(cfg), global_batch=2, seed=0)
    assert len(inputs.val_sources) == 1 and next(iter(inputs.loader))["actions"].shape[0] == 2


def test_attention_kernel_choice():
    """trunk.attention: cuDNN flash attention only on GPU in half precision, and under "auto"
    only where no attention dropout applies; XLA elsewhere (same math)."""
    import jax.numpy as jnp

    from uva_jax.models.layers import attention_kernel, use_flash_attention

    on_gpu = jax.default_backend() == "gpu"
    assert not use_flash_attention("xla", jnp.bfloat16, False)
    assert not use_flash_attention("auto", jnp.bfloat16, True)  # training with dropout: faithful XLA path
    assert not use_flash_attention("cudnn", jnp.float32, False)  # cuDNN has no fp32 flash kernel
    assert use_flash_attention("auto", jnp.bfloat16, False) == on_gpu
    assert use_flash_attention("cudnn", jnp.bfloat16, True) == on_gpu
    assert attention_kernel("pallas", jnp.float32, True) == "pallas"  # any backend, any dtype
    assert attention_kernel("pallas", jnp.bfloat16, False) == ("cudnn" if on_gpu else "xla")  # eval
    assert attention_kernel("auto", jnp.bfloat16, True) == "xla_dropout"
    assert attention_kernel("xla", jnp.float32, False) == "xla"
    from uva_jax.config import uva_config_from_dict

    with pytest.raises(ValueError, match="trunk.attention"):
        uva_config_from_dict({"trunk": {"attention": "flash"}})


def test_cudnn_dropout_attention_choice_seeds_and_remat():
    """trunk.attention=cudnn_dropout: cuDNN's dropout kernel only where a GPU trains with attention
    dropout in half precision (else as "auto"; off GPU XLA's keyed dropout); every attention layer
    of the trunk its own static seed (cuDNN calls with one seed share a mask); no remat."""
    import jax.numpy as jnp
    from flax import nnx

    from uva_jax.config import uva_config_from_dict
    from uva_jax.models.layers import Attention, attention_kernel, lowering_for
    from uva_jax.models.trunk import Trunk

    with lowering_for("gpu"):
        assert attention_kernel("cudnn_dropout", jnp.bfloat16, True) == "cudnn_dropout"
        assert attention_kernel("cudnn_dropout", jnp.bfloat16, False) == "cudnn"  # eval: as "auto"
        assert attention_kernel("cudnn_dropout", jnp.float32, True) == "xla_dropout"
    with lowering_for("cpu"):
        assert attention_kernel("cudnn_dropout", jnp.bfloat16, True) == "xla_dropout"
    cfg = uva_config_from_dict(
        {"trunk": {"attention": "cudnn_dropout", "width": 32, "encoder_depth": 2, "decoder_depth": 3, "num_heads": 2}}
    )
    trunk = Trunk(cfg, rngs=nnx.Rngs(0))
    seeds = [m.seed for _, m in nnx.iter_graph(trunk) if isinstance(m, Attention)]
    assert len(seeds) == 5 and len(set(seeds)) == 5
    with pytest.raises(ValueError, match="remat"):
        uva_config_from_dict({"trunk": {"attention": "cudnn_dropout", "remat": True}})


def test_dropout_rng_option():
    """trunk.dropout_rng=rbg / hash: training forward draws other (but deterministic) dropout masks;
    eval (no key) is unchanged; an unknown value is a clear config error."""
    import dataclasses

    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from uva_jax.config import uva_config_from_dict
    from uva_jax.configs_io import load_config, model_config
    from uva_jax.models.trunk import Trunk, TrunkInputs

    cfg = model_config(load_config("configs/uva_pusht.py:tiny"))
    t_a = Trunk(cfg, rngs=nnx.Rngs(0))
    n, s = cfg.n_future, cfg.tokens_per_frame
    r = np.random.default_rng(0)
    c = cfg.vae.z_channels
    inp = TrunkInputs(
        future=jnp.asarray(r.normal(size=(2, n, s, c)), jnp.float32),
        history=jnp.asarray(r.normal(size=(2, cfg.n_history, s, c)), jnp.float32),
        future_keep=True,
        history_real=True,
        actions=jnp.asarray(r.normal(size=(2, cfg.n_actions, cfg.act_dim)), jnp.float32),
        actions_real=True,
    )
    k = jax.random.key(1)
    za = t_a(inp, k)
    for impl in ("rbg", "hash"):
        other = dataclasses.replace(cfg, trunk=dataclasses.replace(cfg.trunk, dropout_rng=impl))
        t_b = Trunk(other, rngs=nnx.Rngs(0))
        np.testing.assert_array_equal(np.asarray(t_a(inp)), np.asarray(t_b(inp)))  # eval: same
        zb, zb2 = t_b(inp, k), t_b(inp, k)
        np.testing.assert_array_equal(np.asarray(zb), np.asarray(zb2))  # deterministic per key
        assert not np.allclose(np.asarray(za), np.asarray(zb))  # other masks
    with pytest.raises(ValueError, match="trunk.dropout_rng"):
        uva_config_from_dict({"trunk": {"dropout_rng": "philox"}})


def test_model_flops_closed_form():
    """training.metrics.model_flops: 3 x (2 * matmul params per token/row + attention) per sample."""
    import numpy as np

    from uva_jax.configs_io import load_config, model_config
    from uva_jax.models.uva import UVA
    from uva_jax.training.metrics import model_flops

    cfg = model_config(load_config("configs/uva_pusht.py:paper"))
    m = UVA(cfg)
    p = m.abstract_params()
    trunk_k = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(p["trunk"]) if x.ndim == 2)
    assert 170e6 < trunk_k < 175e6  # 24 MAR-B blocks (7.08 M each) + projections
    s, d = 1024, 768
    per_sample = 3 * (2 * trunk_k * s + 4 * s * s * d * 24)
    f = model_flops(m, 32)
    assert f == 2 * model_flops(m, 16)
    assert 32 * per_sample < f < 32 * per_sample * 1.2  # the heads add ~15 %
    assert abs(f / 1e12 - 48.45) < 0.05


def test_roofline_floor_by_card():
    """training.metrics.roofline_ms: the slower of the FLOP and HBM bounds, per device kind."""
    from uva_jax.training.metrics import peak_flops, peak_hbm_bandwidth, roofline_ms

    assert peak_flops("NVIDIA H100 80GB HBM3") == 989e12 and peak_hbm_bandwidth("NVIDIA H200") == 4.8e12
    assert roofline_ms(989e9, 0.0, "NVIDIA H100 80GB HBM3") == pytest.approx(1.0)  # compute bound
    assert roofline_ms(1e9, 3.35e9, "H100") == pytest.approx(1.0)  # memory bound
    assert roofline_ms(1e9, 4.8e9, "NVIDIA H200") == pytest.approx(1.0)
    assert roofline_ms(1.0, 1.0, "cpu") is None and peak_flops("cpu") is None


def test_task_configs_follow_the_official_task_yamls():
    """LIBERO-10 / ToolHang / UMI: the official per-task data settings, the two-stage switch, and
    unknown config args refused (they were silently ignored)."""
    from uva_jax.training.inputs import augment_config

    lib = load_config("configs/uva_libero10.py")
    aug = augment_config(lib.data)
    assert aug.crop == 0 and aug.blur_p == 0 and aug.color_jitter == (0.2, 0.2, 0.2, 0.05)  # ColorJitter only
    assert tuple(lib.data.action_norm_dims) == (0, 1, 2)  # position only, rot6d / gripper identity
    th = load_config("configs/uva_toolhang.py")
    assert augment_config(th.data) is None and tuple(th.data.action_norm_dims) == (0, 1, 2)  # data_aug: false
    umi = load_config("configs/uva_umi.py")
    aug = augment_config(umi.data)
    assert (aug.crop, aug.crop_p, aug.color_jitter, aug.color_jitter_p) == (208, 0.5, (0.3, 0.4, 0.5, 0.08), 0.8)
    assert tuple(umi.data.action_norm_dims) == ()  # normalizer_type: none
    assert load_config("configs/uva_pusht.py:paper").data.action_norm_dims is None  # all dims
    for name in ("uva_libero10", "uva_toolhang", "uva_umi"):
        s1 = model_config(load_config(f"configs/{name}.py:tiny,stage=1"))
        assert s1.modes == ("video",) and not s1.predict_action
        with pytest.raises(ValueError, match="unknown key"):
            load_config(f"configs/{name}.py:tiny,history=8")
    for bad in ("configs/dp_pusht.py:paper,stage=1", "configs/uva_pusht.py:tiny,histroy=4", "configs/vae_pusht.py:x=1"):
        with pytest.raises(ValueError, match="unknown key"):
            load_config(bad)
    # "None" on the command line resets a field (all action dims normalised again)
    assert load_config("configs/uva_libero10.py", ["--config.data.action_norm_dims=None"]).data.action_norm_dims is None
    s1 = model_config(load_config("configs/uva_umi.py:tiny,stage=1"))  # official stage 1: no proprio
    assert s1.proprio_dim == 0 and s1.proprio_pred_dim == 0
    assert model_config(load_config("configs/uva_umi.py:tiny,stage=2")).proprio_dim == 16


def test_action_normaliser_on_some_dims_only():
    """The official robomimic / LIBERO absolute-action normaliser: position min-max to [-1, 1],
    the other dims unchanged; () = identity (UMI)."""
    from uva_jax.training.inputs import normalizers_from_stats

    lo, hi = np.array([0.0, -1.0, 2.0, -1.0, 0.5]), np.array([2.0, 1.0, 6.0, 1.0, 0.5])
    stats = {"actions": {"min": lo.tolist(), "max": hi.tolist()}}
    x = np.array([[1.0, 0.0, 6.0, 0.3, 0.5]], np.float32)
    full = normalizers_from_stats(stats)["action"]
    pos = normalizers_from_stats(stats, (0, 1, 2))["action"]
    none = normalizers_from_stats(stats, ())["action"]
    np.testing.assert_allclose(pos.normalize(x), [[0.0, 0.0, 1.0, 0.3, 0.5]], atol=1e-6)
    np.testing.assert_allclose(pos.normalize(x)[:, :3], full.normalize(x)[:, :3])
    np.testing.assert_array_equal(none.normalize(x), x)
    np.testing.assert_allclose(pos.unnormalize(pos.normalize(x)), x, atol=1e-6)
    with pytest.raises(ValueError, match="action_norm_dims"):
        normalizers_from_stats(stats, (0, 7))


def test_color_jitter_probability():
    from uva_jax.data.transforms import AugmentConfig, augment_clip

    clip = np.random.default_rng(0).integers(0, 256, (2, 8, 8, 3), dtype=np.uint8)
    base = dict(crop=0, blur_p=0.0, color_jitter=(0.4, 0.4, 0.4, 0.1))
    never = [augment_clip(clip, np.random.default_rng(s), AugmentConfig(**base, color_jitter_p=0.0)) for s in range(8)]
    assert all(np.array_equal(c, clip) for c in never)
    some = [augment_clip(clip, np.random.default_rng(s), AugmentConfig(**base, color_jitter_p=0.5)) for s in range(40)]
    changed = sum(not np.array_equal(c, clip) for c in some)
    assert 8 < changed < 32, changed
    always = AugmentConfig(**base)  # p = 1: the stream of a config without p is unchanged
    np.testing.assert_array_equal(
        augment_clip(clip, np.random.default_rng(3), always),
        augment_clip(clip, np.random.default_rng(3), AugmentConfig(**base, color_jitter_p=1.0)),
    )


def test_resume_refuses_other_data_settings():
    """A checkpoint trained on other normalisers / episode subset / augmentation does not resume
    silently under the current config; one from before the new keys existed resumes."""
    from uva_jax.training.trainer import check_resume_data

    norms = {"action": {"scale": [1.0, 2.0], "offset": [0.0, -1.0], "input_min": [0, 0], "input_max": [2, 1]}}
    aug = {"enabled": True, "crop": 91, "crop_p": 0.5, "blur_kernel": 5, "blur_sigma": [0.1, 2.0], "blur_p": 0.5}
    old = {"normalizers": norms, "config": {"data": {"augment": aug}}}  # before max_train_episodes etc.
    new_aug = dict(aug, color_jitter=[0.0, 0.0, 0.0, 0.0], color_jitter_p=1.0)
    data = {"augment": new_aug, "max_train_episodes": 0, "train_subset_seed": 42}
    cur = {"normalizers": norms, "config": {"data": data}}
    check_resume_data(old, cur)  # same training data: fine
    check_resume_data({}, cur)  # no meta: nothing to compare
    with pytest.raises(ValueError, match="max_train_episodes: 0 -> 90"):
        check_resume_data(old, {**cur, "config": {"data": {**cur["config"]["data"], "max_train_episodes": 90}}})
    with pytest.raises(ValueError, match="augment.crop"):
        check_resume_data(old, {**cur, "config": {"data": {**cur["config"]["data"], "augment": dict(new_aug, crop=0)}}})
    other = {"action": dict(norms["action"], scale=[1.0, 1.0])}
    with pytest.raises(ValueError, match="normalizers"):
        check_resume_data(old, {**cur, "normalizers": other})
