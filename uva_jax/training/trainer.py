"""The UVA training loop: sharded jitted steps over a ``("data", "fsdp")`` mesh, orbax checkpoints
with the data-iterator state (exact resume), metrics, validation, sample videos and pluggable
evaluators (e.g. MJX rollouts, wired by the CLI).

    summary = train(cfg, workdir)      # cfg: a loaded experiment ConfigDict (configs/uva_*.py)
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import signal
import time
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uva_jax.config import TASK_MODES
from uva_jax.configs_io import model_config, resolve_paths
from uva_jax.models import layers
from uva_jax.models.registry import build_model
from uva_jax.training import diagnostics, init_from, inputs, sharding
from uva_jax.training.metrics import MetricWriter, model_flops, peak_flops, step_flops
from uva_jax.training.optim import EMAConfig, OptimConfig, lr_schedule, make_optimizer
from uva_jax.training.train_step import TrainState, init_state, make_train_step
from uva_jax.utils import checkpoints
from uva_jax.utils.paths import absolute

log = logging.getLogger("uva_jax.training")

Evaluator = Callable[[int, Any, Mapping[str, Any]], Mapping[str, float]]


class NonFiniteError(FloatingPointError):
    pass


def optim_config(cfg: Any) -> OptimConfig:
    d = dict(cfg.train.optim)
    if int(d.get("total_steps", -1)) <= 0:
        d["total_steps"] = int(cfg.train.num_steps)
    return OptimConfig.from_dict(d)


def ema_config(cfg: Any) -> EMAConfig | None:
    e = cfg.train.get("ema", None)
    if e is None or not e.get("enabled", True):
        return None
    return EMAConfig.from_dict(e)


def shard_rules(cfg: Any) -> list[tuple[str, Any]]:
    return [(str(r[0]), r[1] if isinstance(r[1], str) else tuple(r[1])) for r in cfg.train.get("shard_rules", ())]


class Setup:
    """Everything the loop needs, built from a config (also used by benchmarks and tests)."""

    def __init__(self, cfg: Any, mesh: jax.sharding.Mesh | None = None):
        self.cfg = cfg
        t = cfg.train
        self.model_cfg = model_config(cfg)
        self.model = build_model(self.model_cfg)  # model.name: uva (default) | dp_cnn
        if mesh is None:
            n = int(t.mesh.get("num_devices", -1))
            devices = jax.devices() if n == -1 else jax.devices()[:n]
            mesh = sharding.make_mesh(int(t.mesh.data), int(t.mesh.fsdp), devices=devices)
        self.mesh = mesh
        self.optim = optim_config(cfg)
        self.tx = make_optimizer(self.optim)
        self.ema = ema_config(cfg)
        self.abstract = jax.eval_shape(lambda k: init_state(self.model, self.tx, k), jax.random.key(0))
        rules = shard_rules(cfg)
        min_bytes = int(t.get("shard_min_bytes", 4 << 20))
        self.state_sharding = sharding.tree_shardings(self.abstract, self.mesh, min_bytes=min_bytes, overrides=rules)
        self.batch_sharding = sharding.batch_sharding(self.mesh)
        self.repl = sharding.replicated(self.mesh)
        accum = int(t.get("grad_accum", 1))
        micro = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec(None, sharding.DATA_AXES))
        self.step_fn = make_train_step(
            self.model,
            self.tx,
            self.ema,
            grad_accum=accum,
            skip_nonfinite=t.get("nonfinite", "raise") == "skip",
            lr_fn=lr_schedule(self.optim),
            batch_constraint=micro,
        )
        attention = getattr(getattr(self.model_cfg, "trunk", None), "attention", None)
        self.jit_step = jax.jit(
            self.step_fn,
            in_shardings=(self.state_sharding, self.batch_sharding),
            out_shardings=(self.state_sharding, self.repl),
            donate_argnums=(0,),
            compiler_options=layers.train_compiler_options(attention),
        )

    def abstract_state(self) -> TrainState:
        return jax.tree.map(
            lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), self.abstract, self.state_sharding
        )

    def init(self, key: jax.Array) -> TrainState:
        """Fresh state on the mesh. ``train.init_on="host"`` (default) runs the initialisers eagerly
        on the host CPU and places the result (seconds; a jitted init of the paper model takes
        minutes to compile on a GPU); ``"device"`` jits it with sharded outputs (for models that
        do not fit in host memory). Call it outside ``jax.set_mesh`` (eager host ops)."""
        where = self.cfg.train.get("init_on", "host")
        cpu = None
        if where == "host":
            try:
                cpu = jax.local_devices(backend="cpu")[0]
            except RuntimeError:
                cpu = None
        if cpu is None:
            return jax.jit(lambda k: init_state(self.model, self.tx, k), out_shardings=self.state_sharding)(key)
        with jax.default_device(cpu):
            host = jax.device_get(init_state(self.model, self.tx, jax.device_put(key, cpu)))
        return place(host, self.state_sharding)


def place(host_tree: Any, shardings: Any) -> Any:
    """Host numpy tree -> global arrays with ``shardings`` (every process passes the same values)."""

    def one(x, s):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, s, lambda idx: x[idx])

    return jax.tree.map(one, host_tree, shardings)


def _resolve_vae_scale(cfg: Any) -> Any:
    """``train.vae_scale_factor="auto"`` with a ``train.vae_checkpoint`` trained by uva-train-vae:
    the model's latent scale becomes 1/std of that VAE's latents (a copy of ``cfg`` is returned)."""
    t = cfg.train
    mode = str(t.get("vae_scale_factor", "auto"))
    if mode == "config" or not t.get("vae_checkpoint", ""):
        return cfg
    if mode != "auto":
        raise ValueError(f"train.vae_scale_factor: 'auto' or 'config', got {mode!r}")
    from uva_jax.training.vae_trainer import latent_scale_factor

    sf = latent_scale_factor(t.vae_checkpoint)
    if sf is None:
        return cfg
    cfg = cfg.copy_and_resolve_references()
    log.warning("vae_checkpoint %s: latent scale factor %.4f (1/std of its latents)", t.vae_checkpoint, sf)
    cfg.model.vae.scale_factor = float(sf)
    return cfg


def _checkpoint_path(path: str | Path) -> Path:
    """A workdir (``uva-train`` / ``uva-train-vae``) -> its ``checkpoints/``; else ``path``."""
    p = Path(path)
    return p / "checkpoints" if (p / "checkpoints").is_dir() else p


def _apply_inits(setup: Setup, state: TrainState) -> TrainState:
    t = setup.cfg.train
    trunk = getattr(setup.model_cfg, "trunk", None)
    if not t.get("init_from", "") and trunk is not None and trunk.width >= 768:
        log.warning(
            "training a %d-wide trunk from random weights: the official recipe starts it from MAR-B "
            "(`uva-convert mar --ckpt checkpoint-last.pth --out DIR`, then --config.train.init_from=DIR) "
            "and trains two stages (config arg stage=1, then stage=2 with init_from the stage-1 run)",
            trunk.width,
        )
    vae_from = "random"
    if t.get("init_from", ""):
        src = checkpoints.restore_params(_checkpoint_path(t.init_from))
        params, rep = init_from.merge_matching(state.params, src)
        log.warning("init_from %s: %s", t.init_from, init_from.summarize(rep))
        state = state.replace(params=params, ema=jax.tree.map(jnp.copy, params))
        if "vae" in src and not t.get("vae_checkpoint", ""):
            frozen, _ = init_from.merge_matching(state.frozen, {"vae": src["vae"]})
            state = state.replace(frozen=frozen)
            vae_from = init_from.vae_provenance(_checkpoint_path(t.init_from))
    if t.get("vae_checkpoint", ""):
        vae = checkpoints.restore_params(_checkpoint_path(t.vae_checkpoint))
        vae = vae.get("vae", vae) if isinstance(vae, dict) else vae
        frozen, rep = init_from.merge_matching(state.frozen, {"vae": vae})
        if rep["missing"] or rep["shape_mismatch"]:
            raise ValueError(
                f"vae_checkpoint {t.vae_checkpoint}: does not match the configured VAE "
                f"(missing {rep['missing'][:3]}, shape mismatch {rep['shape_mismatch'][:3]})"
            )
        state = state.replace(frozen=frozen)
        log.warning("vae_checkpoint %s: %d arrays loaded (frozen)", t.vae_checkpoint, len(rep["copied"]))
        vae_from = "checkpoint"
    if vae_from != "checkpoint" and "vae" in state.frozen:
        init_from.warn_random_vae(vae_from, t.get("init_from", ""))
    return state


def _mode_name(i: int) -> str:
    return TASK_MODES[i] if 0 <= i < len(TASK_MODES) else "mixed"


class _Preempt:
    def __init__(self):
        self.flag = False
        self._old = None

    def __enter__(self):
        try:
            self._old = signal.signal(signal.SIGTERM, self._handle)
        except ValueError:  # not the main thread
            self._old = None
        return self

    def _handle(self, *_):
        self.flag = True

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)


def _write_samples(setup: Setup, params: Any, batch: Mapping[str, np.ndarray], step: int, out: Path, key) -> None:
    import imageio.v2 as imageio

    t = setup.cfg.train
    model = setup.model
    n = min(int(t.get("sample_count", 4)), len(batch["history_frames"]))
    obs = {k: jnp.asarray(v[:n]) for k, v in batch.items() if k in ("history_frames", "text", "proprio", "agent_pos")}
    gen = jax.jit(lambda p, o, k: model.generate_video(p, o, k, num_iters=int(t.get("sample_iters", 1))))
    video = gen(params, obs, key)
    frames = video["frames"] if isinstance(video, dict) else video
    real = np.asarray(batch["future_frames"][:n], np.float32)
    if real.max() > 1.5:
        real = real / 255.0
    fake = np.asarray(jax.image.resize(frames, real.shape, "linear")).clip(0, 1)
    strip = np.concatenate([np.concatenate(list(real), axis=2), np.concatenate(list(fake), axis=2)], axis=1)
    out.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(out / f"step_{step:08d}.gif", [(f * 255).astype(np.uint8) for f in strip], duration=0.4, loop=0)


def adopt_frame_size(cfg: Any) -> Any:
    """``model.image_size`` is the size of the frames the policy is given (the model resizes them
    to ``vae.resolution``); it is no parameter shape. Trained on a dataset of other frames, the
    checkpoint would serve a layout the envs do not render: take the dataset's size, and say so."""
    size = inputs.dataset_frame_size(cfg.data)
    if size is None or "image_size" not in cfg.model or int(cfg.model.image_size) == size:
        return cfg
    log.warning(
        "model.image_size=%s but the dataset's frames are %dx%d: using %d", cfg.model.image_size, size, size, size
    )  # noqa: E501
    cfg = cfg.copy_and_resolve_references()
    cfg.model.image_size = size
    return cfg


def train(
    cfg: Any,
    workdir: str | Path,
    *,
    evaluators: Sequence[Evaluator] = (),
    mesh: jax.sharding.Mesh | None = None,
    stop_at: int | None = None,
) -> dict[str, Any]:
    """Train (or resume) to ``cfg.train.num_steps``; ``stop_at`` ends earlier (tests). Returns a
    summary dict (final step, last metrics, wall time). Relative paths (``workdir``, the config's
    path fields) are taken against the current directory; nothing is written before the data opens."""
    wd = Path(absolute(workdir))
    cfg = resolve_paths(cfg.copy_and_resolve_references())
    t = cfg.train
    cfg = _resolve_vae_scale(cfg)
    cfg = adopt_frame_size(cfg)
    setup = Setup(cfg, mesh)
    model_cfg = setup.model_cfg
    seed = int(cfg.get("seed", 0))
    data = inputs.build_inputs(cfg, model_cfg, global_batch=int(t.batch_size), seed=seed)
    it = iter(data.loader)
    wd.mkdir(parents=True, exist_ok=True)
    meta = {
        "config": json.loads(cfg.to_json_best_effort()),
        "normalizers": inputs.normalizers_to_json(data.normalizers),
        "model": dataclasses.asdict(model_cfg),
    }
    if jax.process_index() == 0:
        (wd / "config.json").write_text(cfg.to_json_best_effort(indent=2))
        (wd / "normalizers.json").write_text(json.dumps(meta["normalizers"], indent=1))

    ckpt = checkpoints.CheckpointManager(
        wd / "checkpoints",
        save_every=int(t.ckpt_every),
        keep_last=int(t.get("keep_last", 2)),
        keep_every=int(t.get("keep_every", 0)) or None,
        async_save=bool(t.get("async_ckpt", True)),
    )
    resume = ckpt.latest_step() is not None
    if not resume:  # host-side init runs outside the mesh context (eager CPU ops)
        state = _apply_inits(setup, setup.init(jax.random.key(seed)))
    with jax.set_mesh(setup.mesh):
        if resume:
            restored = ckpt.restore(state=setup.abstract_state(), data_iter=it)
            check_resume_data(restored.meta, meta, wd / "checkpoints")
            state = restored.state
            log.warning("resumed from step %d (%s)", restored.step, wd / "checkpoints")
        try:
            summary = _loop(setup, state, it, data, ckpt, wd, meta, evaluators, stop_at)
        except BaseException:
            _close_quietly(ckpt)  # the loop's error is the one to report, not a pending save's
            raise
    ckpt.close()
    return summary


def _close_quietly(ckpt: checkpoints.CheckpointManager) -> None:
    try:
        ckpt.close()
    except Exception as e:  # noqa: BLE001 - secondary to the error being raised
        log.warning("while stopping on an error, closing the checkpoints failed too: %s", e)


# data settings that change what a resumed run trains on; missing in an older checkpoint = this value
_RESUME_DATA_KEYS = {"max_train_episodes": 0, "train_subset_seed": 42, "action_norm_dims": None}
_NEUTRAL_AUGMENT = {"color_jitter": [0.0, 0.0, 0.0, 0.0], "color_jitter_p": 1.0}


def check_resume_data(saved: dict[str, Any], meta: dict[str, Any], where: Any = "?") -> None:
    """Refuse to resume when the checkpoint was trained on other normalisers, another episode subset
    or another augmentation than the current config gives (the run would change silently)."""
    if not saved:
        return
    problems = []
    old_n, new_n = saved.get("normalizers"), meta.get("normalizers")
    if old_n is not None and new_n is not None:
        same = old_n.keys() == new_n.keys() and all(
            np.allclose(np.asarray(old_n[k][f], np.float64), np.asarray(new_n[k][f], np.float64), rtol=1e-6, atol=1e-7)
            for k in old_n
            for f in ("scale", "offset")
        )
        if not same:
            problems.append("normalizers (data.action_norm_dims or the dataset's statistics)")
    old_d = (saved.get("config") or {}).get("data", {}) or {}
    new_d = (meta.get("config") or {}).get("data", {}) or {}

    def plain(v: Any) -> Any:
        return [plain(x) for x in v] if isinstance(v, (list, tuple)) else v

    for k, default in _RESUME_DATA_KEYS.items():
        if plain(old_d.get(k, default)) != plain(new_d.get(k, default)):
            problems.append(f"data.{k}: {old_d.get(k, default)!r} -> {new_d.get(k, default)!r}")
    old_a, new_a = old_d.get("augment") or {}, new_d.get("augment") or {}
    for k in sorted(set(old_a) | set(new_a)):
        if plain(old_a.get(k, _NEUTRAL_AUGMENT.get(k))) != plain(new_a.get(k, _NEUTRAL_AUGMENT.get(k))):
            problems.append(f"data.augment.{k}: {old_a.get(k)!r} -> {new_a.get(k)!r}")
    if problems:
        raise ValueError(
            f"cannot resume {where}: the checkpoint was trained with other data settings ({'; '.join(problems)}); "
            "resume with the config it was saved with (config.json in the workdir) or start a new workdir"
        )


def _loop(setup, state, it, data, ckpt, wd, meta, evaluators, stop_at) -> dict[str, Any]:
    t = setup.cfg.train
    total = int(t.num_steps) if stop_at is None else min(int(stop_at), int(t.num_steps))
    start = int(jax.device_get(state.step))
    writer = MetricWriter(wd, tensorboard=bool(t.get("tensorboard", True)), wandb=t.get("wandb", None))
    log_every = max(1, int(t.get("log_every", 50)))
    val = inputs.val_batches(data.val_sources, data.local_batch, int(t.get("val_batches", 2)), seed=1)
    if val and int(t.get("val_every", 0)):
        val_modes(setup.cfg, setup.model_cfg.modes)  # a wrong name fails now, not at the first validation
    raise_nonfinite = t.get("nonfinite", "raise") == "raise"
    compiled = None
    flops = None
    peak = peak_flops()
    n_dev = setup.mesh.size
    acc: dict[str, list[float]] = defaultdict(list)
    pending: tuple[int, Any, dict] | None = None  # (step, device metrics, host meta) of the last step
    t_window, n_window = time.perf_counter(), 0
    last: dict[str, float] = {}

    def check(p):
        step_i, m_dev, host = p
        m = {k: np.asarray(v) for k, v in jax.device_get(m_dev).items()}
        if not bool(m["finite"]):
            mode = _mode_name(int(m.get("mode", -1)))
            where = {k: v.tolist() for k, v in host.items()}
            msg = (
                f"non-finite loss or gradient at step {step_i} (mode {mode}, loss {float(m['loss'])}, "
                f"grad_norm {float(m['grad_norm'])}); batch windows (episode_index, window_start): {where}"
            )
            if raise_nonfinite:
                raise NonFiniteError(msg)
            log.warning("skipped: %s", msg)
        mode = _mode_name(int(m.get("mode", -1)))
        for k, v in m.items():
            if k not in ("mode", "finite"):
                acc[k].append(float(v))
        acc[f"loss/{mode}"].append(float(m["loss"]))

    pbar = None
    if t.get("progress", True) and jax.process_index() == 0:
        from uva_jax.utils.progress import StepBar

        pbar = StepBar(total=total, initial=start, desc="train", dynamic_ncols=True)
    step = start
    limit = float(t.get("time_limit_s", 0) or 0)  # wall-clock budget of this run (0 = none)
    t_loop = time.perf_counter()
    with _Preempt() as pre:
        while step < total:
            batch_np = next(it)
            model_in, host = inputs.device_batch(batch_np)
            gb = sharding.global_batch(model_in, setup.mesh)
            with jax.profiler.StepTraceAnnotation("train", step_num=step):
                if compiled is None:
                    compiled = setup.jit_step.lower(state, gb).compile()
                    flops = model_flops(setup.model, int(t.batch_size)) or step_flops(compiled)
                state, m = compiled(state, gb)
            if pending is not None:
                check(pending)
            pending = (step, m, host)
            step += 1
            n_window += 1
            if pbar is not None:
                pbar.update(1)
            if step % log_every == 0 or step == total:
                check(pending)
                pending = None
                jax.block_until_ready(state.step)
                dt = time.perf_counter() - t_window
                rec = {k: float(np.mean(v)) for k, v in acc.items()}
                rec["steps_per_s"] = n_window / dt
                rec["samples_per_s"] = n_window * int(t.batch_size) / dt
                if flops and peak:
                    rec["mfu"] = flops * rec["steps_per_s"] / (peak * n_dev)
                rec["skipped_total"] = float(jax.device_get(state.skipped))
                writer.write(step, rec)
                last = rec
                if pbar is not None:
                    pbar.set_postfix(loss=f"{rec.get('loss', float('nan')):.4f}")
                acc.clear()
                t_window, n_window = time.perf_counter(), 0
            val_every = int(t.get("val_every", 0))
            if val and val_every and step % val_every == 0:
                writer.write(step, _validate(setup, state, val), prefix="val")
            se = int(t.get("sample_every", 0))
            video = getattr(setup.model_cfg, "predict_video", False)  # DP-C / UVA-action write no samples
            if val and se and step % se == 0 and video and "history_frames" in val[0]:
                _write_samples(setup, state.full_params(), val[0], step, wd / "samples", jax.random.key(step))
            ee = int(t.get("eval_every", 0))
            if evaluators and ee and step % ee == 0:
                _evaluate(evaluators, step, state, data.normalizers, writer)
            out_of_time = limit > 0 and time.perf_counter() - t_loop > limit
            if ckpt.should_save(step) or step == total or pre.flag or out_of_time:
                if pending is not None:
                    check(pending)
                    pending = None
                ckpt.save(step, state=state, params=state.full_params(), data_iter=it, meta=meta, force=True)
            if pre.flag or out_of_time:
                why = "SIGTERM" if pre.flag else f"train.time_limit_s={limit:g} reached"
                log.warning("%s: saved step %d, exiting (resume with the same command)", why, step)
                break
    if pending is not None:
        check(pending)
    if pbar is not None:
        pbar.close()
    ckpt.wait()
    writer.close()
    return {"step": step, "metrics": last, "workdir": str(wd)}


def _evaluate(evaluators: Sequence[Evaluator], step: int, state: TrainState, normalizers, writer) -> None:
    """Rollout evaluators on one device of process 0, outside the training mesh.

    The (sharded) EMA params are gathered from every process (all take part), then placed on
    process 0's first local device; the evaluators' envs and policy run there, on that host's
    local devices, while the other processes wait at the next step's collectives."""
    params = state.full_params()
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        params = multihost_utils.process_allgather(params, tiled=True)
    if jax.process_index() != 0:
        return
    with jax.set_mesh(None):
        params = jax.device_put(params, jax.local_devices()[0])
        for ev in evaluators:
            writer.write(step, dict(ev(step, params, normalizers)), prefix="eval")


def val_modes(cfg: Any, modes: Sequence[str]) -> tuple[str, ...]:
    """``train.val_modes`` (empty: every mode the model trains), checked against ``modes``. Each
    validated mode is one more compiled program (~10 s each for ``tiny`` on 2 CPU cores)."""
    raw = cfg.train.get("val_modes", ()) or ()
    raw = (raw,) if isinstance(raw, str) else raw
    want = tuple(m.strip() for r in raw for m in str(r).split(",") if m.strip())  # "policy,video" too
    bad = [m for m in want if m not in modes]
    if bad:
        raise ValueError(f"train.val_modes: {bad} not among the model's training modes {tuple(modes)}")
    return want or tuple(modes)


def _validate(setup: Setup, state: TrainState, val: list[dict[str, np.ndarray]]) -> dict[str, float]:
    """Mean loss per mode on the fixed validation batches (EMA params, no dropout, fixed keys)."""
    model = setup.model
    out: dict[str, float] = {}
    fns = getattr(setup, "_val_fns", None)
    if fns is None:  # one program per mode, compiled at the first validation
        fns = {
            m: jax.jit(lambda p, b, k, m=m: model.compute_loss(p, b, k, mode=m, train=False)[1])
            for m in val_modes(setup.cfg, setup.model_cfg.modes)
        }
        setup._val_fns = fns
    params = state.full_params()
    for m, fn in fns.items():
        vals = []
        for i, b in enumerate(val):
            model_in, _ = inputs.device_batch(b)
            vals.append(float(fn(params, model_in, jax.random.key(i))["loss"]))
        out[f"loss/{m}"] = float(np.mean(vals))
    out["loss"] = float(np.mean([v for k, v in out.items()]))
    if "policy" in fns:  # the conditioning gap: the same loss with another window's history
        batches = [inputs.device_batch(b)[0] for b in val if len(b["actions"]) > 1]
        if batches:
            policy = fns["policy"]
            g = diagnostics.conditioning_gap(model, params, batches, loss_fn=lambda p, b, k: policy(p, b, k)["loss"])
            out["loss/policy_shuffled_history"] = g["shuffled"]
            out["policy_gap"] = g["gap"]  # both losses over the same batches (windows of >= 2)
    if hasattr(model, "features") and getattr(setup.model_cfg, "predict_action", True):
        alive_fn = getattr(setup, "_alive_fn", None)
        if alive_fn is None:  # the action path's liveness: 0 = the aggregator passes nothing
            alive_fn = setup._alive_fn = jax.jit(lambda p, b: diagnostics.conv_alive_units(model, p, b))
        alive = [np.asarray(alive_fn(params, inputs.device_batch(b)[0])) for b in val]
        out["agg_alive"] = float(np.logical_or.reduce(alive).mean())
    return out


def steps_per_epoch(n_windows: int, batch: int) -> int:
    return max(1, math.floor(n_windows / batch))
