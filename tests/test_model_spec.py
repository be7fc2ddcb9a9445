"""Typed model inputs (``uva_jax.models.spec``): shapes come from the config, the fakes are valid
inputs, and the model refuses an unknown key or a wrong shape, naming it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uva_jax.configs_io import load_config, model_config
from uva_jax.models.spec import InputSpecError, batch_spec, check_inputs, fake_batch, fake_obs, inputs_spec


def _cfg(spec: str):
    return model_config(load_config(spec))


@pytest.mark.parametrize(
    "spec", ["uva_pusht:paper", "uva_pusht:tiny", "uva_libero10:tiny", "uva_umi:tiny", "dp_pusht:tiny"]
)
def test_fakes_follow_the_config(spec):
    cfg = _cfg(spec)
    b, o = fake_batch(cfg, batch_size=3, seed=1), fake_obs(cfg, batch_size=3, seed=1)
    check_inputs(cfg, b, "batch")
    check_inputs(cfg, o, "obs")
    assert b["history_frames"].shape == (3, cfg.n_history, cfg.image_size, cfg.image_size, 3)
    assert b["history_frames"].dtype == np.uint8
    assert b["actions"].shape == (3, cfg.n_actions, cfg.act_dim) and np.abs(b["actions"]).max() <= 1
    assert set(o) <= set(b) and "actions" not in o
    assert ("text" in b) == bool(getattr(cfg, "text_dim", 0))
    assert ("proprio" in b) == bool(getattr(cfg, "proprio_dim", 0))
    assert ("agent_pos" in b) == (getattr(cfg, "name", "uva") == "dp_cnn")  # only DP-C reads it
    np.testing.assert_array_equal(fake_batch(cfg, 3, seed=1)["history_frames"], b["history_frames"])
    sds = inputs_spec(cfg, 3)
    assert {k: (v.shape, v.dtype) for k, v in sds.items()} == {k: (v.shape, v.dtype) for k, v in b.items()}


def test_paper_shapes_by_name():
    spec = batch_spec(_cfg("uva_pusht:paper"))
    assert spec["actions"].shape == ("B", 16, 2)
    assert spec["history_frames"].shape == ("B", 4, "H", "W", 3)
    assert spec["history_moments"].shape == ("B", 4, 16, 16, 32)
    assert not spec["agent_pos"].used


def test_check_names_the_key_and_the_shape():
    cfg = _cfg("uva_pusht:tiny")
    b = fake_batch(cfg)
    with pytest.raises(InputSpecError, match=r"batch key 'action' .*did you mean 'actions'\?"):
        check_inputs(cfg, {**b, "action": b.pop("actions")})
    b = fake_batch(cfg)
    with pytest.raises(
        InputSpecError, match=r"batch\['actions'\]: expected shape \(B, 4, 2\) = \(2, 4, 2\), got \(2, 3, 2\)"
    ):
        check_inputs(cfg, {**b, "actions": b["actions"][:, :3]})
    with pytest.raises(InputSpecError, match=r"batch\['future_frames'\].*B must be the same"):
        check_inputs(cfg, {**b, "future_frames": b["future_frames"][:1]})
    with pytest.raises(InputSpecError, match=r"future_frames.*= \(2, 2, 32, 32, 3\), got \(2, 2, 16, 32, 3\)"):
        check_inputs(cfg, {**b, "future_frames": b["future_frames"][:, :, :16]})  # H differs from history
    with pytest.raises(InputSpecError, match=r"'has_actions'\]: expected bool"):
        check_inputs(cfg, {**b, "has_actions": np.ones(2, np.float32)})
    with pytest.raises(InputSpecError, match=r"'text' .*model.text_dim > 0"):
        check_inputs(cfg, {**b, "text": np.zeros((2, 16), np.float32)}, "obs")
    check_inputs(cfg, {**b, "history_frames": b["history_frames"].astype(jnp.bfloat16)})  # any float dtype


def test_model_functions_refuse_bad_inputs_by_name():
    from uva_jax.models.uva import UVA

    cfg = _cfg("uva_pusht:tiny")
    model = UVA(cfg)
    params = model.abstract_params()
    key = jax.random.key(0)
    b, o = fake_batch(cfg), fake_obs(cfg)
    with pytest.raises(InputSpecError, match="'history_frame'.*did you mean 'history_frames'"):
        jax.eval_shape(lambda p, x: model.compute_loss(p, x, key), params, {**b, "history_frame": b["history_frames"]})
    bad = {"history_frames": o["history_frames"][:, :1]}
    with pytest.raises(InputSpecError, match=r"observation\['history_frames'\]: expected shape \(B, 2, H, W, 3\)"):
        jax.eval_shape(lambda p, x: model.sample_actions(p, x, key), params, bad)
    with pytest.raises(InputSpecError, match=r"'actions'\]: expected shape \(B, 4, 2\)"):
        jax.eval_shape(lambda p, x: model.generate_video(p, x, key, actions=jnp.zeros((2, 3, 2))), params, o)
    with pytest.raises(InputSpecError, match="future_frames"):
        jax.eval_shape(lambda p, f: model.infer_actions_from_video(p, f, key), params, b["future_frames"][:, :1])
    out = jax.eval_shape(lambda p, x: model.sample_actions(p, x, key), params, o)  # the fakes pass
    assert out.shape == (2, cfg.n_actions, cfg.act_dim)
