"""The CPU check behind RESULTS' substep_unroll paragraph (2-core CPU, 2026-12-25, session 28): 4 chunks
of 8 contact-rich env steps for 50 envs (no pixels) per (substep_unroll, step_unroll) setting; the
first chunk's time (compile) and the final qpos against the loop's.

    python docs/results/env_unroll_h200_2026-12-25/cpu_unroll_check.py 1:1,10:1,2:1,5:1
    (10:0 = the chunk's env-step loop unrolled too: step_unroll=True)
"""

import sys
import time

import jax
import numpy as np

from uva_jax.envs.pusht import make_pusht
from uva_jax.envs.samplers import states_for_seeds
from uva_jax.evaluation.backends import MJXBackend

states = np.asarray(states_for_seeds(range(100000, 100050)))
rng = np.random.default_rng(0)
acts = [states[:, None, 2:4] + rng.uniform(-80, 80, (50, 8, 2)) for _ in range(4)]
base = None
for su, cu in [tuple(int(v) for v in x.split(":")) for x in sys.argv[1].split(",")]:
    b = MJXBackend(make_pusht("pusht", pixels=False, substep_unroll=su), step_unroll=cu if cu else True)
    t0 = time.perf_counter()
    b.reset(states)
    b.step_chunk(acts[0])
    jax.block_until_ready(b.state)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for a in acts[1:]:
        b.step_chunk(a)
    jax.block_until_ready(b.state)
    chunk = (time.perf_counter() - t0) / 3
    qpos = np.asarray(b.state.pipeline_state.data.qpos)
    base = qpos if base is None else base
    print(
        f"substep_unroll={su} step_unroll={cu if cu else True}: first chunk {first:.1f} s, chunk {chunk * 1e3:.1f} ms, "
        f"qpos equal to the first setting's: {np.array_equal(qpos, base)} (max diff {np.abs(qpos - base).max():.2g})",
        flush=True,
    )
