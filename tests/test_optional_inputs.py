"""Optional streams (text, proprioception + its head, history actions) and dropout semantics."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ROOT, make_batch, tiny_model_config

from uva_jax.configs_io import load_config, model_config
from uva_jax.models.trunk import TrunkInputs
from uva_jax.models.uva import UVA


def test_umi_tiny_trains_with_proprio_text_and_proprio_head():
    cfg = model_config(load_config(str(ROOT / "configs/uva_umi.py:tiny")))
    model = UVA(cfg)
    params = model.init(jax.random.key(0))
    batch = make_batch(cfg, jax.random.key(1), frames=False)
    loss, m = jax.jit(model.compute_loss)(params, batch, jax.random.key(2))
    assert int(m["mode"]) in (0, 4)  # policy or policy_planner only
    assert float(m["proprio_loss"]) > 0
    np.testing.assert_allclose(loss, m["video_loss"] + m["action_loss"] + m["proprio_loss"], rtol=1e-5)
    f = jax.jit(functools.partial(model.features, mode="policy"))
    z1 = f(params, batch, jax.random.key(3))
    z2 = f(params, dict(batch, proprio=batch["proprio"] + 1.0), jax.random.key(3))
    z3 = f(params, dict(batch, text=batch["text"] + 1.0), jax.random.key(3))
    assert float(jnp.abs(z1 - z2).max()) > 1e-6 and float(jnp.abs(z1 - z3).max()) > 1e-6
    a = jax.jit(functools.partial(model.sample_actions, num_steps=4))(params, batch, jax.random.key(4))
    assert a.shape == (2, cfg.n_actions, 10)


def test_history_actions_are_an_input_and_dropped_in_training():
    cfg = tiny_model_config(use_history_action=True, n_history_actions=4)
    model = UVA(cfg)
    params = model.init(jax.random.key(0))
    batch = make_batch(cfg, jax.random.key(1), frames=False)
    batch["history_actions"] = jax.random.uniform(jax.random.key(2), (2, 4, cfg.act_dim), minval=-1, maxval=1)
    assert params["trunk"]["proj_cond_x_layer"]["kernel"].shape[0] == 4 * cfg.trunk.width
    f = jax.jit(functools.partial(model.features, mode="policy"))
    z1 = f(params, batch, jax.random.key(3))
    z2 = f(params, dict(batch, history_actions=-batch["history_actions"]), jax.random.key(3))
    assert float(jnp.abs(z1 - z2).max()) > 1e-6
    loss, _ = jax.jit(model.compute_loss)(params, batch, jax.random.key(4))
    assert np.isfinite(float(loss))


def test_dropout_only_with_a_training_key():
    cfg = tiny_model_config()
    model = UVA(cfg)
    params = model.init(jax.random.key(0))
    net = model._net(params)
    g = cfg.grid
    k = jax.random.split(jax.random.key(1), 2)
    inp = TrunkInputs(
        future=jax.random.normal(k[0], (2, cfg.n_future, g * g, cfg.token_dim)),
        history=jax.random.normal(k[1], (2, cfg.n_history, g * g, cfg.token_dim)),
        future_keep=True,
    )
    eval1, eval2 = net.trunk(inp), net.trunk(inp)
    np.testing.assert_array_equal(eval1, eval2)  # no attention dropout at eval (unlike timm 0.9.7)
    train1, train2 = net.trunk(inp, jax.random.key(5)), net.trunk(inp, jax.random.key(6))
    assert float(jnp.abs(train1 - eval1).max()) > 1e-4 and float(jnp.abs(train1 - train2).max()) > 1e-4


def test_libero_windows_carry_the_instructions_text_features(tmp_path):
    """A language-conditioned config trains from a dataset + a feature file: every window gets the
    feature of its episode's instruction; missing settings / instructions are clear errors."""
    import pytest

    from data_pipelines.writer import write_dataset
    from uva_jax.data.episodes import DataError
    from uva_jax.data.loader import WindowSource
    from uva_jax.data.storage import open_dataset
    from uva_jax.training.inputs import build_inputs, device_batch

    rng = np.random.default_rng(0)
    langs = ["turn on the stove", "open the drawer"]
    eps = [
        {
            "frames": rng.integers(0, 256, (20, 32, 32, 3), dtype=np.uint8),
            "actions": rng.uniform(-1, 1, (20, 10)).astype(np.float32),
            "language": langs[i % 2],
            "episode_id": f"ep{i}",
        }
        for i in range(6)
    ]
    write_dataset(eps, tmp_path / "d", metadata={"task": "libero10"}, val_ratio=0.2)
    cfg = load_config(str(ROOT / "configs/uva_libero10.py:tiny"))
    cfg.data.update(horizon=8, pad_before=1, pad_after=1, frame_stride=2, frame_offset=1, n_obs_steps=4)
    cfg.data.path = str(tmp_path / "d")
    m = model_config(cfg)
    with pytest.raises(DataError, match="data.text_features"):
        build_inputs(cfg, m, global_batch=4, seed=0)
    feats = {s: rng.normal(size=m.text_dim).astype(np.float32) for s in langs}
    np.savez(tmp_path / "clip.npz", **feats)
    cfg.data.text_features = str(tmp_path / "clip.npz")
    inputs = build_inputs(cfg, m, global_batch=4, seed=0)
    batch, host = device_batch(next(iter(inputs.loader)))
    train = open_dataset(tmp_path / "d", "train")
    assert batch["text"].shape == (4, m.text_dim)
    for t, e in zip(batch["text"], host["episode_index"], strict=True):
        np.testing.assert_array_equal(t, feats[train[int(e)]["language"]])
    val = inputs.val_sources[0]
    np.testing.assert_array_equal(val[0]["text"], feats[val.episodes[int(val.index[0][0])]["language"]])
    model = UVA(m)
    loss, _ = jax.jit(model.compute_loss)(model.init(jax.random.key(0)), batch, jax.random.key(1))
    assert np.isfinite(float(loss))
    src = WindowSource(train, inputs.spec, {}, act_dim=10, text_features={langs[0]: feats[langs[0]]})
    other = next(i for i in range(len(src)) if train[int(src.index[i][0])]["language"] == langs[1])
    with pytest.raises(DataError, match="no text feature for instruction 'open the drawer'"):
        src[other]
    np.savez(tmp_path / "bad.npz", **{langs[0]: np.zeros(3, np.float32)})
    cfg.data.text_features = str(tmp_path / "bad.npz")
    with pytest.raises(DataError, match=r"expected \(16,\)"):
        build_inputs(cfg, m, global_batch=4, seed=0)


def test_umi_training_from_a_dataset_says_what_is_missing(tmp_path):
    import pytest

    from uva_jax.training.inputs import build_inputs

    cfg = load_config(str(ROOT / "configs/uva_umi.py:tiny"))
    cfg.data.path = str(tmp_path / "nowhere")
    with pytest.raises(NotImplementedError, match="proprio_target"):
        build_inputs(cfg, model_config(cfg), global_batch=2, seed=0)


def test_agent_pos_is_an_input_of_real_histories_only():
    """``model.agent_pos_dim``: the history frames' agent positions, one channel-wise stream; hidden
    (the history's fake latent) where the history is (inverse dynamics)."""
    cfg = tiny_model_config(agent_pos_dim=2)
    model = UVA(cfg)
    params = model.init(jax.random.key(0))
    assert params["trunk"]["proj_cond_x_layer"]["kernel"].shape[0] == 4 * cfg.trunk.width
    batch = make_batch(cfg, jax.random.key(1), frames=False)
    batch["agent_pos"] = jax.random.uniform(jax.random.key(2), (2, cfg.n_history, 2), minval=-1, maxval=1)
    moved = dict(batch, agent_pos=-batch["agent_pos"])
    for mode, sees in (("policy", True), ("video", True), ("inverse_dynamics", False)):
        f = jax.jit(functools.partial(model.features, mode=mode))
        diff = float(jnp.abs(f(params, batch, jax.random.key(3)) - f(params, moved, jax.random.key(3))).max())
        assert (diff > 1e-6) == sees, (mode, diff)
    loss, _ = jax.jit(model.compute_loss)(params, batch, jax.random.key(4))
    assert np.isfinite(float(loss))
    # inverse dynamics reads the future frames only; the policy must be given the positions
    obs = {"history_moments": batch["history_moments"]}
    fut = jax.random.uniform(jax.random.key(5), (2, cfg.n_future, cfg.image_size, cfg.image_size, 3))
    assert model.infer_actions_from_video(params, fut, jax.random.key(6), num_steps=2).shape == (2, cfg.n_actions, 2)
    with pytest.raises(ValueError, match="agent_pos"):
        model.sample_actions(params, obs, jax.random.key(6), num_steps=2)


def test_policy_normalises_agent_pos_and_picks_the_history_rows():
    from conftest import perturb_heads

    from uva_jax.data.transforms import MinMaxNormalizer
    from uva_jax.serving.policy import Policy

    cfg = tiny_model_config(agent_pos_dim=2)
    model = UVA(cfg)
    params = perturb_heads(model.init(jax.random.key(0)), jax.random.key(1))
    norm = MinMaxNormalizer.from_min_max([0.0, 0.0], [512.0, 512.0])
    with pytest.raises(ValueError, match="agent_pos"):
        Policy(model, params, {"action": norm.to_dict()}, n_obs_steps=4, frame_stride=2, frame_offset=1)
    pol = Policy(
        model, params, {"action": norm.to_dict(), "agent_pos": norm.to_dict()}, n_obs_steps=4, frame_stride=2,
        frame_offset=1,
    )  # fmt: skip
    px = np.random.default_rng(0).integers(0, 256, (2, 4, 32, 32, 3), dtype=np.uint8)
    pos = np.random.default_rng(1).uniform(0, 512, (2, 4, 2)).astype(np.float32)
    a = pol.infer({"pixels": px, "agent_pos": pos}, key=3)["actions"]
    # the same as the model on the normalised positions of history frames {1, 3}
    sample = jax.jit(lambda p, o, k: model.sample_actions(p, o, k))
    ref = sample(
        params, {"history_frames": px[:, [1, 3]], "agent_pos": norm.normalize(pos[:, [1, 3]])}, jax.random.key(3)
    )
    np.testing.assert_allclose(norm.normalize(a), np.asarray(ref), atol=1e-5)
    # rows already picked give the same; other rows do not matter; the positions do
    b = pol.infer({"pixels": px, "agent_pos": pos[:, [1, 3]]}, key=3)["actions"]
    np.testing.assert_allclose(a, b, atol=1e-3)
    other = pos.copy()
    other[:, [0, 2]] = 0.0
    np.testing.assert_allclose(a, pol.infer({"pixels": px, "agent_pos": other}, key=3)["actions"], atol=1e-3)
    assert np.abs(a - pol.infer({"pixels": px, "agent_pos": 512.0 - pos}, key=3)["actions"]).max() > 1e-2
    with pytest.raises(ValueError, match="agent_pos"):
        pol.infer({"pixels": px}, key=3)
    assert pol.metadata["inputs"]["agent_pos"]["shape"] == ["B", 2, 2]
