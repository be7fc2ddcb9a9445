"""UVA on LIBERO-10: 128x128 agent-view frames, 10-d actions (pos + rot6d + gripper), CLIP text.

Variants: ``paper`` (default, official shapes) and ``tiny``.
"""

from __future__ import annotations

from configs import common


def get_config(arg: str | None = None):
    return common.experiment(
        "uva_libero10",
        "libero10",
        arg,
        {
            "paper": lambda: common.model(image_size=128, act_dim=10, text_dim=512),
            "tiny": lambda: common.tiny_model(act_dim=10, text_dim=16, text_tokens=4),
        },
    )
