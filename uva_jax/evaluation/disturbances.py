"""Visual-disturbance presets for policy evaluation (the paper's robustness table): the policy is
trained on the normal look and evaluated with a changed background color, background distractor
objects, or a changed goal color. Each preset is an :class:`uva_jax.envs.render.RenderOptions`."""

from __future__ import annotations

from uva_jax.envs.render import RenderOptions

PRESETS: dict[str, RenderOptions] = {
    "none": RenderOptions(),
    "background": RenderOptions(background=(200, 220, 255)),  # light blue instead of white
    "distractors": RenderOptions(
        distractors=(
            (90.0, 110.0, 28.0, (230, 120, 40)),
            (420.0, 90.0, 22.0, (150, 60, 200)),
            (110.0, 420.0, 24.0, (40, 170, 170)),
            (400.0, 410.0, 30.0, (200, 200, 60)),
        )
    ),
    "goal_color": RenderOptions(goal_color=(255, 170, 200)),  # pink instead of light green
}


def render_options(name: str) -> RenderOptions:
    if name not in PRESETS:
        raise ValueError(f"unknown disturbance {name!r} ({' | '.join(PRESETS)})")
    return PRESETS[name]
