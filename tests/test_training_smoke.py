"""A few optimizer steps on a fixed tiny batch drive the loss down in every mode."""

import functools

import jax
import numpy as np
import optax
import pytest
from conftest import make_batch, tiny_model_config

from uva_jax.config import TASK_MODES
from uva_jax.models.uva import UVA


@pytest.fixture(scope="module")
def setup():
    cfg = tiny_model_config()
    model = UVA(cfg)
    return model, model.init(jax.random.key(0)), make_batch(cfg, jax.random.key(1), batch=4, frames=False)


@pytest.mark.parametrize("mode", TASK_MODES)
def test_loss_decreases(setup, mode):
    model, params, batch = setup
    trainable = {k: v for k, v in params.items() if k != "vae"}
    frozen = {"vae": params["vae"]}
    tx = optax.adam(2e-3)
    key = jax.random.key(3)  # fixed: the objective is deterministic, so its decrease is exact

    def loss_fn(tp):
        return model.compute_loss({**tp, **frozen}, batch, key, mode=mode, train=False)[0]

    @jax.jit
    def step(tp, opt):
        loss, g = jax.value_and_grad(loss_fn)(tp)
        upd, opt = tx.update(g, opt, tp)
        return optax.apply_updates(tp, upd), opt, loss

    opt = tx.init(trainable)
    losses = []
    for _ in range(12):
        trainable, opt, loss = step(trainable, opt)
        losses.append(float(loss))
    assert np.all(np.isfinite(losses))
    assert losses[-1] < 0.8 * losses[0], losses


def test_random_mode_switch_and_per_example_modes():
    cfg = tiny_model_config()
    model = UVA(cfg)
    params = model.init(jax.random.key(0))
    batch = make_batch(cfg, jax.random.key(1), batch=4, frames=False)
    fn = jax.jit(model.compute_loss)
    seen = {int(fn(params, batch, jax.random.key(i))[1]["mode"]) for i in range(12)}
    assert len(seen) >= 3 and seen <= set(range(5))
    pe = UVA(tiny_model_config(per_example_modes=True))
    loss, m = jax.jit(pe.compute_loss)(params, batch, jax.random.key(0))
    assert np.isfinite(float(loss)) and int(m["mode"]) == -1
    # action-free examples: no action loss even when the mode would want one
    b = dict(batch, has_actions=np.zeros((4,), bool))
    _, m = jax.jit(functools.partial(pe.compute_loss))(params, b, jax.random.key(1))
    assert float(m["action_loss"]) == 0.0
