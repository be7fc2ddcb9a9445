"""Export a policy as a self-contained directory runnable with only jax + numpy
(:mod:`uva_jax.serving.exported`).

The program is ``jax.export``-ed (StableHLO, serialized) for ``platforms`` (default cpu and cuda:
lowering for CUDA needs no GPU) with a symbolic batch dimension ``b``::

    (params: {"a/b/c": f32[...]}, obs: {"history_frames": u8[b, n_history, H, W, 3], ...},
     key_data: u32[2]) -> {"actions": f32[b, n_actions, act_dim]}   # env units

Params are *arguments*, not constants baked into the module, and are stored next to it in
``params.npz`` (flattened ``"a/b/c"`` keys); by default only the leaves the policy program reads
are kept (the VAE decoder and the video head are dropped). ``key_data`` is the raw data of a
``threefry2x32`` key (``jax.random.key_data(jax.random.key(seed))``). The frame selection from
the ``n_obs_steps`` history happens on the host (``metadata["history_indices"]``), so a request
sends only the model's frames to the device.

Compatibility: jax.export guarantees that a serialization is readable by jax releases up to 6
months newer (and ~3 weeks older) than the one that wrote it; ``metadata.json`` records the versions.
The serialized module is trusted input (the loader executes it).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform as _platform
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.serving import exported as rt
from uva_jax.serving.policy import action_program, as_normalizer, obs_layout, policy_metadata


def _key_name(k: Any) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def flatten_params(params: Any) -> tuple[list[str], Any, list[Any]]:
    """(names "a/b/c" in leaf order, treedef, leaves)."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(params)
    names = ["/".join(_key_name(k) for k in path) for path, _ in flat]
    if len(set(names)) != len(names):
        raise ValueError("parameter names collide after flattening with '/'")
    return names, treedef, [x for _, x in flat]


def _used_leaves(fn: Any, names: list[str], leaves: list[Any], other_args: Sequence[Any]) -> set[str]:
    """Names of the param leaves that the traced program reads (top-level jaxpr uses; conservative)."""
    spec = {n: jax.ShapeDtypeStruct(np.shape(x), x.dtype) for n, x in zip(names, leaves, strict=True)}
    closed = jax.make_jaxpr(fn)(spec, *other_args)
    jaxpr = closed.jaxpr
    used = {id(v) for eqn in jaxpr.eqns for v in eqn.invars}
    used |= {id(v) for v in jaxpr.outvars}
    order = sorted(spec)  # dict pytrees flatten in sorted-key order
    invars = jaxpr.invars[: len(order)]
    return {n for n, v in zip(order, invars, strict=True) if id(v) in used}


def _versions() -> dict[str, str]:
    import importlib.metadata as im

    out = {"python": _platform.python_version(), "jax": jax.__version__, "numpy": np.__version__}
    for dist in ("jaxlib", "uva_jax", "flax"):
        try:
            out[dist] = im.version(dist)
        except im.PackageNotFoundError:
            pass
    return out


def export_policy(
    model: Any,
    params: Any,
    normalizers: Mapping[str, Any],
    out_dir: str | os.PathLike,
    *,
    n_obs_steps: int,
    frame_stride: int,
    frame_offset: int,
    n_action_steps: int | None = None,
    num_steps: int | str | None = None,
    temperature: float | None = None,
    platforms: Sequence[str] = ("cpu", "cuda"),
    experiment_config: Mapping[str, Any] | None = None,
    prune: bool = True,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Write ``out_dir/{policy.jax_exported, params.npz, metadata.json, normalizers.json, config.json}``.

    Args:
      model, params, normalizers: as for :class:`~uva_jax.serving.policy.Policy` (params on host or device).
      n_obs_steps, frame_stride, frame_offset, n_action_steps: the data config's observation window.
      num_steps, temperature: action-diffusion steps / temperature baked into the program (None: config's).
      platforms: jax.export platforms ("cpu", "cuda", "rocm", "tpu").
      experiment_config: the experiment config (JSON dict) to store in config.json.
      prune: store only the parameters the program reads.
      overwrite: replace an existing export in ``out_dir``.

    Returns the metadata dict (also written to metadata.json).
    """
    out = Path(out_dir)
    if (out / rt.METADATA_FILE).exists() and not overwrite:
        raise FileExistsError(f"{out} already holds an export (pass overwrite=True / --overwrite)")
    cfg = model.config
    if len(tuple(platforms)) > 1 and cfg.trunk.attention != "xla":
        # one program for several platforms: the cuDNN flash kernel would not lower for the CPU
        # (the config written beside the export stays the model's own)
        model = type(model)(dataclasses.replace(cfg, trunk=dataclasses.replace(cfg.trunk, attention="xla")))
    norm = {k: as_normalizer(v) for k, v in normalizers.items()}
    if "action" not in norm:
        raise ValueError(f"normalizers must contain 'action' (got {sorted(norm)})")
    layout = obs_layout(cfg, n_obs_steps=n_obs_steps, frame_stride=frame_stride, frame_offset=frame_offset)
    program = action_program(
        model, norm["action"], num_steps=num_steps, temperature=temperature, agent_pos_normalizer=norm.get("agent_pos")
    )

    names, treedef, leaves = flatten_params(jax.device_get(params))
    leaves = [np.asarray(x) for x in leaves]
    spec_of = {n: (x.shape, x.dtype) for n, x in zip(names, leaves, strict=True)}

    def make_fn(kept: set[str] | None):
        def fn(flat: Mapping[str, jax.Array], obs: Mapping[str, jax.Array], key_data: jax.Array):
            vals = [flat[n] if kept is None or n in kept else jnp.zeros(*spec_of[n]) for n in names]
            tree = jax.tree_util.tree_unflatten(treedef, vals)
            return program(tree, obs, jax.random.wrap_key_data(key_data, impl=rt.KEY_IMPL))

        return fn

    (b,) = jax.export.symbolic_shape("b")
    s, c = layout.image_size, layout.channels
    obs_spec = {"history_frames": jax.ShapeDtypeStruct((b, layout.n_history, s, s, c), jnp.uint8)}
    for name, shape in layout.extras:
        obs_spec[name] = jax.ShapeDtypeStruct((b, *shape), jnp.float32)
    key_spec = jax.ShapeDtypeStruct(
        jax.random.key_data(jax.random.key(0, impl=rt.KEY_IMPL)).shape, jnp.uint32
    )  # (2,) for threefry

    kept = set(names)
    if prune:
        concrete = {k: jax.ShapeDtypeStruct((1, *v.shape[1:]), v.dtype) for k, v in obs_spec.items()}
        kept = _used_leaves(make_fn(None), names, leaves, (concrete, key_spec))
    fn = make_fn(kept)
    flat_spec = {n: jax.ShapeDtypeStruct(*spec_of[n]) for n in names if n in kept}
    exp = jax.export.export(jax.jit(fn), platforms=tuple(platforms))(flat_spec, obs_spec, key_spec)
    blob = exp.serialize()

    out.mkdir(parents=True, exist_ok=True)
    (out / rt.EXPORT_FILE).write_bytes(bytes(blob))
    np.savez(out / rt.PARAMS_FILE, **{n: x for n, x in zip(names, leaves, strict=True) if n in kept})
    (out / rt.NORMALIZERS_FILE).write_text(json.dumps({k: v.to_dict() for k, v in norm.items()}, indent=1))
    config = {"model": dataclasses.asdict(cfg)}
    if experiment_config is not None:
        config["experiment"] = json.loads(json.dumps(dict(experiment_config), default=str))
    (out / rt.CONFIG_FILE).write_text(json.dumps(config, indent=1))

    pol_md = policy_metadata(cfg, layout, n_action_steps=n_action_steps, num_steps=num_steps, temperature=temperature)
    n_kept = sum(int(np.prod(spec_of[n][0])) for n in kept)
    md = {
        "format_version": rt.FORMAT_VERSION,
        **pol_md,
        "program": {
            "file": rt.EXPORT_FILE,
            "inputs": ["params", "obs", "key_data"],
            "obs": {k: {"shape": ["b", *v.shape[1:]], "dtype": str(v.dtype)} for k, v in obs_spec.items()},
            "key_data": {"shape": list(key_spec.shape), "dtype": "uint32", "impl": rt.KEY_IMPL},
            "outputs": {"actions": {"shape": ["b", cfg.n_actions, cfg.act_dim], "dtype": "float32"}},
            "platforms": list(exp.platforms),
            "calling_convention_version": int(exp.calling_convention_version),
            "bytes": len(blob),
        },
        "params": {
            "file": rt.PARAMS_FILE,
            "leaves": len(kept),
            "leaves_total": len(names),
            "count": n_kept,
            "count_total": int(sum(x.size for x in leaves)),
            "pruned": bool(prune),
        },
        "versions": _versions(),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv) if sys.argv else "",
    }
    (out / rt.METADATA_FILE).write_text(json.dumps(md, indent=1))
    return md


def export_checkpoint(
    checkpoint: str | os.PathLike, out_dir: str | os.PathLike, *, dtype: Any | None = None, **kw: Any
) -> dict[str, Any]:
    """:func:`export_policy` for a training checkpoint (model config, normalizers, window from its meta)."""
    from uva_jax.config import uva_config_from_dict
    from uva_jax.models.uva import UVA
    from uva_jax.serving.policy import _with_dtype, window_from_config
    from uva_jax.utils import checkpoints

    if (Path(out_dir) / rt.METADATA_FILE).exists() and not kw.get("overwrite", False):
        raise FileExistsError(f"{out_dir} already holds an export (pass overwrite=True / --overwrite)")
    meta = checkpoints.read_meta(checkpoint)
    if "model" not in meta or "normalizers" not in meta:
        raise ValueError(f"checkpoint {checkpoint}: meta has no 'model' / 'normalizers' (keys: {sorted(meta)})")
    if meta["model"].get("name", "uva") != "uva":
        raise ValueError(f"checkpoint {checkpoint}: export supports UVA only (model.name={meta['model']['name']!r})")
    model = UVA(uva_config_from_dict(meta["model"]))
    params = checkpoints.restore_params(checkpoint, target=model.abstract_params())
    window = window_from_config(meta.get("config", {}))
    missing = [k for k in ("n_obs_steps", "frame_stride", "frame_offset") if k not in window and k not in kw]
    if missing:
        raise ValueError(f"checkpoint {checkpoint}: meta config has no data.{missing}; pass them explicitly")
    args = {**window, **kw}
    return export_policy(
        _with_dtype(model, dtype), params, meta["normalizers"], out_dir, experiment_config=meta.get("config"), **args
    )
