"""``uva-info --config configs/uva_pusht.py:paper [--config.x=y ...]``: shapes and parameter counts."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

from uva_jax.cli.common import ArgumentParser, run, split_overrides

ROWS = [
    ("encoder blocks", "trunk.encoder_blocks"),
    ("decoder blocks", "trunk.decoder_blocks"),
    ("video head", "video_head"),
    ("action head", "action_head"),
    ("  of which aggregation", "action_head.aggregation"),
    ("proprio head", "proprio_head"),
    ("projections/pos-embeds", "trunk.projections_pos_embeds"),
    ("trainable", "trainable"),
    ("VAE encoder", "vae.encoder"),
    ("VAE decoder", "vae.decoder"),
    ("VAE total (frozen)", "vae"),
    ("total", "total"),
]


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="uva-info", description=__doc__)
    p.add_argument(
        "--config", required=True, help="config spec, e.g. configs/uva_pusht.py:paper (found from any directory)"
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    return p


def _dp_info(args: argparse.Namespace, mcfg) -> int:
    """Shapes and parameter counts of the Diffusion Policy baseline (``model.name = "dp_cnn"``)."""
    from uva_jax.models.registry import build_model
    from uva_jax.utils.params import count

    ab = build_model(mcfg).abstract_params()
    counts = {"obs_encoder": count(ab["obs_encoder"]), "unet": count(ab["unet"])}
    counts["trainable"] = counts["total"] = counts["obs_encoder"] + counts["unet"]
    shapes = {
        "observations": f"{mcfg.n_obs_steps} frames {mcfg.image_size}^2 (crop {mcfg.crop_size}) + agent_pos "
        f"-> global cond {mcfg.global_cond_dim}",
        "actions": f"horizon {mcfg.horizon} x {mcfg.act_dim}, executed from step {mcfg.action_offset}",
        "unet": f"down_dims {list(mcfg.down_dims)}, kernel {mcfg.kernel_size}",
        "diffusion": f"DDPM {mcfg.num_train_timesteps} train / {mcfg.num_inference_steps} inference steps",
    }
    if args.json:
        print(json.dumps({"config": args.config, "shapes": shapes, "params": counts}, indent=2))
        return 0
    print(f"config: {args.config}  (dp_cnn)")
    for k, v in shapes.items():
        print(f"  {k:<12} {v}")
    print(f"{'parameters':<26}{'count':>14}{'M':>10}")
    for label, key in (("obs encoder", "obs_encoder"), ("unet", "unet"), ("total (trainable)", "total")):
        print(f"{label:<26}{counts[key]:>14,}{counts[key] / 1e6:>10.2f}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    overrides = split_overrides(parser, rest)
    return run("uva-info", lambda: _info(args, overrides))


def _info(args: argparse.Namespace, overrides: Sequence[str]) -> int:
    import jax

    from uva_jax.configs_io import load_config, model_config
    from uva_jax.models.uva import UVA
    from uva_jax.utils.params import group_counts

    cfg = load_config(args.config, overrides)
    mcfg = model_config(cfg)
    if getattr(mcfg, "name", "uva") == "dp_cnn":
        return _dp_info(args, mcfg)
    model = UVA(mcfg)
    counts = group_counts(jax.eval_shape(model.init, jax.random.key(0)))
    shapes = {
        "frames": f"{mcfg.n_history} history + {mcfg.n_future} future, {mcfg.image_size}^2 -> {mcfg.vae.resolution}^2",
        "latent grid": f"{mcfg.grid}x{mcfg.grid}x{mcfg.token_dim} ({mcfg.tokens_per_frame} tokens/frame)",
        "sequence": f"{mcfg.seq_len} tokens" + (f" + {mcfg.text_tokens} text" if mcfg.text_dim else ""),
        "actions": f"{mcfg.n_actions} x {mcfg.act_dim} ({mcfg.actions_per_frame}/frame, each x{mcfg.action_repeat})",
        "trunk": f"d={mcfg.trunk.width}, {mcfg.trunk.encoder_depth}+{mcfg.trunk.decoder_depth} blocks, "
        f"{mcfg.trunk.num_heads} heads",
        "modes": ", ".join(mcfg.modes),
    }
    if args.json:
        print(json.dumps({"config": args.config, "shapes": shapes, "params": counts}, indent=2))
        return 0
    print(f"config: {args.config}  (task {cfg.get('task', '?')})")
    for k, v in shapes.items():
        print(f"  {k:<12} {v}")
    print(f"{'parameters':<26}{'count':>14}{'M':>10}")
    for label, key in ROWS:
        n = counts[key]
        if n == 0 and key == "proprio_head":
            continue
        print(f"{label:<26}{n:>14,}{n / 1e6:>10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
