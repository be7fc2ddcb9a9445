"""Where a B = 1 policy call's wall time goes beyond the GPU's work (issue 24): the whole
``Policy.infer`` (uint8 numpy frames in, env-unit numpy actions out) against the same compiled
program called with inputs already on the device, new ones each call or the same ones every call.

    python benchmarks/policy_host.py [--config paper --dtype bf16 --batch 1 --steps 16 --reps 50] [--streaming]

Rows (median / p90 / min ms):
- ``infer``: ``Policy.infer`` as a client calls it;
- ``prepare``: its host part before the program (layout checks, key data);
- ``program, new inputs``: frames and key copied to the device each call (outside the timing),
  then the program and ``block_until_ready``;
- ``program, same inputs``: the same device buffers every call;
- ``dispatch, same inputs``: until the program call returns (before the device finishes);
- ``actions to host``: ``np.asarray`` of a finished output;
- with ``--streaming``: the streaming policy's call and its program with new / new-moments-only /
  the same device inputs (``measure_streaming``).

On a GPU, XLA's command buffers (CUDA graphs) are re-recorded when a buffer they use moved, so
"new" against "same" inputs shows what moving inputs cost. Prints the device it ran on.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
for _p in (str(ROOT), str(ROOT / "benchmarks")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from policy_latency import DTYPES, device_label, host_init, stats  # noqa: E402

from uva_jax.configs_io import load_config, model_config  # noqa: E402
from uva_jax.data.transforms import MinMaxNormalizer  # noqa: E402
from uva_jax.models.uva import UVA  # noqa: E402
from uva_jax.serving.policy import Policy, StreamingPolicy, window_from_config  # noqa: E402


def _ms(fn, reps: int) -> list[float]:
    ts = []
    for i in range(reps):
        t0 = time.perf_counter()
        fn(i)
        ts.append((time.perf_counter() - t0) * 1e3)
    return ts


def measure(pol: Policy, batch: int, reps: int, seed: int = 0) -> list[dict]:
    """The rows above for ``pol`` at ``batch``."""
    lay = pol.layout
    s = lay.image_size
    rng = np.random.default_rng(seed)
    obs = {"pixels": rng.integers(0, 256, (batch, lay.n_obs_steps, s, s, 3), dtype=np.uint8)}
    pol.infer(obs, key=0)  # compile
    for i in range(3):
        pol.infer(obs, key=i)
    rows = [("infer", _ms(lambda i: pol.infer(obs, key=i), reps))]

    def prepare(i):
        inputs, _ = lay.prepare(obs)
        return inputs, pol._key_input(i)

    rows.append(("prepare", _ms(prepare, reps)))
    inputs, key = prepare(0)
    fn, _ = pol.compiled(inputs, key)
    dev = pol.device
    fresh = [jax.device_put((dict(inputs), pol._key_input(i)), dev) for i in range(reps)]
    jax.block_until_ready(fresh)
    rows.append(("program, new inputs", _ms(lambda i: jax.block_until_ready(fn(pol._leaves, *fresh[i])), reps)))
    same = fresh[0]
    jax.block_until_ready(fn(pol._leaves, *same))
    rows.append(("program, same inputs", _ms(lambda i: jax.block_until_ready(fn(pol._leaves, *same)), reps)))
    outs: list = []
    rows.append(("dispatch, same inputs", _ms(lambda i: outs.append(fn(pol._leaves, *same)), reps)))
    jax.block_until_ready(outs)
    rows.append(("actions to host", _ms(lambda i: np.asarray(outs[i]["actions"]), reps)))
    return [{"what": w, **stats(ts)} for w, ts in rows]


def measure_streaming(pol: Policy, batch: int, reps: int, seed: int = 0) -> list[dict]:
    """The streaming policy's steady-state call (``StreamingPolicy``: push ``n_action_steps`` frames,
    then infer; it encodes only the new frames), and its compiled encode + sample program with
    device inputs that are new each call (as in the loop: the cached moments are the outputs of
    earlier calls), with only the cached moments new, and with the same inputs every call."""
    lay = pol.layout
    s = lay.image_size
    rng = np.random.default_rng(seed)
    frame = rng.integers(0, 256, (batch, s, s, 3), dtype=np.uint8)
    sp = StreamingPolicy(pol)
    sp.push(frame)
    seen: list = []
    program = sp._program
    sp._program = lambda order, args: seen.append((order, args)) or program(order, args)  # type: ignore[method-assign]

    def call(i):
        for _ in range(pol.n_action_steps):
            sp.push(frame)
        return sp.infer(key=i)

    for i in range(8):  # past the first calls' shorter histories: the steady-state program is compiled
        call(i)
    rows = [("streaming infer (push + infer)", _ms(call, reps))]
    order, args = seen[-1]
    if order is None:
        raise SystemExit("policy_host --streaming: the steady-state call encoded no frame")
    fn = program(order, args)
    leaves, frames, cached, extras, _ = args
    dev = pol.device
    fresh = [
        jax.device_put((frames, tuple(np.asarray(c) for c in cached), pol._key_input(i)), dev) for i in range(reps)
    ]
    jax.block_until_ready(fresh)

    def run(i: int, new_frames: bool, new_moments: bool):
        f, _, k = fresh[i if new_frames else 0]
        c = fresh[i if new_moments else 0][1]
        return jax.block_until_ready(fn(leaves, f, c, extras, k))

    rows.append(("streaming program, new inputs", _ms(lambda i: run(i, True, True), reps)))
    rows.append(("streaming program, new moments", _ms(lambda i: run(i, False, True), reps)))
    run(0, False, False)
    rows.append(("streaming program, same inputs", _ms(lambda i: run(i, False, False), reps)))
    return [{"what": w, **stats(ts)} for w, ts in rows]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="paper")
    p.add_argument("--config-file", default="configs/uva_pusht.py")
    p.add_argument("--dtype", default="bf16", choices=sorted(DTYPES))
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--steps", type=int, default=16)
    p.add_argument("--reps", type=int, default=50)
    p.add_argument("--set", action="append", default=[], help="config override k=v (repeatable)")
    p.add_argument("--streaming", action="store_true", help="also the streaming policy's rows (measure_streaming)")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if a.reps < 1 or a.batch < 1 or a.steps < 1:
        p.error("--reps, --batch and --steps must be >= 1")
    exp = load_config(f"{a.config_file}:{a.config}", a.set)
    base = UVA(model_config(exp))
    cfg = base.config
    dtype = DTYPES[a.dtype]
    model = UVA(dataclasses.replace(cfg, compute_dtype=dtype, vae_dtype=dtype))
    params = host_init(base)
    norm = {"action": MinMaxNormalizer.from_min_max(np.zeros(cfg.act_dim), np.full(cfg.act_dim, 512.0))}
    pol = Policy(model, params, norm, **window_from_config(exp), num_steps=a.steps)
    device, _ = device_label()
    rows = measure(pol, a.batch, a.reps)
    if a.streaming:
        rows += measure_streaming(pol, a.batch, a.reps)
    print(
        f"device: {device} | jax {jax.__version__} | {a.config} {a.dtype} B={a.batch} {a.steps} steps | reps {a.reps}"
    )
    print(f"{'what':<34}{'median ms':>11}{'p90 ms':>9}{'min ms':>9}")
    for r in rows:
        print(f"{r['what']:<34}{r['median_ms']:>11.3f}{r['p90_ms']:>9.3f}{r['min_ms']:>9.3f}")
    if a.json:
        head = {"device": device, "jax": jax.__version__, "config": a.config, "dtype": a.dtype}
        Path(a.json).write_text(json.dumps({**head, "batch": a.batch, "steps": a.steps, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
