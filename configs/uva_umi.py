"""UVA on UMI (multi-task cup / towel / mouse): 224x224 fisheye frames, 10-d relative actions,
16-d proprioception (eef pos 3 + rot6d 6 + gripper 1 + rot-wrt-start 6) at 4 history steps
(``different_history_freq``), a proprioception head (6-d), CLIP text, modes policy + policy_planner.

Variants: ``paper`` (default, official stage-2 shapes) and ``tiny``.
"""

from __future__ import annotations

from configs import common

UMI = dict(act_dim=10, proprio_dim=16, proprio_steps=4, proprio_pred_dim=6, modes=("policy", "policy_planner"))


def get_config(arg: str | None = None):
    return common.experiment(
        "uva_umi",
        "umi",
        arg,
        {
            "paper": lambda: common.model(image_size=224, text_dim=512, compute_dtype="bfloat16", **UMI),
            "tiny": lambda: common.tiny_model(text_dim=16, text_tokens=4, **UMI),
        },
        shift_action=False,
    )
