"""Inverse-dynamics evaluation: action chunks from video on held-out windows, L2 in env units.

For every held-out window (cut as in training, :mod:`uva_jax.data.windows`) the methods predict
its action chunk (``n_actions`` steps) and we report the mean per-step Euclidean distance between
predicted and true actions, in env units (PushT: pixels of the 512x512 workspace; actions are
absolute agent target positions), averaged over the steps of a chunk and over windows, with a
95 % bootstrap interval over windows. Methods:

* **UVA inverse dynamics** (``UVA.infer_actions_from_video``): the window's future frames are
  visible, the history is the learned fake latent (the official inverse-dynamics mode);
* **two-frame inverse dynamics** (UniPi-style baseline): a small CNN on two consecutive model
  frames (O_t, O_t+1) predicts the ``L = n_actions / n_future`` actions of that interval, trained
  with MSE on normalised actions on the *train* split of the same dataset (same windows, same
  normaliser as UVA), chained over the pairs (last history frame, future 1), (future 1, future 2),
  ... to give the whole chunk. Note it sees one frame more than UVA's inverse mode (the last
  history frame), which the first interval needs;
* **UVA policy** (``UVA.sample_actions``, history frames only): a reference row, not inverse
  dynamics (no future frames);
* **zero motion**: the agent stays where it is (every action = the agent position at the last
  history frame; meaningful because PushT actions are absolute target positions);
* **mean action**: the dataset's per-dimension mean action (``norm_stats.json``) for every step.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from uva_jax.data.windows import WindowSpec, window_starts, window_time_index
from uva_jax.evaluation import heldout
from uva_jax.models.preprocess import resize_bilinear, to_model_range

# --------------------------------------------------------------------------------------------
# the metric
# --------------------------------------------------------------------------------------------


def action_l2(pred: Any, true: Any) -> np.ndarray:
    """Per-step Euclidean distance (N, A) between action chunks (N, A, d) (float64)."""
    p, t = np.asarray(pred, np.float64), np.asarray(true, np.float64)
    if p.shape != t.shape or p.ndim != 3:
        raise ValueError(f"action chunks must be (N, A, d) of equal shape, got {p.shape} and {t.shape}")
    return np.sqrt(np.sum(np.square(p - t), axis=-1))


def l2_summary(pred: Any, true: Any, *, n_boot: int = 1000, seed: int = 0) -> dict[str, Any]:
    """Mean per-step L2 (mean over the chunk's steps, then over windows), its 95 % bootstrap
    interval over windows, and the mean L2 at each step of the chunk."""
    d = action_l2(pred, true)
    mean, ci = heldout.mean_interval(d.mean(1), n_boot=n_boot, seed=seed)
    return {"l2_mean": mean, "ci95": list(ci), "per_step": d.mean(0).tolist(), "n_windows": int(len(d))}


# --------------------------------------------------------------------------------------------
# two-frame inverse dynamics baseline (UniPi-style)
# --------------------------------------------------------------------------------------------


class TwoFrameNet(nnx.Module):
    """(O_t, O_t+1) -> the L actions between them. Input channels [O_t, O_t+1, O_t+1 - O_t] in
    [-1, 1]; four stride-2 3x3 convs (ReLU), flatten, MLP."""

    def __init__(self, size: int, n_out: int, *, width: int = 32, hidden: int = 256, rngs: nnx.Rngs):
        chans = [9, width, 2 * width, 4 * width, 4 * width]
        self.convs = nnx.List(
            [
                nnx.Conv(a, b, (3, 3), strides=(2, 2), padding="SAME", rngs=rngs)
                for a, b in zip(chans, chans[1:], strict=False)
            ]
        )
        s = size
        for _ in range(len(chans) - 1):
            s = -(-s // 2)
        self.fc1 = nnx.Linear(s * s * chans[-1], hidden, rngs=rngs)
        self.fc2 = nnx.Linear(hidden, hidden, rngs=rngs)
        self.out = nnx.Linear(hidden, n_out, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        for c in self.convs:
            x = jax.nn.relu(c(x))
        x = x.reshape(x.shape[0], -1)
        x = jax.nn.relu(self.fc1(x))
        x = jax.nn.relu(self.fc2(x))
        return self.out(x)


@dataclasses.dataclass
class PairData:
    """Training pairs of the baseline: ``frames`` (T, H, W, 3) uint8 of all episodes, ``pairs``
    (P, 2) rows of ``frames`` (O_t, O_t+1), ``actions`` (P, L, d) normalised targets."""

    frames: np.ndarray
    pairs: np.ndarray
    actions: np.ndarray


def pair_data(episodes: list[Mapping[str, Any]], spec: WindowSpec, normalizer: Any) -> PairData:
    """Every (consecutive model-frame pair, its L actions) of every window of ``episodes``, with
    the windows' edge padding and action shift, deduplicated (overlapping windows share pairs)."""
    if spec.n_actions % spec.n_future:
        raise ValueError(f"n_actions {spec.n_actions} is not a multiple of n_future {spec.n_future}")
    big_l = spec.n_actions // spec.n_future
    frames, rows, offset = [], [], 0
    for ep in episodes:
        if ep.get("actions") is None:
            continue
        n = int(ep["length"]) if "length" in ep else len(ep["frames"])
        starts = window_starts([n], spec)[:, 1]
        for s in starts:
            fi = window_time_index(n, int(s), spec.frame_indices)
            ai = window_time_index(n, int(s), spec.action_indices)
            for k in range(spec.n_future):
                a, b = fi[spec.n_history - 1 + k], fi[spec.n_history + k]
                rows.append(np.concatenate([[offset + a, offset + b], offset + ai[k * big_l : (k + 1) * big_l]]))
        frames.append(np.asarray(ep["frames"]))
        offset += n
    if not rows:
        raise ValueError("no training pairs: the episodes have no actions or are shorter than a window")
    rows = np.unique(np.asarray(rows, np.int64), axis=0)
    all_frames = np.concatenate(frames)
    acts = np.concatenate([np.asarray(ep["actions"], np.float32) for ep in episodes if ep.get("actions") is not None])
    norm = normalizer.normalize(acts) if normalizer is not None else acts
    return PairData(all_frames, rows[:, :2], norm[rows[:, 2:]].astype(np.float32))


@dataclasses.dataclass
class TwoFrameIDM:
    """A trained baseline: ``predict(frames_t, frames_t1)`` -> (B, L, d) normalised actions."""

    graphdef: Any
    params: Any
    size: int
    n_steps: int  # L
    act_dim: int
    losses: list[float]
    config: dict[str, Any]

    def apply(self, params: Any, fa: jax.Array, fb: jax.Array) -> jax.Array:
        a = resize_bilinear(to_model_range(fa), self.size)
        b = resize_bilinear(to_model_range(fb), self.size)
        y = nnx.merge(self.graphdef, params)(jnp.concatenate([a, b, b - a], axis=-1))
        return y.reshape(y.shape[0], self.n_steps, self.act_dim)

    @functools.cached_property
    def _jit(self):
        return jax.jit(self.apply)

    def predict(self, fa: Any, fb: Any) -> np.ndarray:
        return np.asarray(self._jit(self.params, jnp.asarray(fa), jnp.asarray(fb)))

    def predict_chunk(self, last_history: np.ndarray, future: np.ndarray, batch: int = 64) -> np.ndarray:
        """Chained over (last history, future 1), (future 1, future 2), ...: (N, Tf * L, d)."""
        seq = np.concatenate([last_history[:, None], future], axis=1)  # (N, Tf + 1, H, W, 3)
        n, t = seq.shape[:2]
        fa = seq[:, :-1].reshape((n * (t - 1),) + seq.shape[2:])
        fb = seq[:, 1:].reshape(fa.shape)
        out = [self.predict(fa[i : i + batch], fb[i : i + batch]) for i in range(0, len(fa), batch)]
        return np.concatenate(out).reshape(n, (t - 1) * self.n_steps, self.act_dim)


def train_two_frame_idm(
    data: PairData,
    *,
    steps: int,
    batch: int = 64,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    width: int = 32,
    size: int | None = None,
    seed: int = 0,
    progress: bool = True,
) -> TwoFrameIDM:
    """Train the baseline for ``steps`` AdamW steps (warmup + cosine) on random pairs, MSE on the
    normalised actions. ``size``: input resolution (default: the frames' own, square)."""
    from tqdm.auto import tqdm

    h, w = data.frames.shape[1:3]
    size = int(size or max(h, w))
    n_steps, act_dim = data.actions.shape[1:]
    net = TwoFrameNet(size, n_steps * act_dim, width=width, rngs=nnx.Rngs(seed))
    graphdef, params = nnx.split(net)
    params = nnx.to_pure_dict(params)
    idm = TwoFrameIDM(graphdef, params, size, int(n_steps), int(act_dim), [], {})
    warm = max(1, min(200, steps // 10))
    sched = optax.warmup_cosine_decay_schedule(0.0, lr, warm, max(steps, warm + 1), end_value=lr * 0.05)
    tx = optax.adamw(sched, weight_decay=weight_decay)
    opt = tx.init(params)

    @jax.jit
    def step(params, opt, fa, fb, y):
        def loss_fn(p):
            return jnp.mean(jnp.square(idm.apply(p, fa, fb) - y))

        loss, g = jax.value_and_grad(loss_fn)(params)
        upd, opt = tx.update(g, opt, params)
        return optax.apply_updates(params, upd), opt, loss

    rng = np.random.default_rng(seed)
    losses = []
    t0 = time.perf_counter()
    bar = tqdm(range(steps), desc="two-frame IDM", unit="step", disable=not progress)
    for _ in bar:
        i = rng.integers(0, len(data.pairs), batch)
        pr = data.pairs[i]
        params, opt, loss = step(params, opt, data.frames[pr[:, 0]], data.frames[pr[:, 1]], data.actions[i])
        losses.append(loss)
        if len(losses) % 50 == 0:
            bar.set_postfix(loss=f"{float(loss):.4f}")
    idm.params = params
    idm.losses = [float(x) for x in jax.device_get(losses)]
    idm.config = dict(
        steps=steps,
        batch=batch,
        lr=lr,
        weight_decay=weight_decay,
        width=width,
        input_size=size,
        train_pairs=int(len(data.pairs)),
        train_s=round(time.perf_counter() - t0, 2),
    )
    return idm


# --------------------------------------------------------------------------------------------
# the evaluation
# --------------------------------------------------------------------------------------------


def _unnorm(normalizer: Any, a: np.ndarray) -> np.ndarray:
    return normalizer.unnormalize(a) if normalizer is not None else np.asarray(a, np.float32)


def evaluate_inverse(
    checkpoint: str,
    data: str | None = None,
    *,
    split: str | None = None,
    windows: int | None = 256,
    baseline_steps: int = 2000,
    baseline_batch: int = 64,
    baseline_lr: float = 1e-3,
    batch: int = 32,
    num_steps: int | str | None = None,
    seed: int = 0,
    n_boot: int = 1000,
    progress: bool = True,
) -> dict[str, Any]:
    """All rows (see the module doc) on ``windows`` random windows of ``split``; a JSON-able dict."""
    ld = heldout.load_checkpoint(checkpoint)
    model, cfg = ld.model, ld.model.config
    heldout.check_plain_inputs(cfg)
    if not cfg.predict_action:
        raise ValueError("inverse evaluation needs a model with an action head (predict_action=True)")
    data, split = heldout.resolve_split(ld, data, split)
    w, info = heldout.heldout_windows(data, split, ld.spec, windows, seed)
    if "actions" not in w:
        raise ValueError(f"{data} split {split!r}: windows have no actions")
    true = w["actions"]
    n = len(true)
    units = info["metadata"].get("action_units", "env units")
    key = jax.random.key(seed)
    bsz = max(1, min(batch, n))
    rows: list[dict[str, Any]] = []

    def add(name: str, inputs: str, pred: np.ndarray, **extra: Any) -> None:
        rows.append({"name": name, "inputs": inputs, **l2_summary(pred, true, n_boot=n_boot, seed=seed), **extra})

    t0 = time.perf_counter()
    inv = jax.jit(lambda p, f, k: model.infer_actions_from_video(p, f, k, num_steps=num_steps))
    pred = heldout.batched(
        functools.partial(inv, ld.params),
        (w["future_frames"],),
        bsz,
        jax.random.fold_in(key, 1),
        desc="UVA inverse",
        progress=progress,
    )
    add(
        "UVA inverse dynamics",
        f"{cfg.n_future} future frames (history fake)",
        _unnorm(ld.action_normalizer, pred),
        seconds=round(time.perf_counter() - t0, 2),
    )

    baseline = None
    if baseline_steps > 0:
        t0 = time.perf_counter()
        train_eps, _, _ = heldout.split_windows(data, "train", ld.spec)
        pairs = pair_data(train_eps, ld.spec, ld.action_normalizer)
        del train_eps
        idm = train_two_frame_idm(
            pairs, steps=baseline_steps, batch=baseline_batch, lr=baseline_lr, seed=seed, progress=progress
        )
        del pairs
        pred = idm.predict_chunk(w["history_frames"][:, -1], w["future_frames"])
        k = min(50, len(idm.losses))
        baseline = {
            **idm.config,
            "loss_first": float(np.mean(idm.losses[:k])),
            "loss_last": float(np.mean(idm.losses[-k:])),
            "loss_curve": [float(np.mean(idm.losses[i : i + k])) for i in range(0, len(idm.losses), k)],
        }
        add(
            f"two-frame IDM (UniPi-style, {baseline_steps} steps)",
            f"last history + {cfg.n_future} future frames, pairwise",
            _unnorm(ld.action_normalizer, pred),
            seconds=round(time.perf_counter() - t0, 2),
        )

    t0 = time.perf_counter()
    pol = jax.jit(lambda p, h, k: model.sample_actions(p, {"history_frames": h}, k, num_steps=num_steps))
    pred = heldout.batched(
        functools.partial(pol, ld.params),
        (w["history_frames"],),
        bsz,
        jax.random.fold_in(key, 2),
        desc="UVA policy",
        progress=progress,
    )
    add(
        "UVA policy (reference)",
        f"{cfg.n_history} history frames only",
        _unnorm(ld.action_normalizer, pred),
        seconds=round(time.perf_counter() - t0, 2),
    )

    notes = []
    if "agent_pos" in w and w["agent_pos"].shape[-1] == true.shape[-1]:
        hold = np.repeat(w["agent_pos"][:, -1:], true.shape[1], axis=1)
        add("zero motion (hold agent position)", "agent position at the last history frame", hold)
    else:
        notes.append("zero-motion row skipped: no agent_pos of the action's dimension in the dataset")
    stats = info["norm_stats"].get("actions") or {}
    if "mean" in stats:
        mean = np.asarray(stats["mean"], np.float32)
        where = "train split" if info["norm_stats"].get("split", "train") == "train" else "all episodes"
        add(f"mean action ({where})", "none", np.broadcast_to(mean, true.shape).copy())

    return {
        "command": "uva-eval inverse",
        "checkpoint": str(checkpoint),
        "data": str(data),
        "split": split,
        "n_windows": int(n),
        "split_windows": info["split_windows"],
        "split_episodes": info["split_episodes"],
        "window": dataclasses.asdict(ld.spec),
        "action_units": units,
        "metric": (
            "per-step Euclidean distance between predicted and true actions (env units), mean over the "
            f"{cfg.n_actions} steps of a chunk and over windows; 95% percentile bootstrap over windows"
        ),
        "paper_note": (
            "The UVA paper's inverse-dynamics table is on UMI (cm / degrees); this run is on this dataset's "
            f"action units ({units}; PushT: pixels of the 512x512 workspace, absolute agent target positions): "
            "the numbers are not comparable with the paper's."
        ),
        "action_diffusion_steps": str(num_steps if num_steps is not None else cfg.action_head.sample_steps),
        "rows": rows,
        "baseline": baseline,
        "notes": notes,
        "seed": seed,
    }


def format_table(res: Mapping[str, Any]) -> str:
    """A markdown table of ``evaluate_inverse``'s rows with the units / paper note."""
    lines = [
        f"Inverse dynamics: {res['data']} split {res['split']!r}, {res['n_windows']} windows "
        f"(of {res['split_windows']}), {res['action_units']}",
        "",
        "| method | inputs | L2 (mean per step) | 95% CI |",
        "|---|---|---|---|",
    ]
    for r in res["rows"]:
        lo, hi = r["ci95"]
        lines.append(f"| {r['name']} | {r['inputs']} | {r['l2_mean']:.3f} | [{lo:.3f}, {hi:.3f}] |")
    lines += ["", f"L2: {res['metric']}.", res["paper_note"]]
    lines += list(res.get("notes", []))
    return "\n".join(lines)
