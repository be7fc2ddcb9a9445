"""Action head aggregation (official ``act_model_type=conv_fc``).

Z (B, T*S, D) -> per frame conv3x3 + ReLU + adaptive avg-pool (P x P) -> flatten -> MLP -> (B, T, D)
-> Linear over time (T frames -> A actions) -> MLP -> (B, A, D): one condition per action, each
denoised by its own row of a ``SimpleMLPAdaLN``. ``act`` replaces the three ReLUs (the official
choice, the default) for the small configs, whose short runs can kill every ReLU of ``conv_0``.

The flatten order here is (h, w, c) (NHWC); the official one is (c, h, w). ``fc_0``'s kernel rows
are permuted by the checkpoint converter.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from uva_jax.config import AGG_INITS
from uva_jax.models.layers import gelu_exact, torch_default_bias_init, torch_default_kernel_init, torch_linear

Array = jax.Array

ACTIVATIONS = {
    "relu": jax.nn.relu,
    "gelu": gelu_exact,
    "silu": jax.nn.silu,
    "leaky_relu": lambda x: jax.nn.leaky_relu(x, 0.01),
}


INITS = AGG_INITS  # the config checks the same names


def _he(gain: float):
    return nnx.initializers.variance_scaling(gain, "fan_in", "truncated_normal")


class ActionAggregator(nnx.Module):
    def __init__(
        self,
        dim: int,
        grid: int,
        n_frames: int,
        n_actions: int,
        pool: int,
        *,
        act: str = "relu",
        init: str = "torch",
        rngs: nnx.Rngs,
    ):
        if act not in ACTIVATIONS:
            raise ValueError(f"ActionAggregator: act {act!r} is not one of {', '.join(ACTIVATIONS)}")
        if init not in INITS:
            raise ValueError(f"ActionAggregator: init {init!r} is not one of {', '.join(INITS)}")
        self.act_name = act
        self.grid = grid
        self.pool = pool
        self.n_frames = n_frames

        def linear(din: int, dout: int, gain: float) -> nnx.Linear:
            if init == "torch":
                return torch_linear(din, dout, rngs=rngs)
            return nnx.Linear(din, dout, kernel_init=_he(gain), bias_init=nnx.initializers.zeros, rngs=rngs)

        # "torch" (official): PyTorch's defaults, U(+-1/sqrt(fan_in)) weights and biases. Each layer
        # scales its input's variance by 1/3 and adds a bias of about its output's size, so after
        # the six layers the condition barely varies across windows at init (docs/FIDELITY.md
        # "Aggregator init"). "he": variance-preserving weights (gain 2 before a ReLU, 1 elsewhere),
        # zero biases.
        torch_conv = init == "torch"
        self.conv_0 = nnx.Conv(
            dim,
            dim,
            kernel_size=(3, 3),
            padding="SAME",
            kernel_init=torch_default_kernel_init if torch_conv else _he(2.0),
            bias_init=torch_default_bias_init(dim * 9) if torch_conv else nnx.initializers.zeros,
            rngs=rngs,
        )
        self.fc_0 = linear(dim * pool * pool, dim, 2.0)
        self.fc_2 = linear(dim, dim, 1.0)
        self.interpolate = linear(n_frames, n_actions, 1.0)
        self.refine_0 = linear(dim, dim, 2.0)
        self.refine_2 = linear(dim, dim, 1.0)

    def __call__(self, z: Array) -> Array:
        b, n, d = z.shape
        t, g, p = self.n_frames, self.grid, self.pool
        x = z.reshape(b * t, g, g, d)  # rows = first spatial index (official "b (w h) c -> b w h c")
        act = ACTIVATIONS[self.act_name]
        x = act(self.conv_0(x))
        x = x.reshape(b * t, p, g // p, p, g // p, d).mean(axis=(2, 4))  # adaptive avg pool -> (p, p)
        x = self.fc_2(act(self.fc_0(x.reshape(b * t, p * p * d))))
        x = x.reshape(b, t, d)
        x = jnp.swapaxes(self.interpolate(jnp.swapaxes(x, 1, 2)), 1, 2)  # (B, A, D)
        return self.refine_2(act(self.refine_0(x)))

    def conv_alive(self, z: Array) -> Array:
        """Per ``conv_0`` unit (D,): whether its pre-activation is > 0 anywhere in ``z``'s windows. A
        ReLU unit that is never positive passes neither signal nor gradient."""
        b, n, d = z.shape
        x = self.conv_0(z.reshape(b * self.n_frames, self.grid, self.grid, d))
        return (x > 0).any(axis=(0, 1, 2))
