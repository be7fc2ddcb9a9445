"""``mujoco.mjx`` imported without the two lines it prints when the optional ``warp`` backend is
not installed ("Failed to import warp: ..." / "Failed to import mujoco_warp: ..."): the MJX JAX
backend used here does not need it. Anything else printed during the import still shows.

Import ``mjx`` from here before ``brax`` (which imports ``mujoco.mjx`` too)."""

from __future__ import annotations

import contextlib
import io
import sys

_NOTES = ("Failed to import warp:", "Failed to import mujoco_warp:")

_out = io.StringIO()
with contextlib.redirect_stdout(_out):
    from mujoco import mjx
for _line in _out.getvalue().splitlines(keepends=True):
    if not _line.startswith(_NOTES):
        sys.stdout.write(_line)

__all__ = ["mjx"]
