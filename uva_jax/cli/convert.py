"""``uva-convert {official,mar,vae,inspect}``: official PyTorch checkpoints -> a uva_jax checkpoint dir.

  uva-convert official --ckpt latest.ckpt --out DIR [--config configs/uva_pusht.py:paper]
      UVA workspace checkpoint (state_dicts.ema_model): full params incl. "vae", normalizers in meta.
      DIR works with restore_params(DIR), train.init_from=DIR and train.vae_checkpoint=DIR.
  uva-convert mar --ckpt checkpoint-last.pth --out DIR [--config ...]
      MAR-B (model_ema): name+shape matching into trunk / video head, as the official loader;
      only the copied params are written (use as train.init_from; the rest stays initialised).
  uva-convert vae --ckpt kl16.ckpt --out DIR [--config ...]
      The KL-16 VAE (key "model"): params with the layout of params["vae"] (train.vae_checkpoint,
      vae_trainer.load_vae_params).
  uva-convert inspect --ckpt FILE [--key K] [--json]
      List the tensors of a checkpoint (name, shape, dtype).

Inputs: torch.save files (read with torch if installed, else with a torch-free pickle reader),
.npz or .safetensors flat state dicts. Every source key is used or dropped for a stated reason;
the report is written to DIR/conversion_report.json (and --report). The checkpoint's ``state``
item is a placeholder ({"converted": 0}): DIR is for loading params, not for resuming training.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from uva_jax.cli.common import ArgumentParser, cli_path, run, split_overrides

DEFAULT_CONFIG = "configs/uva_pusht.py:paper"  # the project's config: found from any directory


def build_parser() -> argparse.ArgumentParser:
    from uva_jax.convert.official import DEFAULT_KEYS
    from uva_jax.convert.torch_io import READERS

    p = ArgumentParser(prog="uva-convert", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="kind", required=True)
    helps = {
        "official": "UVA workspace checkpoint (policy EMA) -> full params + normalizers",
        "mar": "MAR checkpoint (model_ema) -> trunk / video-head init (name+shape matching)",
        "vae": "KL-16 VAE checkpoint (key 'model') -> params['vae'] layout",
    }
    for kind, h in helps.items():
        s = sub.add_parser(kind, help=h, description=h)
        s.add_argument("--ckpt", required=True, type=cli_path, help="torch.save file, .npz or .safetensors")
        s.add_argument(
            "--out", required=True, type=cli_path, help="output checkpoint directory (must not hold a step 0)"
        )
        s.add_argument("--config", default=DEFAULT_CONFIG, help=f"target model config (default {DEFAULT_CONFIG})")
        s.add_argument(
            "--key", default=DEFAULT_KEYS[kind], help=f"state dict inside the file (default {DEFAULT_KEYS[kind]})"
        )
        s.add_argument("--reader", choices=READERS, default="auto", help="torch.save reader (default auto)")
        s.add_argument("--allow-unknown", action="store_true", help="drop source keys with no place in the target")
        if kind == "official":
            s.add_argument("--partial", action="store_true", help="allow target params missing from the checkpoint")
        s.add_argument("--report", type=cli_path, help="also write the conversion report (JSON) here")
        s.add_argument("--no-hash", action="store_true", help="skip the sha256 of the input file")
        s.add_argument("--quiet", action="store_true")
    s = sub.add_parser("inspect", help="list the tensors of a checkpoint")
    s.add_argument("--ckpt", required=True, type=cli_path)
    s.add_argument("--key", default=None, help="state dict inside the file (e.g. state_dicts.ema_model)")
    s.add_argument("--reader", choices=READERS, default="auto")
    s.add_argument("--json", action="store_true", help="print a manifest JSON instead of a table")
    return p


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 24), b""):
            h.update(chunk)
    return h.hexdigest()


def _inspect(args: argparse.Namespace) -> int:
    import numpy as np

    from uva_jax.convert.torch_io import load_state_dict

    sd, info = load_state_dict(args.ckpt, args.key, reader=args.reader)
    if args.json:
        keys = {k: {"shape": list(np.shape(v)), "dtype": str(np.asarray(v).dtype)} for k, v in sd.items()}
        print(json.dumps({"source": info, "count": len(keys), "keys": keys}, indent=1))
        return 0
    n = 0
    for k, v in sd.items():
        print(f"{k:<72} {str(tuple(v.shape)):<22} {v.dtype}")
        n += int(np.prod(v.shape))
    print(f"{len(sd)} tensors, {n:,} elements ({info['format']}, reader {info['reader']})")
    return 0


def convert_checkpoint(
    kind: str,
    ckpt: str,
    out: str,
    *,
    config: str = DEFAULT_CONFIG,
    overrides: Sequence[str] = (),
    key: str | None = None,
    reader: str = "auto",
    allow_unknown: bool = False,
    partial: bool = False,
    file_hash: bool = True,
) -> dict[str, Any]:
    """Convert and write ``out`` (a CheckpointManager directory with step 0). Returns the report."""
    import jax
    import numpy as np

    from uva_jax.configs_io import load_config, model_config
    from uva_jax.convert import official as conv
    from uva_jax.convert.torch_io import load_state_dict
    from uva_jax.models.uva import UVA
    from uva_jax.utils.checkpoints import CheckpointManager

    key = conv.DEFAULT_KEYS[kind] if key is None else key
    if (Path(out) / "0").exists():
        raise FileExistsError(f"{out}/0 already exists; choose a new --out directory")
    cfg = load_config(config, overrides)
    if kind == "vae" and "model" not in cfg and "vae" in cfg:  # a VAE training config (configs/vae_pusht.py)
        from uva_jax.config import VAEConfig, _build

        vae_cfg = _build(VAEConfig, cfg.vae.to_dict(), "vae")
        mcfg = None
    else:
        mcfg = model_config(cfg)
        vae_cfg = mcfg.vae
    sd, info = load_state_dict(ckpt, key, reader=reader)
    sd = conv.strip_module_prefix(sd)
    info.update(kind=kind, n_tensors=len(sd))
    if file_hash:
        info["sha256"] = _sha256(ckpt)
    src_dtypes = sorted({str(v.dtype) for v in sd.values()})

    if kind == "vae":
        from uva_jax.training.vae_trainer import init_vae_params

        target = {"vae": jax.eval_shape(lambda: init_vae_params(vae_cfg, jax.random.key(0)))}
    else:
        target = UVA(mcfg).abstract_params()
    params, plan = conv.convert(sd, target, kind, allow_missing=partial or kind == "mar", allow_unknown=allow_unknown)
    if not plan.entries:
        raise conv.ConversionError(f"no tensor of {ckpt} (key {key!r}) matches the target model of {config}")
    normalizers = conv.normalizers_from_state_dict(sd, plan) if kind == "official" else {}
    del sd  # the raw storages (only the "copy" leaves keep theirs alive)
    report = plan.report()
    report.update(source=info, source_dtypes=src_dtypes, config=config, overrides=list(overrides))
    summary = {k: v for k, v in report.items() if k != "copied"}
    meta: dict[str, Any] = {"source": info, "conversion": summary, "converter": "uva_jax.convert (uva-convert)"}
    if kind == "vae":
        params = params.get("vae", {})
        meta.update(kind="vae", config=dataclasses.asdict(vae_cfg))
    else:
        meta.update(
            kind="uva" if kind == "official" else "mar_init",
            model=dataclasses.asdict(mcfg),
            config=json.loads(cfg.to_json_best_effort()),
        )
        if kind == "official":
            meta["normalizers"] = normalizers
            report["normalizers_converted"] = meta["normalizers"]
    meta["state_note"] = (
        "the 'state' item is a placeholder ({'converted': 0}); load this checkpoint with restore_params / "
        "train.init_from / train.vae_checkpoint, do not resume training from it"
    )
    os.makedirs(out, exist_ok=True)
    with CheckpointManager(out, save_every=1, keep_last=1, async_save=False) as mgr:
        mgr.save(0, state={"converted": np.zeros((), np.int32)}, params=params, meta=meta, force=True)
    Path(out, "conversion_report.json").write_text(json.dumps(report, indent=1))
    return report


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    overrides = split_overrides(parser, rest)
    return run(f"uva-convert {args.kind}", lambda: _convert(args, overrides))


def _convert(args: argparse.Namespace, overrides: Sequence[str]) -> int:
    if args.kind == "inspect":
        return _inspect(args)
    report = convert_checkpoint(
        args.kind,
        args.ckpt,
        args.out,
        config=args.config,
        overrides=overrides,
        key=args.key,
        reader=args.reader,
        allow_unknown=args.allow_unknown,
        partial=getattr(args, "partial", False),
        file_hash=not args.no_hash,
    )
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=1))
    if not args.quiet:
        print(
            f"uva-convert {args.kind}: {report['n_copied']} arrays copied, {len(report['dropped'])} source keys "
            f"dropped, {len(report['kept_initialised'])} target params kept initialised"
            + (f", {len(report['unknown'])} unknown keys dropped" if report["unknown"] else "")
            + f" -> {args.out} (reader {report['source']['reader']})"
        )
        for k, why in report["dropped"].items():
            print(f"  dropped {k}: {why}")
        if report["normalizers"]:
            print(f"  normalizers: {', '.join(report['normalizers'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
