"""Forward-pass timings of the model core (no training loop, no serving): policy sampling,
one-iteration video generation and a loss+grad evaluation, for a config on the local device.

    python benchmarks/model_forward.py --config configs/uva_pusht.py:paper [--batch 1] [--reps 20]

Prints a table and the device it ran on. Random weights; frames are random uint8.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.configs_io import load_config, model_config
from uva_jax.models.uva import UVA


def timeit(fn, *args, reps: int) -> tuple[float, float, float]:
    jax.block_until_ready(fn(*args))  # compile + warm up
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts), float(np.percentile(ts, 90)), min(ts)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--config", default="configs/uva_pusht.py:paper")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--train-batch", type=int, default=8)
    p.add_argument("--reps", type=int, default=20)
    args = p.parse_args()
    cfg = model_config(load_config(args.config))
    model = UVA(cfg)
    params = jax.jit(model.init)(jax.random.key(0))
    rng = np.random.default_rng(0)

    def frames(b, t):
        return jnp.asarray(rng.integers(0, 256, (b, t, cfg.image_size, cfg.image_size, 3), dtype=np.uint8))

    obs = {"history_frames": frames(args.batch, cfg.n_history)}
    rows = []
    for steps in (16, 100):
        fn = jax.jit(functools.partial(model.sample_actions, num_steps=steps))
        rows.append(
            (
                f"sample_actions B={args.batch}, {steps} steps",
                *timeit(fn, params, obs, jax.random.key(1), reps=args.reps),
            )
        )
    gen = jax.jit(functools.partial(model.generate_video, num_iters=1, decode=True))
    rows.append(
        (
            f"generate_video B={args.batch}, 1 iter, 100 steps + decode",
            *timeit(gen, params, obs, jax.random.key(2), reps=max(3, args.reps // 4)),
        )
    )
    b = args.train_batch
    batch = {
        "history_frames": frames(b, cfg.n_history),
        "future_frames": frames(b, cfg.n_future),
        "actions": jnp.asarray(rng.uniform(-1, 1, (b, cfg.n_actions, cfg.act_dim)), jnp.float32),
    }
    grad = jax.jit(jax.value_and_grad(lambda pp, bb, k: model.compute_loss(pp, bb, k, mode="policy_planner")[0]))
    rows.append(
        (
            f"loss+grad B={b} (policy_planner, fp32)",
            *timeit(grad, params, batch, jax.random.key(3), reps=max(3, args.reps // 4)),
        )
    )

    dev = jax.devices()[0]
    print(f"device: {dev.platform} {getattr(dev, 'device_kind', '')} | jax {jax.__version__} | config {args.config}")
    print(f"{'what':<52}{'median ms':>11}{'p90 ms':>9}{'min ms':>9}")
    for name, med, p90, mn in rows:
        print(f"{name:<52}{med:>11.2f}{p90:>9.2f}{mn:>9.2f}")


if __name__ == "__main__":
    main()
