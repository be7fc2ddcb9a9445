"""UVA on UMI (multi-task cup / towel / mouse): 224x224 fisheye frames, 10-d relative actions,
16-d proprioception (eef pos 3 + rot6d 6 + gripper 1 + rot-wrt-start 6) at 4 history steps
(``different_history_freq``), a proprioception head (6-d), CLIP text, modes policy + policy_planner.

Variants: ``paper`` (default, official stage-2 shapes) and ``tiny``; ``,stage=1`` is the official
stage 1 (video only, no proprioception input or head), ``,stage=2`` the joint model from it.

Data as the official ``task/umi_lazy.yaml`` / ``umi_multi.yaml`` where our augmentation has the
operation: crop 208 of 224 (p 0.5), ColorJitter(0.3, 0.4, 0.5, 0.08) (p 0.8),
Gaussian blur 5 (sigma 0.1-2, p 0.5); no normaliser (``normalizer_type: none``). Not here:
random sharpness / autocontrast / grayscale, the cup task's mirror mask, UMI's pose processing
(relative eef poses and actions from the raw SLAM poses), the x3 downsampling and the random
history frames (see docs/FIDELITY.md, "Not implemented yet").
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
        stage1_model=dict(proprio_dim=0, proprio_steps=0, proprio_pred_dim=0),
        shift_action=False,
        # crop p 0.5 and blur 5 / sigma (0.1, 2) / p 0.5 are common.data()'s defaults, as in umi_lazy.yaml
        augment=dict(crop=208, color_jitter=(0.3, 0.4, 0.5, 0.08), color_jitter_p=0.8),
        action_norm_dims=(),
    )
