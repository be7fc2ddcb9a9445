"""Checkpointing: a thin wrapper around orbax (the only module in the project that imports it).

One checkpoint step directory ``<dir>/<step>/`` holds up to four items:

* ``state``     -- the train-state pytree (``StandardSave``: sharded arrays, written by every host);
* ``params``    -- optional, the (EMA) params on their own, so serving / stage-2 init loads only them;
* ``data_iter`` -- optional, the grain iterator state, one JSON file per process (grain's orbax
  handler; ``data_iter_json`` when that handler is unavailable, single-process only);
* ``meta``      -- optional JSON (``JsonSave``, written by the primary host): config, normalizer
  stats, anything JSON-able (numpy / jax arrays are converted to nested lists).

Atomicity comes from orbax: a step is written into ``<step>.orbax-checkpoint-tmp-*`` and renamed
on commit, so an interrupted (async) save never appears as a step. A step that *does* appear but
cannot be read (truncated / deleted files) is skipped by :meth:`CheckpointManager.restore` with a
warning when restoring the latest step.

Checksums: once a step has committed, the primary host records the sha256 of each of its files in
``<step>/uva_checksums.json`` (:mod:`uva_jax.utils.ckpt_checksums`; for an async save this happens at
the next :meth:`~CheckpointManager.save`, :meth:`~CheckpointManager.wait` or :meth:`~CheckpointManager.close`).
Restores verify it: a step whose bytes changed (even with every size kept) is skipped like an
unreadable one, with a one-line warning naming the step and the file; a step without a manifest
(saved before checksums) loads with a one-line warning.

PRNG keys: typed key arrays (``jax.random.key``) are stored as their raw ``key_data`` (uint32) and
re-wrapped on restore with the impl of the target leaf, so checkpoints do not depend on orbax's
(version-dependent) support for key dtypes. Legacy raw uint32 keys are ordinary arrays.

Restore targets are pytrees of ``jax.ShapeDtypeStruct`` with ``.sharding`` set (from
``jax.eval_shape`` plus the current mesh's shardings) or concrete arrays; arrays are laid out on
those shardings, so a checkpoint written on 8 devices restores on 1 and vice versa.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath

from uva_jax.utils.ckpt_checksums import verify_manifest, write_manifest
from uva_jax.utils.paths import absolute

log = logging.getLogger(__name__)


class _DropReadOnlyNotes(logging.Filter):
    """orbax warns twice each time a read-only manager lists the steps of a directory (every
    restore / read_meta / list_steps): what it says is expected here, so it is dropped."""

    NOTES = ("CheckpointManagerOptions.read_only=True", "Given directory is read only")

    def filter(self, record: logging.LogRecord) -> bool:
        msg = str(record.msg)
        return not any(n in msg for n in self.NOTES)


logging.getLogger("absl").addFilter(_DropReadOnlyNotes())

STATE, PARAMS, DATA_ITER, DATA_ITER_JSON, META = "state", "params", "data_iter", "data_iter_json", "meta"

# ---------------------------------------------------------------------------------------------
# feature detection (orbax 0.12.4 .. 0.12.13, grain 0.2.x)
# ---------------------------------------------------------------------------------------------

_OPTION_FIELDS = {f.name for f in dataclasses.fields(ocp.CheckpointManagerOptions)}
_CM = getattr(ocp, "checkpoint_managers", None)
HAS_PRESERVATION_POLICY = (
    "preservation_policy" in _OPTION_FIELDS
    and _CM is not None
    and all(hasattr(_CM, n) for n in ("AnyPreservationPolicy", "LatestN", "EveryNSteps"))
)

try:  # grain registers its orbax handler only if orbax was importable when grain.checkpoint loaded
    import grain.checkpoint as _grain_checkpoint

    _GRAIN_SAVE = getattr(_grain_checkpoint, "CheckpointSave", None)
    _GRAIN_RESTORE = getattr(_grain_checkpoint, "CheckpointRestore", None)
except ImportError:  # pragma: no cover - grain is a hard dependency of the project
    _GRAIN_SAVE = _GRAIN_RESTORE = None
HAS_GRAIN_HANDLER = _GRAIN_SAVE is not None and _GRAIN_RESTORE is not None


class CheckpointError(RuntimeError):
    """A checkpoint could not be saved or restored (message names the directory and the cause)."""


class CheckpointMismatchError(CheckpointError):
    """The checkpoint's tree structure / shapes differ from the restore target."""


@dataclasses.dataclass
class Restored:
    """What :meth:`CheckpointManager.restore` returns."""

    step: int
    state: Any  # train-state pytree restored onto the target shardings
    params: Any | None  # the separately saved (EMA) params item, if requested
    meta: dict  # JSON item ({} if the step has none)


# ---------------------------------------------------------------------------------------------
# pytree helpers
# ---------------------------------------------------------------------------------------------


def _is_key(x: Any) -> bool:
    dtype = getattr(x, "dtype", None)
    return dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def _key_data_spec(x: Any) -> tuple[jax.ShapeDtypeStruct, Any]:
    """(ShapeDtypeStruct of the key's raw data, key impl) for a typed key array or its abstract value."""
    impl = []

    def f(k):
        impl.append(jax.random.key_impl(k))
        return jax.random.key_data(k)

    out = jax.eval_shape(f, jax.ShapeDtypeStruct(x.shape, x.dtype))
    return jax.ShapeDtypeStruct(out.shape, out.dtype, sharding=getattr(x, "sharding", None)), impl[0]


def _to_storable(tree: Any) -> Any:
    """Typed PRNG keys -> raw key data; everything else unchanged."""
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _abstract_target(tree: Any) -> Any:
    """Restore target for orbax: arrays -> ShapeDtypeStruct (keeping sharding), keys -> key data."""

    def one(x):
        if _is_key(x):
            return _key_data_spec(x)[0]
        if isinstance(x, jax.Array):
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding)
        return x

    return jax.tree.map(one, tree)


def _from_storable(target: Any, restored: Any) -> Any:
    """Re-wrap raw key data as typed keys where the target has typed keys."""

    def one(t, r):
        if _is_key(t):
            return jax.random.wrap_key_data(r, impl=_key_data_spec(t)[1])
        return r

    return jax.tree.map(one, target, restored)


def _key_str(k: Any) -> str:
    for attr in ("key", "name", "idx"):  # DictKey, GetAttrKey / FlattenedIndexKey, SequenceKey
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def _path(p: Sequence[Any]) -> str:
    return "/".join(_key_str(k) for k in p) or "<root>"


def _leaf_shapes(tree: Any, *, metadata: bool = False) -> dict[str, tuple[int, ...]]:
    if metadata:  # orbax metadata: nested dicts / lists with *Metadata leaves (namedtuples -> dicts)
        flat = jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: not isinstance(x, (dict, list, tuple)))[0]
        flat = [(p, x) for p, x in flat if x is not None]
    else:
        flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {_path(p): tuple(x.shape if hasattr(x, "shape") else np.shape(x)) for p, x in flat}


def _tree_metadata(item_dir: epath.Path) -> Any:
    handler = ocp.StandardCheckpointHandler()
    try:
        md = handler.metadata(item_dir)
    finally:
        handler.close()
    md = getattr(md, "tree", md)  # TreeMetadata (newer orbax) or the plain tree (older)
    if md is None:
        raise FileNotFoundError(f"no readable tree metadata in {item_dir}")
    return md


def _check_tree(item_dir: epath.Path, target: Any) -> None:
    """Raise CheckpointMismatchError naming the keys whose presence / shape differ."""
    saved = _leaf_shapes(_tree_metadata(item_dir), metadata=True)
    want = _leaf_shapes(_abstract_target(target))
    missing = sorted(set(want) - set(saved))
    unexpected = sorted(set(saved) - set(want))
    shapes = sorted(k for k in set(want) & set(saved) if want[k] != saved[k])
    if not (missing or unexpected or shapes):
        return

    def listing(names, fmt, limit=20):
        more = f" ... (+{len(names) - limit} more)" if len(names) > limit else ""
        return ", ".join(fmt(n) for n in names[:limit]) + more

    parts = []
    if missing:
        parts.append(f"in the target but not in the checkpoint: {listing(missing, lambda n: f'{n} {want[n]}')}")
    if unexpected:
        parts.append(f"in the checkpoint but not in the target: {listing(unexpected, lambda n: f'{n} {saved[n]}')}")
    if shapes:
        parts.append(
            f"shape mismatch (checkpoint vs target): {listing(shapes, lambda n: f'{n} {saved[n]} vs {want[n]}')}"
        )
    raise CheckpointMismatchError(f"checkpoint item {item_dir} does not match the restore target; " + "; ".join(parts))


def _jsonable(meta: dict) -> dict:
    def default(x):
        if isinstance(x, (np.ndarray, np.generic, jax.Array)):
            return np.asarray(x).tolist()
        if isinstance(x, os.PathLike):
            return os.fspath(x)
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            return dataclasses.asdict(x)
        raise TypeError(f"meta value of type {type(x).__name__} is not JSON-serialisable: {x!r}")

    try:
        return json.loads(json.dumps(meta, default=default))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint meta must be JSON-able: {e}") from e


# TensorStore / orbax error messages end in whole specs and source locations: "[tensorstore_spec='{...}']"
_NOISE = re.compile(r"\s*\[(?:tensorstore_spec|source locations|tensorstore_status)=")


def _describe(e: BaseException, limit: int = 240) -> str:
    """One line: the error type and the first line of its message, TensorStore reprs removed, cut to ``limit``."""
    msg = _NOISE.split(str(e), maxsplit=1)[0].strip()
    msg = " ".join(msg.splitlines()[0].split()) if msg else ""
    s = f"{type(e).__name__}: {msg}" if msg else type(e).__name__
    return s if len(s) <= limit else s[:limit] + " ..."


def _verify(step_dir: epath.Path, item: str | None = None) -> None:
    """Raise ChecksumMismatch if ``step_dir`` (or its ``item``) differs from its manifest; warn if it has none."""
    if not verify_manifest(step_dir, item):
        log.warning("checkpoint %s has no checksum manifest (saved before checksums); loading it unverified", step_dir)


# ---------------------------------------------------------------------------------------------
# single items (used by restore_params / read_meta, no manager needed)
# ---------------------------------------------------------------------------------------------


def _restore_tree_item(item_dir: epath.Path, target: Any | None) -> Any:
    if not item_dir.exists():
        raise FileNotFoundError(f"{item_dir} does not exist")
    if target is None:  # host numpy arrays, as saved
        tree = _tree_metadata(item_dir)
        restore_args = jax.tree.map(
            lambda _: ocp.RestoreArgs(restore_type=np.ndarray),
            tree,
            is_leaf=lambda x: not isinstance(x, (dict, list, tuple)),
        )
        with ocp.Checkpointer(ocp.PyTreeCheckpointHandler()) as ckptr:
            return ckptr.restore(item_dir, args=ocp.args.PyTreeRestore(restore_args=restore_args))
    _check_tree(item_dir, target)
    with ocp.Checkpointer(ocp.StandardCheckpointHandler()) as ckptr:
        restored = ckptr.restore(item_dir, args=ocp.args.StandardRestore(_abstract_target(target)))
    return _from_storable(target, restored)


def _read_json_item(item_dir: epath.Path) -> dict:
    with ocp.Checkpointer(ocp.JsonCheckpointHandler()) as ckptr:
        return ckptr.restore(item_dir, args=ocp.args.JsonRestore())


def _is_step_dir(path: epath.Path) -> bool:
    return (path / "_CHECKPOINT_METADATA").exists() or any((path / name).is_dir() for name in (STATE, PARAMS, META))


def _steps_newest_first(directory: epath.Path) -> list[int]:
    opts = {"create": False}
    if "read_only" in _OPTION_FIELDS:
        opts["read_only"] = True
    mngr = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(**opts))
    try:
        return sorted(mngr.all_steps(), reverse=True)
    finally:
        mngr.close()


def list_steps(path: str | os.PathLike) -> list[int]:
    """The committed steps of a manager directory, ascending ([] if none; a step directory: its own
    step, from its name)."""
    path = epath.Path(absolute(path))
    if not path.exists():
        raise CheckpointError(f"checkpoint path {path} does not exist")
    if _is_step_dir(path):
        return [int(path.name)] if path.name.isdigit() else []
    return sorted(_steps_newest_first(path))


def _first_good(path: str | os.PathLike, item: str, read: Any) -> Any:
    """``read(<step dir>/<item>)`` for a step directory, or for the newest readable step of a
    manager directory (unreadable steps are skipped with a warning)."""
    path = epath.Path(absolute(path))
    if not path.exists():
        raise CheckpointError(f"checkpoint path {path} does not exist")
    if _is_step_dir(path):
        try:
            _verify(path, item)
            return read(path / item)
        except CheckpointMismatchError:
            raise
        except Exception as e:
            raise CheckpointError(f"could not read item '{item}' of checkpoint {path}: {_describe(e)}") from e
    steps = _steps_newest_first(path)
    if not steps:
        raise CheckpointError(f"no checkpoints in {path}")
    tried = []
    for step in steps:
        try:
            _verify(path / str(step), item)
            return read(path / str(step) / item)
        except CheckpointMismatchError:
            raise
        except Exception as e:
            log.warning("skipping checkpoint %s: item '%s' unusable: %s", path / str(step), item, _describe(e))
            tried.append(f"{path / str(step)}: {_describe(e, 160)}")
    raise CheckpointError(f"no step in {path} has a usable '{item}' item (tried {_tried(tried)})")


def _tried(tried: list[str], limit: int = 4) -> str:
    more = f"; +{len(tried) - limit} older" if len(tried) > limit else ""
    return "; ".join(tried[:limit]) + more


def restore_params(path: str | os.PathLike, target: Any | None = None, *, item: str = "params") -> Any:
    """Load only one tree item (default the EMA ``params``) of a checkpoint.

    Args:
      path: a step directory (``<dir>/<step>``) or a manager directory (then the newest step whose
        item reads, skipping unreadable ones with a warning).
      target: optional abstract / concrete target pytree (shardings respected, typed keys
        re-wrapped). ``None``: host numpy arrays with the saved structure, shapes and dtypes.
      item: which item to load (``"params"`` or ``"state"``).

    Raises:
      CheckpointError: nothing readable; CheckpointMismatchError if ``target`` does not match.
    """
    return _first_good(path, item, lambda d: _restore_tree_item(d, target))


def read_meta(path: str | os.PathLike) -> dict:
    """The JSON ``meta`` item of a step directory, or of the newest step of a manager directory
    whose meta reads (unreadable ones skipped with a warning). A step saved without meta gives ``{}``."""

    def read(item_dir: epath.Path) -> dict:
        if not item_dir.exists() and (item_dir.parent / STATE).is_dir():
            return {}
        return _read_json_item(item_dir)

    return _first_good(path, META, read)


# ---------------------------------------------------------------------------------------------
# the manager
# ---------------------------------------------------------------------------------------------


class CheckpointManager:
    """Periodic, atomic, (async) multi-host checkpoints of train state + EMA params + data iterator + meta.

    Every process must call :meth:`save` / :meth:`restore` with the same arguments (orbax
    coordinates the hosts; the primary host writes the shared files and ``meta``).
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        save_every: int,
        keep_last: int = 2,
        keep_every: int | None = None,
        async_save: bool = True,
    ):
        """
        Args:
          directory: the checkpoint root (created if missing); local path (relative to the current
            directory) or any epath URL (gs://).
          save_every: :meth:`should_save` is true for steps divisible by this.
          keep_last: keep the newest ``keep_last`` steps ...
          keep_every: ... plus every step divisible by ``keep_every`` (None: none extra).
          async_save: write in a background thread (device->host copy is still synchronous). A save
            waits for the previous one; call :meth:`wait` / :meth:`close` before exiting.
        """
        if save_every < 1 or keep_last < 1 or (keep_every is not None and keep_every < 1):
            raise ValueError(f"save_every={save_every}, keep_last={keep_last}, keep_every={keep_every} must be >= 1")
        self.directory = epath.Path(absolute(directory))  # orbax refuses relative paths
        self.save_every = save_every
        self.keep_last = keep_last
        self.keep_every = keep_every
        self.async_save = async_save
        self._bad_steps: set[int] = set()  # steps found unreadable by restore(); save() may overwrite them
        self._unsealed: list[int] = []  # steps saved here whose checksum manifest is not written yet
        opts: dict[str, Any] = {"create": True, "enable_async_checkpointing": async_save}
        if HAS_PRESERVATION_POLICY:
            policies = [_CM.LatestN(keep_last)]
            if keep_every is not None:
                policies.append(_CM.EveryNSteps(keep_every))
            opts["preservation_policy"] = _CM.AnyPreservationPolicy(policies)
        else:
            opts["max_to_keep"] = keep_last
            opts["keep_period"] = keep_every
        self._mngr = ocp.CheckpointManager(self.directory, options=ocp.CheckpointManagerOptions(**opts))

    # -- queries ---------------------------------------------------------------------------

    def should_save(self, step: int) -> bool:
        """Whether ``step`` is a periodic checkpoint step (``step % save_every == 0``)."""
        return step % self.save_every == 0

    def latest_step(self) -> int | None:
        """The newest step on disk (committed; not necessarily readable), or None."""
        return self._mngr.latest_step()

    def all_steps(self) -> list[int]:
        """All committed steps, ascending."""
        return sorted(self._mngr.all_steps())

    def step_dir(self, step: int) -> epath.Path:
        """The directory of ``step``."""
        return self.directory / str(step)

    # -- save ------------------------------------------------------------------------------

    def save(
        self,
        step: int,
        *,
        state: Any,
        params: Any | None = None,
        data_iter: Any | None = None,
        meta: dict | None = None,
        force: bool = False,
    ) -> bool:
        """Save ``step`` if :meth:`should_save` (or ``force``). Returns whether a save started.

        Waits for the previous (async) save first. The data iterator's state is captured before
        this returns, so the caller may keep iterating. A step that already exists is not
        overwritten (returns False) unless an earlier :meth:`restore` found it unreadable.
        """
        if not (force or self.should_save(step)):
            return False
        self._mngr.wait_until_finished()
        self._seal()
        if step in self._mngr.all_steps():
            if step not in self._bad_steps:
                log.warning("checkpoint step %d already exists in %s; not overwriting", step, self.directory)
                return False
            log.warning("replacing unreadable checkpoint %s", self.step_dir(step))
            self._mngr.delete(step)
            self._bad_steps.discard(step)
        items: dict[str, Any] = {STATE: ocp.args.StandardSave(_to_storable(state))}
        if params is not None:
            items[PARAMS] = ocp.args.StandardSave(_to_storable(params))
        if data_iter is not None:
            if HAS_GRAIN_HANDLER:
                items[DATA_ITER] = _GRAIN_SAVE(item=data_iter)
            else:
                if jax.process_count() > 1:
                    raise CheckpointError("grain's orbax handler is unavailable: cannot save per-host iterators")
                items[DATA_ITER_JSON] = ocp.args.JsonSave(_iter_state_json(data_iter))
        if meta is not None:
            items[META] = ocp.args.JsonSave(_jsonable(meta))
        started = self._mngr.save(step, args=ocp.args.Composite(**items), force=True)
        if started:
            log.info("checkpoint step %d -> %s%s", step, self.step_dir(step), " (async)" if self.async_save else "")
            self._unsealed.append(step)
            if not self.async_save:
                self._mngr.wait_until_finished()
                self._seal()
        return bool(started)

    def _seal(self) -> None:
        """Write the checksum manifest of every committed step saved here (call after the save finished)."""
        steps, self._unsealed = self._unsealed, []
        if jax.process_index() != 0:
            return
        committed = set(self._mngr.all_steps())
        for step in steps:
            if step in committed and self.step_dir(step).is_dir():  # not already removed by the keep policy
                write_manifest(self.step_dir(step))

    # -- restore ---------------------------------------------------------------------------

    def restore(
        self,
        step: int | None = None,
        *,
        state: Any,
        params: Any | None = None,
        data_iter: Any | None = None,
    ) -> Restored:
        """Restore ``step`` (None: the newest readable step) onto the targets' shardings.

        ``state`` / ``params``: abstract (ShapeDtypeStruct with sharding) or concrete target pytrees;
        ``params`` None skips that item. ``data_iter``: a grain iterator whose state is set in place.

        With ``step=None`` an unreadable newest step (truncated / missing files) is skipped with a
        warning and the previous one tried, and so on. Raises CheckpointError if nothing (or the
        explicit ``step``) restores, CheckpointMismatchError (at once, no fallback) if the
        checkpoint's keys / shapes differ from the target.
        """
        self._mngr.wait_until_finished()
        steps = self.all_steps()
        if step is not None:
            if step not in steps:
                raise CheckpointError(f"no checkpoint {self.step_dir(step)} (steps in {self.directory}: {steps})")
            try:
                return self._restore_step(step, state, params, data_iter)
            except CheckpointMismatchError:
                raise
            except Exception as e:
                raise CheckpointError(f"could not restore checkpoint {self.step_dir(step)}: {_describe(e)}") from None
        if not steps:
            raise CheckpointError(f"no checkpoints in {self.directory}")
        tried = []
        for s in reversed(steps):
            try:
                return self._restore_step(s, state, params, data_iter)
            except CheckpointMismatchError:
                raise
            except Exception as e:
                self._bad_steps.add(s)
                log.warning(
                    "checkpoint step %d (%s) is unusable, falling back to the previous step: %s",
                    s,
                    self.step_dir(s),
                    _describe(e),
                )
                tried.append(f"{self.step_dir(s)}: {_describe(e, 160)}")
        raise CheckpointError(f"no checkpoint in {self.directory} could be restored (tried {_tried(tried)})")

    def _restore_step(self, step: int, state: Any, params: Any | None, data_iter: Any | None) -> Restored:
        d = self.step_dir(step)
        _verify(d)
        needed = [STATE] + ([PARAMS] if params is not None else [])
        for name in needed:
            if not (d / name).is_dir():
                raise FileNotFoundError(f"{d} has no '{name}' item")
        _check_tree(d / STATE, state)
        if params is not None:
            _check_tree(d / PARAMS, params)
        args: dict[str, Any] = {STATE: ocp.args.StandardRestore(_abstract_target(state))}
        if params is not None:
            args[PARAMS] = ocp.args.StandardRestore(_abstract_target(params))
        iter_json = False
        iter_shared = None
        if data_iter is not None:
            own = d / DATA_ITER / f"process_{jax.process_index()}-of-{jax.process_count()}.json"
            if (d / DATA_ITER).is_dir() and HAS_GRAIN_HANDLER and own.is_file():
                args[DATA_ITER] = _GRAIN_RESTORE(item=data_iter)
            elif (d / DATA_ITER).is_dir() and list((d / DATA_ITER).glob("process_*-of-*.json")):
                iter_shared = _shared_iter_state(d / DATA_ITER)  # saved by another number of processes
            elif (d / DATA_ITER_JSON).is_dir():
                args[DATA_ITER_JSON] = ocp.args.JsonRestore()
                iter_json = True
            else:
                raise FileNotFoundError(f"{d} has no restorable data iterator item")
        if (d / META).is_dir():
            args[META] = ocp.args.JsonRestore()
        out = self._mngr.restore(step, args=ocp.args.Composite(**args))
        if iter_json:
            _set_iter_state_json(data_iter, out[DATA_ITER_JSON])
        if iter_shared is not None:
            data_iter.set_state(iter_shared)
        return Restored(
            step=step,
            state=_from_storable(state, out[STATE]),
            params=_from_storable(params, out[PARAMS]) if params is not None else None,
            meta=dict(out[META]) if META in args and out[META] is not None else {},
        )

    # -- lifecycle -------------------------------------------------------------------------

    def wait(self) -> None:
        """Block until the in-flight async save (if any) is committed (and checksummed); re-raises its error."""
        self._mngr.wait_until_finished()
        self._seal()

    def close(self) -> None:
        """Wait for pending saves, then release orbax's resources."""
        try:
            self._mngr.wait_until_finished()
            self._seal()
        finally:
            self._mngr.close()

    def __enter__(self) -> CheckpointManager:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _shared_iter_state(it_dir: epath.Path) -> Any:
    """The iterator position of a checkpoint written by another number of processes.

    The loader counts its position in batches and gives every process the same number of them
    (``data.loader.HostBlocks``), so all processes' saved states are equal and any process count
    can continue from it. Anything else cannot be carried over: say so."""
    files = sorted(it_dir.glob("process_*-of-*.json"))
    states = {f.name: json.loads(f.read_text()) for f in files}
    first = next(iter(states.values()))
    differ = [n for n, v in states.items() if v != first]
    if differ:
        raise CheckpointError(
            f"{it_dir}: the data iterator was saved by {len(files)} processes in different states "
            f"({', '.join(f'{n}: {states[n]}' for n in sorted(states)[:4])}); it cannot be restored into "
            f"{jax.process_count()} process(es)"
        )
    log.warning(
        "%s: data iterator saved by %d process(es), restored into %d at the shared position %s",
        it_dir,
        len(files),
        jax.process_count(),
        first,
    )
    return first


def _iter_state_json(it: Any) -> dict:
    state = it.get_state()
    if isinstance(state, bytes):
        return {"bytes": state.decode()}
    return {"state": state}


def _set_iter_state_json(it: Any, saved: dict) -> None:
    it.set_state(saved["bytes"].encode() if "bytes" in saved else saved["state"])
