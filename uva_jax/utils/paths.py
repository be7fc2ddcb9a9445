"""User-given paths -> absolute paths, once, where they enter the program.

orbax refuses relative checkpoint paths ("Checkpoint path should be absolute"), and a relative path
kept in a config means something else once another process (or a later ``cd``) reads it. Every
boundary -- CLI flags, path fields of a loaded config, the public Python functions that take a
directory -- passes what the user gave through :func:`absolute`. URLs (``gs://...``) and empty
strings ("not set") are returned unchanged.
"""

from __future__ import annotations

import argparse
import os


def is_url(path: str | os.PathLike) -> bool:
    """Whether ``path`` names a remote location (``scheme://...``: gs, s3, ...)."""
    return "://" in os.fspath(path)


def absolute(path: str | os.PathLike) -> str:
    """``~`` expanded and made absolute against the current directory (symlinks kept); URLs and
    ``""`` unchanged."""
    p = os.fspath(path)
    if not p or is_url(p):
        return p
    return os.path.abspath(os.path.expanduser(p))


def cli_path(text: str) -> str:
    """``argparse`` type of a path flag: the absolute path (``type=cli_path``)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("empty path")
    return absolute(text)
