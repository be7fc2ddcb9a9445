"""Meshes and shardings for training: a ``("data", "fsdp")`` mesh, the FSDP rule for params and
optimizer state (with regex overrides from config), and the batch sharding.

The rule (openpi / big_vision): an array is replicated when it is 0/1-D or smaller than
``min_bytes``; otherwise its largest dimension divisible by the ``fsdp`` axis size is sharded over
``fsdp`` (replicated if none divides). Overrides are ``(regex, spec)`` pairs matched against the
``/``-joined parameter path, first match wins; ``spec`` is ``"replicate"``, ``"fsdp"`` (the rule
above, ignoring the size threshold) or a tuple of axis names / None per dimension.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXES = ("data", "fsdp")
BATCH_SPEC = P(DATA_AXES)


def make_mesh(data: int = -1, fsdp: int = 1, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A ``(data, fsdp)`` mesh with explicit Auto axis types; ``-1`` takes the remaining devices."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if data == -1 and fsdp == -1:
        raise ValueError("mesh: at most one of data/fsdp may be -1")
    if data == -1:
        if n % fsdp:
            raise ValueError(f"mesh: fsdp={fsdp} does not divide the {n} devices")
        data = n // fsdp
    if fsdp == -1:
        if n % data:
            raise ValueError(f"mesh: data={data} does not divide the {n} devices")
        fsdp = n // data
    if data * fsdp != n:
        raise ValueError(f"mesh: data*fsdp = {data}*{fsdp} != {n} devices")
    return jax.make_mesh((data, fsdp), DATA_AXES, axis_types=(AxisType.Auto, AxisType.Auto), devices=devices)


def path_str(path: tuple) -> str:
    out = []
    for k in path:
        if hasattr(k, "key"):
            out.append(str(k.key))
        elif hasattr(k, "idx"):
            out.append(str(k.idx))
        elif hasattr(k, "name"):
            out.append(str(k.name))
        else:
            out.append(str(k))
    return "/".join(out)


def _fsdp_spec(shape: tuple[int, ...], n_fsdp: int) -> P:
    if n_fsdp == 1 or not shape:
        return P()
    order = sorted(range(len(shape)), key=lambda i: (-shape[i], i))
    for i in order:
        if shape[i] % n_fsdp == 0:
            spec: list[Any] = [None] * len(shape)
            spec[i] = "fsdp"
            return P(*spec)
    return P()


def param_spec(
    name: str,
    shape: tuple[int, ...],
    dtype: Any,
    n_fsdp: int,
    *,
    min_bytes: int = 4 << 20,
    overrides: Sequence[tuple[str, Any]] = (),
) -> P:
    """The PartitionSpec of one parameter (see the module docstring)."""
    for pattern, spec in overrides:
        if re.fullmatch(pattern, name) or re.search(pattern, name):
            if spec == "replicate":
                return P()
            if spec == "fsdp":
                return _fsdp_spec(shape, n_fsdp)
            spec = tuple(spec)
            if len(spec) != len(shape):
                raise ValueError(f"sharding override {pattern!r}: spec {spec} has {len(spec)} dims, {name} has {shape}")
            return P(*spec)
    nbytes = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize if shape else 0
    if len(shape) < 2 or nbytes < min_bytes:
        return P()
    return _fsdp_spec(shape, n_fsdp)


def tree_shardings(
    tree: Any, mesh: Mesh, *, min_bytes: int = 4 << 20, overrides: Sequence[tuple[str, Any]] = ()
) -> Any:
    """NamedShardings for every leaf of ``tree`` (arrays or ShapeDtypeStructs) by the FSDP rule."""
    n = mesh.shape["fsdp"]

    def one(path, x):
        if not hasattr(x, "shape"):
            return NamedSharding(mesh, P())
        return NamedSharding(
            mesh, param_spec(path_str(path), tuple(x.shape), x.dtype, n, min_bytes=min_bytes, overrides=overrides)
        )

    return jax.tree_util.tree_map_with_path(one, tree)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, BATCH_SPEC)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def global_batch(batch: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """Host-local numpy batch -> global arrays sharded over ``("data", "fsdp")`` on the leading axis.

    Each process passes its own slice (local batch = global batch / process count)."""
    sharding = batch_sharding(mesh)
    n = mesh.shape["data"] * mesh.shape["fsdp"]
    out = {}
    for k, v in batch.items():
        v = np.asarray(v)
        if v.shape[0] * jax.process_count() % n:
            raise ValueError(
                f"batch field {k!r}: global batch {v.shape[0] * jax.process_count()} is not divisible by the "
                f"{n} data-parallel devices of the mesh {dict(mesh.shape)}"
            )
        out[k] = jax.make_array_from_process_local_data(sharding, v)
    return out
