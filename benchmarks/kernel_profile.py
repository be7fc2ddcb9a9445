"""Where a jitted program's device time goes: trace a few calls with the JAX profiler (perfetto
JSON, no TensorBoard needed), then sum the device-side events by kernel name and by coarse class.

Used by ``benchmarks/train_step.py --profile DIR`` and ``benchmarks/policy_latency.py --profile DIR``;
also runnable on a saved trace: ``python benchmarks/kernel_profile.py TRACE.json.gz``.
"""

from __future__ import annotations

import glob
import gzip
import json
import os
import re
import sys
from collections import defaultdict
from collections.abc import Callable

# coarse classes, first match wins (kernel names of cuBLAS/cuDNN/XLA-emitted fusions)
CLASSES = (
    # attention by its own words only: cuDNN's convolution kernels carry "cudnn" / "xmma" / "gemm"
    # too ("sm90_xmma_fprop_implicit_gemm_..._cudnn"); "convert" (XLA fusions) is not a convolution
    ("attention", re.compile(r"flash|fmha|sdpa|attn", re.I)),
    ("convolution", re.compile(r"conv(?!ert)|implicit|winograd|fprop|dgrad|wgrad", re.I)),
    ("matmul", re.compile(r"gemm|nvjet|xmma|cutlass|cublas|wgmma|dot|matmul|sm90|sm80", re.I)),
    ("rng", re.compile(r"rng|threefry|philox|random", re.I)),
    ("reduction", re.compile(r"reduce|reduction|softmax|norm", re.I)),
    ("copy/transpose", re.compile(r"copy|transpose|memcpy|memset|concatenate|dynamic.update|slice", re.I)),
    ("elementwise/fusion", re.compile(r"fusion|loop|input|elementwise|convert|broadcast", re.I)),
)


def classify(name: str) -> str:
    for cls, pat in CLASSES:
        if pat.search(name):
            return cls
    return "other"


def _device_pids(events: list[dict]) -> set[int]:
    pids = set()
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            pname = str(e.get("args", {}).get("name", ""))
            if re.search(r"/device:(GPU|TPU)|gpu|stream", pname, re.I) and "host" not in pname.lower():
                pids.add(e["pid"])
    return pids


def _threads(events: list[dict], pids: set[int]) -> tuple[set, set]:
    """(kernel stream threads, "XLA Ops" threads) of the device processes. A device process also
    carries derived lines (XLA Modules / XLA Ops / launch stats) that repeat the kernels' time."""
    names = {
        (e["pid"], e.get("tid")): str(e.get("args", {}).get("name", ""))
        for e in events
        if e.get("ph") == "M" and e.get("name") == "thread_name" and e.get("pid") in pids
    }
    streams = {k for k, v in names.items() if re.match(r"stream", v, re.I)}
    ops = {k for k, v in names.items() if re.search(r"xla ops", v, re.I)}
    if not streams:  # no "Stream #n" lines: take every line but the derived ones
        derived = re.compile(r"xla (ops|modules)|launch|steps|source|framework|tensorflow", re.I)
        streams = {k for k, v in names.items() if not derived.search(v)}
    return streams, ops


def _top(by_name: dict, count: dict, per: float, n_calls: int, top: int) -> list[dict]:
    rows = sorted(by_name.items(), key=lambda kv: -kv[1])[:top]
    return [{"kernel": k[:160], "ms": v / per, "n": count[k] / max(n_calls, 1)} for k, v in rows]


def summarize_trace(path: str, n_calls: int, top: int = 25) -> dict:
    """Sum device events of a perfetto/chrome trace by kernel name; times in ms per call."""
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    pids = _device_pids(events)
    streams, op_threads = _threads(events, pids)
    by_name: dict[str, float] = defaultdict(float)
    count: dict[str, int] = defaultdict(int)
    op_time: dict[str, float] = defaultdict(float)
    op_count: dict[str, int] = defaultdict(int)
    t_lo, t_hi = float("inf"), float("-inf")
    for e in events:
        if e.get("ph") != "X" or e.get("pid") not in pids:
            continue
        where = (e["pid"], e.get("tid"))
        if where in op_threads:
            name = re.sub(r"\.\d+$", "", str(e.get("name", "?")))  # fusion.123 -> fusion
            op_time[name] += float(e.get("dur", 0.0))
            op_count[name] += 1
            continue
        if where not in streams:
            continue
        dur = float(e.get("dur", 0.0))  # microseconds
        name = str(e.get("name", "?"))
        args = e.get("args") or {}
        op = args.get("hlo_op") or args.get("tf_op") or ""
        key = f"{name} [{op}]" if op and op != name else name
        by_name[key] += dur
        count[key] += 1
        t_lo, t_hi = min(t_lo, float(e["ts"])), max(t_hi, float(e["ts"]) + dur)
    total = sum(by_name.values())
    by_class: dict[str, float] = defaultdict(float)
    for k, v in by_name.items():
        by_class[classify(k)] += v
    per = max(n_calls, 1) * 1e3
    return {
        "trace": path,
        "device_pids": sorted(pids),
        "calls": n_calls,
        "kernel_ms_per_call": total / per,
        "span_ms_per_call": (t_hi - t_lo) / per if total else 0.0,
        "kernels_per_call": sum(count.values()) / max(n_calls, 1),
        "by_class_ms": {k: v / per for k, v in sorted(by_class.items(), key=lambda kv: -kv[1])},
        "top": _top(by_name, count, per, n_calls, top),
        "top_xla_ops": _top(op_time, op_count, per, n_calls, 15),
    }


def format_summary(s: dict) -> str:
    lines = [
        f"  device kernels {s['kernel_ms_per_call']:.2f} ms/call over a {s['span_ms_per_call']:.2f} ms span, "
        f"{s['kernels_per_call']:.0f} kernels/call"
    ]
    tot = s["kernel_ms_per_call"] or 1.0
    lines.append("  by class: " + ", ".join(f"{k} {v:.2f} ms ({v / tot:.0%})" for k, v in s["by_class_ms"].items()))
    for r in s["top"]:
        lines.append(f"  {r['ms']:9.3f} ms {r['n']:6.1f}x  {r['kernel']}")
    if s.get("top_xla_ops"):
        lines.append("  XLA ops (HLO names, digits stripped):")
        for r in s["top_xla_ops"]:
            lines.append(f"  {r['ms']:9.3f} ms {r['n']:6.1f}x  {r['kernel']}")
    return "\n".join(lines)


def profile_calls(fn: Callable[[], object], n_calls: int, log_dir: str, top: int = 25) -> dict | None:
    """Trace ``n_calls`` calls of ``fn`` (which must block until done) and summarise; None if the
    profiler is unavailable or wrote no perfetto trace."""
    import jax

    os.makedirs(log_dir, exist_ok=True)
    try:
        with jax.profiler.trace(log_dir, create_perfetto_trace=True):
            for _ in range(n_calls):
                fn()
    except Exception as e:  # profiler plugin missing, CUPTI unavailable, ...
        print(f"  profile failed: {type(e).__name__}: {e}", file=sys.stderr)
        return None
    traces = sorted(
        glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True), key=os.path.getmtime
    )
    if not traces:
        print(f"  profile: no perfetto trace under {log_dir}", file=sys.stderr)
        return None
    return summarize_trace(traces[-1], n_calls, top)


if __name__ == "__main__":
    path = sys.argv[1]
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 1
    print(format_summary(summarize_trace(path, n)))
