"""Two-block pushing: physics sanity, rendering, assignments, and the scripted expert."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uva_jax.envs.two_block import TwoBlockConfig, TwoBlockEnv, assignment_for, render_two_block
from uva_jax.envs.two_block_expert import two_block_expert_act


def test_assignment_specs():
    assert assignment_for("R-R") == ((0, 1), 0)
    assert assignment_for("R-G") == ((1, 0), 0)
    assert assignment_for("G-R") == ((1, 0), 1)
    assert assignment_for("G-G") == ((0, 1), 1)
    with pytest.raises(ValueError, match="assignment"):
        assignment_for("R-B")


def test_render_shows_blocks_targets_and_agent():
    img = np.asarray(
        render_two_block(
            jnp.array([60.0, 60.0]),
            jnp.array([[150.0, 150.0, 0.3], [350.0, 350.0, 0.0]]),
            jnp.array([[150.0, 350.0], [350.0, 150.0]]),
        )
    )
    assert img.shape == (96, 96, 3) and img.dtype == np.uint8
    px = lambda x, y: img[int(y * 96 / 512), int(x * 96 / 512)]  # noqa: E731
    assert tuple(px(150, 150)) == (214, 39, 40) and tuple(px(350, 350)) == (44, 160, 44)
    assert tuple(px(150, 350)) == (255, 180, 180) and tuple(px(60, 60)) == (65, 105, 225)
    assert tuple(px(480, 30)) == (255, 255, 255)


@pytest.mark.parametrize("spec", ["R-G", "G-G"])
def test_expert_satisfies_demanded_assignment(spec):
    env = TwoBlockEnv(TwoBlockConfig(pixels=False))
    (a0, a1), primary = assignment_for(spec)
    n = 8

    @jax.jit
    def run(key):
        st = jax.vmap(lambda k: env.reset(k, jnp.array([a0, a1]), primary))(jax.random.split(key, n))

        def body(st, k):
            o = st.obs
            act = jax.vmap(functools.partial(two_block_expert_act, first=jnp.asarray(primary)))(
                jax.random.split(k, n), o["agent_pos"], o["blocks"], o["targets"], o["assignment"]
            )
            nxt = jax.vmap(env.step)(st, act)
            done = st.done > 0
            keep = lambda a, b: jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), b, a)  # noqa: E731
            nxt = jax.tree_util.tree_map(keep, nxt, st)
            return nxt, nxt.info["success"]

        st, succ = jax.lax.scan(body, st, jax.random.split(key, 300))
        return succ.any(0), st.info["block_dist"]

    success, dist = run(jax.random.key(1))
    assert float(success.mean()) >= 0.75, np.asarray(dist)
    # the primary block ends in its demanded target for the successes
    assert np.all(np.asarray(dist)[np.asarray(success), primary] < 20.0)
