"""UVA on robomimic ToolHang: 240x240 side-view frames, 10-d absolute actions.

Variants: ``paper`` (default, official shapes; vision only as the official defaults) and ``tiny``.
"""

from __future__ import annotations

from configs import common


def get_config(arg: str | None = None):
    return common.experiment(
        "uva_toolhang",
        "toolhang",
        arg,
        {
            "paper": lambda: common.model(image_size=240, act_dim=10),
            "tiny": lambda: common.tiny_model(act_dim=10),
        },
    )
