"""robomimic / LIBERO hdf5 demo files.

Layout::

    data/                      attrs: "problem_info" (LIBERO: JSON with "language_instruction"), "env_args", ...
      demo_0/
        actions                (T, act_dim) float
        obs/<image_key>        (T, H, W, 3) uint8   robomimic "agentview_image", LIBERO "agentview_rgb"
        obs/<low-dim keys>     (T, d)  robomimic robot0_eef_pos / robot0_eef_quat / robot0_gripper_qpos,
                                       LIBERO ee_pos / ee_ori / gripper_states / joint_states
      demo_1/ ...

Demos are read in numeric order of ``k`` in ``demo_k`` (demo_2 before demo_10). Low-dim keys are concatenated, in
the order given, into ``state``. Language: the ``language`` option, else ``problem_info["language_instruction"]``,
else derived from the file name the way the LIBERO file names encode it
(``KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5`` -> ``"turn on the stove"``: leading upper-case scene tokens and the
``_demo`` suffix dropped, underscores to spaces; ``official_language=True``: the official string, scene kept).
LIBERO images are stored upside down: for LIBERO files (``problem_info`` or ``agentview_rgb``) the importer applies
what official UVA does (``rot90(k=2)`` over H, W then a flip along W, i.e. a vertical flip) unless the call gives an
orientation (``libero_orient``, ``rot90_k`` / ``flip_w``). ``abs_rot6d=True`` stores absolute 7-d actions as the
official 10-d ``[pos, rot6d, gripper]``; it refuses delta actions (LIBERO files, or ``env_args`` with a delta
controller).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from data_pipelines.importers import DataError, Episode, emit_episodes, guard
from uva_jax.data.rotations import abs_actions_to_rot6d

ROBOMIMIC_STATE_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
LIBERO_STATE_KEYS = ("ee_pos", "ee_ori", "gripper_states")
# third-person cameras first (the official LIBERO / robomimic configs: agentview; ToolHang: sideview)
IMAGE_KEY_CANDIDATES = ("agentview_image", "agentview_rgb", "sideview_image")
WRIST_KEY_MARKERS = ("eye_in_hand", "wrist")


def language_from_filename(path: str | os.PathLike[str]) -> str:
    """``.../KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5`` -> ``"turn on the stove"`` (LIBERO naming)."""
    stem = os.path.basename(os.fspath(path))
    stem = re.sub(r"(\.hdf5|\.h5)$", "", stem)
    stem = re.sub(r"_demo$", "", stem)
    words = stem.split("_")
    while words and words[0] and words[0] == words[0].upper() and any(c.isalpha() for c in words[0]):
        words.pop(0)  # KITCHEN, SCENE3, LIVING, ROOM, ...
    return " ".join(w for w in words if w)


def official_libero_language(path: str | os.PathLike[str]) -> str:
    """The instruction string the official LIBERO dataset and runner give CLIP: the file name without
    ``_demo.hdf5``, underscores as spaces, the scene prefix kept (``"KITCHEN SCENE3 turn on the stove"``)."""
    stem = os.path.basename(os.fspath(path))
    stem = re.sub(r"(_demo)?(\.hdf5|\.h5)$", "", stem)
    return " ".join(stem.split("_"))


def _delta_controller(env_args: Any) -> bool:
    """Whether robomimic's ``env_args`` attribute says the controller takes delta actions."""
    if env_args is None:
        return False
    try:
        args = json.loads(env_args.decode() if isinstance(env_args, bytes) else str(env_args))
        ctrl = args.get("env_kwargs", {}).get("controller_configs", {})
    except (ValueError, AttributeError):
        return False
    return bool(ctrl.get("control_delta", False)) if isinstance(ctrl, dict) else False


def _demo_index(name: str) -> int:
    m = re.fullmatch(r"demo_(\d+)", name)
    return int(m.group(1)) if m else -1


def iter_episodes(
    path: str | os.PathLike[str],
    *,
    image_key: str | None = None,
    action_key: str = "actions",
    state_keys: Sequence[str] | None = None,
    language: str | None = None,
    language_from_name: bool = True,
    official_language: bool = False,
    libero_orient: bool | None = None,
    rot90_k: int = 0,
    flip_w: bool = False,
    demos: Sequence[str] | None = None,
    abs_rot6d: bool = False,
    drop_actions: bool = False,
    skip_bad: bool = False,
    allow_nan: bool = False,
    min_length: int = 1,
) -> Iterator[Episode]:
    """Yield the demos of a robomimic / LIBERO hdf5 file as episodes.

    Args:
        path: the ``.hdf5`` file.
        image_key: obs key of the camera (default: ``agentview_image``, ``agentview_rgb`` or
            ``sideview_image``, whichever exists, else the first image key that is not a wrist /
            eye-in-hand camera).
        action_key: dataset of actions in each demo; if no demo has it the file is action-free.
        state_keys: low-dim obs keys concatenated into ``state``; default the robomimic or LIBERO eef/gripper keys
            when all present, else no state. Pass ``()`` for none.
        language: instruction for every demo (overrides the file's ``problem_info`` and the file name).
        language_from_name: fall back to :func:`language_from_filename` when the file has no instruction.
        official_language: use :func:`official_libero_language` (the string the official LIBERO
            code encodes with CLIP, scene prefix kept) instead of ``problem_info``; needed to compute
            text features that match an official checkpoint.
        libero_orient: shortcut for ``rot90_k=2, flip_w=True`` (a vertical flip: raw LIBERO frames
            are stored upside down, and the official dataset flips them). ``None`` (default): on
            for LIBERO files (a ``problem_info`` attribute or ``agentview_rgb`` frames), off else.
        rot90_k, flip_w: image re-orientation, applied in that order.
        demos: demo group names to read (default all ``demo_*`` in numeric order).
        abs_rot6d: the actions are absolute ``[pos, axis-angle, gripper]`` (7-d, or 14-d dual arm;
            robomimic's ``*_abs`` datasets): store them as the official ``[pos, rot6d, gripper]``
            (10-d / 20-d), the layout the ToolHang / LIBERO configs train on
            (:func:`uva_jax.data.rotations.abs_actions_to_rot6d`).
        drop_actions, skip_bad, allow_nan, min_length: see :mod:`data_pipelines.importers`.
    """
    import h5py

    source = os.fspath(path)
    if not os.path.isfile(source):
        raise DataError("file not found", source=source, field="<file>")
    f = guard(lambda: h5py.File(source, "r"), source=source, field="<file>")
    with f:
        if "data" not in f:
            raise DataError("no 'data' group", source=source, field="data")
        data = f["data"]
        lang = language
        if lang is None and official_language:
            lang = official_libero_language(source)
        if lang is None and "problem_info" in data.attrs:
            raw = data.attrs["problem_info"]
            raw = raw.decode() if isinstance(raw, bytes) else str(raw)
            info = guard(lambda: json.loads(raw), source=source, field="problem_info")
            lang = info.get("language_instruction") if isinstance(info, dict) else None
            if isinstance(lang, list):  # some LIBERO files store the instruction as a list of words / strings
                lang = " ".join(lang)
        if lang is None and language_from_name:
            lang = language_from_filename(source) or None
        names = list(demos) if demos is not None else sorted((k for k in data if _demo_index(k) >= 0), key=_demo_index)
        if not names:
            raise DataError("no demo_* groups", source=source, field="data")
        first = data[names[0]] if names[0] in data else None
        # the file has actions if any demo has them; then every demo must
        has_actions = any(action_key in data[k] for k in data if _demo_index(k) >= 0)
        obs0: Any = first["obs"] if first is not None and "obs" in first else {}
        cam = image_key
        if cam is None:
            cam = next((k for k in IMAGE_KEY_CANDIDATES if k in obs0), None)
            images = [k for k in obs0 if getattr(obs0[k], "ndim", 0) == 4]
            if cam is None:
                cam = next((k for k in images if not any(m in k for m in WRIST_KEY_MARKERS)), None)
            if cam is None:
                cam = next(iter(images), None)
            if cam is None:
                raise DataError(
                    "no image key found in obs (pass image_key=)", source=source, episode=names[0], field="frames"
                )
        is_libero = "problem_info" in data.attrs or cam == "agentview_rgb"
        if libero_orient is None:  # auto, unless the caller gave an orientation of their own
            libero_orient = not (rot90_k or flip_w) and is_libero
        if libero_orient:
            rot90_k, flip_w = 2, True
        if abs_rot6d and has_actions and not drop_actions:
            delta = _delta_controller(data.attrs.get("env_args"))
            if delta or is_libero:
                raise DataError(
                    "abs_rot6d=True needs absolute actions; this file's are delta actions "
                    + ("(LIBERO; the official code replays them in the simulator to get absolute ones)"
                       if not delta else "(env_args: control_delta is true)"),
                    source=source,
                    field="actions",
                )  # fmt: skip
        if state_keys is None:
            state_keys = next(
                (ks for ks in (ROBOMIMIC_STATE_KEYS, LIBERO_STATE_KEYS) if all(k in obs0 for k in ks)), ()
            )

        def make(name: str):
            def load() -> Episode:
                if name not in data:
                    raise DataError("demo group not found", source=source, episode=name, field="<demo>")
                g = data[name]

                def read(key: str, field: str) -> np.ndarray:
                    if key not in g:
                        raise DataError(f"dataset {name}/{key} not found", source=source, episode=name, field=field)
                    return guard(lambda: np.asarray(g[key][()]), source=source, episode=name, field=field)

                frames = read(f"obs/{cam}", "frames")
                if frames.ndim == 4:
                    if rot90_k % 4:
                        frames = np.rot90(frames, k=rot90_k, axes=(1, 2))
                    if flip_w:
                        frames = frames[:, :, ::-1]
                    frames = np.ascontiguousarray(frames)
                ep: Episode = {"episode_id": name, "frames": frames}
                if has_actions and not drop_actions:
                    ep["actions"] = read(action_key, "actions")
                    if abs_rot6d:
                        try:
                            ep["actions"] = abs_actions_to_rot6d(ep["actions"])
                        except ValueError as e:
                            raise DataError(str(e), source=source, episode=name, field="actions") from e
                if state_keys:
                    parts = []
                    for k in state_keys:
                        a = read(f"obs/{k}", "state")
                        parts.append(a.reshape(len(a), -1))
                    if len({len(p) for p in parts}) != 1:
                        raise DataError(
                            f"state keys {list(state_keys)} have different lengths",
                            source=source,
                            episode=name,
                            field="state",
                        )
                    ep["state"] = np.concatenate(parts, axis=1)
                if lang:
                    ep["language"] = lang
                return ep

            return name, load

        yield from emit_episodes(
            source,
            (make(n) for n in names),
            require_actions=has_actions,
            drop_actions=drop_actions,
            skip_bad=skip_bad,
            allow_nan=allow_nan,
            min_length=min_length,
        )
