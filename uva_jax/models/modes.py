"""Task-mode semantics: which inputs are real vs learned fake latents, and which losses apply.

| mode             | future input        | history | actions in | video loss | action loss |
|------------------|---------------------|---------|------------|------------|-------------|
| policy           | all fake            | real    | fake       | no         | yes         |
| video            | masked (tube)       | real    | fake       | yes        | no          |
| forward_dynamics | masked (tube)       | real    | real       | yes        | no          |
| inverse_dynamics | fully visible       | fake    | fake       | no         | yes         |
| policy_planner   | masked (tube)       | real    | fake       | yes        | yes         |
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from uva_jax.config import TASK_MODES, canonical_mode

# future input: 0 = all fake, 1 = masked, 2 = fully visible
_TABLE = {
    #                    future, history_real, actions_real, video_loss, action_loss
    "policy": (0, True, False, False, True),
    "video": (1, True, False, True, False),
    "forward_dynamics": (1, True, True, True, False),
    "inverse_dynamics": (2, False, False, False, True),
    "policy_planner": (1, True, False, True, True),
}
NEEDS_ACTIONS = {m for m, row in _TABLE.items() if row[2] or row[4]}


@dataclass(frozen=True)
class ModeSpec:
    future: int
    history_real: bool
    actions_real: bool
    video_loss: bool
    action_loss: bool


def mode_spec(mode: str) -> ModeSpec:
    return ModeSpec(*_TABLE[canonical_mode(mode)])


def mode_id(mode: str) -> int:
    return TASK_MODES.index(canonical_mode(mode))


def mode_tables() -> dict[str, jnp.ndarray]:
    """Per-mode-id lookup tables, for per-example (traced) modes."""
    rows = np.array([_TABLE[m] for m in TASK_MODES], dtype=np.int32)
    return {
        "future": jnp.asarray(rows[:, 0]),
        "history_real": jnp.asarray(rows[:, 1].astype(bool)),
        "actions_real": jnp.asarray(rows[:, 2].astype(bool)),
        "video_loss": jnp.asarray(rows[:, 3].astype(bool)),
        "action_loss": jnp.asarray(rows[:, 4].astype(bool)),
    }
