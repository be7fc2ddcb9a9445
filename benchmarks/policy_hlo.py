"""Write the optimised HLO of the compiled policy program, to read its fusions beside a profile.

    python benchmarks/policy_hlo.py [--config paper] [--dtype bf16] [--batch 50] [--steps 100] --out FILE

The program is ``serving.Policy``'s (uint8 frames -> env-unit actions, random weights), compiled
for this machine's first device; a kernel name in a trace (``loop_multiply_fusion_31``) is a
fusion's name in this text. The top of the file lists the fusions with the most instructions.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import re
import sys
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
for _p in (str(ROOT), str(ROOT / "benchmarks")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from policy_latency import DTYPES, device_label, host_init  # noqa: E402

from uva_jax.configs_io import load_config, model_config  # noqa: E402
from uva_jax.data.transforms import MinMaxNormalizer  # noqa: E402
from uva_jax.models.uva import UVA  # noqa: E402
from uva_jax.serving.policy import Policy, window_from_config  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paper")
    p.add_argument("--config-file", default=str(ROOT / "configs/uva_pusht.py"))
    p.add_argument("--set", action="append", default=[], help="config override k=v (repeatable)")
    p.add_argument("--dtype", default="bf16")
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)

    exp = load_config(f"{args.config_file}:{args.config}", args.set)
    base = UVA(model_config(exp))
    dtype = DTYPES.get(args.dtype, args.dtype)
    model = UVA(dataclasses.replace(base.config, compute_dtype=dtype, vae_dtype=dtype))
    cfg = model.config
    norm = {"action": MinMaxNormalizer.from_min_max(np.zeros(cfg.act_dim), np.full(cfg.act_dim, 512.0))}
    pol = Policy(model, host_init(base), norm, **window_from_config(exp), num_steps=args.steps)
    s = pol.layout.image_size
    inputs = {"history_frames": np.zeros((args.batch, pol.layout.n_history, s, s, 3), np.uint8)}
    fn, ms = pol.compiled(inputs, pol._key_input(0))
    text = fn.as_text()
    sizes = collections.Counter()
    name = None
    for line in text.splitlines():
        m = re.match(r"\s*(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$", line)
        if m:
            name = m.group(1)
        elif name and "=" in line:
            sizes[name] += 1
    head = [f"# {device_label()[0]} | jax {jax.__version__} | {args.config} {args.dtype} B={args.batch}"]
    head += [f"# {args.steps} steps | compiled in {ms / 1e3:.1f} s | computations by instruction count:"]
    head += [f"#   {n:6d}  {c}" for c, n in sizes.most_common(40)]
    Path(args.out).write_text("\n".join(head) + "\n" + text)
    print(f"wrote {args.out} ({len(text) / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
