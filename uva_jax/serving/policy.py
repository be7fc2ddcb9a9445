"""In-process serving policies: :class:`Policy` (stateless) and :class:`StreamingPolicy` (robot loop).

``Policy.infer({"pixels": (B, T, H, W, 3) uint8}) -> {"actions": (B, n_actions, act_dim), "timing"}``
runs one jitted program: uint8 frames -> VAE encode -> trunk -> the whole action-diffusion loop
(a ``fori_loop`` on the device) -> unnormalise to env units. There is no host work between
diffusion steps; the program is compiled ahead of time once per batch size (and PRNG impl) and
kept. :func:`enable_compilation_cache` turns on JAX's persistent compilation cache
(``jax_compilation_cache_dir``) so a restarted server skips the XLA compile.

The observation history is the runner's (:mod:`uva_jax.evaluation.runner`): ``n_obs_steps``
frames, oldest first; the model sees frames ``frame_offset + k * frame_stride`` of it (PushT:
{3, 7, 11, 15} of 16), exactly as :func:`uva_jax.evaluation.policies.uva_policy` picks them.

:class:`StreamingPolicy` is the stateful form for a control loop: ``push(frame)`` every env step,
``infer()`` every ``n_action_steps``. It keeps the VAE posterior *moments* of the model's history
frames between calls and encodes only frames it has not encoded before (PushT: 2 of 4 per call),
then samples with the same key derivation as the stateless path, so the actions are the same
(up to float reassociation, ~1e-6) for the same frames and key.

The action normaliser is the training one (:class:`uva_jax.data.transforms.MinMaxNormalizer`,
saved in the checkpoint meta); its stats are applied inside the program with the same formula.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.data.transforms import MinMaxNormalizer, as_normalizer
from uva_jax.data.windows import history_indices, window_from_config
from uva_jax.serving.exported import ObsLayout, _fmt_shape

DEFAULT_CACHE_DIR = os.path.join(os.path.expanduser("~"), ".cache", "uva_jax", "xla")


def enable_compilation_cache(path: str | os.PathLike | None = None, *, min_compile_time_s: float = 1.0) -> str:
    """Turn on JAX's persistent compilation cache (``jax_compilation_cache_dir``).

    ``path`` None: ``$JAX_COMPILATION_CACHE_DIR`` or ``~/.cache/uva_jax/xla``. Programs whose
    compile took at least ``min_compile_time_s`` are written there and reused by later processes
    (same jax/jaxlib version, device kind and flags). Call it before the first compile. Returns the path.
    """
    path = os.fspath(path or os.environ.get("JAX_COMPILATION_CACHE_DIR") or DEFAULT_CACHE_DIR)
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    return path


def obs_layout(model_cfg: Any, *, n_obs_steps: int, frame_stride: int, frame_offset: int) -> ObsLayout:
    """The request layout of a model config + the data config's frame selection."""
    idx = history_indices(n_obs_steps, model_cfg.n_history, frame_stride, frame_offset)
    extras: list[tuple[str, tuple[int, ...]]] = []
    if model_cfg.text_dim:
        extras.append(("text", (model_cfg.text_dim,)))
    if model_cfg.proprio_dim:
        extras.append(("proprio", (model_cfg.proprio_steps, model_cfg.proprio_dim)))
    if getattr(model_cfg, "agent_pos_dim", 0):  # env units, one row per model history frame
        extras.append(("agent_pos", (model_cfg.n_history, model_cfg.agent_pos_dim)))
    return ObsLayout(
        n_obs_steps=int(n_obs_steps),
        history_indices=tuple(int(i) for i in idx),
        image_size=int(model_cfg.image_size),
        channels=int(model_cfg.vae.in_channels),
        extras=tuple(extras),
    )


def action_program(
    model: Any,
    action_normalizer: MinMaxNormalizer,
    *,
    num_steps: int | str | None,
    temperature: float | None,
    agent_pos_normalizer: MinMaxNormalizer | None = None,
) -> Callable[[Any, Mapping[str, jax.Array], jax.Array], dict[str, jax.Array]]:
    """``(params, obs, key) -> {"actions": env units}``: ``UVA.sample_actions`` + unnormalisation.

    ``obs`` holds ``history_frames`` (uint8) or ``history_moments`` plus the config's extras
    (``agent_pos`` in env units: normalised here, with ``agent_pos_normalizer``). This is the
    function that :class:`Policy`, :class:`StreamingPolicy` and the export all run."""
    scale = np.asarray(action_normalizer.scale, np.float32)
    offset = np.asarray(action_normalizer.offset, np.float32)
    ap_norm = None
    if getattr(model.config, "agent_pos_dim", 0):
        if agent_pos_normalizer is None:
            raise ValueError(
                f"the model reads agent_pos (agent_pos_dim={model.config.agent_pos_dim}) but the normalizers "
                "have no 'agent_pos' entry"
            )
        ap_norm = (
            np.asarray(agent_pos_normalizer.scale, np.float32),
            np.asarray(agent_pos_normalizer.offset, np.float32),
        )

    def program(params: Any, obs: Mapping[str, jax.Array], key: jax.Array) -> dict[str, jax.Array]:
        if ap_norm is not None:  # MinMaxNormalizer.normalize, on the device
            obs = {**obs, "agent_pos": obs["agent_pos"].astype(jnp.float32) * ap_norm[0] + ap_norm[1]}
        a = model.sample_actions(params, obs, key, num_steps=num_steps, temperature=temperature)
        # MinMaxNormalizer.unnormalize, on the device
        return {"actions": ((a.astype(jnp.float32) - offset) / scale).astype(jnp.float32)}

    return program


def as_key(key: Any) -> jax.Array:
    """int seed -> ``jax.random.key(seed)``; typed key -> itself; raw uint32 key data -> wrapped."""
    if isinstance(key, (int, np.integer)):
        return jax.random.key(int(key))
    dtype = getattr(key, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(f"key: expected one PRNG key (shape ()), got shape {key.shape}")
        return key
    kd = np.asarray(key)
    if kd.dtype != np.uint32:
        raise ValueError(f"key: expected an int seed, a jax.random.key or uint32 key data, got {kd.dtype} {kd.shape}")
    return jax.random.wrap_key_data(kd)


def host_key_data(key: Any) -> np.ndarray | None:
    """``jax.random.key_data(as_key(key))`` built on the host, or None where only the device can.

    An int seed under the default ``threefry2x32`` impl gives the data ``jax.random.key(seed)``
    has, ``[seed >> 32, seed & 0xFFFFFFFF]`` (the high word is 0 without x64), and uint32 key
    data is itself. A program that takes this data and wraps it (``jax.random.wrap_key_data``)
    runs with the key of ``as_key(key)`` without the separate device dispatch that building a key
    costs (~1 ms of a 9 ms B = 1 policy call on an H100). Typed keys and other impls: None."""
    if isinstance(key, (bool, np.bool_)):
        return None
    if isinstance(key, (int, np.integer)):
        if str(jax.config.jax_default_prng_impl) != "threefry2x32":
            return None
        seed = int(key)
        if jax.config.jax_enable_x64:
            if not -(2**63) <= seed < 2**63:
                return None
            seed %= 2**64
            return np.array([seed >> 32, seed & 0xFFFFFFFF], np.uint32)
        return np.array([0, seed % 2**32], np.uint32)
    if isinstance(key, np.ndarray) and key.dtype == np.uint32 and key.shape == (2,):
        return key
    return None


def _with_dtype(model: Any, dtype: Any) -> Any:
    if dtype is None:
        return model
    name = jnp.dtype(dtype).name
    cfg = model.config
    if cfg.compute_dtype == name and cfg.vae_dtype == name:
        return model
    return type(model)(dataclasses.replace(cfg, compute_dtype=name, vae_dtype=name))


class Policy:
    """Stateless policy: ``infer(obs, key) -> {"actions": (B, n_actions, act_dim) env units, "timing"}``.

    Args:
      model: a ``UVA`` (static model description).
      params: the full parameter tree (EMA trainable + frozen ``vae``); host or device arrays. They
        are placed on ``device`` once.
      normalizers: ``{"action": MinMaxNormalizer or its to_dict()}`` (other entries are ignored).
      n_obs_steps, frame_stride, frame_offset: the data config's observation window (see module doc).
      n_action_steps: how many of the chunk's actions the caller executes (metadata only).
      num_steps: action-diffusion steps (None: the config's ``action_head.sample_steps``).
      temperature: sampling temperature (None: the config's).
      dtype: compute dtype of the trunk, heads and VAE (None: the config's ``compute_dtype`` /
        ``vae_dtype``). The policy holds its params cast to these dtypes once, on the device
        (``UVA.compute_params``, the cast every program makes anyway): a bf16 policy reads bf16
        weights instead of casting float32 ones on every call; the actions are the same.
        Assigning ``policy.params`` casts again.
      device: where params live and programs run (None: ``jax.devices()[0]``).
    """

    def __init__(
        self,
        model: Any,
        params: Any,
        normalizers: Mapping[str, Any],
        *,
        n_obs_steps: int,
        frame_stride: int,
        frame_offset: int,
        n_action_steps: int | None = None,
        num_steps: int | str | None = None,
        temperature: float | None = None,
        dtype: Any | None = None,
        device: Any | None = None,
    ):
        self.model = _with_dtype(model, dtype)
        cfg = self.model.config
        if not cfg.predict_action:
            raise ValueError("Policy needs a model with an action head (config.predict_action=True)")
        if "action" not in normalizers:
            raise ValueError(f"normalizers must contain 'action' (got {sorted(normalizers)})")
        self.action_normalizer = as_normalizer(normalizers["action"])
        if np.shape(self.action_normalizer.scale) != (cfg.act_dim,):
            raise ValueError(
                f"action normalizer has {np.shape(self.action_normalizer.scale)} dims, model act_dim is {cfg.act_dim}"
            )
        self.normalizers = {k: as_normalizer(v) for k, v in normalizers.items()}
        self.n_obs_steps, self.frame_stride, self.frame_offset = int(n_obs_steps), int(frame_stride), int(frame_offset)
        self.n_action_steps = int(n_action_steps) if n_action_steps is not None else cfg.n_actions
        self.num_steps = num_steps
        self.temperature = temperature
        self.layout = obs_layout(cfg, n_obs_steps=n_obs_steps, frame_stride=frame_stride, frame_offset=frame_offset)
        self.device = device if device is not None else jax.devices()[0]
        cast = getattr(self.model, "compute_params", None)
        lowp = cfg.compute_dtype != "float32" or getattr(cfg, "vae_dtype", "float32") != "float32"
        self._cast = jax.jit(cast) if cast is not None and lowp else None
        self.params = params
        self.program = action_program(
            self.model,
            self.action_normalizer,
            num_steps=num_steps,
            temperature=temperature,
            agent_pos_normalizer=self.normalizers.get("agent_pos"),
        )
        self._compiled: dict[Any, Any] = {}
        self._lock = threading.Lock()  # compile once even when a server calls infer from several threads
        self._calls = 0
        self._base_seed = int.from_bytes(os.urandom(4), "little")

    @property
    def params(self) -> Any:
        """The params the programs run on: on ``device``, in the model's compute dtypes."""
        return self._params

    @params.setter
    def params(self, params: Any) -> None:
        params = jax.device_put(params, self.device)
        cast = getattr(self, "_cast", None)  # DPPolicy: none (its programs cast per call)
        self._params = cast(params) if cast is not None else params
        # the compiled programs take the leaves as one flat tuple: a call then skips flattening the
        # nested dict (~0.3 ms for the paper config's 756 leaves on a 2-core CPU)
        leaves, treedef = jax.tree.flatten(self._params)
        old = getattr(self, "_treedef", None)
        if old is not None and old != treedef:
            raise ValueError(f"params: the tree differs from the policy's ({treedef} vs {old})")
        self._leaves, self._treedef = tuple(leaves), treedef

    # ---- construction ------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, **overrides: Any) -> Policy:
        """A policy from a training checkpoint (a ``checkpoints/`` dir -> newest readable step, or a
        step dir): the model config, normalizers and observation window come from its meta; the
        EMA params from its ``params`` item. ``overrides`` replace any constructor argument. A
        Diffusion Policy checkpoint (``model.name = "dp_cnn"``) gives a
        :class:`uva_jax.serving.dp_policy.DPPolicy`."""
        from uva_jax.models.registry import build_model
        from uva_jax.utils import checkpoints

        meta = checkpoints.read_meta(path)
        if "model" not in meta or "normalizers" not in meta:
            raise ValueError(f"checkpoint {path}: meta has no 'model' / 'normalizers' (keys: {sorted(meta)})")
        model = overrides.pop("model", None) or build_model(meta["model"])  # by model.name (uva | dp_cnn)
        params = overrides.pop("params", None)
        if params is None:
            params = checkpoints.restore_params(path, target=model.abstract_params())
        normalizers = overrides.pop("normalizers", None) or meta["normalizers"]
        kw = window_from_config(meta.get("config", {}))
        kw.update(overrides)
        if getattr(model.config, "name", "uva") == "dp_cnn":
            from uva_jax.serving.dp_policy import DPPolicy

            if not issubclass(cls, DPPolicy):
                cls = DPPolicy
        return cls(model, params, normalizers, **kw)

    # ---- inference ---------------------------------------------------------------------------
    def _key(self, key: Any) -> jax.Array:
        """The typed key of a call (``key`` None: a fresh one)."""
        k = self._key_input(key)
        return jax.random.wrap_key_data(jnp.asarray(k)) if isinstance(k, np.ndarray) else k

    def _key_input(self, key: Any) -> jax.Array | np.ndarray:
        """What a compiled program takes for ``key``: host uint32 key data where it can be built on
        the host (:func:`host_key_data`; ``key`` None: ``[base seed, call count]``, a fresh key per
        call), else the typed key (``as_key``)."""
        if key is None:
            with self._lock:
                n = self._calls
                self._calls += 1
            return np.array([self._base_seed, n % 2**32], np.uint32)
        data = host_key_data(key)
        return data if data is not None else as_key(key)

    def compiled(self, inputs: Mapping[str, Any], key: jax.Array | np.ndarray) -> tuple[Any, float]:
        """The AOT-compiled program for these input shapes (compiling it on first use): (fn, compile ms).
        ``key``: a typed key, or uint32 key data (2,) that the program wraps (``_key_input``)."""
        sig = (tuple((k, np.shape(v), str(v.dtype)) for k, v in sorted(inputs.items())), str(key.dtype))
        fn = self._compiled.get(sig)
        if fn is not None:
            return fn, 0.0
        with self._lock:
            if sig in self._compiled:
                return self._compiled[sig], 0.0
            t0 = time.perf_counter()
            treedef, program = self._treedef, self.program
            raw = not jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)

            lay = self.layout
            pick = list(lay.history_indices)

            def run(leaves, x, k):
                k = jax.random.wrap_key_data(k) if raw else k
                if x["history_frames"].shape[1] != lay.n_history:  # a whole device history: pick here
                    x = {**x, "history_frames": x["history_frames"][:, pick]}
                return program(jax.tree.unflatten(treedef, leaves), x, k)

            fn = jax.jit(run).lower(self._leaves, dict(inputs), key).compile()
            self._compiled[sig] = fn
            return fn, (time.perf_counter() - t0) * 1e3

    def warmup(self, batch_sizes: tuple[int, ...] = (1,)) -> dict[int, float]:
        """Compile the program for these batch sizes now; returns compile ms per batch size."""
        out = {}
        s, c = self.layout.image_size, self.layout.channels
        for b in batch_sizes:
            inputs = {"history_frames": np.zeros((b, self.layout.n_history, s, s, c), np.uint8)}
            for name, shape in self.layout.extras:
                inputs[name] = np.zeros((b, *shape), np.float32)
            out[b] = self.compiled(inputs, self._key_input(0))[1]
        return out

    def infer(self, obs: Mapping[str, Any], key: Any = None) -> dict[str, Any]:
        """``obs["pixels"]`` uint8 (B, T, H, W, 3) or (T, H, W, 3), T = n_obs_steps or n_history
        (+ ``text`` / ``proprio`` if the config uses them) -> ``{"actions", "timing"}``.

        ``key``: int seed, ``jax.random.key`` or uint32 key data; None: a fresh key per call."""
        t0 = time.perf_counter()
        out, batched, compile_ms, t1 = self._dispatch(obs, key)
        actions = _to_host(out["actions"])
        t2 = time.perf_counter()
        timing = {"infer_ms": (t2 - t0) * 1e3, "program_ms": (t2 - t1) * 1e3, "batch_size": int(actions.shape[0])}
        if compile_ms:
            timing["compile_ms"] = compile_ms
        return {"actions": actions if batched else actions[0], "timing": timing}

    def _dispatch(self, obs: Mapping[str, Any], key: Any) -> tuple[dict[str, Any], bool, float, float]:
        """Check the request and start the program: (its outputs on the device, batched, compile
        ms, the time the program was called); nothing waits for the device."""
        if isinstance(obs, Mapping) and isinstance(obs.get("pixels"), jax.Array):
            inputs, batched = self._device_inputs(obs)
        else:
            inputs, batched = self.layout.prepare(obs)
        key = self._key_input(key)
        fn, compile_ms = self.compiled(inputs, key)
        t1 = time.perf_counter()
        return fn(self._leaves, inputs, key), batched, compile_ms, t1

    def infer_device(self, obs: Mapping[str, Any], key: Any = None) -> jax.Array:
        """``infer(obs, key)["actions"]`` left on the device (B, n_actions, act_dim), not waited
        for: for a caller that feeds them to a device env (the pipelined MJX runner)."""
        out, batched, _, _ = self._dispatch(obs, key)
        return out["actions"] if batched else out["actions"][0]

    def _device_inputs(self, obs: Mapping[str, Any]) -> tuple[dict[str, Any], bool]:
        """``layout.prepare`` for frames already on a device (the MJX runner's history): the same
        checks, no copy to the host; the program picks the model's frames itself."""
        lay, px = self.layout, obs["pixels"]
        batched = lay.check_pixels(px.shape, px.dtype)
        px = jax.device_put(px if batched else px[None], self.device)
        extras = {name: np.asarray(obs[name]) for name, _ in lay.extras if name in obs}
        return {"history_frames": px, **lay.prepare_extras(extras, batched, px.shape[0])}, batched

    def infer_batch(self, obs: Mapping[str, Any], seed: int | None = None) -> dict[str, np.ndarray]:
        """Batched request -> ``{"actions": (B, n_actions, act_dim)}`` (the interface of
        ``ExportedPolicy.infer_batch`` and the server); ``seed`` None: a fresh key."""
        px = np.asarray(obs["pixels"]) if isinstance(obs, Mapping) and "pixels" in obs else None
        if px is not None and px.ndim != 5:
            s = self.layout.image_size
            raise ValueError(
                f"obs['pixels']: infer_batch expects a batch (B, T, {s}, {s}, 3); got shape {_fmt_shape(px.shape)} "
                "(use infer() for one unbatched request)"
            )
        return {"actions": self.infer(obs, key=seed)["actions"]}

    def runner_policy(self) -> Callable[[Any, Mapping[str, np.ndarray], jax.Array], np.ndarray]:
        """This policy as a runner policy ``(params, obs_history, key) -> actions`` (the runner's
        ``params`` are ignored: this policy's own are used), like ``evaluation.policies.uva_policy``."""
        keys = ("pixels",) + tuple(name for name, _ in self.layout.extras if name == "agent_pos")

        def run(_params, obs_history, key):
            return self.infer({k: obs_history[k] for k in keys}, key=key)["actions"]

        def device_call(obs_history, key, continues=None):  # the pipelined runner's call (actions stay on device)
            return self.infer_device({k: obs_history[k] for k in keys}, key=key)

        run.accepts_device_arrays = True  # type: ignore[attr-defined]  (the runner may keep its history on device)
        run.device_call = device_call  # type: ignore[attr-defined]
        return run

    @property
    def metadata(self) -> dict[str, Any]:
        """What a client needs to know (the server's handshake; the export's metadata.json)."""
        return policy_metadata(
            self.model.config,
            self.layout,
            n_action_steps=self.n_action_steps,
            num_steps=self.num_steps,
            temperature=self.temperature,
        )


def policy_metadata(
    cfg: Any, layout: ObsLayout, *, n_action_steps: int | None, num_steps: Any, temperature: Any
) -> dict[str, Any]:
    """Input / output layout and sampling settings of a policy (JSON-able)."""
    stride = layout.history_indices[1] - layout.history_indices[0] if layout.n_history > 1 else None
    return {
        "inputs": layout.to_dict(),
        "outputs": {"actions": {"shape": ["B", cfg.n_actions, cfg.act_dim], "dtype": "float32", "units": "env"}},
        "n_obs_steps": layout.n_obs_steps,
        "history_indices": list(layout.history_indices),
        "frame_stride": stride,
        "frame_offset": layout.history_indices[0],
        "n_history": cfg.n_history,
        "n_action_steps": int(n_action_steps) if n_action_steps is not None else cfg.n_actions,
        "n_actions": cfg.n_actions,
        "action_dim": cfg.act_dim,
        "image_size": cfg.image_size,
        "num_steps": str(num_steps if num_steps is not None else cfg.action_head.sample_steps),
        "temperature": float(temperature if temperature is not None else cfg.action_head.temperature),
        "compute_dtype": cfg.compute_dtype,
        "vae_dtype": cfg.vae_dtype,
    }


def _to_host(x: jax.Array) -> np.ndarray:
    """``np.asarray(x)`` with the device-to-host copy enqueued first (``copy_to_host_async``), so it
    runs on the device's stream right after the program instead of as a separate transfer once the
    host asks (a 128-byte B = 1 action copy took 0.74 ms on an H100 host; docs/RESULTS.md run 7)."""
    try:
        x.copy_to_host_async()
    except (AttributeError, RuntimeError):  # not a device array / a backend without it
        pass
    return np.asarray(x)


@functools.partial(jax.jit, static_argnums=2)
def _continues(prev: jax.Array, hist: jax.Array, n_new: int) -> jax.Array:
    """Whether ``hist`` is ``prev`` moved on by ``n_new`` steps (its older part = prev's newer part)."""
    return jnp.array_equal(prev[:, n_new:], hist[:, : hist.shape[1] - n_new])


class StreamingPolicy:
    """Stateful wrapper of a :class:`Policy` for a control loop.

    Usage::

        sp = StreamingPolicy(policy)
        sp.push(obs0)                      # at reset: the first frame (B, H, W, 3) or (H, W, 3)
        while True:
            chunk = sp.infer()["actions"]  # every n_action_steps env steps
            for a in chunk[..., :n_action_steps, :]:  # (per env step)
                obs = env.step(a); sp.push(obs)

    The equivalent stateless request is ``history()`` (the last ``n_obs_steps`` pushed frames,
    padded at the start by repeating the first one, as the runner does): ``infer(key=k)`` gives
    the same actions as ``policy.infer({"pixels": sp.history()}, key=k)``. The posterior moments
    of every model frame are cached by its env-step index, so a call encodes only frames that no
    earlier call encoded; moments (not posterior samples) are cached, so the posterior is sampled
    with this call's key exactly as in the stateless program.
    """

    def __init__(self, policy: Policy):
        self.policy = policy
        model = policy.model
        if not hasattr(model, "encode_frames"):
            raise ValueError(f"StreamingPolicy needs a UVA policy (caches VAE moments); got {type(model).__name__}")

        treedef = policy._treedef

        def wrap(key):
            return key if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) else jax.random.wrap_key_data(key)

        def sample(leaves, moments, extras, key):
            obs = {"history_moments": jnp.stack(moments, axis=1), **extras}
            return policy.program(jax.tree.unflatten(treedef, leaves), obs, wrap(key)), ()

        def encode_sample(leaves, frames, cached, extras, key, order):
            # one program per call: encode the new frames and sample (one dispatch, no host round
            # trip between them); ``order`` places new (True, j) and cached (False, j) moments. The
            # new moments come back one array per frame, so the host slices nothing.
            params = jax.tree.unflatten(treedef, leaves)
            new = model.encode_frames(params, frames)
            moments = tuple(new[:, j] if is_new else cached[j] for is_new, j in order)
            obs = {"history_moments": jnp.stack(moments, axis=1), **extras}
            return policy.program(params, obs, wrap(key)), tuple(new[:, j] for j in range(frames.shape[1]))

        self._sample_fn = sample
        self._encode_sample_fn = encode_sample
        self._programs: dict[Any, Any] = {}  # AOT-compiled, by (order, input shapes and dtypes)
        self.reset()

    def _program(self, order: tuple | None, args: tuple) -> Any:
        """The compiled encode+sample (``order`` given) or sample program for these arguments."""
        leaves, tree = jax.tree.flatten(args[1:])
        sig = (order, tree, tuple((np.shape(a), str(a.dtype)) for a in leaves))
        fn = self._programs.get(sig)
        if fn is None:
            if order is None:
                fn = jax.jit(self._sample_fn).lower(*args).compile()
            else:
                fn = jax.jit(self._encode_sample_fn, static_argnums=5).lower(*args, order).compile()
            self._programs[sig] = fn
        return fn

    def reset(self) -> None:
        """Forget all frames (call at env reset, before pushing the first observation)."""
        self.t = 0  # frames pushed
        self._dev_hist: jax.Array | None = None  # the runner's device history of the last call
        self._frames: dict[int, np.ndarray] = {}  # env-step index -> (B, H, W, C) uint8
        self._moments: dict[int, jax.Array] = {}  # env-step index -> (B, h, w, 2z) on device
        self._batch: int | None = None
        self._batched = True
        self.last_encoded = 0

    def push(self, frame: Any) -> None:
        """Append the newest observation frame: uint8 (B, H, W, 3), or (H, W, 3) for one env."""
        if self._dev_hist is not None:
            raise RuntimeError(
                "StreamingPolicy.push: the last call ran on the runner's device history, which keeps no host "
                "frames; call reset() and push the whole history"
            )
        lay = self.policy.layout
        s, c = lay.image_size, lay.channels
        x = np.asarray(frame)
        if x.ndim not in (3, 4) or x.shape[-3:] != (s, s, c) or x.dtype != np.uint8:
            raise ValueError(
                f"frame: expected shape (B, {s}, {s}, {c}) or ({s}, {s}, {c}) uint8; "
                f"got shape {_fmt_shape(x.shape)} ({x.dtype})"
            )
        batched = x.ndim == 4
        if not batched:
            x = x[None]
        if self._batch is None:
            self._batch, self._batched = x.shape[0], batched
        elif x.shape[0] != self._batch or batched != self._batched:
            want = f"({self._batch}, {s}, {s}, {c})" if self._batched else f"({s}, {s}, {c})"
            raise ValueError(f"frame: expected shape {want} as the earlier pushes; got {_fmt_shape(np.shape(frame))}")
        self._frames[self.t] = np.array(x)  # copy: the caller may reuse its buffer
        self.t += 1
        lo = self.t - lay.n_obs_steps
        for i in [i for i in self._frames if i < lo]:
            del self._frames[i]

    def _window(self) -> list[int]:
        """Env-step indices of the history window (oldest first, clamped to the first frame)."""
        n = self.policy.layout.n_obs_steps
        return [max(0, self.t - n + i) for i in range(n)]

    def history(self) -> np.ndarray:
        """The equivalent stateless ``pixels`` (B, n_obs_steps, H, W, 3) (unbatched if pushes were)."""
        if not self.t:
            raise RuntimeError("StreamingPolicy: push at least one frame first")
        if self._dev_hist is not None and not self._frames:
            return np.asarray(self._dev_hist)
        h = np.stack([self._frames[i] for i in self._window()], axis=1)
        return h if self._batched else h[0]

    def infer(self, extras: Mapping[str, Any] | None = None, key: Any = None) -> dict[str, Any]:
        """Actions for the pushed history. ``extras``: ``text`` / ``proprio`` if the config uses
        them (same shapes as in ``Policy.infer``). Returns ``{"actions", "timing"}``."""
        if not self.t:
            raise RuntimeError("StreamingPolicy: push at least one frame before infer()")
        return self._infer(lambda new: np.stack([self._frames[i] for i in new], axis=1), extras, key)

    def _infer(
        self,
        frames_of: Callable[[list[int]], Any],
        extras: Mapping[str, Any] | None,
        key: Any,
        device_out: bool = False,
    ) -> dict:
        """``infer`` given ``frames_of(env-step indices) -> (B, k, H, W, C)`` uint8 frames;
        ``device_out``: the actions are left on the device, not waited for."""
        t0 = time.perf_counter()
        pol, lay = self.policy, self.policy.layout
        window = self._window()
        needed = [window[i] for i in lay.history_indices]
        inputs = lay.prepare_extras(extras or {}, self._batched, self._batch)
        new = sorted(set(needed) - set(self._moments))
        key = pol._key_input(key)
        if new:
            old = sorted(set(needed) - set(new))
            order = tuple((True, new.index(i)) if i in new else (False, old.index(i)) for i in needed)
            frames = frames_of(new)
            args = (pol._leaves, frames, tuple(self._moments[i] for i in old), inputs, key)
            out, m = self._program(order, args)(*args)
            for j, i in enumerate(new):
                self._moments[i] = m[j]
        else:
            args = (pol._leaves, tuple(self._moments[i] for i in needed), inputs, key)
            out, _ = self._program(None, args)(*args)
        t1 = time.perf_counter()
        actions = out["actions"] if device_out else _to_host(out["actions"])
        t2 = time.perf_counter()
        for i in [i for i in self._moments if i < min(needed)]:  # indices only grow: never needed again
            del self._moments[i]
        self.last_encoded = len(new)
        timing = {
            "infer_ms": (t2 - t0) * 1e3,
            "dispatch_ms": (t1 - t0) * 1e3,
            "encoded_frames": len(new),
            "batch_size": int(actions.shape[0]),
        }
        return {"actions": actions if self._batched else actions[0], "timing": timing}

    def runner_policy(self) -> Callable[[Any, Mapping[str, np.ndarray], jax.Array], np.ndarray]:
        """This streaming policy as a runner policy ``(params, obs_history, key) -> actions``
        (``evaluation.runner.evaluate``; ``params`` ignored), encoding only the frames it has not
        seen: the runner appends the executed steps' frames to its history between calls. Each call
        checks that the history's older part equals the frames pushed so far (shifted by the
        policy's ``n_action_steps``) and pushes only the new ones; anything else (the first call,
        a new episode batch, another step count) resets and pushes the whole history, so the actions
        are always those of ``Policy.runner_policy`` on the same history and key (up to float
        reassociation)."""
        n_new = self.policy.n_action_steps

        def run(_params, obs_history, key):
            if isinstance(obs_history["pixels"], jax.Array):
                return self._run_device(obs_history, key)
            if self._dev_hist is not None:  # the last call was on a device history: no host frames kept
                self.reset()
            hist = np.asarray(obs_history["pixels"])
            n_obs = self.policy.layout.n_obs_steps
            if hist.ndim != 5 or hist.shape[1] != n_obs:
                raise ValueError(
                    f"obs_history['pixels']: expected (B, {n_obs}, H, W, C) (n_obs_steps = {n_obs}); "
                    f"got {_fmt_shape(hist.shape)}"
                )
            window = self._window() if self.t else []
            ok = (
                self.t > 0
                and 0 < n_new < n_obs
                and self._batch == hist.shape[0]
                and all(np.array_equal(hist[:, j], self._frames[window[j + n_new]]) for j in range(n_obs - n_new))
            )
            if ok:
                for i in range(n_obs - n_new, n_obs):
                    self.push(hist[:, i])
            else:
                self.reset()
                for i in range(n_obs):
                    self.push(hist[:, i])
            extras = {}
            if any(name == "agent_pos" for name, _ in self.policy.layout.extras):
                extras["agent_pos"] = np.asarray(obs_history["agent_pos"])
            return self.infer(extras, key=key)["actions"]

        def device_call(obs_history, key, continues=None):  # the pipelined runner's call
            return self._run_device(obs_history, key, continues, device_out=True)

        run.accepts_device_arrays = True  # type: ignore[attr-defined]  (see _run_device)
        run.device_call = device_call  # type: ignore[attr-defined]
        return run

    def _run_device(
        self, obs_history: Mapping[str, Any], key: Any, continues: int | None = None, device_out: bool = False
    ) -> Any:
        """``runner_policy`` for a history that lives on a device (the MJX runner's): nothing goes
        to the host but the actions (none with ``device_out``: then they stay on the device). The
        continuation check (the history's older part equals the last call's newer part) runs on
        the device, and waits for it, unless the caller says how many env steps the history moved
        on since the last call (``continues``; the pipelined runner does); the new model frames
        are picked from the history there. Same actions as the host path for the same history
        and key."""
        hist = obs_history["pixels"]
        lay, n_new = self.policy.layout, self.policy.n_action_steps
        n_obs, s, c = lay.n_obs_steps, lay.image_size, lay.channels
        if hist.ndim != 5 or hist.shape[1] != n_obs or hist.shape[2:] != (s, s, c) or hist.dtype != jnp.uint8:
            raise ValueError(
                f"obs_history['pixels']: expected (B, {n_obs}, {s}, {s}, {c}) uint8 (n_obs_steps = {n_obs}); "
                f"got {_fmt_shape(hist.shape)} {hist.dtype}"
            )
        prev = self._dev_hist
        ok = prev is not None and 0 < n_new < n_obs and prev.shape == hist.shape
        if ok:  # the caller's word, else the device's (a host sync)
            ok = continues == n_new if continues is not None else bool(_continues(prev, hist, n_new))
        if ok:
            self.t += n_new
        else:
            self.reset()
            self.t = n_obs
            self._batch, self._batched = hist.shape[0], True
        self._dev_hist = hist  # this path keeps no host frames (history() reads the device history)
        base = self.t - n_obs  # env-step index of hist[:, 0]
        extras = {}
        if any(name == "agent_pos" for name, _ in lay.extras):
            extras["agent_pos"] = np.asarray(obs_history["agent_pos"])
        pick = lambda new: hist[:, np.asarray([i - base for i in new])]  # noqa: E731  (one gather, on the device)
        return self._infer(pick, extras, key, device_out)["actions"]
