"""The pure train step and its state: differentiate the masked multi-mode loss w.r.t. the trainable
params only (the VAE stays frozen and outside the gradient), AdamW update, EMA, optional gradient
accumulation over micro-batches and non-finite handling. ``make_train_step`` returns a function
``(state, batch) -> (state, metrics)`` to be jitted with shardings by the trainer."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from uva_jax.training.optim import EMAConfig, ema_decay, ema_update

FROZEN_KEYS = ("vae",)
# optax.global_norm is deprecated in favour of optax.tree.norm (absent from older optax releases)
_tree_norm = getattr(getattr(optax, "tree", None), "norm", None) or optax.global_norm
DEFAULT_EMA = EMAConfig()


@struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: optimizer steps done
    params: Any  # trainable params (everything but the VAE)
    frozen: Any  # frozen params ({"vae": ...})
    opt_state: Any
    ema: Any  # EMA of ``params`` (what eval and export use)
    rng: jax.Array  # uint32 key data; the key of step s is fold_in(rng, s)
    skipped: jax.Array  # int32: steps skipped for non-finite loss/grads

    def full_params(self, ema: bool = True) -> dict[str, Any]:
        return {**(self.ema if ema else self.params), **self.frozen}


def split_params(params: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    trainable = {k: v for k, v in params.items() if k not in FROZEN_KEYS}
    frozen = {k: v for k, v in params.items() if k in FROZEN_KEYS}
    return trainable, frozen


def init_state(model: Any, tx: optax.GradientTransformation, key: jax.Array) -> TrainState:
    k_init, k_rng = jax.random.split(key)
    params, frozen = split_params(model.init(k_init))
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        frozen=frozen,
        opt_state=tx.init(params),
        ema=jax.tree.map(jnp.copy, params),
        rng=jax.random.key_data(k_rng),
        skipped=jnp.zeros((), jnp.int32),
    )


def step_key(state: TrainState) -> jax.Array:
    return jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)


def make_train_step(
    model: Any,
    tx: optax.GradientTransformation,
    ema_cfg: EMAConfig | None = DEFAULT_EMA,
    *,
    grad_accum: int = 1,
    skip_nonfinite: bool = False,
    lr_fn: Callable[[jax.Array], jax.Array] | None = None,
    batch_constraint: Any = None,
) -> Callable[[TrainState, Mapping[str, jax.Array]], tuple[TrainState, dict[str, jax.Array]]]:
    """``(state, batch) -> (state, metrics)``; metrics are scalars (loss, per-head losses, the mode
    index, grad_norm, lr, ema_decay, finite)."""

    def loss_fn(params, frozen, batch, key, batch_key=None):
        return model.compute_loss({**params, **frozen}, batch, key, train=True, batch_key=batch_key)

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def grads_of(state: TrainState, batch, key):
        if grad_accum == 1:
            (loss, m), g = grad_fn(state.params, state.frozen, batch, key)
            return loss, m, g
        b = jax.tree.leaves(batch)[0].shape[0]
        if b % grad_accum:
            raise ValueError(f"batch {b} is not divisible by grad_accum={grad_accum}")
        micro = jax.tree.map(lambda x: x.reshape((grad_accum, b // grad_accum) + x.shape[1:]), batch)
        if batch_constraint is not None:
            micro = jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, batch_constraint), micro)

        def body(carry, inp):
            i, mb = inp
            # per-example draws from the micro-batch's key; the mode and mask ratio from the step's
            (loss, m), g = grad_fn(state.params, state.frozen, mb, jax.random.fold_in(key, i), key)
            gsum, lsum = carry
            return (jax.tree.map(jnp.add, gsum, g), lsum + loss), m

        zeros = jax.tree.map(jnp.zeros_like, state.params)
        (gsum, lsum), ms = jax.lax.scan(body, (zeros, jnp.zeros((), jnp.float32)), (jnp.arange(grad_accum), micro))
        g = jax.tree.map(lambda x: x / grad_accum, gsum)
        m = jax.tree.map(lambda x: x.mean(0) if x.dtype != jnp.int32 else x[0], ms)
        return lsum / grad_accum, m, g

    def step(state: TrainState, batch: Mapping[str, jax.Array]):
        key = step_key(state)
        loss, m, g = grads_of(state, batch, key)
        gnorm = _tree_norm(g)
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        updates, opt_state = tx.update(g, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        if ema_cfg is not None:
            decay = ema_decay(ema_cfg, state.step)
            ema = ema_update(state.ema, params, decay)
        else:
            decay = jnp.zeros((), jnp.float32)
            ema = params
        new = state.replace(step=state.step + 1, params=params, opt_state=opt_state, ema=ema)
        if skip_nonfinite:
            new = jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, state.replace(step=state.step + 1))
            new = new.replace(skipped=state.skipped + (~finite).astype(jnp.int32))
        metrics = dict(m)
        metrics.update(
            loss=loss,
            grad_norm=gnorm,
            ema_decay=decay,
            finite=finite,
            lr=lr_fn(state.step) if lr_fn is not None else jnp.zeros((), jnp.float32),
        )
        return new, metrics

    return step
