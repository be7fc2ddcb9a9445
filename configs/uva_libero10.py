"""UVA on LIBERO-10: 128x128 agent-view frames, 10-d actions (pos + rot6d + gripper), CLIP text.

Variants: ``paper`` (default, official shapes) and ``tiny``; ``,stage=1|2`` for the official
two-stage recipe (``train_uva_libero10.sh``: video-only from MAR-B, then joint).

Data as the official ``task/libero10.yaml``: per-clip ColorJitter(0.2, 0.2, 0.2, 0.05) only (no
crop or blur), the action normaliser on position only (rot6d and gripper pass through). The
importer (``import_episodes("hdf5", ...)``) flips raw LIBERO frames upright as the official dataset
does. Text: ``--config.data.text_features=FILE`` (``{instruction: 512-d CLIP text feature}``,
computed offline; ``uva_jax/data/text_features.py``). Still needed from the user: absolute 10-d
actions (the official replays LIBERO's delta actions in the simulator and converts the rotation to
rot6d; see docs/FIDELITY.md, "Not implemented yet").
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
        augment=dict(enabled=True, crop=0, blur_p=0.0, color_jitter=(0.2, 0.2, 0.2, 0.05)),
        action_norm_dims=(0, 1, 2),
    )
