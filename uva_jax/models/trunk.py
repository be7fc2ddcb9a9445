"""The UVA trunk: MAR-B style encoder/decoder over channel-concatenated video-action tokens.

Input assembly (official ``forward_mae_encoder``): at every future-token position (t, s) the
projected future token (or the learned ``fake_latent_x`` where masked), the projected history
token at the same position (or ``fake_latent_x`` in inverse mode), the action token covering that
slot (projected real action in forward dynamics, else ``fake_action_latent``, each action repeated
``seq_len / n_actions`` times) and optional history-action / proprioception tokens are
concatenated on the channel axis and mixed by ``proj_cond_x_layer``. Optional language tokens are
prepended on the sequence axis. No token dropping (unlike MAR).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from uva_jax.config import UVAConfig
from uva_jax.models.hash_prng import hash_key
from uva_jax.models.layers import Block, normal_002, split_or_none, xavier_linear

Array = jax.Array
Flag = bool | Array  # a Python bool (static) or a per-example (B,) bool array


def _select(flag: Flag, real: Array, fake: Array) -> Array:
    """Per-example choice between a real stream (B, N, D) and a fake one (broadcastable)."""
    if isinstance(flag, bool):
        return real if flag else jnp.broadcast_to(fake, real.shape).astype(real.dtype)
    return jnp.where(flag[:, None, None], real, fake.astype(real.dtype))


@dataclass(frozen=True)
class TrunkInputs:
    """What the trunk sees. Flags are Python bools (one compiled variant) or (B,) arrays."""

    future: Array  # (B, Tf, S, C) future-frame latent tokens (values ignored where not kept)
    history: Array  # (B, Th, S, C)
    future_keep: Array | bool  # (B, Tf*S) True = real future token; False = fake latent
    history_real: Flag = True
    actions: Array | None = None  # (B, A, act_dim), normalised
    actions_real: Flag = False
    text: Array | None = None  # (B, text_dim)
    text_drop: Array | None = None  # (B,) True = replace text by the learned null latent (CFG)
    proprio: Array | None = None  # (B, P, proprio_dim)
    agent_pos: Array | None = None  # (B, Th, agent_pos_dim), normalised; None with a fake history
    history_actions: Array | None = None  # (B, Ah, act_dim)
    history_actions_keep: Array | None = None  # (B, Ah) True = real history action


class Trunk(nnx.Module):
    def __init__(self, cfg: UVAConfig, *, rngs: nnx.Rngs):
        t = cfg.trunk
        d = t.width
        self.cfg = cfg
        g, _ = cfg.history_group
        param = lambda shape: nnx.Param(normal_002(rngs.params(), shape, jnp.float32))  # noqa: E731

        self.z_proj_cond = xavier_linear(cfg.token_dim * g, d, rngs=rngs)
        self.z_proj = xavier_linear(cfg.token_dim, d, rngs=rngs)
        self.action_proj_cond = xavier_linear(cfg.act_dim, d, rngs=rngs)
        self.fake_latent_x = param((1, d))
        self.fake_action_latent = param((1, d))
        if cfg.use_history_action:
            self.history_action_proj_cond = xavier_linear(cfg.act_dim, d, rngs=rngs)
            self.fake_latent_history_action = param((1, d))
        if cfg.proprio_dim:
            self.proprioception_proj_cond = xavier_linear(cfg.proprio_dim, d, rngs=rngs)
        if cfg.agent_pos_dim:
            self.agent_pos_proj_cond = xavier_linear(cfg.agent_pos_dim * g, d, rngs=rngs)
        if cfg.text_dim:
            self.fake_latent = param((1, d))
            self.text_proj_cond = xavier_linear(cfg.text_dim, d, rngs=rngs)
            self.text_pos_embed = param((1, cfg.text_tokens, d))
            self.decoder_text_pos_embed = param((1, cfg.text_tokens, d))
        self.proj_cond_x_layer = xavier_linear(cfg.concat_parts * d, d, rngs=rngs)

        tf, s = cfg.n_future, cfg.tokens_per_frame
        self.temporal_pos_embed = param((1, tf, d))
        self.spatial_pos_embed = param((1, s, d))
        self.decoder_temporal_pos_embed = param((1, tf, d))
        self.decoder_spatial_pos_embed = param((1, s, d))
        self.diffusion_temporal_embed = param((1, tf, d))
        self.diffusion_spatial_embed = param((1, s, d))

        ln = lambda: nnx.LayerNorm(d, epsilon=t.ln_eps, use_fast_variance=False, rngs=rngs)  # noqa: E731
        block = lambda i: Block(  # noqa: E731
            d,
            t.num_heads,
            t.mlp_ratio,
            eps=t.ln_eps,
            attn_drop=t.attn_dropout,
            proj_drop=t.proj_dropout,
            attention=t.attention,
            attn_seed=i,  # a distinct cuDNN dropout seed per layer (attention="cudnn_dropout")
            rngs=rngs,
        )
        self.z_proj_ln = ln()
        self.encoder_blocks = nnx.List([block(i) for i in range(t.encoder_depth)])
        self.encoder_norm = ln()
        self.decoder_embed = xavier_linear(d, d, rngs=rngs)
        self.decoder_blocks = nnx.List([block(t.encoder_depth + i) for i in range(t.decoder_depth)])
        self.decoder_norm = ln()

    # ---- helpers ------------------------------------------------------------------------------
    def _pos(self, temporal: nnx.Param, spatial: nnx.Param) -> Array:
        tp, sp = temporal[...], spatial[...]
        return (tp[:, :, None, :] + sp[:, None, :, :]).reshape(1, -1, tp.shape[-1])

    def _align_history(self, history: Array) -> Array:
        b, th, s, c = history.shape
        g, r = self.cfg.history_group
        if th != self.cfg.n_history:
            raise ValueError(f"history has {th} frames, config n_history={self.cfg.n_history}")
        if g > 1:
            history = history.reshape(b, th // g, g, s, c).transpose(0, 1, 3, 2, 4).reshape(b, th // g, s, g * c)
        if r > 1:
            history = jnp.repeat(history, r, axis=1)
        return history

    def _agent_pos(self, inp: TrunkInputs, b: int, dtype: Any) -> Array:
        """(B, Tf, D): each history frame's agent position, aligned to the future slots as its frame
        tokens are; where the history is fake (inverse dynamics) the history's fake latent."""
        cfg = self.cfg
        fake = self.fake_latent_x[...]
        if inp.agent_pos is None:
            if not (isinstance(inp.history_real, bool) and not inp.history_real):
                raise ValueError(
                    f"config has agent_pos_dim={cfg.agent_pos_dim} but no 'agent_pos' (B, {cfg.n_history}, "
                    f"{cfg.agent_pos_dim}) was given with a real history"
                )
            return jnp.broadcast_to(fake, (b, cfg.n_future, fake.shape[-1])).astype(dtype)
        ap = inp.agent_pos
        if ap.shape[1:] != (cfg.n_history, cfg.agent_pos_dim):
            raise ValueError(f"agent_pos shape {tuple(ap.shape)}, expected (B, {cfg.n_history}, {cfg.agent_pos_dim})")
        ap = self._align_history(ap.astype(dtype)[:, :, None, :])[:, :, 0]  # (B, Tf, g * agent_pos_dim)
        ap = self.agent_pos_proj_cond(ap)
        return _select(inp.history_real, ap, fake)

    def _run_blocks(self, blocks: nnx.List, x: Array, key: Array | None) -> Array:
        if key is not None and self.cfg.trunk.dropout_rng == "rbg":
            # an rbg-typed key: every split / bernoulli below it draws through RngBitGenerator
            key = jax.random.wrap_key_data(jax.random.bits(key, (4,), jnp.uint32), impl="rbg")
        elif key is not None and self.cfg.trunk.dropout_rng == "hash":
            key = hash_key(key)  # every split / bernoulli below it draws through the counter hash
        keys = split_or_none(key, len(blocks))
        for blk, k in zip(blocks, keys, strict=True):
            if self.cfg.trunk.remat:
                x = nnx.remat(lambda b, h, kk: b(h, kk))(blk, x, k)
            else:
                x = blk(x, k)
        return x

    # ---- forward ------------------------------------------------------------------------------
    def __call__(self, inp: TrunkInputs, key: Array | None = None) -> Array:
        """-> Z (B, Tf*S, D). ``key`` enables dropout / label drop (training); None = eval."""
        cfg = self.cfg
        b, tf, s, c = inp.future.shape
        n = tf * s
        dtype = self.fake_latent_x[...].dtype
        k_enc, k_dec, k_hist = split_or_none(key, 3)

        x = self.z_proj(inp.future.reshape(b, n, c).astype(dtype))
        if isinstance(inp.future_keep, bool):
            x = _select(inp.future_keep, x, self.fake_latent_x[...])
        else:
            x = jnp.where(inp.future_keep[..., None], x, self.fake_latent_x[...])
        hist = self._align_history(inp.history.astype(dtype))
        cond = self.z_proj_cond(hist.reshape(b, n, hist.shape[-1]))
        cond = _select(inp.history_real, cond, self.fake_latent_x[...])
        parts = [x, cond]

        if cfg.use_history_action:
            fake = jnp.broadcast_to(self.fake_latent_history_action[...], (b, cfg.n_history_actions, x.shape[-1]))
            if inp.history_actions is None:
                ha = fake
            else:
                ha = self.history_action_proj_cond(inp.history_actions.astype(dtype))
                keep = inp.history_actions_keep
                if keep is None and k_hist is not None:  # training: drop each with prob action_mask_ratio
                    keep = jax.random.uniform(k_hist, ha.shape[:2]) <= cfg.history_action_mask_ratio
                if keep is not None:
                    ha = jnp.where(keep[..., None], ha, fake)
            parts.append(jnp.repeat(ha, n // cfg.n_history_actions, axis=1))

        fake_act = jnp.broadcast_to(self.fake_action_latent[...], (b, cfg.n_actions, x.shape[-1]))
        if inp.actions is None:
            if not (isinstance(inp.actions_real, bool) and not inp.actions_real):
                raise ValueError("actions_real is set but no actions were given")
            act = fake_act
        else:
            if inp.actions.shape[1:] != (cfg.n_actions, cfg.act_dim):
                raise ValueError(f"actions shape {inp.actions.shape}, expected (B, {cfg.n_actions}, {cfg.act_dim})")
            act = _select(inp.actions_real, self.action_proj_cond(inp.actions.astype(dtype)), fake_act)
        parts.append(jnp.repeat(act, cfg.action_repeat, axis=1))

        if cfg.proprio_dim:
            if inp.proprio is None:
                raise ValueError(f"config has proprio_dim={cfg.proprio_dim} but the batch has no 'proprio'")
            pr = self.proprioception_proj_cond(inp.proprio.astype(dtype))
            parts.append(jnp.repeat(pr, n // cfg.proprio_steps, axis=1))

        if cfg.agent_pos_dim:
            parts.append(jnp.repeat(self._agent_pos(inp, b, dtype), s, axis=1))

        x = self.proj_cond_x_layer(jnp.concatenate(parts, axis=-1))
        x = x + self._pos(self.temporal_pos_embed, self.spatial_pos_embed)

        n_text = 0
        if cfg.text_dim:
            if inp.text is None:
                raise ValueError(f"config has text_dim={cfg.text_dim} but no text embedding was given")
            txt = self.text_proj_cond(inp.text.astype(dtype))  # (B, D)
            if inp.text_drop is not None:
                txt = jnp.where(inp.text_drop[:, None], self.fake_latent[...], txt)
            txt = jnp.repeat(txt[:, None, :], cfg.text_tokens, axis=1) + self.text_pos_embed[...]
            x = jnp.concatenate([txt, x], axis=1)
            n_text = cfg.text_tokens

        x = self.z_proj_ln(x)
        x = self.encoder_norm(self._run_blocks(self.encoder_blocks, x, k_enc))

        x = self.decoder_embed(x)
        dpos = self._pos(self.decoder_temporal_pos_embed, self.decoder_spatial_pos_embed)
        if n_text:
            dpos = jnp.concatenate([self.decoder_text_pos_embed[...], dpos], axis=1)
        x = x + dpos
        x = self.decoder_norm(self._run_blocks(self.decoder_blocks, x, k_dec))
        x = x[:, n_text:]
        return x + self._pos(self.diffusion_temporal_embed, self.diffusion_spatial_embed)
