"""Parameter-tree utilities: flattening, counting, grouping as the official model reports them."""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from typing import Any


def flatten(tree: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """Yield ``("a.b.0.kernel", leaf)`` pairs in sorted key order."""
    for k in sorted(tree, key=str):
        v = tree[k]
        path = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            yield from flatten(v, path)
        else:
            yield path, v


def count(tree: Mapping[str, Any]) -> int:
    return sum(math.prod(leaf.shape) for _, leaf in flatten(tree))


# (group name, predicate over the dotted path); the first matching group wins.
GROUPS: list[tuple[str, Any]] = [
    ("trunk.encoder_blocks", lambda p: p.startswith("trunk.encoder_blocks.")),
    ("trunk.decoder_blocks", lambda p: p.startswith("trunk.decoder_blocks.")),
    ("trunk.projections_pos_embeds", lambda p: p.startswith("trunk.")),
    ("video_head", lambda p: p.startswith("video_head.")),
    ("action_head.aggregation", lambda p: p.startswith("action_head.agg.")),
    ("action_head.diffusion_mlp", lambda p: p.startswith("action_head.")),
    ("proprio_head", lambda p: p.startswith("proprio_head.")),
    ("vae.encoder", lambda p: p.startswith("vae.encoder.") or p.startswith("vae.quant_conv.")),
    ("vae.decoder", lambda p: p.startswith("vae.decoder.") or p.startswith("vae.post_quant_conv.")),
]


def is_trainable(path: str) -> bool:
    """The VAE is frozen (official: requires_grad=False, not in the optimizer)."""
    return not path.startswith("vae.")


def group_counts(tree: Mapping[str, Any]) -> dict[str, int]:
    out = {name: 0 for name, _ in GROUPS}
    for path, leaf in flatten(tree):
        n = math.prod(leaf.shape)
        for name, pred in GROUPS:
            if pred(path):
                out[name] += n
                break
        else:
            raise KeyError(f"parameter {path} belongs to no group")
    out["action_head"] = out["action_head.aggregation"] + out["action_head.diffusion_mlp"]
    out["trainable"] = sum(math.prod(leaf.shape) for p, leaf in flatten(tree) if is_trainable(p))
    out["vae"] = out["vae.encoder"] + out["vae.decoder"]
    out["total"] = out["trainable"] + out["vae"]
    return out
