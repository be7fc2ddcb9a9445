"""The MLP's exact GELU (``models.layers.gelu_exact``): PyTorch's ``x/2 (1 + erf(x / sqrt 2))``
in float32, its gradient, and its bf16 rounding."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.models.layers import gelu_exact


def _ref(x: np.ndarray) -> np.ndarray:  # float64
    return np.array([0.5 * v * (1.0 + math.erf(v / math.sqrt(2.0))) for v in x])


def _ref_grad(x: np.ndarray) -> np.ndarray:
    return np.array(
        [0.5 * (1.0 + math.erf(v / math.sqrt(2.0))) + v * math.exp(-0.5 * v * v) / math.sqrt(2 * math.pi) for v in x]
    )


def test_values_and_gradient_match_the_erf_definition():
    x = np.linspace(-10.0, 10.0, 4001, dtype=np.float32)
    got = np.asarray(gelu_exact(jnp.asarray(x)), np.float64)
    np.testing.assert_allclose(got, _ref(x.astype(np.float64)), atol=2e-6, rtol=1e-6)
    np.testing.assert_allclose(got, np.asarray(jax.nn.gelu(jnp.asarray(x), approximate=False)), atol=2e-6, rtol=1e-6)
    grad = np.asarray(jax.vmap(jax.grad(gelu_exact))(jnp.asarray(x)), np.float64)
    np.testing.assert_allclose(grad, _ref_grad(x.astype(np.float64)), atol=2e-6, rtol=1e-6)


def test_half_precision_is_computed_in_float32_and_rounded_once():
    """bf16 in, bf16 out, the value of the float32 formula rounded once (PyTorch's opmath):
    ``jax.nn.gelu`` rounds sqrt(1/2) to bf16 first and misses the rounded value more often."""
    x = jnp.linspace(-6.0, 6.0, 2001, dtype=jnp.float32).astype(jnp.bfloat16)
    out = gelu_exact(x)
    assert out.dtype == jnp.bfloat16
    want = _ref(np.asarray(x.astype(jnp.float32), np.float64))
    want = np.asarray(jnp.asarray(want, jnp.float32).astype(jnp.bfloat16).astype(jnp.float32))
    ours = int((np.asarray(out.astype(jnp.float32)) != want).sum())
    theirs = int((np.asarray(jax.nn.gelu(x, approximate=False).astype(jnp.float32)) != want).sum())
    assert ours < theirs and ours <= 0.25 * len(want), (ours, theirs)
    g = jax.grad(lambda v: gelu_exact(v).astype(jnp.float32).sum())(x)
    assert g.dtype == jnp.bfloat16 and np.isfinite(np.asarray(g.astype(jnp.float32))).all()
