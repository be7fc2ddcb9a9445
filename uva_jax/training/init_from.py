"""Initialise params from another checkpoint by name + shape matching (the official
``load_pretrained_model``: every key whose name and shape match is copied; the rest stays as
initialised, e.g. stage 2's new action head when starting from the stage-1 video model's EMA)."""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from uva_jax.training.sharding import path_str
from uva_jax.utils import checkpoints

log = logging.getLogger("uva_jax.training")


def flatten(tree: Any) -> dict[str, Any]:
    return {path_str(p): x for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def merge_matching(target: Any, source: Mapping[str, Any] | Any) -> tuple[Any, dict[str, list[str]]]:
    """Leaves of ``target`` replaced by same-name, same-shape leaves of ``source`` (cast to the
    target dtype, placed on the target leaf's sharding). Returns ``(merged, report)`` with
    ``copied``, ``shape_mismatch`` (kept) and ``missing`` (not in source) name lists."""
    flat = isinstance(source, dict) and all(isinstance(k, str) and "/" in k for k in source)
    src = source if flat else flatten(source)
    report: dict[str, list[str]] = {"copied": [], "shape_mismatch": [], "missing": []}

    def one(path, x):
        name = path_str(path)
        if name not in src:
            report["missing"].append(name)
            return x
        v = src[name]
        if tuple(np.shape(v)) != tuple(x.shape):
            report["shape_mismatch"].append(f"{name}: {tuple(np.shape(v))} vs {tuple(x.shape)}")
            return x
        report["copied"].append(name)
        arr = np.asarray(v).astype(x.dtype)
        sharding = getattr(x, "sharding", None)
        return jax.device_put(arr, sharding) if sharding is not None else arr

    merged = jax.tree_util.tree_map_with_path(one, target)
    report["unused"] = sorted(set(src) - set(report["copied"]) - {s.split(":")[0] for s in report["shape_mismatch"]})
    return merged, report


def summarize(report: Mapping[str, list[str]]) -> str:
    return (
        f"copied {len(report['copied'])} arrays; kept {len(report['missing'])} not in the source and "
        f"{len(report['shape_mismatch'])} with other shapes; {len(report.get('unused', []))} source arrays unused"
    )


def vae_provenance(init_checkpoint: str | os.PathLike) -> str:
    """Whether the VAE in an ``init_from`` checkpoint was trained: "checkpoint" when that run loaded
    one (its own ``train.vae_checkpoint``, or a converted official checkpoint) or it cannot be told
    (it started from another ``init_from``), "inherited-random" when that run trained on a random VAE."""
    try:
        meta = checkpoints.read_meta(init_checkpoint)
    except checkpoints.CheckpointError:
        return "checkpoint"
    train_cfg = (meta.get("config") or {}).get("train") or {}
    known = train_cfg.get("vae_checkpoint") or train_cfg.get("init_from")
    if meta.get("kind") == "uva" or known or not meta.get("config"):
        return "checkpoint"
    return "inherited-random"


def warn_random_vae(provenance: str, init: str = "") -> None:
    """Say loudly that the frozen VAE is untrained: its latents keep little of the frames, so the
    video and policy losses learn from noise-like targets."""
    why = f" (the init_from run {init} trained on a random VAE too)" if provenance == "inherited-random" else ""
    bar = "!" * 78
    log.warning(
        "\n%s\n!! training with a RANDOM frozen VAE%s.\n!! Set --config.train.vae_checkpoint=RUN (a "
        "uva-train-vae workdir, or `uva-convert vae` output):\n!! without it the latents keep little of the "
        "frames.\n%s",
        bar,
        why,
        bar,
    )
