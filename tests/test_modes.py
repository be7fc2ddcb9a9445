"""Task-mode semantics as invariances of the joint latent Z and of the gradients."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_batch, tiny_model_config

from uva_jax.config import TASK_MODES
from uva_jax.models.uva import UVA
from uva_jax.utils.params import flatten


@pytest.fixture(scope="module")
def setup():
    cfg = tiny_model_config()
    model = UVA(cfg)
    params = model.init(jax.random.key(0))
    batch = make_batch(cfg, jax.random.key(1), batch=2, frames=False)
    other = make_batch(cfg, jax.random.key(2), batch=2, frames=False)
    return model, params, batch, other


@functools.cache
def _features(model, mode):
    return jax.jit(functools.partial(model.features, mode=mode))


def _z(setup, mode, **replace):
    model, params, batch, other = setup
    b = dict(batch)
    for k in replace:
        b[k] = other[k]
    s = model.config.tokens_per_frame
    half = jnp.tile(jnp.arange(s) % 2 == 0, (2, 1))  # half of the positions masked
    return np.asarray(_features(model, mode)(params, b, jax.random.key(7), mask=half))


def _changed(a, b):
    return float(np.abs(a - b).max()) > 1e-6


@pytest.mark.parametrize("mode", TASK_MODES)
def test_input_dependence_per_mode(setup, mode):
    z = _z(setup, mode)
    # future frames: ignored only by the policy (future fully fake)
    assert _changed(z, _z(setup, mode, future_moments=True)) == (mode != "policy")
    # history frames: ignored only by inverse dynamics (history fake)
    assert _changed(z, _z(setup, mode, history_moments=True)) == (mode != "inverse_dynamics")
    # actions: an input only in forward dynamics
    assert _changed(z, _z(setup, mode, actions=True)) == (mode == "forward_dynamics")


def test_masked_modes_hide_masked_future_tokens(setup):
    model, params, batch, _ = setup
    # With every future token masked the video mode sees no future at all (it equals policy inputs).
    cfg = model.config
    g, z = cfg.vae.latent_size, cfg.vae.z_channels
    lv = jnp.full((2, cfg.n_future, g, g, z), -30.0)
    b1 = dict(batch, future_moments=jnp.concatenate([jnp.zeros((2, cfg.n_future, g, g, z)), lv], -1))
    b2 = dict(batch, future_moments=jnp.concatenate([jnp.ones((2, cfg.n_future, g, g, z)), lv], -1))
    m = UVA(tiny_model_config(mask_ratio_min=1.0))
    f = jax.jit(functools.partial(m.features, mode="video"))
    np.testing.assert_allclose(f(params, b1, jax.random.key(3)), f(params, b2, jax.random.key(3)), atol=1e-6)
    np.testing.assert_allclose(
        f(params, b1, jax.random.key(3)),
        jax.jit(functools.partial(m.features, mode="policy"))(params, b1, jax.random.key(3)),
        atol=1e-5,
    )


def _grad_norms(model, params, batch, mode):
    g = jax.jit(jax.grad(lambda p: model.compute_loss(p, batch, jax.random.key(5), mode=mode)[0]))(params)
    out = {}
    for path, leaf in flatten(g):
        top = path.split(".")[0]
        out[top] = out.get(top, 0.0) + float(jnp.sum(leaf.astype(jnp.float32) ** 2))
    return out


@pytest.mark.parametrize("mode", TASK_MODES)
def test_gradients_reach_heads_only_with_their_loss(setup, mode):
    model, params, batch, _ = setup
    norms = _grad_norms(model, params, batch, mode)
    has_action_loss = mode in ("policy", "inverse_dynamics", "policy_planner")
    has_video_loss = mode in ("video", "forward_dynamics", "policy_planner")
    assert (norms["action_head"] > 0) == has_action_loss
    assert (norms["video_head"] > 0) == has_video_loss
    assert norms["vae"] == 0.0  # the VAE is frozen


def test_losses_are_reported_per_mode(setup):
    model, params, batch, _ = setup
    for mode in TASK_MODES:
        loss, m = model.compute_loss(params, batch, jax.random.key(1), mode=mode)
        assert np.isfinite(float(loss))
        np.testing.assert_allclose(loss, m["video_loss"] + m["action_loss"], rtol=1e-6)
        assert (float(m["video_loss"]) > 0) == (mode in ("video", "forward_dynamics", "policy_planner"))
        assert (float(m["action_loss"]) > 0) == (mode in ("policy", "inverse_dynamics", "policy_planner"))
        assert int(m["mode"]) == TASK_MODES.index(mode)


def test_missing_actions_is_a_clear_error(setup):
    model, params, batch, _ = setup
    b = {k: v for k, v in batch.items() if k != "actions"}
    with pytest.raises(KeyError, match="actions"):
        model.compute_loss(params, b, jax.random.key(0), mode="policy")
    loss, _ = model.compute_loss(params, b, jax.random.key(0), mode="video")  # video needs none
    assert np.isfinite(float(loss))


def test_masked_dispatch_equals_switch():
    """``mode_dispatch="masked"`` (one program) gives the switch's mode, loss and gradients."""
    import jax
    import numpy as np
    from conftest import make_batch, tiny_model_config

    from uva_jax.models.uva import UVA

    sw, mk = UVA(tiny_model_config()), UVA(tiny_model_config(mode_dispatch="masked"))
    params = sw.init(jax.random.key(0))
    batch = make_batch(sw.config, jax.random.key(1), batch=3)
    fa = jax.jit(jax.value_and_grad(lambda p, k: sw.compute_loss(p, batch, k), has_aux=True))
    fb = jax.jit(jax.value_and_grad(lambda p, k: mk.compute_loss(p, batch, k), has_aux=True))
    seen = set()
    for i in range(8):
        k = jax.random.key(10 + i)
        (la, ma), ga = fa(params, k)
        (lb, mb), gb = fb(params, k)
        assert int(ma["mode"]) == int(mb["mode"])
        seen.add(int(ma["mode"]))
        np.testing.assert_allclose(float(la), float(lb), rtol=1e-5)
        for x, y in zip(jax.tree.leaves(ga), jax.tree.leaves(gb), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)
    assert len(seen) >= 3


def test_micro_batches_share_the_mode_and_mask_ratio(setup):
    """Gradient accumulation: ``compute_loss(..., batch_key=K)`` draws the task mode and the mask
    ratio from K (shared by the micro-batches of one step, as the official single batch has one
    of each), per-example draws from its own key; the accumulated train step is the mean of such
    micro-batch losses."""
    import optax

    from uva_jax.models import masking
    from uva_jax.training.train_step import init_state, make_train_step, step_key

    model, params, batch, other = setup
    s = model.config.tokens_per_frame
    tube = jax.jit(lambda k, rk: masking.random_tube_mask(k, 2, s, 0.7, ratio_key=rk))
    for i in range(6):
        k = jax.random.key(100 + i)
        masks = [np.asarray(tube(jax.random.key(j), k)) for j in range(4)]
        assert len({int(c) for m in masks for c in m.sum(-1)}) == 1  # one ratio for all micro-batches
        assert any(not np.array_equal(masks[0], m) for m in masks[1:])  # per-example orders differ
    loss = jax.jit(lambda p, b, k, bk: model.compute_loss(p, b, k, batch_key=bk))
    modes = []
    for i in range(6):
        k = jax.random.key(200 + i)
        per = {int(loss(params, batch, jax.random.fold_in(k, j), k)[1]["mode"]) for j in range(3)}
        assert len(per) == 1
        modes.append(per.pop())
    assert len(set(modes)) > 1  # but it changes from step to step

    tx = optax.sgd(0.0)
    state = init_state(model, tx, jax.random.key(3))
    big = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), batch, other)
    step_fn = jax.jit(make_train_step(model, tx, None, grad_accum=2))
    for step in range(3):
        st = state.replace(step=jnp.asarray(step, jnp.int32))
        _, m = step_fn(st, big)
        key = step_key(st)
        p = {**st.params, **st.frozen}
        micro = [jax.tree.map(lambda x, j=j: x[2 * j : 2 * j + 2], big) for j in range(2)]
        ref = np.mean([float(loss(p, mb, jax.random.fold_in(key, j), key)[0]) for j, mb in enumerate(micro)])
        np.testing.assert_allclose(float(m["loss"]), ref, rtol=2e-5)
