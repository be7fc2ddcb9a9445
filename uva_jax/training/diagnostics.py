"""Does a UVA model use its observation? Two numbers any run can print (the trainer logs the first
at every validation as ``val/policy_gap``):

* :func:`conditioning_gap`: the policy-mode loss with each window's own history and with another
  window's (the same targets, noise and diffusion steps). A model that has learnt to condition on
  what it sees has a clearly higher loss with the wrong history; one that ignores it has gap ~0.
* :func:`aggregator_spread`: how much the action head's condition (the ``conv_fc`` aggregation of
  Z) varies across windows, relative to its magnitude (std over windows / mean |value|). Near 0,
  the action head receives the same condition whatever the observation.
* :func:`aggregator_alive`: the fraction of the aggregator's ``conv_0`` units whose pre-activation
  is positive for some token of some window (the trainer logs it as ``val/agg_alive``). With the
  official ReLU, 0 means a dead action path: a constant condition and no action-loss gradient into
  the trunk (seen in a GPU-trained ``small`` UVA-action, docs/FIDELITY.md "Dead aggregator").
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

# every observation input of a window (targets -- future frames, actions -- are left in place)
HISTORY_KEYS = ("history_frames", "history_moments", "proprio", "history_actions", "agent_pos", "text")


def shuffle_history(batch: Mapping[str, Any], shift: int = 1) -> dict[str, Any]:
    """``batch`` with every window's observation (history frames / latents, proprioception, history
    actions, text) replaced by another window's: rolled by ``shift`` along the batch."""
    b = _batch_size(batch)
    if b < 2:
        raise ValueError(f"shuffle_history needs a batch of >= 2 windows, got {b}")
    out = dict(batch)
    for k in HISTORY_KEYS:
        if k in out:
            out[k] = np.roll(np.asarray(out[k]), shift, axis=0)
    return out


def _batch_size(batch: Mapping[str, Any]) -> int:
    for k in ("actions", *HISTORY_KEYS):
        if k in batch:
            return int(np.shape(batch[k])[0])
    raise KeyError(f"batch has no actions or observation keys (got {sorted(batch)})")


def policy_loss_fn(model: Any) -> Callable[[Any, Mapping[str, Any], jax.Array], jax.Array]:
    """Jitted ``(params, batch, key) -> policy-mode loss`` (eval: no dropout)."""
    return jax.jit(lambda p, b, k: model.compute_loss(p, b, k, mode="policy", train=False)[0])


def conditioning_gap(
    model: Any,
    params: Any,
    batches: Sequence[Mapping[str, Any]],
    *,
    loss_fn: Callable | None = None,
    seed: int = 0,
) -> dict[str, float]:
    """``{"true", "shuffled", "gap"}``: mean policy loss over ``batches`` with the true history and
    with another window's (:func:`shuffle_history`), the same key for both; ``gap = shuffled - true``."""
    fn = loss_fn or policy_loss_fn(model)
    true, shuf = [], []
    for i, b in enumerate(batches):
        k = jax.random.key(seed + i)
        true.append(float(fn(params, dict(b), k)))
        shuf.append(float(fn(params, shuffle_history(b), k)))
    t, s = float(np.mean(true)), float(np.mean(shuf))
    return {"true": t, "shuffled": s, "gap": s - t}


def aggregator_spread(model: Any, params: Any, batch: Mapping[str, Any], key: jax.Array | None = None) -> dict:
    """Relative variation across the windows of ``batch`` (std over windows / mean magnitude) of
    the history tokens, Z (policy mode: future all masked) and the action aggregator's output."""
    cfg = model.config
    key = jax.random.key(0) if key is None else key
    b = _batch_size(batch)
    z = model.features(params, batch, key, mode="policy", mask=jnp.ones((b, cfg.tokens_per_frame), bool))
    hist = model._tokens(params, batch, "history", jax.random.fold_in(key, 1))
    agg = model._net(params).action_head.agg(z)

    def spread(x: jax.Array) -> float:
        return float(x.std(0).mean() / (jnp.abs(x).mean() + 1e-9))

    return {"history": spread(hist), "z": spread(z), "aggregator": spread(agg)}


def conv_alive_units(model: Any, params: Any, batch: Mapping[str, Any], key: jax.Array | None = None) -> jax.Array:
    """(D,) bool: which ``conv_0`` units of the action aggregator are positive somewhere on
    ``batch``'s policy-mode Z (future all masked, eval; jit-able). A ReLU unit never positive is dead."""
    cfg = model.config
    key = jax.random.key(0) if key is None else key
    b = _batch_size(batch)
    z = model.features(params, batch, key, mode="policy", mask=jnp.ones((b, cfg.tokens_per_frame), bool))
    return model._net(params).action_head.agg.conv_alive(z)


def aggregator_alive(
    model: Any, params: Any, batches: Sequence[Mapping[str, Any]], key: jax.Array | None = None
) -> float:
    """Fraction of ``conv_0`` units alive (:func:`conv_alive_units`) on any of ``batches``."""
    alive = [np.asarray(conv_alive_units(model, params, b, key)) for b in batches]
    return float(np.logical_or.reduce(alive).mean())
