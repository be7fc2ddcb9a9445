"""Standalone runtime for a policy written by :func:`uva_jax.serving.export.export_policy`.

Imports only ``jax``, ``numpy`` and the standard library (no Flax, Optax, Orbax or model code), so a
robot-side process can run an exported policy with a bare ``pip install jax``. It can also be loaded
by file path without the ``uva_jax`` package::

    spec = importlib.util.spec_from_file_location("exported", ".../uva_jax/serving/exported.py")

An export directory holds::

    policy.jax_exported   jax.export serialization: (params, obs, key_data) -> {"actions"}, symbolic batch "b"
    params.npz            the parameters the program reads, flattened to "a/b/c" keys (float32)
    metadata.json         input names / shapes / dtypes, history indices, action layout, versions
    normalizers.json      the action (and other) MinMaxNormalizer statistics (already applied in the program)
    config.json           the model config (and the experiment config, when known)

``load_export(dir).infer_batch({"pixels": (B, T, H, W, 3) uint8}, seed=0)["actions"]`` gives the
action chunk (B, n_actions, act_dim) in env units, equal to the in-process
:class:`uva_jax.serving.policy.Policy` for the same seed (``jax.random.key(seed)``). ``T`` is the
observation history length ``n_obs_steps`` (the model's frames are picked at
``metadata["history_indices"]``) or exactly ``n_history`` (frames already picked).

The observation checks (:class:`ObsLayout`) live here so that the in-process policy and this runtime
reject bad requests with the same messages.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

EXPORT_FILE = "policy.jax_exported"
PARAMS_FILE = "params.npz"
METADATA_FILE = "metadata.json"
NORMALIZERS_FILE = "normalizers.json"
CONFIG_FILE = "config.json"
KEY_IMPL = "threefry2x32"  # the exported program wraps its uint32 key data with this PRNG impl
FORMAT_VERSION = 1

# ---------------------------------------------------------------------------------------------
# observation layout and checks
# ---------------------------------------------------------------------------------------------


def _fmt_shape(shape: Sequence[Any]) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


@dataclasses.dataclass(frozen=True)
class ObsLayout:
    """What a policy request must contain.

    ``pixels``: uint8 (B, T, H, W, 3) or unbatched (T, H, W, 3) with T = ``n_obs_steps`` (the
    model's frames are ``history_indices`` of it) or T = ``len(history_indices)`` (already picked).
    ``extras``: further float inputs passed to the model as they are, name -> per-example shape
    (``text`` (text_dim,), ``proprio`` (proprio_steps, proprio_dim), ``agent_pos`` (n_history, d) in
    env units, or (n_obs_steps, d): the ``history_indices`` rows are taken). Other keys are ignored.
    """

    n_obs_steps: int
    history_indices: tuple[int, ...]
    image_size: int
    channels: int = 3
    extras: tuple[tuple[str, tuple[int, ...]], ...] = ()

    @property
    def n_history(self) -> int:
        return len(self.history_indices)

    def to_dict(self) -> dict[str, Any]:
        """The ``inputs`` section of the metadata (``"B"`` = batch, omitted for one request)."""
        s, c = self.image_size, self.channels
        t = [self.n_obs_steps] if self.n_obs_steps == self.n_history else [self.n_obs_steps, self.n_history]
        out: dict[str, Any] = {"pixels": {"shape": ["B", "T", s, s, c], "T": t, "dtype": "uint8"}}
        for name, shape in self.extras:
            out[name] = {"shape": ["B", *shape], "dtype": "float32"}
        return out

    @classmethod
    def from_metadata(cls, md: Mapping[str, Any]) -> ObsLayout:
        px = md["inputs"]["pixels"]["shape"]
        extras = tuple((k, tuple(int(d) for d in v["shape"][1:])) for k, v in md["inputs"].items() if k != "pixels")
        return cls(
            n_obs_steps=int(md["n_obs_steps"]),
            history_indices=tuple(int(i) for i in md["history_indices"]),
            image_size=int(px[2]),
            channels=int(px[4]),
            extras=extras,
        )

    def check_pixels(self, shape: tuple[int, ...], dtype: Any) -> bool:
        """Check the shape / dtype of ``obs["pixels"]`` (a host or a device array); returns whether
        it is batched. Raises ValueError naming the expected and the received shape / dtype."""
        s, c = self.image_size, self.channels
        ts = sorted({self.n_obs_steps, self.n_history})
        t_txt = " or ".join(str(t) for t in ts)
        expect = f"(B, T, {s}, {s}, {c}) or (T, {s}, {s}, {c}) uint8 with T = {t_txt}"
        shape = tuple(shape)
        if len(shape) not in (4, 5) or shape[-3:] != (s, s, c) or shape[-4] not in ts or shape[0] == 0:
            raise ValueError(f"obs['pixels']: expected shape {expect}; got shape {_fmt_shape(shape)} ({dtype})")
        if np.dtype(dtype) != np.uint8:
            raise ValueError(f"obs['pixels']: expected dtype uint8 {expect}; got {dtype} {_fmt_shape(shape)}")
        return len(shape) == 5

    def prepare(self, obs: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], bool]:
        """Check a request and build the program's inputs.

        Returns ``({"history_frames": uint8 (B, n_history, H, W, C), **extras float32}, batched)``.
        Raises ValueError naming the key, the expected and the received shape / dtype.
        """
        if not isinstance(obs, Mapping):
            raise ValueError(f"obs must be a dict of arrays, got {type(obs).__name__}")
        if "pixels" not in obs:
            raise ValueError(f"obs is missing 'pixels' (keys: {sorted(obs)})")
        px = np.asarray(obs["pixels"])
        batched = self.check_pixels(px.shape, px.dtype)
        if not batched:
            px = px[None]
        if px.shape[1] == self.n_obs_steps and px.shape[1] != self.n_history:
            px = px[:, list(self.history_indices)]
        out = {"history_frames": np.ascontiguousarray(px), **self.prepare_extras(obs, batched, px.shape[0])}
        return out, batched

    def prepare_extras(self, obs: Mapping[str, Any], batched: bool, b: int) -> dict[str, np.ndarray]:
        """Check and convert the float ``extras`` of a request (batch ``b``) to float32 (B, ...)."""
        out: dict[str, np.ndarray] = {}
        for name, shape in self.extras:
            want = (b, *shape) if batched else tuple(shape)
            want_txt = _fmt_shape(("B", *shape) if batched else shape)
            if name not in obs:
                raise ValueError(f"obs is missing {name!r}: expected shape {want_txt} float32 (keys: {sorted(obs)})")
            x = np.asarray(obs[name])
            if name == "agent_pos" and x.ndim == len(want) and x.shape[-2] == self.n_obs_steps != self.n_history:
                x = x[..., list(self.history_indices), :]  # every observed step given: pick the model's
            if x.shape != want:
                raise ValueError(f"obs[{name!r}]: expected shape {want_txt} float32; got shape {_fmt_shape(x.shape)}")
            if not np.issubdtype(x.dtype, np.floating):
                raise ValueError(f"obs[{name!r}]: expected a float32 array {want_txt}; got dtype {x.dtype}")
            x = x.astype(np.float32)
            if not np.isfinite(x).all():
                raise ValueError(f"obs[{name!r}]: contains NaN or inf (shape {_fmt_shape(x.shape)})")
            out[name] = x if batched else x[None]
        return out


# ---------------------------------------------------------------------------------------------
# the exported policy
# ---------------------------------------------------------------------------------------------


def seed_key_data(seed: int) -> np.ndarray:
    """The uint32 key data the exported program takes for ``seed`` (= ``jax.random.key(seed)``)."""
    return np.asarray(jax.random.key_data(jax.random.key(int(seed), impl=KEY_IMPL)))


def _platform() -> str:
    """The current default backend in jax.export's platform names (cpu, cuda, rocm, tpu)."""
    dev = jax.devices()[0]
    if dev.platform != "gpu":
        return dev.platform
    version = str(getattr(dev.client, "platform_version", "")).lower()
    return "rocm" if "rocm" in version else "cuda"


class ExportedPolicy:
    """A loaded export: ``infer_batch`` / ``infer`` run the deserialized program on the default device."""

    def __init__(self, directory: str | os.PathLike, *, device: Any | None = None):
        self.directory = Path(directory)
        self.metadata: dict[str, Any] = json.loads((self.directory / METADATA_FILE).read_text())
        if int(self.metadata.get("format_version", 0)) != FORMAT_VERSION:
            raise ValueError(
                f"{self.directory}: export format version {self.metadata.get('format_version')} "
                f"(this loader reads {FORMAT_VERSION})"
            )
        norm_file = self.directory / NORMALIZERS_FILE
        self.normalizers: dict[str, Any] = json.loads(norm_file.read_text()) if norm_file.exists() else {}
        self.layout = ObsLayout.from_metadata(self.metadata)
        self.exported = jax.export.deserialize(bytearray((self.directory / EXPORT_FILE).read_bytes()))
        platform = _platform()
        if platform not in self.exported.platforms:
            raise RuntimeError(
                f"{self.directory}: exported for platforms {list(self.exported.platforms)}, "
                f"but this process runs on {platform!r}; re-export with --platforms including {platform}"
            )
        self.device = device if device is not None else jax.devices()[0]
        with np.load(self.directory / PARAMS_FILE) as npz:
            host = {k: npz[k] for k in npz.files}
        self.params = jax.device_put(host, self.device)
        self._call = jax.jit(self.exported.call)
        self._rng = np.random.default_rng()
        self.last_timing: dict[str, float] = {}

    def __repr__(self) -> str:
        md = self.metadata
        return (
            f"ExportedPolicy({str(self.directory)!r}, platforms={list(self.exported.platforms)}, "
            f"actions=(B, {md['n_actions']}, {md['action_dim']}), num_steps={md['num_steps']})"
        )

    def _run(self, obs: Mapping[str, Any], seed: int | None) -> tuple[np.ndarray, bool]:
        t0 = time.perf_counter()
        inputs, batched = self.layout.prepare(obs)
        if seed is None:
            seed = int(self._rng.integers(0, 2**31 - 1))
        kd = seed_key_data(seed)
        out = self._call(self.params, inputs, kd)
        actions = np.asarray(out["actions"])
        self.last_timing = {"infer_ms": (time.perf_counter() - t0) * 1e3, "seed": seed}
        return actions, batched

    def infer_batch(self, obs: Mapping[str, Any], seed: int | None = None) -> dict[str, np.ndarray]:
        """Batched request: ``pixels`` (B, T, H, W, 3) uint8 -> ``{"actions": (B, n_actions, act_dim)}``
        float32 in env units. ``seed`` None draws a fresh one (see ``last_timing["seed"]``)."""
        px = np.asarray(obs["pixels"]) if isinstance(obs, Mapping) and "pixels" in obs else None
        if px is not None and px.ndim != 5:
            s = self.layout.image_size
            raise ValueError(
                f"obs['pixels']: infer_batch expects a batch (B, T, {s}, {s}, 3); got shape {_fmt_shape(px.shape)} "
                "(use infer() for one unbatched request)"
            )
        actions, _ = self._run(obs, seed)
        return {"actions": actions}

    def infer(self, obs: Mapping[str, Any], seed: int | None = None) -> dict[str, Any]:
        """One request, batched or not (unbatched in -> unbatched out), plus ``timing``."""
        actions, batched = self._run(obs, seed)
        return {"actions": actions if batched else actions[0], "timing": dict(self.last_timing)}


def load_export(directory: str | os.PathLike, *, device: Any | None = None) -> ExportedPolicy:
    """Load an export directory written by :func:`uva_jax.serving.export.export_policy`."""
    return ExportedPolicy(directory, device=device)
