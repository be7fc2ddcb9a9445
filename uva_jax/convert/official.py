"""Official PyTorch checkpoints -> uva_jax params (torch-free: the input is a dict of numpy arrays).

Three sources (``kind``):

* ``"official"`` -- the UVA policy state dict (``state_dicts.ema_model`` of a workspace
  checkpoint): ``vae_model.*`` -> ``vae``, ``model.*`` -> ``trunk`` / ``video_head`` /
  ``action_head`` / ``proprio_head``, ``normalizer.params_dict.*`` -> normalizers (returned
  separately, for the checkpoint ``meta``). Every target param must be filled and every source key
  used or dropped for a stated reason.
* ``"mar"`` -- a MAR checkpoint (``model_ema``): the official ``load_pretrained_model`` rule,
  i.e. every key whose (UVA) name and shape match is copied (``z_proj``, ``z_proj_ln``, the
  encoder / decoder blocks and norms, ``decoder_embed``, ``diffloss.net.*`` -> ``video_head``);
  the rest of the target is reported as kept-initialised.
* ``"vae"`` -- the KL-16 VAE (``kl16.ckpt``, key ``model``): keys without the ``vae_model.``
  prefix; the result has the layout of ``params["vae"]``.

Name mapping (official -> ours), then a per-leaf transform chosen from the source / target ranks:

* ``weight`` of rank 1 (LayerNorm / GroupNorm) -> ``scale``; ``bias`` -> ``bias``;
* Linear ``weight`` (O, I) -> ``kernel`` (I, O);
* Conv2d ``weight`` (O, I, kh, kw) -> ``kernel`` (kh, kw, I, O), or (I, O) where the target is a
  Dense layer (the VAE's 1x1 q / k / v / proj_out / quant_conv / post_quant_conv);
* ``diffactloss.fc.0.weight`` (O, C*P*P) in (c, w, h) flatten order -> ``agg.fc_0.kernel``
  (P*P*C, O) in our NHWC (w, h, c) order;
* every other tensor (pos-embeds, fake latents) is copied as is;
* module renames: ``downsample`` / ``upsample`` -> ``resample`` (VAE), ``mlp.0`` / ``mlp.2`` ->
  ``mlp_0`` / ``mlp_2`` and ``adaLN_modulation.1`` -> ``adaLN_modulation`` (heads),
  ``conv.0``, ``fc.0``, ``fc.2``, ``refine.0``, ``refine.2`` -> ``conv_0`` ... (action aggregation).

:func:`plan_conversion` works on shapes only (used by the manifest test); :func:`convert` applies a
plan to arrays.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

KINDS = ("official", "mar", "vae")
DEFAULT_KEYS = {"official": "state_dicts.ema_model", "mar": "model_ema", "vae": "model"}

Shape = tuple[int, ...]

# ---- explicit drop list ------------------------------------------------------------------------
DUMMY_REASON = "ModuleAttrMixin._dummy_variable: an empty device/dtype probe, not a parameter"
IMAGE_NORM_REASON = "fixed image range normalizer ([0, 1] -> [-1, 1]); uva_jax maps frames to [-1, 1] in preprocessing"
STATS_REASON = "mean/std input statistics: uva_jax's MinMaxNormalizer keeps scale, offset, min and max only"
TEXT_MODEL_REASON = (
    "the frozen HF CLIP text encoder inside the official policy; uva_jax takes precomputed CLIP text "
    "features (config text_dim)"
)
VAE_LOSS_REASON = "the VAE's training loss (LPIPS / discriminator), not part of the autoencoder"
MAR_DROPS = {
    "class_emb.weight": "MAR's ImageNet class embedding; UVA has no class conditioning",
    "mask_token": "MAR's decoder mask token; UVA does not drop tokens (masked inputs use fake_latent_x)",
    "encoder_pos_embed_learned": (
        "MAR's 1-D learned pos-embed over 64 buffer + 256 tokens; UVA's factorised temporal + spatial "
        "embeddings have other names and shapes (the official loader skips it too)"
    ),
    "decoder_pos_embed_learned": "as encoder_pos_embed_learned (decoder side); skipped by the official loader",
    "diffusion_pos_embed_learned": "as encoder_pos_embed_learned (diffusion side); skipped by the official loader",
}
MAR_FAKE_LATENT_REASON = (
    "MAR's class-CFG null latent; UVA has it only with language conditioning (text_dim > 0), which this "
    "config does not use"
)
NOT_IN_TARGET_REASON = "no parameter of this name in the target model (name+shape matching, as the official loader)"

_AGG = {"conv.0": "conv_0", "fc.0": "fc_0", "fc.2": "fc_2", "interpolate": "interpolate"}
_AGG.update({"refine.0": "refine_0", "refine.2": "refine_2"})
_HEADS = (
    ("diffloss.net.", "video_head."),
    ("diffactloss.net.", "action_head.net."),
    ("diffproploss.net.", "proprio_head.net."),
)
_AGGS = (("diffactloss.", "action_head.agg."), ("diffproploss.", "proprio_head.agg."))


class ConversionError(ValueError):
    """The checkpoint does not fit the target model (the message lists the offending keys)."""


# ---- name mapping --------------------------------------------------------------------------------
def _split_leaf(key: str) -> tuple[str, str]:
    mod, _, leaf = key.rpartition(".")
    return mod, leaf


def _head_path(rest: str) -> str:
    rest = re.sub(r"(^|\.)mlp\.(0|2)(?=\.|$)", r"\1mlp_\2", rest)
    return re.sub(r"(^|\.)adaLN_modulation\.1(?=\.|$)", r"\1adaLN_modulation", rest)


def _model_module(rest: str) -> str:
    """Module path after ``model.`` -> our module path (without the leaf)."""
    for src, dst in _HEADS:
        if rest.startswith(src) or rest + "." == src:
            return dst + _head_path(rest[len(src) :])
    for src, dst in _AGGS:
        if rest.startswith(src):
            sub = rest[len(src) :]
            if sub in _AGG:
                return dst + _AGG[sub]
    return "trunk." + rest


def target_name(key: str, kind: str = "official") -> tuple[str | None, str]:
    """Official key -> (our module path + source leaf name, "") or (None, drop reason).

    The returned name still carries the *source* leaf (``weight`` / ``bias`` / a bare parameter
    name); :func:`_resolve_leaf` picks ``kernel`` / ``scale`` from the shapes."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if kind == "mar":
        if key in MAR_DROPS:
            return None, MAR_DROPS[key]
        key = "model." + key
    elif kind == "vae":
        if key.startswith("loss."):
            return None, VAE_LOSS_REASON
        key = "vae_model." + key
    if key == "_dummy_variable":
        return None, DUMMY_REASON
    if key.startswith("text_model."):
        return None, TEXT_MODEL_REASON
    if key.startswith("normalizer."):
        return None, "normalizer"  # handled by _plan_normalizers
    mod, leaf = _split_leaf(key)
    if key.startswith("vae_model."):
        mod = mod[len("vae_model.") :] if mod != "vae_model" else ""
        mod = re.sub(r"(^|\.)(downsample|upsample)(?=\.|$)", r"\1resample", mod)
        return ("vae." + mod + "." + leaf) if mod else ("vae." + leaf), ""
    if key.startswith("model."):
        rest = mod[len("model.") :] if mod != "model" else ""
        if not rest:  # a bare parameter of MAR (model.fake_latent_x ...)
            return "trunk." + leaf, ""
        return _model_module(rest) + "." + leaf, ""
    return None, "unknown"


# ---- leaf transforms -----------------------------------------------------------------------------
def _conv_shape(s: Shape) -> Shape:
    return (s[2], s[3], s[1], s[0])


TRANSFORMS = {
    "copy": lambda s: tuple(s),
    "linear": lambda s: (s[1], s[0]),
    "conv": _conv_shape,
    "conv1x1_dense": lambda s: (s[1], s[0]),
    "fc0_chw_to_hwc": lambda s: (s[1], s[0]),
}


def _resolve_leaf(name: str, src_shape: Shape, targets: Mapping[str, Shape]) -> tuple[str, str]:
    """(target param name, transform) for a mapped source name (source leaf still attached)."""
    mod, leaf = _split_leaf(name)
    nd = len(src_shape)
    if leaf == "bias":
        return name, "copy"
    if leaf != "weight":
        return name, "copy"
    if nd == 1:
        return f"{mod}.scale", "copy"
    tgt = f"{mod}.kernel"
    if nd == 2:
        return tgt, "fc0_chw_to_hwc" if mod.endswith("agg.fc_0") else "linear"
    if nd == 4:
        t_shape = targets.get(tgt)
        if t_shape is not None and len(t_shape) == 2:
            return tgt, "conv1x1_dense"
        return tgt, "conv"
    return tgt, "copy"


def apply_transform(transform: str, x: np.ndarray) -> np.ndarray:
    """Official tensor layout -> ours (numpy; views where possible)."""
    if transform == "copy":
        return x
    if transform == "linear":
        return x.T
    if transform == "conv":
        return x.transpose(2, 3, 1, 0)
    if transform == "conv1x1_dense":
        if x.shape[2:] != (1, 1):
            raise ConversionError(f"expected a 1x1 conv weight, got {x.shape}")
        return x[:, :, 0, 0].T
    if transform == "fc0_chw_to_hwc":
        o, n = x.shape
        c = o  # official: Linear(z_channels * P * P, z_channels)
        p = math.isqrt(n // c)
        if p * p * c != n:
            raise ConversionError(f"fc.0 weight {x.shape}: input {n} is not z_channels ({c}) x P x P")
        return x.reshape(o, c, p, p).transpose(2, 3, 1, 0).reshape(p * p * c, o)
    raise ValueError(f"unknown transform {transform!r}")


# ---- plans ---------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Entry:
    source: str
    target: str
    transform: str
    source_shape: Shape
    target_shape: Shape


@dataclasses.dataclass
class Plan:
    """How every source key is used and every target param filled (shapes only)."""

    kind: str
    entries: list[Entry]
    dropped: dict[str, str]  # source key -> reason
    unknown: dict[str, str]  # source key -> why it cannot be placed (an error for kind="official")
    shape_mismatch: dict[str, str]  # source key -> message
    missing: list[str]  # target params nobody fills (kept initialised for "mar")
    normalizers: dict[str, dict[str, str]]  # normalizer name -> {field: source key}

    def errors(self, *, allow_missing: bool = False, allow_unknown: bool = False) -> list[str]:
        msgs = []
        if self.shape_mismatch and self.kind != "mar":
            msgs.append("shape mismatch:\n    " + "\n    ".join(f"{k}: {v}" for k, v in self.shape_mismatch.items()))
        if self.unknown and not allow_unknown:
            msgs.append(
                "source keys with no place in the target model:\n    "
                + "\n    ".join(f"{k}: {v}" for k, v in self.unknown.items())
            )
        if self.missing and not allow_missing and self.kind != "mar":
            msgs.append("target params not in the checkpoint:\n    " + "\n    ".join(self.missing))
        return msgs

    def check(self, *, allow_missing: bool = False, allow_unknown: bool = False) -> None:
        msgs = self.errors(allow_missing=allow_missing, allow_unknown=allow_unknown)
        if msgs:
            hint = ""
            if self.shape_mismatch or self.missing:
                hint = "\n  (does --config match the checkpoint? e.g. act_dim, trunk size, predict_action / stage)"
            raise ConversionError(
                f"{self.kind} checkpoint does not fit the target model:\n  " + "\n  ".join(msgs) + hint
            )

    def report(self) -> dict[str, Any]:
        """JSON-able summary: counts, copied keys, dropped keys with reasons, kept-initialised params."""
        return {
            "kind": self.kind,
            "n_source_keys": len(self.entries)
            + len(self.dropped)
            + len(self.unknown)
            + len(self.shape_mismatch)
            + sum(len(v) for v in self.normalizers.values()),
            "n_copied": len(self.entries),
            "copied": {e.source: f"{e.target} ({e.transform})" for e in self.entries},
            "dropped": dict(self.dropped),
            "unknown": dict(self.unknown),
            "shape_mismatch": dict(self.shape_mismatch),
            "kept_initialised": list(self.missing),
            "normalizers": {k: dict(v) for k, v in self.normalizers.items()},
        }


_NORM_RE = re.compile(r"^normalizer\.params_dict\.(?P<name>[^.]+)\.(?P<field>.+)$")
_NORM_FIELDS = {"scale": "scale", "offset": "offset", "input_stats.min": "input_min", "input_stats.max": "input_max"}


def plan_conversion(source_shapes: Mapping[str, Shape], target_shapes: Mapping[str, Shape], kind: str) -> Plan:
    """Map source keys (official names, torch shapes) onto target params (our dotted names, shapes)."""
    plan = Plan(kind, [], {}, {}, {}, [], {})
    filled: dict[str, str] = {}
    for key in source_shapes:
        shape = tuple(int(d) for d in source_shapes[key])
        name, reason = target_name(key, kind)
        if name is None:
            if reason == "normalizer":
                m = _NORM_RE.match(key)
                if not m:
                    plan.dropped[key] = "not a LinearNormalizer parameter"
                elif m["name"] == "image" or "image" in m["name"]:
                    plan.dropped[key] = IMAGE_NORM_REASON
                elif m["field"] in _NORM_FIELDS:
                    plan.normalizers.setdefault(m["name"], {})[_NORM_FIELDS[m["field"]]] = key
                elif m["field"] in ("input_stats.mean", "input_stats.std"):
                    plan.dropped[key] = STATS_REASON
                else:
                    plan.dropped[key] = "unrecognised LinearNormalizer field"
            elif reason == "unknown":
                plan.unknown[key] = "no mapping rule for this key (not a vae_model. / model. / normalizer. key)"
            else:
                plan.dropped[key] = reason
            continue
        if kind == "mar" and name == "trunk.fake_latent" and "trunk.fake_latent" not in target_shapes:
            plan.dropped[key] = MAR_FAKE_LATENT_REASON
            continue
        tgt, transform = _resolve_leaf(name, shape, target_shapes)
        if tgt not in target_shapes:
            if kind == "mar":
                plan.dropped[key] = NOT_IN_TARGET_REASON + f" (would be {tgt})"
            else:
                plan.unknown[key] = (
                    f"maps to {tgt}, which the target model does not have (config mismatch, or an official "
                    "feature uva_jax does not implement, e.g. the wrist-image stream)"
                )
            continue
        want = tuple(target_shapes[tgt])
        try:
            got = TRANSFORMS[transform](shape)
        except IndexError:
            got = None
        if got != want:
            plan.shape_mismatch[key] = (
                f"torch shape {shape} -> {tgt} ({transform}) gives {got}, the target expects {want}"
                + (" (kept initialised)" if kind == "mar" else "")
            )
            continue
        if tgt in filled:
            plan.unknown[key] = f"maps to {tgt}, already filled from {filled[tgt]}"
            continue
        filled[tgt] = key
        plan.entries.append(Entry(key, tgt, transform, shape, want))
    plan.missing = sorted(t for t in target_shapes if t not in filled)
    for name, fields in plan.normalizers.items():
        for f in ("scale", "offset"):
            if f not in fields:
                plan.unknown[f"normalizer.params_dict.{name}"] = f"normalizer {name!r} has no {f}"
    return plan


# ---- target trees ------------------------------------------------------------------------------
def flat_target(tree: Mapping[Any, Any], prefix: str = "") -> dict[str, tuple[tuple, Any]]:
    """Nested params (dict keys may be ints, as ``nnx.to_pure_dict``) -> {dotted name: (keys, leaf)}."""
    out: dict[str, tuple[tuple, Any]] = {}

    def rec(node: Any, keys: tuple) -> None:
        if isinstance(node, Mapping):
            for k in node:
                rec(node[k], keys + (k,))
        else:
            out[".".join(str(k) for k in keys)] = (keys, node)

    rec(tree, ())
    if prefix:
        out = {f"{prefix}.{k}": (v[0], v[1]) for k, v in out.items()}
    return out


def target_shapes(tree: Mapping[Any, Any]) -> dict[str, Shape]:
    return {k: tuple(leaf.shape) for k, (_, leaf) in flat_target(tree).items()}


def _set(tree: dict, keys: tuple, value: Any) -> None:
    node = tree
    for k in keys[:-1]:
        node = node.setdefault(k, {})
    node[keys[-1]] = value


def convert(
    sd: Mapping[str, np.ndarray],
    target: Mapping[Any, Any],
    kind: str = "official",
    *,
    allow_missing: bool = False,
    allow_unknown: bool = False,
) -> tuple[dict, Plan]:
    """Convert a flat official state dict onto ``target`` (an abstract or concrete params tree).

    Returns ``(params, plan)``: ``params`` has the structure (and key types) of ``target`` with
    numpy leaves cast to the target dtypes; only the filled leaves are present when the plan has
    missing params (``kind="mar"`` or ``allow_missing``). Raises :class:`ConversionError` naming
    every offending key otherwise."""
    flat = flat_target(target)
    shapes = {k: tuple(leaf.shape) for k, (_, leaf) in flat.items()}
    plan = plan_conversion({k: np.shape(v) for k, v in sd.items()}, shapes, kind)
    plan.check(allow_missing=allow_missing, allow_unknown=allow_unknown)
    out: dict = {}
    for e in plan.entries:
        keys, leaf = flat[e.target]
        x = apply_transform(e.transform, np.asarray(sd[e.source]))
        dtype = np.dtype(getattr(leaf, "dtype", np.float32))
        _set(out, keys, np.ascontiguousarray(x, dtype=dtype))
    return out, plan


def normalizers_from_state_dict(sd: Mapping[str, np.ndarray], plan: Plan) -> dict[str, dict[str, list[float]]]:
    """The official LinearNormalizer entries as ``MinMaxNormalizer.to_dict()`` dicts (meta format).

    ``y = x * scale + offset`` in both; min / max default to the inputs mapped to -1 / +1 when the
    checkpoint has no ``input_stats``."""
    out = {}
    for name, fields in plan.normalizers.items():
        scale = np.asarray(sd[fields["scale"]], np.float32)
        offset = np.asarray(sd[fields["offset"]], np.float32)
        lo = np.asarray(sd[fields["input_min"]], np.float32) if "input_min" in fields else (-1.0 - offset) / scale
        hi = np.asarray(sd[fields["input_max"]], np.float32) if "input_max" in fields else (1.0 - offset) / scale
        out[name] = {
            "scale": scale.tolist(),
            "offset": offset.tolist(),
            "input_min": np.asarray(lo, np.float32).tolist(),
            "input_max": np.asarray(hi, np.float32).tolist(),
        }
    return out


# ---- the inverse (ours -> official names and layouts; used by tests and for exporting) ---------
_AGG_INV = {v: k for k, v in _AGG.items()}


def _official_module(path: str) -> str:
    """Our module path -> the official one (``vae_model.`` / ``model.`` prefixed)."""
    if path.startswith("vae."):
        rest = path[len("vae.") :]
        if rest.startswith("encoder."):
            rest = re.sub(r"(^|\.)resample(?=\.|$)", r"\1downsample", rest)
        else:
            rest = re.sub(r"(^|\.)resample(?=\.|$)", r"\1upsample", rest)
        return "vae_model." + rest
    for src, dst in _HEADS:
        if path.startswith(dst):
            rest = path[len(dst) :]
            rest = re.sub(r"(^|\.)mlp_(0|2)(?=\.|$)", r"\1mlp.\2", rest)
            rest = re.sub(r"(^|\.)adaLN_modulation(?=\.|$)", r"\1adaLN_modulation.1", rest)
            return "model." + src + rest
    for src, dst in _AGGS:
        if path.startswith(dst):
            return "model." + src + _AGG_INV[path[len(dst) :]]
    if path == "trunk":
        return "model"
    if path.startswith("trunk."):
        return "model." + path[len("trunk.") :]
    raise ValueError(f"no official name for {path}")


def _inverse(transform: str, x: np.ndarray, src_shape: Shape) -> np.ndarray:
    if transform == "copy":
        return x
    if transform in ("linear", "conv1x1_dense"):
        return x.T.reshape(src_shape)
    if transform == "conv":
        return x.transpose(3, 2, 0, 1)
    if transform == "fc0_chw_to_hwc":
        n, o = x.shape
        p = math.isqrt(n // o)
        return x.reshape(p, p, o, o).transpose(3, 2, 0, 1).reshape(o, n)
    raise ValueError(f"unknown transform {transform!r}")


def to_official(params: Mapping[Any, Any]) -> dict[str, np.ndarray]:
    """Our params tree -> an official-layout flat state dict (the inverse of :func:`convert` for
    ``kind="official"``, without ``_dummy_variable`` and the normalizer)."""
    out = {}
    for name, (_, leaf) in flat_target(params).items():
        mod, leaf_name = _split_leaf(name)
        x = np.asarray(leaf)
        off_mod = _official_module(mod)
        if leaf_name == "scale":
            out[f"{off_mod}.weight"] = x
        elif leaf_name == "kernel":
            if x.ndim == 4:
                out[f"{off_mod}.weight"] = _inverse("conv", x, ())
            elif mod.startswith("vae."):  # 1x1 convs stored as Dense
                out[f"{off_mod}.weight"] = _inverse("conv1x1_dense", x, (x.shape[1], x.shape[0], 1, 1))
            elif mod.endswith("agg.fc_0"):
                out[f"{off_mod}.weight"] = _inverse("fc0_chw_to_hwc", x, ())
            else:
                out[f"{off_mod}.weight"] = x.T
        else:
            out[f"{off_mod}.{leaf_name}"] = x
    return out


def strip_module_prefix(sd: Mapping[str, Any]) -> dict[str, Any]:
    """``load_payload`` strips every ``module.`` (DDP) from the keys; so do we."""
    return {k.replace("module.", ""): v for k, v in sd.items()}
