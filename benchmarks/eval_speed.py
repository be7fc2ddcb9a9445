"""Wall time of a closed-loop PushT evaluation with a UVA policy in the loop (random weights).

    python benchmarks/eval_speed.py [--config paper] [--episodes 50] [--dtypes bf16] [--steps 100]
        [--policies stateless,streaming] [--warm 2] [--json OUT]

Each row runs ``evaluation.runner.evaluate`` on the MJX PushT backend over ``--episodes`` Diffusion
Policy test seeds (100000...) for the full 300 env steps (random weights never succeed, so every
episode runs to the limit: 38 policy calls of the whole batch, 8 actions executed per call), as
``uva-eval policy`` does. Per row:

* ``cold_s``: the first evaluation, compiling the policy programs and the env's chunk scan;
* ``warm_s``: the median of ``--warm`` more evaluations (other keys), everything compiled;
* ``policy_s`` / ``env_s``: the warm run's time inside the policy calls (host frames in -> env-unit
  actions out) and the rest (env chunks on the device, history bookkeeping on the host);
  ``chunks_s``: of ``env_s``, the time inside the env chunks (their program and the rewards / done
  back to the host); the remainder is the runner's own work;
* ``--profile DIR``: one more warm evaluation of the first row under the profiler (a perfetto
  trace for ``kernel_profile.py --timeline``).

``stateless`` is ``serving.Policy.runner_policy`` (every call encodes the model's 4 history frames);
``streaming`` is ``serving.StreamingPolicy.runner_policy`` (history moments kept: 2 new frames per
call). The official code's eval loop is ``predict_action`` at the runner's batch once per call: the
number to set beside ours is ``calls`` x the official policy time at that batch
(``benchmarks/official/policy_latency.py --batches 50``), measured on the same card.
CPU smoke run: ``--config tiny --set model.image_size=96 --episodes 4 --warm 1 --max-steps 40``.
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

from policy_latency import DTYPES, csv, device_label, host_init, param_shapes  # noqa: E402  (benchmarks/policy_latency.py)

from uva_jax.configs_io import load_config, model_config  # noqa: E402
from uva_jax.data.transforms import MinMaxNormalizer  # noqa: E402
from uva_jax.envs import pusht_physics as phys  # noqa: E402
from uva_jax.envs.pusht import make_pusht  # noqa: E402
from uva_jax.envs.samplers import states_for_seeds  # noqa: E402
from uva_jax.evaluation.backends import MJXBackend  # noqa: E402
from uva_jax.evaluation.runner import RunnerConfig, evaluate  # noqa: E402
from uva_jax.models.uva import UVA  # noqa: E402
from uva_jax.serving.policy import Policy, StreamingPolicy, enable_compilation_cache, window_from_config  # noqa: E402

DP_TEST_SEED0 = 100_000


class Timed:
    """A runner policy that adds up the wall time spent inside its calls."""

    def __init__(self, policy):
        self.policy, self.seconds, self.calls = policy, 0.0, 0
        self.accepts_device_arrays = getattr(policy, "accepts_device_arrays", False)  # the runner reads it

    def __call__(self, params, obs_history, key):
        t0 = time.perf_counter()
        out = np.asarray(self.policy(params, obs_history, key))
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        return out

    def __getattr__(self, name):
        if name == "device_call" and hasattr(self.policy, "device_call"):
            return self._device_call
        raise AttributeError(name)

    def _device_call(self, obs_history, key, continues=None):
        # the pipelined runner: nothing waits for the device, so this is the host's dispatch time only
        t0 = time.perf_counter()
        out = self.policy.device_call(obs_history, key, continues)
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        return out


class TimedBackend:
    """The MJX backend, adding up the wall time of its env chunks (the chunk's program and the
    rewards / done / coverage back to the host); everything else passes through."""

    def __init__(self, backend):
        self.backend, self.seconds = backend, 0.0

    def reset(self, *a, **k):
        return self.backend.reset(*a, **k)

    def step_chunk(self, actions):
        t0 = time.perf_counter()
        out = self.backend.step_chunk(actions)
        self.seconds += time.perf_counter() - t0
        return out

    def step_chunk_device(self, actions):
        t0 = time.perf_counter()
        out = self.backend.step_chunk_device(actions)
        self.seconds += time.perf_counter() - t0
        return out

    def step_chunk_async(self, actions):  # the pipelined runner: dispatch time only
        t0 = time.perf_counter()
        out = self.backend.step_chunk_async(actions)
        self.seconds += time.perf_counter() - t0
        return out

    @property
    def shard(self):
        return self.backend.shard


def run_row(backend, runner_policy, init, seeds, rc: RunnerConfig, warm: int, profile: str | None = None) -> dict:
    runs = []
    for rep in range(1 + warm + bool(profile)):
        timed, tb = Timed(runner_policy), TimedBackend(backend)
        traced = profile is not None and rep == 1 + warm  # one more warm run under the profiler
        t0 = time.perf_counter()
        if traced:
            import os

            os.makedirs(profile, exist_ok=True)
            with jax.profiler.trace(profile, create_perfetto_trace=True):
                res = evaluate(tb, timed, None, init, jax.random.key(rep), seeds=seeds, config=rc)
            print(f"    profiled run {rep}: {time.perf_counter() - t0:.2f} s -> {profile}", file=sys.stderr)
            continue
        res = evaluate(tb, timed, None, init, jax.random.key(rep), seeds=seeds, config=rc)
        wall = time.perf_counter() - t0
        runs.append(
            {
                "wall_s": wall,
                "policy_s": timed.seconds,
                "chunks_s": tb.seconds,
                "calls": timed.calls,
                "score": res.mean_score,
            }
        )
        print(
            f"    run {rep}: {wall:.2f} s (policy {timed.seconds:.2f} s, env chunks {tb.seconds:.2f} s, "
            f"{timed.calls} calls)",
            file=sys.stderr,
        )
    warm_runs = runs[1:] or runs
    mid = sorted(warm_runs, key=lambda r: r["wall_s"])[len(warm_runs) // 2]
    return {
        "cold_s": runs[0]["wall_s"],
        "warm_s": mid["wall_s"],
        "warm_all_s": [r["wall_s"] for r in warm_runs],
        "policy_s": mid["policy_s"],
        "env_s": mid["wall_s"] - mid["policy_s"],
        "chunks_s": mid["chunks_s"],  # of env_s: inside the env chunks (program + rewards to the host)
        "calls": mid["calls"],
        "per_call_ms": 1e3 * mid["policy_s"] / max(1, mid["calls"]),
        "mean_score": mid["score"],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paper", help="variant of configs/uva_pusht.py (tiny|small|paper)")
    p.add_argument("--config-file", default=str(ROOT / "configs/uva_pusht.py"))
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--max-steps", type=int, default=300)
    p.add_argument("--dtypes", default="bf16")
    p.add_argument("--steps", default="100", help="action-diffusion step counts")
    p.add_argument("--policies", default="stateless,streaming")
    p.add_argument(
        "--history",
        default="pipelined",
        help="where the runner keeps the observation history: pipelined (the runner's default: on the device, and"
        " no host sync inside the loop, RunnerConfig.pipelined; its policy / chunk seconds are the host's dispatch"
        " time only), device (jax arrays, a host sync per call), host (numpy), comma-separated",
    )
    p.add_argument("--warm", type=int, default=2, help="warm evaluations after the cold one")
    p.add_argument("--set", action="append", default=[], help="config override k=v (repeatable)")
    p.add_argument(
        "--variant",
        action="append",
        default=None,
        help="rows with these model overrides k=v,k=v beside --set's (repeatable; ',' = none); the params are "
        "shared, so overrides must keep their shapes",
    )
    p.add_argument("--compilation-cache", default=None)
    p.add_argument(
        "--dynamics", default=phys.DEFAULT_DYNAMICS, help="PushT physics (uva_jax.envs.pusht_physics.DYNAMICS)"
    )
    p.add_argument("--solver", default=None, help="ITERATIONS,LS_ITERATIONS[,PASSES] of MJX's Newton solver")
    p.add_argument(
        "--env-loops",
        default="host",
        help="the env chunk's loops: host (XLA's default: the host reads each iteration's predicate) | graph "
        "(CUDA graphs with the loops inside, evaluation.backends.GRAPH_LOOP_OPTIONS), comma-separated",
    )
    p.add_argument("--profile", default=None, help="trace one more warm evaluation of the first row into DIR")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.solver:
        phys.set_solver(args.dynamics, *phys.parse_solver(args.solver))
    if args.compilation_cache:
        enable_compilation_cache(args.compilation_cache)

    device, _ = device_label()
    exp = load_config(f"{args.config_file}:{args.config}", args.set)
    window = window_from_config(exp)
    base = UVA(model_config(exp))
    t0 = time.perf_counter()
    params = host_init(base)
    print(f"[{args.config}] params initialised in {time.perf_counter() - t0:.1f}s", file=sys.stderr)
    cfg = base.config
    norm = {"action": MinMaxNormalizer.from_min_max(np.zeros(cfg.act_dim), np.full(cfg.act_dim, 512.0))}
    seeds = list(range(DP_TEST_SEED0, DP_TEST_SEED0 + args.episodes))
    init = states_for_seeds(seeds)
    env = make_pusht(str(exp.get("task", "pusht")), dynamics=args.dynamics)
    backends = {}
    for loops in csv(args.env_loops):
        if loops not in ("host", "graph"):
            raise SystemExit(f"--env-loops: unknown {loops!r} (host | graph)")
        backends[loops] = MJXBackend(env, graph_loops=loops == "graph")
    rc = RunnerConfig(
        n_obs_steps=window["n_obs_steps"],
        n_action_steps=window.get("n_action_steps", 8),
        max_steps=args.max_steps,
        n_video=0,
        progress=False,
    )
    rows: list[dict] = []

    def dump() -> None:
        if args.json:
            head = {"device": device, "jax": jax.__version__, "config": args.config, "episodes": args.episodes}
            head |= {"dynamics": args.dynamics, "solver": list(phys.SOLVER[args.dynamics])}
            Path(args.json).write_text(json.dumps({**head, "rows": rows}, indent=1))

    for extra in [[kv for kv in v.split(",") if kv] for v in (args.variant or [""])]:
        vcfg = model_config(load_config(f"{args.config_file}:{args.config}", args.set + extra))
        if extra and param_shapes(UVA(vcfg)) != param_shapes(base):
            raise SystemExit(f"--variant {','.join(extra)}: changes the params' shapes (they are shared)")
        for dname in csv(args.dtypes):
            dtype = DTYPES.get(dname, dname)
            model = UVA(dataclasses.replace(vcfg, compute_dtype=dtype, vae_dtype=dtype))
            for steps in csv(args.steps, int):
                pol = Policy(model, params, norm, **window, num_steps=steps)
                for kind_ in csv(args.policies):
                    if kind_ == "stateless":
                        rp = pol.runner_policy()
                    elif kind_ == "streaming":
                        rp = StreamingPolicy(pol).runner_policy()
                    else:
                        raise SystemExit(f"--policies: unknown {kind_!r} (stateless | streaming)")
                    for where in csv(args.history):
                        if where not in ("device", "host", "pipelined"):
                            raise SystemExit(f"--history: unknown {where!r} (device | host | pipelined)")
                        rcw = dataclasses.replace(rc, device_history=where != "host", pipelined=where == "pipelined")
                        for loops, backend in backends.items():
                            what = f"{kind_}, history on {where}, env loops on {loops}, {','.join(extra) or '-'}"
                            print(f"  {args.config} {dname} {steps} steps {what}", file=sys.stderr)
                            prof, args.profile = args.profile, None  # the first row only
                            r = run_row(backend, rp, init, seeds, rcw, args.warm, prof)
                            row = {"config": args.config, "dtype": dname, "steps": steps, "policy": kind_}
                            row |= {"history": where, "env_loops": loops, "overrides": ",".join(extra) or "-"}
                            rows.append({**row, **r})
                            print(f"  {rows[-1]}", file=sys.stderr)
                            dump()
                del pol

    print(
        f"device: {device} | jax {jax.__version__} | {args.config} | {args.episodes} episodes x {args.max_steps} steps"
        f" | {args.dynamics} dynamics, solver {phys.SOLVER[args.dynamics]}"
    )
    print(
        f"{'dtype':<6}{'steps':>6}  {'policy':<10}{'history':<10}{'env':<6}{'cold s':>8}{'warm s':>8}{'policy s':>10}"
        f"{'env s':>7}{'chunks s':>9}{'calls':>6}{'ms/call':>9}  overrides"
    )
    for r in rows:
        print(
            f"{r['dtype']:<6}{r['steps']:>6}  {r['policy']:<10}{r['history']:<10}{r['env_loops']:<6}{r['cold_s']:>8.2f}"
            f"{r['warm_s']:>8.2f}{r['policy_s']:>10.2f}{r['env_s']:>7.2f}{r['chunks_s']:>9.2f}{r['calls']:>6}"
            f"{r['per_call_ms']:>9.1f}  {r['overrides']}"
        )
    dump()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
