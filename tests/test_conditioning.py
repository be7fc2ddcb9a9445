"""The conditioning diagnostics (``training.diagnostics``): the policy loss with a shuffled history
is the same for a model that cannot see its history and clearly higher for one that learnt to use
it; ``shuffle_history`` moves observations only."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import make_batch, perturb_heads, tiny_model_config

from uva_jax.models.uva import UVA
from uva_jax.training import diagnostics


def test_shuffle_history_moves_observations_only():
    b = {
        "history_frames": np.arange(4)[:, None] * np.ones((4, 3)),
        "proprio": np.arange(4.0)[:, None],
        "future_frames": np.arange(4)[:, None] * np.ones((4, 3)),
        "actions": np.arange(4.0)[:, None],
    }
    s = diagnostics.shuffle_history(b)
    np.testing.assert_array_equal(s["history_frames"][:, 0], [3, 0, 1, 2])
    np.testing.assert_array_equal(s["proprio"][:, 0], [3, 0, 1, 2])
    np.testing.assert_array_equal(s["future_frames"], b["future_frames"])  # targets stay
    np.testing.assert_array_equal(s["actions"], b["actions"])
    with pytest.raises(ValueError, match=">= 2 windows"):
        diagnostics.shuffle_history({k: v[:1] for k, v in b.items()})


def _cut_history(params):
    """The trunk's projection of the history tokens zeroed: the model cannot see its history."""
    p = jax.tree.map(lambda x: x, params)
    p["trunk"]["z_proj_cond"] = jax.tree.map(jnp.zeros_like, p["trunk"]["z_proj_cond"])
    return p


def test_gap_is_zero_for_a_model_that_cannot_see_its_history():
    cfg = tiny_model_config()
    m = UVA(cfg)
    params = perturb_heads(m.init(jax.random.key(0)), jax.random.key(1), scale=0.3)
    batch = make_batch(cfg, jax.random.key(2), batch=4, frames=False)
    blind = diagnostics.conditioning_gap(m, _cut_history(params), [batch, batch])
    assert abs(blind["gap"]) < 1e-6 * max(1.0, blind["true"])
    seeing = diagnostics.conditioning_gap(m, params, [batch, batch])
    assert abs(seeing["gap"]) > 1e-4  # random weights already depend on the history


def test_gap_opens_when_the_model_learns_from_its_history():
    """Synthetic windows whose actions are +0.8 or -0.8 as the history latents are bright or dark:
    a tiny UVA trained in policy mode must use its history, and the diagnostic must show it."""
    cfg = tiny_model_config()
    m = UVA(cfg)
    g, z = cfg.vae.latent_size, cfg.vae.z_channels
    sign = np.array([1.0, -1.0] * 8, np.float32)  # 16 windows

    def moments(t: int) -> np.ndarray:
        mean = sign[:, None, None, None, None] * np.ones((16, t, g, g, z), np.float32) * 3.0
        return np.concatenate([mean, np.full_like(mean, -6.0)], -1)

    batch = {
        "history_moments": moments(cfg.n_history),
        "future_moments": moments(cfg.n_future),
        "actions": np.broadcast_to(0.8 * sign[:, None, None], (16, cfg.n_actions, cfg.act_dim)).copy(),
    }
    params = m.init(jax.random.key(0))
    tx = optax.adam(2e-3)
    opt = tx.init(params)

    @jax.jit
    def step(p, o, k):
        loss, grads = jax.value_and_grad(lambda q: m.compute_loss(q, batch, k, mode="policy")[0])(p)
        grads["vae"] = jax.tree.map(jnp.zeros_like, grads["vae"])  # frozen
        u, o = tx.update(grads, o, p)
        return optax.apply_updates(p, u), o, loss

    before = diagnostics.conditioning_gap(m, params, [batch] * 4)
    for i in range(150):
        params, opt, _ = step(params, opt, jax.random.key(100 + i))
    after = diagnostics.conditioning_gap(m, params, [batch] * 4)
    # at the official init the heads ignore Z (zero adaLN): no gap; trained, the wrong history costs
    assert abs(before["gap"]) < 0.01, before
    assert after["gap"] > 0.1 and after["shuffled"] > 1.5 * after["true"], after
    spread = diagnostics.aggregator_spread(m, params, batch)
    assert spread["aggregator"] > 0.05, spread


def _kill_conv(m, params, batch):
    """The aggregator's conv_0 biases set 0.5 below each unit's turn-on point on
    ``batch``: every ReLU unit off for these windows, while a smooth activation still varies."""
    p = jax.tree.map(lambda x: x, params)
    conv = p["action_head"]["agg"]["conv_0"]
    conv["bias"] = jnp.zeros_like(conv["bias"])
    cfg = m.config
    z = m.features(p, batch, jax.random.key(0), mode="policy", mask=jnp.ones((4, cfg.tokens_per_frame), bool))
    agg = m._net(p).action_head.agg
    pre = agg.conv_0(z.reshape(4 * cfg.n_future, cfg.grid, cfg.grid, -1)).max(axis=(0, 1, 2))
    conv["bias"] = -pre - 0.5
    return p


def test_a_dead_relu_aggregator_is_reported_and_cuts_the_action_path():
    """A ``conv_0`` whose ReLUs are all off (as in a GPU-trained ``small`` UVA-action) passes a
    constant condition: the diagnostic reports 0 units alive, the shuffled-history gap is 0 and no
    action-loss gradient reaches the trunk. GELU (``action_agg_act``) on the same weights is not dead."""
    cfg = tiny_model_config()
    m = UVA(cfg)
    params = perturb_heads(m.init(jax.random.key(0)), jax.random.key(1), scale=0.3)
    batch = make_batch(cfg, jax.random.key(2), batch=4, frames=False)
    assert diagnostics.aggregator_alive(m, params, [batch]) > 0.5
    dead = _kill_conv(m, params, batch)
    assert diagnostics.aggregator_alive(m, dead, [batch]) == 0.0
    assert diagnostics.aggregator_spread(m, dead, batch)["aggregator"] == 0.0
    gap = diagnostics.conditioning_gap(m, dead, [batch, batch])
    assert abs(gap["gap"]) < 1e-6 * max(1.0, gap["true"]), gap
    grads = jax.grad(lambda p: m.compute_loss(p, batch, jax.random.key(3), mode="policy", train=False)[0])(dead)
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(grads["trunk"]))

    mg = UVA(dataclasses.replace(cfg, action_agg_act="gelu"))
    assert diagnostics.aggregator_spread(mg, dead, batch)["aggregator"] > 0.0  # GELU(x) != const for x << 0
    g = jax.grad(lambda p: mg.compute_loss(p, batch, jax.random.key(3), mode="policy", train=False)[0])(dead)
    assert max(float(jnp.abs(x).max()) for x in jax.tree.leaves(g["trunk"])) > 0.0
    with pytest.raises(ValueError, match="action_agg_act"):
        dataclasses.replace(cfg, action_agg_act="tanh").validate()


def test_he_aggregator_init_lets_the_condition_vary_across_windows():
    """The official (PyTorch default) aggregator init passes almost none of Z's variation across
    windows to the action condition; ``action_agg_init=he`` passes it (docs/FIDELITY.md
    "Aggregator init"). Same shapes, so the same parameter tree."""
    spread, shapes = {}, {}
    for init in ("torch", "he"):
        cfg = tiny_model_config(action_agg_init=init)
        model = UVA(cfg)
        params = model.init(jax.random.key(0))
        batch = make_batch(cfg, jax.random.key(1), batch=16, frames=False)
        s = diagnostics.aggregator_spread(model, params, batch)
        assert s["z"] > 0.5  # the trunk's output varies across windows either way
        spread[init] = s["aggregator"]
        shapes[init] = jax.tree.map(jnp.shape, params["action_head"])
        agg = params["action_head"]["agg"]
        biases = [agg[n]["bias"] for n in ("conv_0", "fc_0", "fc_2", "interpolate", "refine_0", "refine_2")]
        assert all(float(jnp.abs(b).max()) == 0.0 for b in biases) == (init == "he")
    assert spread["torch"] < 0.1 < 0.3 < spread["he"], spread
    assert shapes["torch"] == shapes["he"]
    with pytest.raises(ValueError, match="action_agg_init"):
        tiny_model_config(action_agg_init="xavier")
