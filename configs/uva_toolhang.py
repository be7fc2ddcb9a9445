"""UVA on robomimic ToolHang: 240x240 side-view frames, 10-d absolute actions.

Variants: ``paper`` (default, official shapes; vision only as the official defaults) and ``tiny``.
"""

from __future__ import annotations

from configs import common


def get_config(arg: str | None = None):
    a = common.parse_arg(arg)
    variant = a.variant or "paper"
    cfg = common.mlc.ConfigDict()
    cfg.task = "toolhang"
    cfg.variant = variant
    cfg.seed = 42
    cfg.data = common.data()
    if variant == "paper":
        cfg.model = common.model(image_size=240, act_dim=10)
    elif variant == "tiny":
        cfg.model = common.tiny_model(act_dim=10)
    else:
        raise ValueError(f"uva_toolhang: unknown variant {variant!r} (paper|tiny)")
    return cfg
