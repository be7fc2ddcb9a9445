"""Optional streams (text, proprioception + its head, history actions) and dropout semantics."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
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
