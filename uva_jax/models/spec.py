"""The model's inputs, typed: what a training batch and an observation hold, with every shape taken
from the config, valid fake inputs in one line, and a check that names a wrong key or shape.

    from uva_jax.models.spec import batch_spec, fake_batch, fake_obs

    batch = fake_batch(cfg, batch_size=2)        # history/future frames, actions (+ the config's extras)
    obs = fake_obs(cfg, batch_size=2)            # what a policy call sees
    batch_spec(cfg)["actions"].shape             # ("B", 16, 2) for the paper's PushT model

:class:`Batch` and :class:`Observation` are the dict layouts (``TypedDict``: the model functions
take plain dicts); :func:`batch_spec` / :func:`obs_spec` give each field's shape for one config
(``"B"``: the batch size, ``"H"`` / ``"W"``: any frame size, resized by the model; integers are
fixed by the config), and :func:`check_inputs` -- called by the model functions -- raises
:class:`InputSpecError` for a key no field has (with "did you mean") or a shape that differs.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Mapping
from typing import Annotated, Any, Literal, TypedDict

import numpy as np

Dim = int | str
Kind = Literal["frames", "float", "bool"]

__all__ = [
    "Batch",
    "Field",
    "InputSpecError",
    "Observation",
    "batch_spec",
    "check_inputs",
    "fake_batch",
    "fake_obs",
    "inputs_spec",
    "obs_spec",
]


class Observation(TypedDict, total=False):
    """What a policy / video-generation call sees (NHWC frames: uint8 [0, 255] or float [0, 1])."""

    history_frames: Annotated[Any, ("B", "Th", "H", "W", 3)]  # or history_moments
    history_moments: Annotated[Any, ("B", "Th", "h", "w", "2z")]  # cached VAE posterior (mean, logvar)
    text: Annotated[Any, ("B", "text_dim")]  # language-conditioned configs
    proprio: Annotated[Any, ("B", "proprio_steps", "proprio_dim")]  # UMI-style proprioception
    history_actions: Annotated[Any, ("B", "n_history_actions", "act_dim")]  # configs with use_history_action
    agent_pos: Annotated[Any, ("B", "Th", "agent_pos_dim")]  # DP-C reads it; UVA ignores it


class Batch(Observation, total=False):
    """A training batch: an observation plus the targets."""

    future_frames: Annotated[Any, ("B", "Tf", "H", "W", 3)]  # or future_moments
    future_moments: Annotated[Any, ("B", "Tf", "h", "w", "2z")]
    actions: Annotated[Any, ("B", "n_actions", "act_dim")]  # normalised to [-1, 1]
    has_actions: Annotated[Any, ("B",)]  # bool; False = an action-free (video-only) window
    proprio_target: Annotated[Any, ("B", "n_actions", "proprio_pred_dim")]


class InputSpecError(ValueError):
    """An input key the config has no field for, or a field of the wrong shape / dtype (the message
    names both)."""


@dataclasses.dataclass(frozen=True)
class Field:
    """One input of a config: ``shape`` (ints fixed by the config; ``"B"`` the batch, shared by all
    fields; ``"H"`` / ``"W"`` any frame size, the same in every frames field), ``kind`` (``frames``:
    uint8 or float; ``float``; ``bool``) and whether the model reads it (``used=False``: accepted and
    ignored, e.g. ``agent_pos`` for UVA, which the PushT window loader always gives)."""

    shape: tuple[Dim, ...]
    kind: Kind = "float"
    doc: str = ""
    used: bool = True

    def describe(self) -> str:
        return f"({', '.join(str(d) for d in self.shape)})"


def _dims(cfg: Any) -> dict[str, int]:
    g = lambda name, default=0: int(getattr(cfg, name, default) or 0)  # noqa: E731
    vae = getattr(cfg, "vae", None)
    return {
        "n_history": g("n_history"),
        "n_future": g("n_future"),
        "n_actions": g("n_actions"),
        "act_dim": g("act_dim"),
        "channels": int(getattr(vae, "in_channels", 0) or getattr(cfg, "in_channels", 3)),
        "latent": int(getattr(vae, "latent_size", 0) or 0),
        "moments": 2 * int(getattr(vae, "z_channels", 0) or 0),
    }


def obs_spec(cfg: Any) -> dict[str, Field]:
    """The observation fields of a model config (a :class:`uva_jax.config.UVAConfig` or the DP-C
    ``DPConfig``): exactly one of ``history_frames`` / ``history_moments`` is given per call."""
    d = _dims(cfg)
    dp = getattr(cfg, "name", "uva") == "dp_cnn"
    th = d["n_history"]
    size: tuple[Dim, Dim] = (cfg.image_size, cfg.image_size) if dp else ("H", "W")
    out = {"history_frames": Field(("B", th, *size, d["channels"]), "frames", "history frames")}
    if not dp:
        out["history_moments"] = Field(("B", th, d["latent"], d["latent"], d["moments"]), "float", "cached VAE moments")
    if getattr(cfg, "text_dim", 0):
        out["text"] = Field(("B", cfg.text_dim), "float", "text feature (e.g. CLIP ViT-B/32)")
    if getattr(cfg, "proprio_dim", 0):
        out["proprio"] = Field(("B", cfg.proprio_steps, cfg.proprio_dim), "float", "proprioception")
    if getattr(cfg, "use_history_action", False):
        out["history_actions"] = Field(("B", cfg.n_history_actions, d["act_dim"]), "float", "past actions")
    ap = int(getattr(cfg, "agent_pos_dim", 0) or 0)
    if ap:  # DP-C, and UVA with model.agent_pos_dim > 0
        out["agent_pos"] = Field(("B", th, ap), "float", "normalised agent position")
    else:  # the window loader gives it with every PushT window; this model does not read it
        out["agent_pos"] = Field(("B", th, "P"), "float", "agent position (not read by this model)", used=False)
    return out


def batch_spec(cfg: Any) -> dict[str, Field]:
    """The training-batch fields of a model config: the observation plus targets (future frames or
    moments, normalised actions, ``has_actions``, the proprioception target if predicted)."""
    d = _dims(cfg)
    out = obs_spec(cfg)
    hist = out["history_frames"].shape
    if d["n_future"]:
        out["future_frames"] = Field(("B", d["n_future"], *hist[2:]), "frames", "future frames (targets)")
        out["future_moments"] = Field(
            ("B", d["n_future"], d["latent"], d["latent"], d["moments"]), "float", "cached VAE moments (targets)"
        )
    out["actions"] = Field(("B", d["n_actions"], d["act_dim"]), "float", "actions normalised to [-1, 1]")
    out["has_actions"] = Field(("B",), "bool", "False: an action-free (video-only) window")
    if getattr(cfg, "proprio_pred_dim", 0):
        out["proprio_target"] = Field(("B", d["n_actions"], cfg.proprio_pred_dim), "float", "proprioception target")
    return out


def _same(want: Any, got: Any) -> bool:
    """``want == got``; a comparison a symbolic dimension cannot decide counts as equal."""
    try:
        return bool(want == got)
    except Exception:  # noqa: BLE001 - jax.export's InconclusiveDimensionOperation
        return True


def _kind_ok(kind: Kind, dtype: Any) -> bool:
    import jax.numpy as jnp  # bfloat16 / float16 count as floating too

    floating = jnp.issubdtype(dtype, jnp.floating)
    if kind == "bool":
        return jnp.issubdtype(dtype, jnp.bool_)
    if kind == "frames":
        return jnp.issubdtype(dtype, jnp.uint8) or floating
    return floating


# fields of other configs, and which setting turns them on
_NOT_READ = {
    "text": "only text-conditioned configs read it: model.text_dim > 0",
    "proprio": "only configs with model.proprio_dim > 0 read it",
    "history_actions": "only configs with model.use_history_action=True read it",
    "proprio_target": "only configs with model.proprio_pred_dim > 0 predict it",
    "history_moments": "the Diffusion Policy baseline reads frames only",
    "future_moments": "the Diffusion Policy baseline reads frames only",
    "future_frames": "the Diffusion Policy baseline predicts no video",
}
_KIND_TEXT = {"frames": "uint8 or float", "float": "float", "bool": "bool"}


def check_inputs(cfg: Any, data: Mapping[str, Any], kind: Literal["batch", "obs"] = "batch") -> None:
    """Raise :class:`InputSpecError` naming the first key of ``data`` that the config has no field
    for, or whose rank, size or dtype differs from :func:`batch_spec` (``kind="obs"``: the same
    fields; a policy call may pass a whole batch). Works on jax tracers (shapes are static)."""
    spec = batch_spec(cfg)
    what = "batch" if kind == "batch" else "observation"
    unknown = sorted(k for k in data if k not in spec)
    if unknown:
        k = unknown[0]
        near = difflib.get_close_matches(k, list(spec), n=1, cutoff=0.6)
        if k in _NOT_READ:
            hint = f" ({_NOT_READ[k]})"
        elif near:
            hint = f"; did you mean {near[0]!r}?"
        else:
            hint = f"; fields of this config: {', '.join(spec)}"
        raise InputSpecError(f"{what} key {k!r} is not an input of this model config{hint}")
    bound: dict[str, int] = {}
    for k, v in data.items():
        f = spec[k]
        shape = tuple(v.shape) if hasattr(v, "shape") else np.shape(v)  # dims may be symbolic (jax.export)
        dtype = v.dtype if hasattr(v, "dtype") else np.asarray(v).dtype
        if not f.used:
            continue
        if len(shape) != len(f.shape):
            raise InputSpecError(f"{what}[{k!r}]: expected shape {f.describe()}, got {shape}")
        for want, got in zip(f.shape, shape, strict=True):
            if not _same(bound.setdefault(want, got) if isinstance(want, str) else want, got):
                expect = tuple(bound.get(w, w) if isinstance(w, str) else w for w in f.shape)
                raise InputSpecError(
                    f"{what}[{k!r}]: expected shape {f.describe()} = {expect}, got {shape}"
                    + (" (B must be the same in every field)" if want == "B" else "")
                )
        if not _kind_ok(f.kind, dtype):
            raise InputSpecError(f"{what}[{k!r}]: expected {_KIND_TEXT[f.kind]} values, got {dtype}")


def _resolve(shape: tuple[Dim, ...], batch_size: int, cfg: Any) -> tuple[int, ...]:
    size = int(getattr(cfg, "image_size", 0) or 0)
    names = {"B": batch_size, "H": size, "W": size, "P": 2}
    return tuple(d if isinstance(d, int) else names[d] for d in shape)


def inputs_spec(cfg: Any, batch_size: int = 1, *, kind: Literal["batch", "obs"] = "batch") -> dict[str, Any]:
    """``jax.ShapeDtypeStruct`` of every field :func:`fake_batch` / :func:`fake_obs` fills (frames
    as uint8 at ``cfg.image_size``), e.g. for ``jax.eval_shape`` or an export signature."""
    import jax

    fake = fake_batch(cfg, batch_size) if kind == "batch" else fake_obs(cfg, batch_size)
    return {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in fake.items()}


def _fill(cfg: Any, spec: Mapping[str, Field], batch_size: int, seed: int, moments: bool) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    for k, f in spec.items():
        if not f.used or k.endswith("_frames" if moments else "_moments"):
            continue
        shape = _resolve(f.shape, batch_size, cfg)
        if f.kind == "frames":
            out[k] = rng.integers(0, 256, shape, dtype=np.uint8)
        elif f.kind == "bool":
            out[k] = np.ones(shape, bool)
        elif k.endswith("_moments"):  # (mean, logvar): unit-scale means, a small posterior variance
            z = shape[-1] // 2
            mean = rng.normal(0.0, 1.0, shape[:-1] + (z,))
            out[k] = np.concatenate([mean, np.full_like(mean, -4.0)], axis=-1).astype(np.float32)
        else:
            out[k] = rng.uniform(-1.0, 1.0, shape).astype(np.float32)
    return out


def fake_batch(cfg: Any, batch_size: int = 2, *, seed: int = 0, moments: bool = False) -> dict[str, np.ndarray]:
    """A valid random training batch for ``cfg``: uint8 frames at ``cfg.image_size`` (``moments=True``:
    cached VAE moments instead), actions in [-1, 1], ``has_actions`` True and the config's extras."""
    return _fill(cfg, batch_spec(cfg), batch_size, seed, moments)


def fake_obs(cfg: Any, batch_size: int = 2, *, seed: int = 0, moments: bool = False) -> dict[str, np.ndarray]:
    """A valid random observation for ``cfg`` (what ``sample_actions`` / ``generate_video`` take)."""
    return _fill(cfg, obs_spec(cfg), batch_size, seed, moments)
