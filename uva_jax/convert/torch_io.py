"""Reading PyTorch checkpoints (``torch.save`` files) as numpy, with or without torch installed.

:func:`load_state_dict` returns a flat ``{name: np.ndarray}`` state dict from

* a ``torch.save`` file (``.ckpt`` / ``.pth`` / ``.pt``): the zip format (torch >= 1.6) or the
  legacy tar-less pickle format, optionally descending into a nested key such as
  ``state_dicts.ema_model`` (official UVA workspace checkpoints), ``model_ema`` (MAR) or
  ``model`` (the KL-16 VAE);
* a ``.npz`` archive or a ``.safetensors`` file of a flat state dict (handy for tests).

Readers (``reader=``):

* ``"pickle"`` -- the torch-free reader below: :class:`pickle.Unpickler` with ``find_class``
  restricted to a small allow-list (torch's tensor / storage rebuild functions mapped to numpy,
  ``collections.OrderedDict``, numpy scalars / arrays and plain builtins). Every other global --
  OmegaConf ``DictConfig``, ``argparse.Namespace``, dill functions in workspace payloads -- becomes
  an inert :class:`Stub` that records its arguments; nothing from the file is ever imported or
  executed. Storages are read lazily: only the tensors under the selected key are materialised (an
  official workspace checkpoint also holds the optimizer state).
* ``"torch"`` -- ``torch.load(..., weights_only=True)`` (safe loading; needs torch).
* ``"auto"`` (default) -- ``"torch"`` when torch is importable, falling back to ``"pickle"`` when
  safe loading refuses the file (workspace payloads and MAR checkpoints contain non-tensor
  objects); ``"pickle"`` when torch is absent.

bfloat16 tensors become float32 (numpy has no bfloat16); float16 stays float16. Contiguous tensors
of the pickle reader are read-only views of the file's storage bytes (no second copy in memory).
"""

from __future__ import annotations

import io
import json
import logging
import os
import pickle
import struct
import zipfile
from collections import OrderedDict
from collections.abc import Mapping
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

READERS = ("auto", "torch", "pickle")

# torch storage class name -> (numpy dtype of the raw bytes, numpy dtype of the result)
_STORAGE_DTYPES: dict[str, tuple[str, str]] = {
    "DoubleStorage": ("<f8", "float64"),
    "FloatStorage": ("<f4", "float32"),
    "HalfStorage": ("<f2", "float16"),
    "BFloat16Storage": ("<u2", "bfloat16"),
    "LongStorage": ("<i8", "int64"),
    "IntStorage": ("<i4", "int32"),
    "ShortStorage": ("<i2", "int16"),
    "CharStorage": ("i1", "int8"),
    "ByteStorage": ("u1", "uint8"),
    "BoolStorage": ("?", "bool"),
    "ComplexFloatStorage": ("<c8", "complex64"),
    "ComplexDoubleStorage": ("<c16", "complex128"),
    "UntypedStorage": ("u1", "uint8"),
}
# torch.<dtype> globals (pickled e.g. inside TypedStorage metadata)
_TORCH_DTYPES = {
    "float64": "DoubleStorage",
    "double": "DoubleStorage",
    "float32": "FloatStorage",
    "float": "FloatStorage",
    "float16": "HalfStorage",
    "half": "HalfStorage",
    "bfloat16": "BFloat16Storage",
    "int64": "LongStorage",
    "long": "LongStorage",
    "int32": "IntStorage",
    "int": "IntStorage",
    "int16": "ShortStorage",
    "int8": "CharStorage",
    "uint8": "ByteStorage",
    "bool": "BoolStorage",
}

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_PROTOCOL = 1001


class CheckpointReadError(ValueError):
    """The file could not be read as a checkpoint (message names the file and the cause)."""


# ---------------------------------------------------------------------------------------------
# inert stand-ins for everything that is not a tensor / container
# ---------------------------------------------------------------------------------------------


class Stub:
    """An object of a class that was not imported (``module.name``); args and state are kept."""

    _module = "?"
    _name = "?"

    def __new__(cls, *args: Any, **kwargs: Any):
        obj = object.__new__(cls)
        obj.args, obj.kwargs, obj.state = args, kwargs, None
        return obj

    def __init__(self, *args: Any, **kwargs: Any):
        pass

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def __call__(self, *args: Any, **kwargs: Any) -> Stub:  # a stubbed function "called" in REDUCE
        return _stub_class(self._module, self._name + "()")(*args, **kwargs)

    def __repr__(self) -> str:
        return f"<stub {self._module}.{self._name}>"


_STUB_CLASSES: dict[tuple[str, str], type] = {}


def _stub_class(module: str, name: str) -> type:
    key = (module, name)
    if key not in _STUB_CLASSES:
        _STUB_CLASSES[key] = type(name.replace(".", "_"), (Stub,), {"_module": module, "_name": name})
    return _STUB_CLASSES[key]


class _StorageType:
    """A pickled ``torch.<X>Storage`` class (or ``torch.<dtype>``)."""

    def __init__(self, name: str):
        if name not in _STORAGE_DTYPES:
            raise CheckpointReadError(f"unsupported torch storage type torch.{name}")
        self.name = name
        self.raw_dtype, self.dtype = _STORAGE_DTYPES[name]


class _Storage:
    """A lazily read storage: ``read()`` returns its bytes."""

    def __init__(self, key: str, stype: _StorageType, numel: int, read: Any):
        self.key, self.stype, self.numel, self._read = key, stype, numel, read
        self._array: np.ndarray | None = None

    def array(self, byteorder: str) -> np.ndarray:
        if self._array is None:
            raw = np.frombuffer(self._read(), dtype=np.dtype(self.stype.raw_dtype).newbyteorder(byteorder))
            self._array = raw
        return self._array


class LazyTensor:
    """A tensor view (storage, offset, size, stride) that is materialised on demand."""

    def __init__(self, storage: Any, offset: int, size: tuple[int, ...], stride: tuple[int, ...]):
        self.storage, self.offset, self.size, self.stride = storage, int(offset), tuple(size), tuple(stride)
        self.byteorder = "<"

    @property
    def shape(self) -> tuple[int, ...]:
        return self.size

    @property
    def dtype(self) -> str:
        return self.storage.stype.dtype

    def numpy(self) -> np.ndarray:
        st = self.storage
        base = st.array(self.byteorder)
        n = int(np.prod(self.size)) if self.size else 1
        if n == 0:
            out = np.zeros(self.size, base.dtype)
        else:
            end = self.offset + 1 + sum((s - 1) * k for s, k in zip(self.size, self.stride, strict=True))
            if end > base.shape[0]:
                raise CheckpointReadError(
                    f"tensor view (offset {self.offset}, size {self.size}, stride {self.stride}) runs past "
                    f"its storage of {base.shape[0]} elements"
                )
            contiguous = [int(np.prod(self.size[i + 1 :])) for i in range(len(self.size))]
            if all(k == c or s == 1 for k, c, s in zip(self.stride, contiguous, self.size, strict=True)):
                out = base[self.offset : self.offset + n].reshape(self.size)  # zero-copy (read-only) view
            else:
                view = np.lib.stride_tricks.as_strided(
                    base[self.offset :], shape=self.size, strides=[k * base.itemsize for k in self.stride]
                )
                out = np.array(view)  # own, contiguous copy
        out = out.astype(out.dtype.newbyteorder("="), copy=False)
        if st.stype.dtype == "bfloat16":
            out = (out.astype(np.uint32) << 16).view(np.float32)
        return out

    def __repr__(self) -> str:
        return f"LazyTensor({self.dtype}, {self.size})"


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    return LazyTensor(storage, storage_offset, size, stride)


def _rebuild_tensor(storage, storage_offset, size, stride):
    return LazyTensor(storage, storage_offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, *rest):
    return data


def _rebuild_from_type_v2(func, new_type, args, state):
    return func(*args)


def _rebuild_device_tensor_from_numpy(data, dtype, device, requires_grad):
    return np.asarray(data)


_TORCH_FUNCS = {
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
    ("torch._utils", "_rebuild_device_tensor_from_numpy"): _rebuild_device_tensor_from_numpy,
    ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type_v2,
}
_SAFE_GLOBALS = {
    ("collections", "OrderedDict"): OrderedDict,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "slice"): slice,
    ("builtins", "complex"): complex,
    ("builtins", "object"): object,
    ("builtins", "tuple"): tuple,
    ("builtins", "list"): list,
    ("builtins", "dict"): dict,
    ("builtins", "bytearray"): bytearray,
}


def _numpy_global(module: str, name: str) -> Any | None:
    """numpy array / scalar / dtype reconstruction (numpy 1.x and 2.x module paths)."""
    if module in ("numpy.core.multiarray", "numpy._core.multiarray") and name in ("_reconstruct", "scalar"):
        return getattr(np._core.multiarray if hasattr(np, "_core") else np.core.multiarray, name)
    if module == "numpy" and name in ("ndarray", "dtype"):
        return getattr(np, name)
    if module == "numpy.dtypes" or (module.startswith("numpy") and name.endswith("DType")):
        import numpy.dtypes as npd

        return getattr(npd, name, None)
    return None


class _Unpickler(pickle.Unpickler):
    def __init__(self, file: Any, storage_for: Any):
        super().__init__(file, encoding="utf-8")
        self._storage_for = storage_for

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _TORCH_FUNCS:
            return _TORCH_FUNCS[(module, name)]
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        if module == "torch" and name in _TORCH_DTYPES:
            return _StorageType(_TORCH_DTYPES[name])
        if (module, name) in _SAFE_GLOBALS:
            return _SAFE_GLOBALS[(module, name)]
        if module == "copyreg" and name == "_reconstructor":
            import copyreg

            return copyreg._reconstructor
        if module.startswith("numpy"):
            g = _numpy_global(module, name)
            if g is not None:
                return g
        return _stub_class(module, name)

    def persistent_load(self, pid: Any) -> Any:
        if not isinstance(pid, tuple) or not pid or pid[0] != "storage":
            raise CheckpointReadError(f"unsupported persistent id {pid!r:.120}")
        return self._storage_for(pid)


# ---------------------------------------------------------------------------------------------
# the two torch.save formats
# ---------------------------------------------------------------------------------------------


def _load_zip(path: str) -> Any:
    zf = zipfile.ZipFile(path)
    names = zf.namelist()
    pkl = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
    if not pkl:
        raise CheckpointReadError(f"{path}: zip file without data.pkl (not a torch.save checkpoint)")
    prefix = pkl[0][: -len("data.pkl")]
    byteorder = "<"
    if prefix + "byteorder" in names and zf.read(prefix + "byteorder").strip() == b"big":
        byteorder = ">"
    storages: dict[str, _Storage] = {}

    def storage_for(pid: tuple) -> _Storage:
        _, stype, key, _location, numel = pid[:5]
        if isinstance(stype, Stub):
            raise CheckpointReadError(f"{path}: unsupported storage type {stype!r}")
        key = str(key)
        if key not in storages:
            storages[key] = _Storage(key, stype, int(numel), lambda k=key: zf.read(f"{prefix}data/{k}"))
        return storages[key]

    obj = _Unpickler(io.BytesIO(zf.read(pkl[0])), storage_for).load()
    _set_byteorder(obj, byteorder)
    return obj


def _load_legacy(path: str) -> Any:
    """The pre-1.6 format: magic, protocol, sys_info, the pickled object, storage keys, storage data."""
    f = open(path, "rb")  # noqa: SIM115 - kept open for lazy storage reads
    safe = lambda: pickle.Unpickler(f).load()  # noqa: E731 - these three records are plain ints/dicts
    magic = safe()
    if magic != _LEGACY_MAGIC:
        raise CheckpointReadError(f"{path}: not a torch.save file (bad magic number)")
    protocol = safe()
    if protocol != _LEGACY_PROTOCOL:
        raise CheckpointReadError(f"{path}: unsupported legacy torch protocol {protocol}")
    sys_info = safe()
    little = sys_info.get("little_endian", True) if isinstance(sys_info, dict) else True
    storages: dict[str, _Storage] = {}

    def storage_for(pid: tuple) -> Any:
        _, stype, key, _location, numel, view_metadata = (pid + (None,))[:6]
        key = str(key)
        if key not in storages:
            storages[key] = _Storage(key, stype, int(numel), None)
        if view_metadata is not None:
            _view_key, offset, view_size = view_metadata
            return _ViewStorage(storages[key], int(offset), int(view_size))
        return storages[key]

    obj = _Unpickler(f, storage_for).load()
    keys = pickle.Unpickler(f).load()
    for key in keys:
        key = str(key)
        (numel,) = struct.unpack("<q", f.read(8))
        st = storages.get(key)
        itemsize = np.dtype(st.stype.raw_dtype).itemsize if st is not None else 0
        start = f.tell()
        if st is not None:
            st._read = lambda s=start, n=numel * itemsize: _read_at(f, s, n)
        f.seek(start + numel * itemsize)
    _set_byteorder(obj, "<" if little else ">")
    return obj


class _ViewStorage:
    """A legacy storage view (a slice of a root storage)."""

    def __init__(self, root: _Storage, offset: int, size: int):
        self.root, self.view_offset, self.size = root, offset, size
        self.stype = root.stype

    def array(self, byteorder: str) -> np.ndarray:
        return self.root.array(byteorder)[self.view_offset : self.view_offset + self.size]


def _read_at(f: Any, start: int, n: int) -> bytes:
    f.seek(start)
    return f.read(n)


def _walk(obj: Any, fn: Any, seen: set[int] | None = None) -> Any:
    """Apply ``fn`` to every LazyTensor in dict / list / tuple / Stub trees (returns the new tree)."""
    seen = set() if seen is None else seen
    if isinstance(obj, LazyTensor):
        return fn(obj)
    if id(obj) in seen:
        return obj
    if isinstance(obj, Mapping):
        seen.add(id(obj))
        out = {k: _walk(v, fn, seen) for k, v in obj.items()}
        return OrderedDict(out) if isinstance(obj, OrderedDict) else out
    if isinstance(obj, list):
        seen.add(id(obj))
        return [_walk(v, fn, seen) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_walk(v, fn, seen) for v in obj)
    if isinstance(obj, Stub):
        seen.add(id(obj))
        obj.args = _walk(obj.args, fn, seen)
        obj.state = _walk(obj.state, fn, seen)
        return obj
    return obj


def _set_byteorder(obj: Any, byteorder: str) -> None:
    def f(t: LazyTensor) -> LazyTensor:
        t.byteorder = byteorder
        return t

    _walk(obj, f)


def materialize(obj: Any) -> Any:
    """Replace every LazyTensor in ``obj`` by a numpy array (reads only those storages)."""
    return _walk(obj, lambda t: t.numpy())


def read_torch_file(path: str | os.PathLike) -> Any:
    """Unpickle a ``torch.save`` file without torch; tensors are :class:`LazyTensor` (call
    :func:`materialize` on the part you need)."""
    path = os.fspath(path)
    try:
        if zipfile.is_zipfile(path):
            return _load_zip(path)
        return _load_legacy(path)
    except CheckpointReadError:
        raise
    except Exception as e:
        raise CheckpointReadError(f"{path}: could not read as a torch checkpoint: {type(e).__name__}: {e}") from e


# ---------------------------------------------------------------------------------------------
# other flat formats
# ---------------------------------------------------------------------------------------------

_ST_DTYPES = {
    "F64": "<f8",
    "F32": "<f4",
    "F16": "<f2",
    "BF16": "<u2",
    "I64": "<i8",
    "I32": "<i4",
    "I16": "<i2",
    "I8": "i1",
    "U8": "u1",
    "BOOL": "?",
}


def read_safetensors(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A ``.safetensors`` file (8-byte header length, JSON header, raw little-endian data)."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        base = 8 + n
        out = {}
        for name, info in header.items():
            if name == "__metadata__":
                continue
            if info["dtype"] not in _ST_DTYPES:
                raise CheckpointReadError(f"{path}: tensor {name}: unsupported dtype {info['dtype']}")
            start, end = info["data_offsets"]
            f.seek(base + start)
            arr = np.frombuffer(f.read(end - start), dtype=_ST_DTYPES[info["dtype"]]).reshape(info["shape"])
            if info["dtype"] == "BF16":
                arr = (arr.astype(np.uint32) << 16).view(np.float32)
            out[name] = arr.astype(arr.dtype.newbyteorder("="), copy=False)
    return out


def read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


# ---------------------------------------------------------------------------------------------
# the public entry point
# ---------------------------------------------------------------------------------------------


def _torch_available() -> bool:
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


def _select(obj: Any, key: str | None, path: str) -> Any:
    if not key:
        return obj
    cur = obj
    for part in key.split("."):
        if isinstance(cur, Mapping) and part in cur:
            cur = cur[part]
        else:
            have = sorted(map(str, cur.keys())) if isinstance(cur, Mapping) else type(cur).__name__
            raise CheckpointReadError(f"{path}: no key {key!r} (at {part!r}; available: {have})")
    return cur


def _is_flat_state_dict(obj: Any) -> bool:
    return isinstance(obj, Mapping) and bool(obj) and all(isinstance(k, str) for k in obj)


def _flatten(obj: Mapping, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in obj.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, name + "."))
        else:
            out[name] = v
    return out


def _via_torch(path: str) -> Any:
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)


def _torch_to_numpy(obj: Any) -> Any:
    import torch

    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu()
        if t.dtype == torch.bfloat16:
            t = t.float()
        return t.numpy().copy()
    if isinstance(obj, Mapping):
        return {k: _torch_to_numpy(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_torch_to_numpy(v) for v in obj)
    return obj


def load_checkpoint_tree(path: str | os.PathLike, key: str | None = None, *, reader: str = "auto") -> tuple[Any, str]:
    """The (sub)object at ``key`` of a ``torch.save`` file with numpy leaves, and the reader used."""
    path = os.fspath(path)
    if reader not in READERS:
        raise ValueError(f"reader must be one of {READERS}, got {reader!r}")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if reader in ("auto", "torch"):
        if _torch_available():
            try:
                return _torch_to_numpy(_select(_via_torch(path), key, path)), "torch"
            except CheckpointReadError:
                raise
            except Exception as e:  # weights_only refuses arbitrary objects (workspace payloads, MAR args)
                if reader == "torch":
                    raise CheckpointReadError(f"{path}: torch.load(weights_only=True) failed: {e}") from e
                lines = str(e).splitlines() or [type(e).__name__]
                why = next((ln.strip() for ln in lines if "Unsupported global" in ln), lines[0])
                log.info("torch.load(weights_only=True) refused %s (%s); using the pickle reader", path, why)
        elif reader == "torch":
            raise CheckpointReadError("reader='torch' but torch is not installed")
    return materialize(_select(read_torch_file(path), key, path)), "pickle"


def load_state_dict(
    path: str | os.PathLike, key: str | None = None, *, reader: str = "auto"
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """A flat ``{name: array}`` state dict and a description of the source.

    ``key``: dotted path inside a torch checkpoint (``state_dicts.ema_model``); ignored for .npz /
    .safetensors. Nested dicts below ``key`` are flattened with ``.``; non-array leaves are an error.
    """
    path = os.fspath(path)
    low = path.lower()
    if low.endswith(".npz"):
        sd, used, fmt = read_npz(path), "npz", "npz"
    elif low.endswith(".safetensors"):
        sd, used, fmt = read_safetensors(path), "safetensors", "safetensors"
    else:
        obj, used = load_checkpoint_tree(path, key, reader=reader)
        fmt = "torch-zip" if zipfile.is_zipfile(path) else "torch-legacy"
        if not _is_flat_state_dict(obj):
            raise CheckpointReadError(
                f"{path}: the object at key {key!r} is a {type(obj).__name__}, not a state dict"
                + (f" (keys: {sorted(map(str, obj))[:20]})" if isinstance(obj, Mapping) else "")
            )
        sd = _flatten(obj)
    bad = {k: type(v).__name__ for k, v in sd.items() if not isinstance(v, np.ndarray)}
    if bad:
        raise CheckpointReadError(f"{path}: non-tensor entries in the state dict: {dict(list(bad.items())[:10])}")
    info = {
        "path": os.path.abspath(path),
        "format": fmt,
        "reader": used,
        "key": key if fmt.startswith("torch") else None,
    }
    return sd, info
