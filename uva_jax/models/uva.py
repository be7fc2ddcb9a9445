"""The Unified Video Action model: NNX module tree + the pure functional model contract.

``UVA(config)`` holds only static things (config, graphdef, diffusion schedules). Parameters are a
plain nested dict (``UVA.init``) passed explicitly to every call, so each call is a pure function
that can be ``jax.jit``-ed, differentiated and sharded:

- ``compute_loss(params, batch, key, *, mode=None, train=True, batch_key=None) -> (loss, metrics)``
- ``sample_actions(params, obs, key, *, num_steps=None) -> (B, A, act_dim)`` (normalised actions)
- ``generate_video(params, obs, key, *, num_iters=None, actions=None) -> dict``
- ``infer_actions_from_video(params, frames, key) -> (B, A, act_dim)``
- ``plan(params, obs, key) -> dict(actions, latents, frames)``

Batch / observation keys (NHWC frames, uint8 [0, 255] or float [0, 1]):
``history_frames`` (B, Th, H, W, 3), ``future_frames`` (B, Tf, H, W, 3), ``actions`` (B, A, act_dim)
normalised to [-1, 1]; optional ``history_moments`` / ``future_moments`` (B, T, h, w, 2z) from a
latent cache instead of frames, ``text`` (B, text_dim), ``proprio`` (B, P, proprio_dim),
``history_actions`` (B, Ah, act_dim), ``proprio_target`` (B, A, proprio_pred_dim), ``has_actions``
(B,) bool for action-free video. :mod:`uva_jax.models.spec` types these (``batch_spec(config)``),
builds valid fakes (``fake_batch`` / ``fake_obs``) and every function here refuses an unknown key
or a wrong shape by name (:class:`uva_jax.models.spec.InputSpecError`).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx, struct

from uva_jax.config import TASK_MODES, UVAConfig
from uva_jax.models import diffusion as gd
from uva_jax.models import masking
from uva_jax.models.action_head import ActionAggregator
from uva_jax.models.diffusion_head import SimpleMLPAdaLN
from uva_jax.models.layers import floating_cast, trace_platform
from uva_jax.models.modes import NEEDS_ACTIONS, mode_id, mode_spec, mode_tables
from uva_jax.models.preprocess import resize_bilinear, to_model_range, to_unit_range
from uva_jax.models.spec import check_inputs
from uva_jax.models.trunk import Trunk, TrunkInputs
from uva_jax.models.vae import AutoencoderKL, sample_posterior

Array = jax.Array
Params = dict[str, Any]


class ActionHead(nnx.Module):
    def __init__(self, cfg: UVAConfig, out_dim: int, *, rngs: nnx.Rngs):
        d = cfg.trunk.width
        self.agg = ActionAggregator(
            d,
            cfg.grid,
            cfg.n_future,
            cfg.n_actions,
            cfg.action_agg_pool,
            act=cfg.action_agg_act,
            init=cfg.action_agg_init,
            rngs=rngs,
        )
        self.net = SimpleMLPAdaLN(out_dim, cfg.action_head.width, d, cfg.action_head.depth, rngs=rngs)


def per_block_adaln() -> bool:
    """Whether a sampling loop without precomputed modulations keeps one adaLN dot per block (the
    CPU, where one wide dot measured slower) rather than the concatenated kernel (GPUs). A function
    so that tests can take the other branch on the CPU."""
    return trace_platform() == "cpu"


class UVANet(nnx.Module):
    """All parameters: ``vae`` (frozen), ``trunk``, ``video_head``, ``action_head``, ``proprio_head``."""

    def __init__(self, cfg: UVAConfig, *, rngs: nnx.Rngs):
        self.vae = AutoencoderKL(cfg.vae, rngs=rngs)
        self.trunk = Trunk(cfg, rngs=rngs)
        d = cfg.trunk.width
        if cfg.predict_video:
            self.video_head = SimpleMLPAdaLN(cfg.token_dim, cfg.video_head.width, d, cfg.video_head.depth, rngs=rngs)
        if cfg.predict_action:
            self.action_head = ActionHead(cfg, cfg.act_dim, rngs=rngs)
        if cfg.proprio_pred_dim:
            self.proprio_head = ActionHead(cfg, cfg.proprio_pred_dim, rngs=rngs)


@struct.dataclass
class GenState:
    """Iterative-decoding state (one ``fori_loop`` carry)."""

    tokens: Array  # (B, Tf, S, C) future latent tokens; valid where ~mask
    mask: Array  # (B, S) bool, True = still unknown (same positions in every frame)
    key: Array
    writes: Array  # (B, S, Tf) int32: how often each token was written (trace)
    revealed_at: Array  # (B, S, Tf) int32: iteration that wrote the token, -1 if none (trace)


class UVA:
    """Static model description + pure functions over explicit ``params``."""

    def __init__(self, config: UVAConfig):
        self.config = config
        abstract = nnx.eval_shape(lambda: UVANet(config, rngs=nnx.Rngs(0)))
        self.graphdef, _ = nnx.split(abstract)
        vh, ah = config.video_head, config.action_head
        self.video_train_diffusion = gd.make_diffusion(vh.train_steps, "", vh.noise_schedule)
        self.action_train_diffusion = gd.make_diffusion(ah.train_steps, "", ah.noise_schedule)
        self._sample_cache: dict[tuple[str, str], gd.Diffusion] = {}

    # ---- parameters ---------------------------------------------------------------------------
    def init(self, key: Array) -> Params:
        """Fresh parameters (official initialisation) as a nested dict of arrays."""
        net = UVANet(self.config, rngs=nnx.Rngs(params=key))
        return nnx.to_pure_dict(nnx.state(net))

    def abstract_params(self) -> Params:
        return jax.eval_shape(self.init, jax.random.key(0))

    def compute_params(self, params: Params) -> Params:
        """``params`` in the dtypes the programs compute in: ``vae`` in ``config.vae_dtype``, the
        rest in ``config.compute_dtype`` (floating leaves only). Every program applies this cast
        itself (``_net`` / ``_vae``; a no-op on params already cast), so a server can cast once
        and hold the result instead of reading float32 weights and casting them on every call;
        the outputs are the same."""
        out = {}
        for k, v in params.items():
            dt = jnp.dtype(self.config.vae_dtype if k == "vae" else self.config.compute_dtype)
            out[k] = v if dt == jnp.float32 else floating_cast(v, dt)
        return out

    def _net(self, params: Params) -> UVANet:
        dt = jnp.dtype(self.config.compute_dtype)
        if dt != jnp.float32:
            params = {k: (v if k == "vae" else floating_cast(v, dt)) for k, v in params.items()}
        return nnx.merge(self.graphdef, params)

    def _vae(self, params: Params) -> tuple[Any, Any]:
        """The VAE module in its compute dtype (``config.vae_dtype``; params cast, not stored)."""
        dt = jnp.dtype(self.config.vae_dtype)
        vp = params["vae"] if dt == jnp.float32 else floating_cast(params["vae"], dt)
        return nnx.merge(self.graphdef, {**params, "vae": vp}).vae, dt

    def sample_diffusion(self, head: str, steps: str) -> gd.Diffusion:
        """The respaced sampling process of ``head`` ("video" | "action"), cached per step spec."""
        if (head, steps) not in self._sample_cache:
            hc = self.config.video_head if head == "video" else self.config.action_head
            # respaced from the head's training schedule; the official action head always respaces
            # from 1000 base steps (identical for every shipped config: train_steps = 1000)
            self._sample_cache[(head, steps)] = gd.make_diffusion(hc.train_steps, str(steps), hc.noise_schedule)
        return self._sample_cache[(head, steps)]

    # ---- latents ------------------------------------------------------------------------------
    def encode_frames(self, params: Params, frames: Array) -> Array:
        """Frames (B, T, H, W, 3) -> posterior moments (B, T, h, w, 2z) of the frozen VAE."""
        cfg = self.config
        if frames.ndim != 5 or frames.shape[-1] != cfg.vae.in_channels:
            raise ValueError(f"frames must be (B, T, H, W, {cfg.vae.in_channels}), got {frames.shape}")
        b, t = frames.shape[:2]
        x = resize_bilinear(to_model_range(frames.reshape((b * t,) + frames.shape[2:])), cfg.vae.resolution)
        vae, dt = self._vae(params)
        mean, logvar = vae.moments(x.astype(dt))
        m = jax.lax.stop_gradient(jnp.concatenate([mean, logvar], axis=-1).astype(jnp.float32))
        return m.reshape((b, t) + m.shape[1:])

    def latents_from_moments(self, moments: Array, key: Array | None) -> Array:
        """Sample the posterior (or take its mean), scale, patchify -> tokens (B, T, S, C)."""
        cfg = self.config
        mean, logvar = jnp.split(moments.astype(jnp.float32), 2, axis=-1)
        z = sample_posterior(mean, logvar, key if cfg.vae.sample_posterior else None) * cfg.vae.scale_factor
        return self.patchify(z)

    def patchify(self, z: Array) -> Array:
        """(B, T, h, w, c) -> (B, T, S, c*p*p), channel order (c, p, q) as the official code."""
        p = self.config.patch_size
        b, t, h, w, c = z.shape
        z = z.reshape(b, t, h // p, p, w // p, p, c).transpose(0, 1, 2, 4, 6, 3, 5)
        return z.reshape(b, t, (h // p) * (w // p), c * p * p)

    def unpatchify(self, tokens: Array) -> Array:
        p, g, c = self.config.patch_size, self.config.grid, self.config.vae.z_channels
        b, t = tokens.shape[:2]
        z = tokens.reshape(b, t, g, g, c, p, p).transpose(0, 1, 2, 5, 3, 6, 4)
        return z.reshape(b, t, g * p, g * p, c)

    def _tokens(self, params: Params, data: Mapping[str, Array], which: str, key: Array | None) -> Array:
        cfg = self.config
        n = cfg.n_history if which == "history" else cfg.n_future
        if f"{which}_moments" in data:
            moments = data[f"{which}_moments"]
        elif f"{which}_frames" in data:
            moments = self.encode_frames(params, data[f"{which}_frames"])
        else:
            raise KeyError(f"input needs '{which}_frames' or '{which}_moments'; got keys {sorted(data)}")
        if moments.shape[1] != n:
            raise ValueError(f"'{which}' has {moments.shape[1]} frames, config expects {n}")
        return self.latents_from_moments(moments, key)

    def decode_latents(self, params: Params, latents: Array) -> Array:
        """Scaled latents (B, T, h, w, z) -> frames in [0, 1] at the VAE resolution."""
        b, t = latents.shape[:2]
        vae, dt = self._vae(params)
        img = vae.decode((latents.reshape((b * t,) + latents.shape[2:]) / self.config.vae.scale_factor).astype(dt))
        return to_unit_range(img.astype(jnp.float32)).reshape((b, t) + img.shape[1:])

    # ---- shared forward pieces ---------------------------------------------------------------
    def _trunk_inputs(self, data: Mapping[str, Array], future: Array, history: Array, **kw: Any) -> TrunkInputs:
        return TrunkInputs(
            future=future,
            history=history,
            text=data.get("text"),
            proprio=data.get("proprio"),
            agent_pos=data.get("agent_pos") if self.config.agent_pos_dim else None,
            history_actions=data.get("history_actions"),
            **kw,
        )

    @staticmethod
    def _head_fn(net: SimpleMLPAdaLN, z: Array):
        return lambda x, t: net(x, t, z)

    def _head_loss(self, net: SimpleMLPAdaLN, d: gd.Diffusion, target: Array, z: Array, key: Array, mul: int) -> Array:
        """Per-row hybrid diffusion loss, averaged over ``mul`` independent (t, noise) draws."""
        r = target.shape[0]
        if mul > 1:
            target = jnp.tile(target, (mul, 1))
            z = jnp.tile(z, (mul, 1))
        kt, kn = jax.random.split(key)
        t = jax.random.randint(kt, (target.shape[0],), 0, d.num_steps)
        noise = jax.random.normal(kn, target.shape, jnp.float32)
        loss = gd.training_losses(d, self._head_fn(net, z), target.astype(jnp.float32), t, noise)["loss"]
        return loss.reshape(mul, r).mean(0)

    # ---- training -----------------------------------------------------------------------------
    def compute_loss(
        self,
        params: Params,
        batch: Mapping[str, Array],
        key: Array,
        *,
        mode: str | None = None,
        train: bool = True,
        batch_key: Array | None = None,
    ) -> tuple[Array, dict[str, Array]]:
        """Masked multi-mode loss. ``mode=None`` samples one of ``config.modes`` per batch (or per
        example when ``config.per_example_modes``) from ``key``; a mode name fixes it (static).

        ``batch_key``: when ``batch`` is one micro-batch of a larger batch (gradient accumulation),
        the per-batch draws -- the task mode and the mask ratio -- come from this key, shared by all
        micro-batches, so the accumulated step is one mode and one ratio as the official single
        batch is; everything per example still comes from ``key``. None: from ``key``."""
        cfg = self.config
        check_inputs(cfg, batch, "batch")
        k_hist, k_fut, k_mask, k_mode, k_drop, k_text, k_loss = jax.random.split(key, 7)
        k_ratio = None
        if batch_key is not None:
            _, _, k_ratio, k_mode_shared, _, _, _ = jax.random.split(batch_key, 7)
            if not cfg.per_example_modes:  # per-example modes stay per micro-batch row
                k_mode = k_mode_shared
        history = self._tokens(params, batch, "history", k_hist)
        future = self._tokens(params, batch, "future", k_fut)
        b = future.shape[0]
        mask = masking.random_tube_mask(
            k_mask, b, cfg.tokens_per_frame, cfg.mask_ratio_min, cfg.mask_ratio_std, ratio_key=k_ratio
        )
        has_actions = batch.get("has_actions")
        text_drop = None
        if cfg.text_dim and train:
            text_drop = jax.random.uniform(k_text, (b,)) < cfg.label_drop_prob
        common = dict(
            params=params,
            batch=batch,
            history=history,
            future=future,
            mask=mask,
            has_actions=has_actions,
            text_drop=text_drop,
            drop_key=k_drop if train else None,
            loss_key=k_loss,
        )

        if mode is not None:
            spec = mode_spec(mode)
            return self._loss_core(flags=spec, **common, mode_index=mode_id(mode))
        if cfg.per_example_modes:
            ids = self._sample_mode_ids(k_mode, b, has_actions)
            return self._loss_core(flags=None, mode_ids=ids, **common, mode_index=None)
        choice = jax.random.randint(k_mode, (), 0, len(cfg.modes))
        if cfg.mode_dispatch == "masked" and len(cfg.modes) > 1:
            # one mode for the whole batch as with lax.switch, but through the per-example masks:
            # one program instead of one per mode (much faster to compile; both heads always run)
            mid = jnp.asarray([mode_id(m) for m in cfg.modes], jnp.int32)[choice]
            loss, metrics = self._loss_core(flags=None, mode_ids=jnp.full((b,), mid), **common, mode_index=None)
            return loss, {**metrics, "mode": mid}
        branches = [
            functools.partial(lambda c, m: self._loss_core(flags=mode_spec(m), **c, mode_index=mode_id(m)), m=m)
            for m in cfg.modes
        ]
        if len(branches) == 1:
            return branches[0](common)
        return jax.lax.switch(choice, branches, common)

    def _sample_mode_ids(self, key: Array, b: int, has_actions: Array | None) -> Array:
        cfg = self.config
        allowed = jnp.array([m in cfg.modes for m in TASK_MODES])
        logits = jnp.where(allowed, 0.0, -jnp.inf)[None].repeat(b, 0)
        if has_actions is not None:
            needs = jnp.array([m in NEEDS_ACTIONS for m in TASK_MODES])
            ok = jnp.where(has_actions[:, None], allowed[None], allowed[None] & ~needs[None])
            # an action-free example in an action-only mode set falls back to the allowed set
            ok = jnp.where(ok.any(-1, keepdims=True), ok, allowed[None])
            logits = jnp.where(ok, 0.0, -jnp.inf)
        return jax.random.categorical(key, logits, axis=-1).astype(jnp.int32)

    def _mode_inputs(
        self,
        batch: Mapping[str, Array],
        history: Array,
        future: Array,
        mask: Array,
        has_actions: Array | None,
        text_drop: Array | None,
        flags: Any,
        mode_ids: Array | None,
    ) -> tuple[TrunkInputs, Array | None, Array | None]:
        """Trunk inputs for a static mode (``flags``) or per-example ``mode_ids``, plus the
        per-token video-loss weights (B, N) and per-example action-loss weights (B,) (None = off)."""
        cfg = self.config
        b, tf = future.shape[:2]
        masked_tokens = jnp.tile(mask, (1, tf))  # (B, Tf*S) tube mask
        has_act = None if has_actions is None else has_actions.astype(bool)
        actions = batch.get("actions")

        if flags is not None:  # one static mode for the whole batch
            future_keep: Array | bool = {0: False, 1: None, 2: True}[flags.future]
            if future_keep is None:
                future_keep = ~masked_tokens
            history_real, actions_real = flags.history_real, flags.actions_real
            video_w = masked_tokens.astype(jnp.float32) if flags.video_loss else None
            action_w = jnp.ones((b,), jnp.float32) if flags.action_loss else None
            if actions_real and has_act is not None:
                actions_real = has_act
        else:  # per-example modes
            tab = {k: v[mode_ids] for k, v in mode_tables().items()}
            fut = tab["future"][:, None]
            future_keep = jnp.where(fut == 0, False, jnp.where(fut == 2, True, ~masked_tokens))
            history_real, actions_real = tab["history_real"], tab["actions_real"]
            if has_act is not None:
                actions_real = actions_real & has_act
            video_w = masked_tokens.astype(jnp.float32) * tab["video_loss"][:, None]
            action_w = tab["action_loss"].astype(jnp.float32)
        if action_w is not None and has_act is not None:
            action_w = action_w * has_act
        needs_actions = action_w is not None or not (isinstance(actions_real, bool) and not actions_real)
        if needs_actions and actions is None:
            raise KeyError(
                f"mode needs 'actions' (B, {cfg.n_actions}, {cfg.act_dim}) in the batch "
                "(mark action-free examples with has_actions=False)"
            )
        inp = self._trunk_inputs(
            batch,
            future,
            history,
            future_keep=future_keep,
            history_real=history_real,
            actions=actions,
            actions_real=actions_real,
            text_drop=text_drop,
        )
        return inp, video_w, action_w

    def features(
        self, params: Params, batch: Mapping[str, Array], key: Array, *, mode: str, mask: Array | None = None
    ) -> Array:
        """The joint video-action latent Z (B, Tf*S, D) that ``compute_loss`` feeds the heads in
        ``mode`` (eval: no dropout). ``mask`` (B, S) bool (True = masked) fixes the tube mask;
        otherwise it and the posterior samples are drawn from ``key``."""
        cfg = self.config
        k_hist, k_fut, k_mask = jax.random.split(key, 3)
        history = self._tokens(params, batch, "history", k_hist)
        future = self._tokens(params, batch, "future", k_fut)
        if mask is None:
            mask = masking.random_tube_mask(
                k_mask, future.shape[0], cfg.tokens_per_frame, cfg.mask_ratio_min, cfg.mask_ratio_std
            )
        inp, _, _ = self._mode_inputs(
            batch, history, future, mask, batch.get("has_actions"), None, mode_spec(mode), None
        )
        return self._net(params).trunk(inp)

    def _loss_core(
        self,
        *,
        params: Params,
        batch: Mapping[str, Array],
        history: Array,
        future: Array,
        mask: Array,
        has_actions: Array | None,
        text_drop: Array | None,
        drop_key: Array | None,
        loss_key: Array,
        flags: Any,
        mode_index: int | None,
        mode_ids: Array | None = None,
    ) -> tuple[Array, dict[str, Array]]:
        cfg = self.config
        net = self._net(params)
        b, tf, s, _ = future.shape
        actions = batch.get("actions")
        inp, video_w, action_w = self._mode_inputs(
            batch, history, future, mask, has_actions, text_drop, flags, mode_ids
        )
        z = net.trunk(inp, drop_key)  # (B, N, D)
        k_v, k_a, k_p = jax.random.split(loss_key, 3)
        zero = jnp.zeros((), jnp.float32)
        metrics: dict[str, Array] = {}

        video_loss = zero
        if video_w is not None:
            rows = future.reshape(b * tf * s, -1)
            per = self._head_loss(
                net.video_head,
                self.video_train_diffusion,
                rows,
                z.reshape(rows.shape[0], -1),
                k_v,
                cfg.video_head.batch_mul,
            )
            w = video_w.reshape(-1)
            video_loss = jnp.sum(per * w) / jnp.maximum(jnp.sum(w), 1.0)

        action_loss = zero
        if action_w is not None:
            cond = net.action_head.agg(z)  # (B, A, D)
            a = actions.reshape(b * cfg.n_actions, cfg.act_dim)
            per = self._head_loss(
                net.action_head.net,
                self.action_train_diffusion,
                a,
                cond.reshape(a.shape[0], -1),
                k_a,
                cfg.action_head.batch_mul,
            ).reshape(b, cfg.n_actions)
            action_loss = jnp.sum(per * action_w[:, None]) / jnp.maximum(jnp.sum(action_w) * cfg.n_actions, 1.0)

        loss = video_loss + action_loss
        if cfg.proprio_pred_dim:
            target = batch["proprio_target"]
            cond = net.proprio_head.agg(z)
            tgt = target.reshape(b * cfg.n_actions, cfg.proprio_pred_dim)
            per = self._head_loss(
                net.proprio_head.net,
                self.action_train_diffusion,
                tgt,
                cond.reshape(tgt.shape[0], -1),
                k_p,
                cfg.action_head.batch_mul,
            )
            metrics["proprio_loss"] = per.mean()
            loss = loss + metrics["proprio_loss"]

        metrics.update(loss=loss, video_loss=video_loss, action_loss=action_loss)
        if mode_index is not None:
            metrics["mode"] = jnp.asarray(mode_index, jnp.int32)
        else:
            metrics["mode"] = jnp.asarray(-1, jnp.int32)
        return loss, metrics

    # ---- inference ----------------------------------------------------------------------------
    def _sample_rows(
        self,
        net: SimpleMLPAdaLN,
        head: str,
        z: Array,
        z_uncond: Array | None,
        scale: float | Array,
        key: Array,
        *,
        num_steps: str | int | None,
        temperature: float | None,
        clip: bool,
        inpaint: tuple[Array, Array] | None = None,
    ) -> Array:
        cfg = self.config
        hc = cfg.video_head if head == "video" else cfg.action_head
        d = self.sample_diffusion(head, str(num_steps if num_steps is not None else hc.sample_steps))
        c = net.in_channels
        fn = self._head_fn(net, z)
        if z_uncond is not None:
            fn = gd.cfg_model_fn(fn, self._head_fn(net, z_uncond), scale, c)
        k0, k1 = jax.random.split(key)
        noise = jax.random.normal(k0, (z.shape[0], c), jnp.float32)
        temp = hc.temperature if temperature is None else temperature
        rows = z.shape[0]

        def loop(pre: Array | None) -> Array:
            if pre is not None:  # every step's modulations, computed before the loop
                f = lambda x, t, m: net.apply_modulated(x, m, hc.fused_blocks)  # noqa: E731
            elif z_uncond is not None:  # CFG: the two branches per step
                f = fn
            else:
                # per step only what depends on x: the step's time embedding comes in as a step
                # input; cond_embed(z) and the concatenated adaLN kernels are computed once here.
                # XLA:CPU does not merge the blocks' adaLN dots, and one wide dot is slower there
                # (2-core CPU, 800 rows x 10 steps: 1.13 s vs 0.83 s, benchmarks/head_ops.py): it keeps them per block.
                pre, cz, kernel, bias = net.loop_parts(jnp.asarray(gd.loop_timesteps(d)), z)
                if per_block_adaln():
                    f = lambda x, t, te: net.apply_y(x, te + cz)  # noqa: E731
                else:
                    f = lambda x, t, te: net.apply_modulated(  # noqa: E731
                        x, net.modulations_at(te, cz, kernel, bias), hc.fused_blocks
                    )
            return gd.p_sample_loop(
                d,
                f,
                noise,
                k1,
                temperature=temp,
                clip_denoised=clip,
                x0_clip=hc.x0_clip,
                unroll=hc.sample_unroll,
                step_inputs=pre,
                inpaint=inpaint,
            )

        def precomputed() -> Array:
            ts = jnp.asarray(gd.loop_timesteps(d))
            return loop(net.modulations(ts[:, None], z[None]))  # (num_steps, rows, modulation_width)

        # every step's adaLN modulations before the loop, when they fit in sample_precompute_mib
        row_mib = d.num_steps * net.modulation_width * jnp.dtype(z.dtype).itemsize / 2**20
        max_rows = int(hc.sample_precompute_mib // row_mib) if z_uncond is None else 0
        if max_rows < 1:
            return loop(None)
        if isinstance(rows, int):
            return precomputed() if rows <= max_rows else loop(None)
        # a symbolic batch (jax.export): both paths are exported; once the call's shapes are known
        # the predicate is a constant and XLA keeps only the taken branch
        return jax.lax.cond(jnp.asarray(rows) <= max_rows, precomputed, lambda: loop(None))

    def _history_tokens(self, params: Params, obs: Mapping[str, Array], key: Array) -> Array:
        return self._tokens(params, obs, "history", key)

    def _uncond(self, cfg_scale: float) -> bool:
        if cfg_scale == 1.0:
            return False
        if not self.config.text_dim:
            raise ValueError(
                f"classifier-free guidance (scale {cfg_scale}) needs text conditioning (config.text_dim > 0)"
            )
        return True

    def _actions_from_z(
        self,
        net: UVANet,
        z: Array,
        z_u: Array | None,
        key: Array,
        num_steps: Any,
        temperature: float | None,
        inpaint: tuple[Array, Array] | None = None,
    ) -> Array:
        cfg = self.config
        b = z.shape[0]
        rows = None
        if inpaint is not None:
            known, weight = (jnp.asarray(v, jnp.float32) for v in inpaint)
            shapes = ((b, cfg.n_actions), (cfg.n_actions,))
            if known.shape != (b, cfg.n_actions, cfg.act_dim) or weight.shape not in shapes:
                raise ValueError(
                    f"inpaint: known actions must be ({b}, {cfg.n_actions}, {cfg.act_dim}) and weights "
                    f"({b}, {cfg.n_actions}) or ({cfg.n_actions},); got {known.shape} and {weight.shape}"
                )
            weight = jnp.broadcast_to(weight, (b, cfg.n_actions))
            rows = (known.reshape(b * cfg.n_actions, cfg.act_dim), weight.reshape(b * cfg.n_actions, 1))
        cond = net.action_head.agg(z).reshape(b * cfg.n_actions, -1)
        cond_u = None if z_u is None else net.action_head.agg(z_u).reshape(b * cfg.n_actions, -1)
        a = self._sample_rows(
            net.action_head.net,
            "action",
            cond,
            cond_u,
            cfg.action_cfg,
            key,
            num_steps=num_steps,
            temperature=temperature,
            clip=cfg.action_head.clip_denoised,
            inpaint=rows,
        )
        return a.reshape(b, cfg.n_actions, cfg.act_dim)

    def sample_actions(
        self,
        params: Params,
        obs: Mapping[str, Array],
        key: Array,
        *,
        num_steps: int | str | None = None,
        temperature: float | None = None,
        inpaint: tuple[Array, Array] | None = None,
    ) -> Array:
        """Policy: one trunk pass (future fully fake), action diffusion, no video head / VAE decode.

        ``inpaint``: ``(known (B, n_actions, act_dim) normalised, weight (B, n_actions))``: the
        chunk is sampled with weight-1 actions fixed to ``known`` and fractional weights pulled
        towards it (``diffusion.p_sample_loop``; real-time chunking, ``serving.rtc``).
        Returns normalised actions (B, n_actions, act_dim) in [-1, 1]."""
        cfg = self.config
        check_inputs(cfg, obs, "obs")
        if not cfg.predict_action:
            raise ValueError("sample_actions needs an action head (config.predict_action=True)")
        k_h, k_a = jax.random.split(key)
        net = self._net(params)
        history = self._history_tokens(params, obs, k_h)
        future = jnp.zeros((history.shape[0], cfg.n_future) + history.shape[2:], history.dtype)
        inp = self._trunk_inputs(obs, future, history, future_keep=False, history_real=True)
        z = net.trunk(inp)
        z_u = None
        if self._uncond(cfg.action_cfg):
            z_u = net.trunk(self._with_text_drop(inp))
        return self._actions_from_z(net, z, z_u, k_a, num_steps, temperature, inpaint)

    @staticmethod
    def _with_text_drop(inp: TrunkInputs) -> TrunkInputs:
        b = inp.future.shape[0]
        return TrunkInputs(**{**inp.__dict__, "text_drop": jnp.ones((b,), bool)})

    def infer_actions_from_video(
        self,
        params: Params,
        frames: Array | Mapping[str, Array],
        key: Array,
        *,
        num_steps: int | str | None = None,
        temperature: float | None = None,
    ) -> Array:
        """Inverse dynamics: future frames visible, history replaced by the fake latent.

        ``frames``: (B, Tf, H, W, 3) future frames, or a mapping with ``future_frames`` /
        ``future_moments`` (and ``text``/``proprio`` if the config uses them)."""
        cfg = self.config
        data = {"future_frames": frames} if not isinstance(frames, Mapping) else dict(frames)
        check_inputs(cfg, data, "batch")
        k_f, k_a = jax.random.split(key)
        net = self._net(params)
        future = self._tokens(params, data, "future", k_f)
        history = jnp.zeros((future.shape[0], cfg.n_history) + future.shape[2:], future.dtype)
        inp = self._trunk_inputs(data, future, history, future_keep=True, history_real=False)
        z = net.trunk(inp)
        return self._actions_from_z(net, z, None, k_a, num_steps, temperature)

    def generate_video(
        self,
        params: Params,
        obs: Mapping[str, Array],
        key: Array,
        *,
        num_iters: int | None = None,
        actions: Array | None = None,
        num_steps: int | str | None = None,
        temperature: float | None = None,
        cfg_scale: float | None = None,
        decode: bool = True,
        return_actions: bool = False,
        return_trace: bool = False,
    ) -> dict[str, Array]:
        """MAR-style iterative generation of the future frames.

        Tokens are revealed over ``num_iters`` cosine-scheduled iterations, the same spatial
        positions in every frame. With ``actions`` it is forward dynamics (actions are an input);
        otherwise fake actions (video generation / policy+planner). Returns ``latents``
        (B, Tf, h, w, z) (scaled), ``frames`` (B, Tf, R, R, 3) in [0, 1] if ``decode``, and
        ``actions`` (from the final pass) if ``return_actions``; ``writes`` / ``revealed_at``
        (B, S, Tf) per-token write counts and reveal iterations if ``return_trace``."""
        cfg = self.config
        check_inputs(cfg, obs if actions is None else {**obs, "actions": actions}, "obs")
        if not cfg.predict_video:
            raise ValueError("generate_video needs a video head (config.predict_video=True)")
        k_iters = cfg.video_num_iters if num_iters is None else int(num_iters)
        scale = cfg.cfg if cfg_scale is None else float(cfg_scale)
        use_cfg = self._uncond(scale)
        s = cfg.tokens_per_frame
        counts = masking.unmask_schedule(s, k_iters)
        n_max = int(max(counts[:-1] - counts[1:]))
        # Official linear CFG schedule uses the clamped next-mask length (>= 1 even on the last step).
        cfg_len = jnp.asarray([max(int(c), 1) for c in counts[1:]], jnp.float32)
        counts_j = jnp.asarray(counts, jnp.int32)

        k_h, k_o, k_loop, k_act = jax.random.split(key, 4)
        net = self._net(params)
        history = self._history_tokens(params, obs, k_h)
        b = history.shape[0]
        tf, c = cfg.n_future, cfg.token_dim
        orders = masking.sample_orders(k_o, b, s)
        actions_real = actions is not None

        def trunk(tokens: Array, mask: Array, text_drop: bool = False) -> Array:
            inp = self._trunk_inputs(
                obs,
                tokens,
                history,
                future_keep=~jnp.tile(mask, (1, tf)),
                history_real=True,
                actions=actions,
                actions_real=actions_real,
            )
            if text_drop:
                inp = self._with_text_drop(inp)
            return net.trunk(inp)

        def step(k: Array | int, st: GenState) -> tuple[GenState, Array]:
            z = trunk(st.tokens, st.mask)
            z_u = trunk(st.tokens, st.mask, True) if use_cfg else None
            lo, hi = counts_j[k + 1], counts_j[k]
            idx = lo + jnp.arange(n_max, dtype=jnp.int32)
            valid = idx < hi
            pos = jnp.take_along_axis(orders, jnp.minimum(idx, s - 1)[None].repeat(b, 0), axis=1)  # (B, n)

            def gather(zz: Array) -> Array:
                zz = zz.reshape(b, tf, s, -1)
                return jnp.take_along_axis(zz, pos[:, None, :, None], axis=2).reshape(b * tf * n_max, -1)

            scale_k = 1.0 + (scale - 1.0) * (s - cfg_len[k]) / s if cfg.cfg_schedule == "linear" else scale
            key, k_s = jax.random.split(st.key)
            new = self._sample_rows(
                net.video_head,
                "video",
                gather(z),
                None if z_u is None else gather(z_u),
                scale_k,
                k_s,
                num_steps=num_steps,
                temperature=temperature,
                clip=cfg.video_head.clip_denoised,
            ).reshape(b, tf, n_max, c)
            pos_w = jnp.where(valid[None], pos, s)  # out of range -> dropped
            bi = jnp.arange(b)[:, None]
            tok = jnp.swapaxes(st.tokens, 1, 2).at[bi, pos_w].set(jnp.swapaxes(new, 1, 2), mode="drop")
            wrote = jnp.zeros((b, s, tf), jnp.int32).at[bi, pos_w].set(1, mode="drop")
            mask = masking.mask_from_orders(orders, jnp.broadcast_to(lo, (b,)))
            return GenState(
                tokens=jnp.swapaxes(tok, 1, 2),
                mask=mask,
                key=key,
                writes=st.writes + wrote,
                revealed_at=jnp.where(wrote > 0, k, st.revealed_at),
            ), z

        st = GenState(
            tokens=jnp.zeros((b, tf, s, c), jnp.float32),
            mask=jnp.ones((b, s), bool),
            key=k_loop,
            writes=jnp.zeros((b, s, tf), jnp.int32),
            revealed_at=jnp.full((b, s, tf), -1, jnp.int32),
        )
        if k_iters > 1:
            st = jax.lax.fori_loop(0, k_iters - 1, lambda k, x: step(k, x)[0], st)
        st, z_last = step(k_iters - 1, st)

        out: dict[str, Array] = {"latents": self.unpatchify(st.tokens)}
        if decode:
            out["frames"] = self.decode_latents(params, out["latents"])
        if return_actions:
            if not cfg.predict_action:
                raise ValueError("return_actions needs an action head (config.predict_action=True)")
            out["actions"] = self._actions_from_z(net, z_last, None, k_act, None, None)
        if return_trace:
            out["writes"], out["revealed_at"] = st.writes, st.revealed_at
        return out

    def plan(
        self,
        params: Params,
        obs: Mapping[str, Array],
        key: Array,
        *,
        num_iters: int | None = None,
        decode: bool = True,
        **kw: Any,
    ) -> dict[str, Array]:
        """Policy + planner: jointly predicted future video and the action chunk."""
        return self.generate_video(params, obs, key, num_iters=num_iters, decode=decode, return_actions=True, **kw)
