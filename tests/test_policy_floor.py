"""benchmarks/policy_latency.py's roofline input: FLOPs from the CPU lowering, on any default device."""

import jax
import jax.numpy as jnp
from conftest import load_script


def test_cost_counts_a_matmul_from_abstract_inputs_placed_on_the_cpu():
    pl = load_script("benchmarks/policy_latency.py")
    x = jax.ShapeDtypeStruct((64, 128), jnp.bfloat16)
    w = jnp.ones((128, 32), jnp.bfloat16)  # a concrete array works as well
    placed = pl.on_cpu((x, w))
    assert all(a.sharding.device_set == {jax.devices("cpu")[0]} for a in placed)
    gflop = pl._cost(jax.jit(lambda a, b: a @ b), (x, w))["gflop"]
    assert abs(gflop * 1e9 - 2 * 64 * 128 * 32) / (2 * 64 * 128 * 32) < 0.05


def test_cost_of_a_model_traced_for_a_gpu_lowers_on_the_cpu():
    """On a GPU machine the trunk's attention is traced as cuDNN's, which has no CPU lowering: the
    cost analysis traces the model's kernel choices for the CPU (layers.lowering_for), so it
    counts the attention's matmuls instead of failing (run 7's breakdown stages did)."""
    from flax import nnx

    from uva_jax.models import layers

    pl = load_script("benchmarks/policy_latency.py")
    with layers.lowering_for("gpu"):  # what a GPU machine's default backend decides
        assert layers.attention_kernel("auto", jnp.bfloat16, False) == "cudnn"
        with layers.lowering_for("cpu"):
            assert layers.attention_kernel("auto", jnp.bfloat16, False) == "xla"
        assert layers.trace_platform() == "gpu"
        attn = layers.Attention(64, 4, 0.0, 0.0, attention="auto", rngs=nnx.Rngs(0))
        graph, state = nnx.split(attn)
        x = jax.ShapeDtypeStruct((2, 32, 64), jnp.bfloat16)
        state = jax.tree.map(lambda a: a.astype(jnp.bfloat16), state)
        gflop = pl._cost(jax.jit(lambda s, x: nnx.merge(graph, s)(x)), (state, x))["gflop"]
    # qkv + proj (2 * 32 * 64 * 256 per sample) and the two attention matmuls (2 * 2 * 32^2 * 64)
    want = 2 * (2 * 32 * 64 * 256 + 4 * 32 * 32 * 64)
    assert abs(gflop * 1e9 - want) / want < 0.1
    assert layers.trace_platform() == jax.default_backend()
