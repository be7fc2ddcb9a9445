"""trunk.attention=cudnn_dropout, lowered for CUDA on this CPU: every attention layer of the trunk
becomes one cuDNN flash-attention-with-dropout call with the config's rate and its own static seed
(cuDNN calls with one seed share a mask), and each backward call carries its forward's seed."""

import re

import jax
import jax.numpy as jnp
import pytest
from flax import nnx

from uva_jax.config import uva_config_from_dict
from uva_jax.models.layers import lowering_for
from uva_jax.models.trunk import Trunk

FWD, BWD = "__cudnn$fmhaSoftmaxDropout", "__cudnn$fmhaSoftmaxDropoutBackward"


@pytest.fixture
def cudnn_for_cuda(monkeypatch):
    """Lower JAX's cuDNN attention here: its trace-time cuDNN version check asks the local GPU."""
    try:  # a private module: if a jax release moves it, skip with the reason rather than fail
        from jax._src.cudnn import fused_attention_stablehlo as fa

        monkeypatch.setattr(fa, "check_cudnn_version", lambda: 91300)
    except (ImportError, AttributeError) as e:
        pytest.skip(f"jax {jax.__version__}: no cuDNN attention version hook to fake ({e})")
    ok = [jax.export.DisabledSafetyCheck.custom_call(t) for t in (FWD, BWD)]
    return lambda fn, *args: jax.export.export(jax.jit(fn), platforms=["cuda"], disabled_checks=ok)(*args)


def _calls(text: str) -> list[tuple[str, int, float]]:
    """(target, seed, dropout rate) of every cuDNN attention custom call in a lowered module."""
    out = []
    for line in text.splitlines():
        m = re.search(r"custom_call @(__cudnn\$fmha\w+)\(", line)
        if m:
            seed = int(re.search(r"seed\\22: (\d+)", line).group(1))
            rate = float(re.search(r"dropout_rate\\22: ([0-9.e-]+)", line).group(1))
            out.append((m.group(1), seed, rate))
    return out


def test_each_layer_has_its_own_seed_and_the_backward_reuses_it(cudnn_for_cuda):
    cfg = uva_config_from_dict(
        {
            "trunk": {
                "attention": "cudnn_dropout",
                "width": 32,
                "num_heads": 2,
                "encoder_depth": 2,
                "decoder_depth": 2,
                "attn_dropout": 0.1,
            }
        }
    )
    trunk = Trunk(cfg, rngs=nnx.Rngs(0))
    blocks = [*trunk.encoder_blocks, *trunk.decoder_blocks]
    graphdef, state = nnx.split(nnx.List(blocks))
    state = jax.tree.map(lambda a: a.astype(jnp.bfloat16), state)  # the compute dtype's params
    x = jnp.ones((2, 64, 32), jnp.bfloat16)

    def loss(state, x, key):
        h = x
        for i, blk in enumerate(nnx.merge(graphdef, state)):
            h = blk(h, jax.random.fold_in(key, i))
        return h.astype(jnp.float32).sum()

    with lowering_for("gpu"):
        exp = cudnn_for_cuda(jax.grad(loss), state, x, jax.random.key(0))
    calls = _calls(exp.mlir_module())
    fwd = [(s, r) for t, s, r in calls if t == FWD]
    bwd = [(s, r) for t, s, r in calls if t == BWD]
    assert len(fwd) == len(blocks) and len({s for s, _ in fwd}) == len(blocks)  # one seed per layer
    assert sorted(bwd) == sorted(fwd)  # the backward pass draws each layer's forward mask
    assert {r for _, r in fwd} == {0.1}


def test_a_cudnn_dropout_step_compiles_without_cudnn_command_buffers():
    """XLA aborts recording cuDNN's dropout graph into a CUDA graph (run 14): the training step for
    cudnn_dropout on a GPU gets command buffers without cuDNN; every other case keeps XLA's defaults,
    and XLA accepts the option (it validates the enum names)."""
    from uva_jax.models.layers import CUDNN_DROPOUT_COMPILER_OPTIONS, train_compiler_options

    with lowering_for("gpu"):
        opts = train_compiler_options("cudnn_dropout")
        assert train_compiler_options("pallas") is None and train_compiler_options(None) is None
    assert opts == CUDNN_DROPOUT_COMPILER_OPTIONS
    assert "CUDNN" not in opts["xla_gpu_enable_command_buffer"].split(",")
    assert train_compiler_options("cudnn_dropout") is None  # this CPU: nothing to work around
    f = jax.jit(lambda x: 2 * x, compiler_options=opts)
    assert float(f(jnp.ones(())).item()) == 2.0
