"""UVA on robomimic ToolHang: 240x240 side-view frames, 10-d absolute actions.

Variants: ``paper`` (default, official shapes; vision only as the official defaults) and ``tiny``;
``,stage=1|2`` for the two-stage recipe.

Data as the official ``task/toolhang.yaml``: no augmentation (``data_aug: false``), the action
normaliser on position only (rot6d and gripper pass through), the ``sideview_image`` camera (the
importer's default for ToolHang files). Actions: absolute 10-d (position, rot6d, gripper), i.e.
robomimic's ``image_abs`` dataset imported with ``import_episodes("hdf5", path, abs_rot6d=True)``.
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
        augment=dict(enabled=False),
        action_norm_dims=(0, 1, 2),
    )
