"""Importers that turn users' datasets into in-memory Episode dicts (see :mod:`uva_jax.data.episodes`).

Every format module exposes ``iter_episodes(path, **options) -> Iterator[Episode]``; each yielded episode
has passed :func:`uva_jax.data.episodes.validate_episode` with ``source=`` the file (or directory) path.

Formats (registry key -> module):

* ``"zarr"`` -> :mod:`.zarr_replay`: Diffusion Policy / UVA zarr replay buffers (``data/*``, ``meta/episode_ends``).
* ``"lerobot"`` -> :mod:`.lerobot`: LeRobot datasets, codebase v2.1 and v3.0 (parquet + mp4).
* ``"rlds"`` -> :mod:`.rlds`: RLDS episodes, from a TFDS ArrayRecord directory or an in-memory iterable.
* ``"hdf5"`` -> :mod:`.robomimic_hdf5`: robomimic / LIBERO hdf5 demo files.

Options every importer accepts:

* ``drop_actions=False``: yield action-free episodes (no ``actions`` key), e.g. to use a dataset as plain video.
* ``skip_bad=False``: on a bad episode, log a ``logging.warning`` and skip it (the count is logged at the end)
  instead of raising :class:`~uva_jax.data.episodes.DataError`. File-level problems (missing file, unreadable
  metadata) always raise.
* ``allow_nan=False``, ``min_length=1``: passed to :func:`~uva_jax.data.episodes.validate_episode`.

Format modules are imported lazily, so only the library of the format in use (zarr, pyarrow + av, h5py,
tensorflow-datasets) needs to be installed.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from uva_jax.data.episodes import DataError, Episode, validate_episode

logger = logging.getLogger(__name__)

__all__ = ["IMPORTERS", "DataError", "Episode", "emit_episodes", "guard", "import_episodes"]


def guard[T](fn: Callable[[], T], *, source: str, episode: str | int = "?", field: str = "?") -> T:
    """Run ``fn()``, turning any non-:class:`DataError` exception into a DataError naming file/episode/field."""
    try:
        return fn()
    except DataError:
        raise
    except Exception as e:  # noqa: BLE001 - every reader error becomes a DataError with context
        raise DataError(f"could not read: {type(e).__name__}: {e}", source=source, episode=episode, field=field) from e


def emit_episodes(
    source: str,
    loaders: Iterable[tuple[str, Callable[[], Episode]]],
    *,
    require_actions: bool,
    drop_actions: bool = False,
    skip_bad: bool = False,
    allow_nan: bool = False,
    min_length: int = 1,
) -> Iterator[Episode]:
    """Load, normalise and validate episodes one at a time (shared by every importer).

    Args:
        source: file or directory path, used in error messages.
        loaders: ``(episode_id, load)`` pairs; ``load()`` returns a raw Episode dict (may raise DataError).
        require_actions: the dataset declares actions, so each episode must have them (unless ``drop_actions``).
        drop_actions: remove ``actions`` and validate with ``required=("frames",)``.
        skip_bad: skip (and log) episodes that raise DataError instead of propagating it.
        allow_nan, min_length: forwarded to :func:`validate_episode`.
    """
    required = ("frames", "actions") if (require_actions and not drop_actions) else ("frames",)
    skipped = 0
    for eid, load in loaders:
        try:
            ep = guard(load, source=source, episode=eid)
            ep.setdefault("episode_id", eid)
            if drop_actions:
                ep.pop("actions", None)
            out = validate_episode(ep, source=source, required=required, min_length=min_length, allow_nan=allow_nan)
        except DataError as e:
            if not skip_bad:
                raise
            skipped += 1
            logger.warning("skipping bad episode: %s", e)
            continue
        yield out
    if skipped:
        logger.warning("%s: skipped %d bad episode(s)", source, skipped)


_MODULES = {"zarr": "zarr_replay", "lerobot": "lerobot", "rlds": "rlds", "hdf5": "robomimic_hdf5"}


def _lazy(module: str) -> Callable[..., Iterator[Episode]]:
    def iter_episodes(path: Any, **options: Any) -> Iterator[Episode]:
        mod = importlib.import_module(f"{__name__}.{module}")
        return mod.iter_episodes(path, **options)

    iter_episodes.__doc__ = f"Lazy alias of :func:`{__name__}.{module}.iter_episodes`."
    iter_episodes.__name__ = f"{module}_iter_episodes"
    return iter_episodes


IMPORTERS: dict[str, Callable[..., Iterator[Episode]]] = {k: _lazy(m) for k, m in _MODULES.items()}


def import_episodes(format: str, path: Any, **options: Any) -> Iterator[Episode]:
    """Iterate the episodes of ``path`` read as ``format`` (a key of :data:`IMPORTERS`)."""
    try:
        fn = IMPORTERS[format]
    except KeyError:
        raise ValueError(f"unknown dataset format {format!r}; known: {sorted(IMPORTERS)}") from None
    return fn(path, **options)
