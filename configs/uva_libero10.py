"""UVA on LIBERO-10: 128x128 agent-view frames, 10-d actions (pos + rot6d + gripper), CLIP text.

Variants: ``paper`` (default, official shapes) and ``tiny``.
"""

from __future__ import annotations

from configs import common


def get_config(arg: str | None = None):
    a = common.parse_arg(arg)
    variant = a.variant or "paper"
    cfg = common.mlc.ConfigDict()
    cfg.task = "libero10"
    cfg.variant = variant
    cfg.seed = 42
    cfg.data = common.data()
    if variant == "paper":
        cfg.model = common.model(image_size=128, act_dim=10, text_dim=512)
    elif variant == "tiny":
        cfg.model = common.tiny_model(act_dim=10, text_dim=16, text_tokens=4)
    else:
        raise ValueError(f"uva_libero10: unknown variant {variant!r} (paper|tiny)")
    return cfg
