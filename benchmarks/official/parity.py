"""Numerical parity of converted official checkpoints: official PyTorch UVA vs uva_jax.

The official PushT policy (paper size) is built from the official yaml with random weights -- all
model and VAE weights re-drawn, so the zero-initialised adaLN / output layers of the heads are not trivially zero --
saved as a workspace checkpoint, converted with ``uva-convert official`` (torch-free reader) and
compared on fixed inputs:

* VAE posterior moments (mean, logvar) and a decode;
* the trunk output Z for the four distinct trunk inputs (video / policy+planner share one) with a
  fixed tube mask;
* the action-head aggregation and both heads' eps / variance outputs;
* a full ``predict_action`` vs ``UVA.sample_actions`` with identical noise: the JAX sampler's noise
  (posterior sample, initial noise and the 100 per-step noises, derived from the JAX key exactly as
  ``sample_actions`` derives them) is fed to the official code by patching ``torch.randn`` /
  ``torch.randn_like`` with a queue that checks every shape and must be empty at the end;
* MAR (a 2+2-block MAR with the MAR-B widths, random weights, ``checkpoint-last.pth`` layout) and
  KL-16 (``{"model": vae state dict}``) conversions: block / head / moment outputs.

Attention dropout: timm 0.9.7 applies ``attn_drop`` (p=0.1) in eval mode; the official modules are
run with ``attn_drop.p = 0`` (uva_jax has no eval-time dropout, docs/FIDELITY.md item 1).

torch and jax live in different venvs, so the work is split in stages (files under ``--work``):

  noise   (jax venv)   noise.npz: the JAX sampler's noise for the full-sample comparison
  torch   (torch venv) official.ckpt, mar.pth, kl16.ckpt, inputs.npz, ref.npz
  jax     (jax venv)   convert (CLI code path, --reader pickle), run uva_jax, compare -> parity.json
  all     runs the three with --torch-python / --jax-python

and two generators that write committed files:

  manifest (torch venv) uva_jax/convert/manifests/{uva_pusht_official,mar_base_official,kl16_official}.json
  fixtures (torch venv) tests/fixtures/convert/torch_{zip,legacy}.pt

Run (here, CPU, about 5 min on 2 cores):

  mkdir -p /tmp/mar_src
  git --git-dir /work/.mirror/LTH14+mar/repo archive HEAD models diffusion | tar -x -C /tmp/mar_src
  pip install --no-index --no-deps --target /tmp/site .official/wheels/timm-0.9.7-py3-none-any.whl
  PYTHONPATH=/tmp/site python benchmarks/official/parity.py --stage all --work /tmp/uva_parity \\
      --torch-python /tmp/torchenv/bin/python --jax-python .venv/bin/python --mar-src /tmp/mar_src
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
MODES = ["full_dynamic_model", "dynamic_model", "policy_model", "inverse_model"]
B_TRUNK = 2  # batch of the trunk / head comparisons
B_SAMPLE = 1  # batch of the full predict_action comparison
N_HEAD = 64  # rows of the head eps comparisons
N_OBS = 16
ACT_STEPS = 100
MAR_TINY_DEPTH = 2
TOL = 1e-4


# =============================================================================================
# torch side
# =============================================================================================
def _torch_setup(args):
    import torch

    sys.path.insert(0, str(HERE))
    import _common as C

    torch.set_num_threads(args.threads)
    mods = C.setup_official(args.repo, "cpu")
    return torch, C, mods


def _randomize(module, seed: int) -> None:
    """Re-draw every parameter: matrices N(0, 1/fan_in), norm weights 1 + 0.1 N, biases 0.1 N,
    bare tensors (pos-embeds, fake latents) 0.5 N."""
    import torch

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            leaf = name.rsplit(".", 1)[-1]
            r = torch.randn(p.shape, generator=g, dtype=torch.float32)
            if leaf == "weight" and p.ndim >= 2:
                fan_in = int(np.prod(p.shape[1:]))
                p.copy_(r / np.sqrt(fan_in))
            elif leaf == "weight":
                p.copy_(1.0 + 0.1 * r)
            elif leaf == "bias":
                p.copy_(0.1 * r)
            else:
                p.copy_(0.5 * r)


def _no_attn_dropout(module) -> int:
    from timm.models.vision_transformer import Attention

    n = 0
    for m in module.modules():
        if isinstance(m, Attention):
            m.attn_drop.p = 0.0
            n += 1
    return n


class _NoiseQueue:
    """Patches torch.randn / torch.randn_like to return pre-made arrays in order (shape-checked)."""

    def __init__(self, torch, arrays):
        self.torch, self.queue, self.n = torch, [np.asarray(a, np.float32) for a in arrays], 0

    def _next(self, shape):
        if not self.queue:
            raise RuntimeError(f"noise queue exhausted at call {self.n} (shape {tuple(shape)})")
        a = self.queue.pop(0)
        if tuple(a.shape) != tuple(shape):
            raise RuntimeError(f"noise call {self.n}: official code asks for {tuple(shape)}, queue has {a.shape}")
        self.n += 1
        return self.torch.from_numpy(a.copy())

    def __enter__(self):
        t = self.torch
        self._orig = (t.randn, t.randn_like)

        def randn(*size, **kw):
            shape = size[0] if len(size) == 1 and isinstance(size[0], (tuple, list, t.Size)) else size
            return self._next(tuple(int(s) for s in shape))

        t.randn = randn
        t.randn_like = lambda x, **kw: self._next(tuple(x.shape))
        return self

    def __exit__(self, *exc):
        self.torch.randn, self.torch.randn_like = self._orig


def _inputs(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    s, t = 256, 4
    inp = {
        "vae_x": rng.uniform(-1, 1, (2, 3, 256, 256)).astype(np.float32),
        "vae_z": rng.normal(0, 1, (1, 16, 16, 16)).astype(np.float32),
        "tok_x": rng.normal(0, 1, (B_TRUNK, t, s, 16)).astype(np.float32),
        "tok_c": rng.normal(0, 1, (B_TRUNK, t, s, 16)).astype(np.float32),
        "nact": rng.uniform(-1, 1, (B_TRUNK, 16, 2)).astype(np.float32),
        "head_x16": rng.normal(0, 1, (N_HEAD, 16)).astype(np.float32),
        "head_x2": rng.normal(0, 1, (N_HEAD, 2)).astype(np.float32),
        "head_t": rng.integers(0, 1000, (N_HEAD,)).astype(np.int64),
        "head_c": rng.normal(0, 1, (N_HEAD, 768)).astype(np.float32),
        "obs_image": (rng.integers(0, 256, (B_SAMPLE, N_OBS, 3, 96, 96)) / 255.0).astype(np.float32),
        "obs_agent_pos": rng.uniform(0, 512, (B_SAMPLE, N_OBS, 2)).astype(np.float32),
        "mar_x": rng.normal(0, 1, (2, 320, 768)).astype(np.float32),
    }
    mask = np.zeros((B_TRUNK, s), np.float32)  # tube mask: ceil(256 * r) positions per example
    for b, r in enumerate([0.8, 0.95][:B_TRUNK]):
        mask[b, rng.permutation(s)[: int(np.ceil(s * r))]] = 1.0
    inp["mask_s"] = mask
    inp["mask"] = np.repeat(mask[:, None], t, axis=1)  # (B, T, S), same positions in every frame
    return inp


def stage_torch(args) -> None:
    torch, C, mods = _torch_setup(args)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    cfg = C.load_cfg(args.repo)
    policy = C.build_policy(mods, cfg)
    policy.eval()
    _randomize(policy.model, args.seed)  # the normalizer keeps its fitted (PushT-range) statistics
    _randomize(policy.vae_model, args.seed + 10)
    n_attn = _no_attn_dropout(policy)
    print(f"[torch] built + randomised the official PushT policy ({time.time() - t0:.1f}s), {n_attn} attention blocks")
    sd = policy.state_dict()
    payload = {
        "cfg": argparse.Namespace(note="parity.py: random weights"),  # a non-tensor object, as the real cfg
        "state_dicts": {"ema_model": sd, "optimizer": {"state": {0: {"exp_avg": torch.ones(3)}}}},
        "pickles": {"global_step": 0, "epoch": 0},
    }
    torch.save(payload, work / "official.ckpt")
    torch.save({"model": policy.vae_model.state_dict()}, work / "kl16.ckpt")
    print(f"[torch] wrote official.ckpt ({len(sd)} tensors) and kl16.ckpt ({time.time() - t0:.1f}s)")

    inp = _inputs(args.seed + 1)
    np.savez(work / "inputs.npz", **inp)
    noise = np.load(work / "noise.npz")
    T = lambda a: torch.from_numpy(np.asarray(a))  # noqa: E731
    ref: dict[str, np.ndarray] = {}
    model = policy.model
    with torch.no_grad():
        # VAE
        post = policy.vae_model.encode(T(inp["vae_x"]))
        ref["vae_mean"], ref["vae_logvar"] = post.mean.numpy(), post.logvar.numpy()
        ref["vae_decode"] = policy.vae_model.decode(T(inp["vae_z"])).numpy()
        print(f"[torch] VAE done ({time.time() - t0:.1f}s)")
        # trunk, per mode
        model.device = torch.device("cpu")
        for mode in MODES:
            enc = model.forward_mae_encoder(
                T(inp["tok_x"]), T(inp["mask"]), T(inp["tok_c"]), None, None, T(inp["nact"]), task_mode=mode
            )
            ref[f"z_{mode}"] = model.forward_mae_decoder(enc, T(inp["mask"])).numpy()
        print(f"[torch] trunk x{len(MODES)} done ({time.time() - t0:.1f}s)")
        # action aggregation (captured from the official sample() path) and head eps
        got = {}
        h = model.diffactloss.refine.register_forward_hook(lambda m, i, o: got.__setitem__("cond", o))
        model.diffactloss.sample(T(ref["z_full_dynamic_model"]), temperature=0.95)
        h.remove()
        ref["agg_cond"] = got["cond"].numpy()
        t_ = T(inp["head_t"])
        ref["eps_video"] = model.diffloss.net(T(inp["head_x16"]), t_, T(inp["head_c"])).numpy()
        ref["eps_action"] = model.diffactloss.net(T(inp["head_x2"]), t_, T(inp["head_c"])).numpy()
        # full predict_action with the JAX sampler's noise
        pn = noise["post"].transpose(0, 1, 4, 2, 3)  # (B, T, h, w, z) -> (B, T, z, h, w)
        post_noise = pn.reshape((pn.shape[0] * pn.shape[1],) + pn.shape[2:])  # posterior.sample(): (B*T, z, h, w)
        queue = [post_noise, noise["act_init"]] + [noise["act_steps"][j] for j in range(noise["act_steps"].shape[0])]
        seen = {}
        orig_sample, orig_tokens = model.diffactloss.sample, model.sample_tokens

        def sample_hook(z, *a, **k):
            seen["z"] = z.clone()
            out = orig_sample(z, *a, **k)
            seen["nact"] = out.clone()
            return out

        def tokens_hook(*a, **k):
            seen["cond"] = k["cond"].clone()
            return orig_tokens(*a, **k)

        model.diffactloss.sample, model.sample_tokens = sample_hook, tokens_hook
        with _NoiseQueue(torch, queue) as q:
            res = policy.predict_action({"image": T(inp["obs_image"]), "agent_pos": T(inp["obs_agent_pos"])})
        model.diffactloss.sample, model.sample_tokens = orig_sample, orig_tokens
        if q.queue:
            raise RuntimeError(f"{len(q.queue)} noise arrays left unused: the official sampler drew less noise")
        ref["sample_action_pred"] = res["action_pred"].numpy()
        ref["sample_naction"] = seen["nact"].numpy()
        ref["sample_z"] = seen["z"].numpy()
        ref["sample_latents"] = seen["cond"].numpy()  # (B, T, C, h, w), scaled posterior sample
        ref["noise_calls"] = np.asarray(q.n)
        print(f"[torch] predict_action done ({q.n} noise draws, {time.time() - t0:.1f}s)")

    # MAR: a 2+2-block MAR with the MAR-B widths, in the checkpoint-last.pth layout
    if args.mar_src:
        sys.path.insert(0, os.path.abspath(args.mar_src))
        from functools import partial

        from models import mar as mar_mod  # noqa: E402  (LTH14/mar)

        mar = mar_mod.MAR(
            encoder_embed_dim=768, encoder_depth=MAR_TINY_DEPTH, encoder_num_heads=12,
            decoder_embed_dim=768, decoder_depth=MAR_TINY_DEPTH, decoder_num_heads=12,
            mlp_ratio=4, norm_layer=partial(torch.nn.LayerNorm, eps=1e-6), diffloss_d=6, diffloss_w=1024,
        ).eval()  # fmt: skip
        _randomize(mar, args.seed + 2)
        _no_attn_dropout(mar)
        msd = mar.state_dict()
        torch.save(
            {"model": msd, "model_ema": msd, "epoch": 3, "args": argparse.Namespace(model="mar_tiny_test")},
            work / "mar.pth",
        )
        with torch.no_grad():
            x = T(inp["mar_x"])
            ref["mar_enc0"] = mar.encoder_blocks[0](x).numpy()
            ref["mar_dec_last"] = mar.decoder_blocks[-1](x).numpy()
            ref["mar_z_proj"] = mar.z_proj_ln(mar.z_proj(T(inp["head_x16"]))).numpy()
            ref["mar_eps"] = mar.diffloss.net(T(inp["head_x16"]), t_, T(inp["head_c"])).numpy()
        print(f"[torch] MAR ({len(msd)} tensors) done ({time.time() - t0:.1f}s)")
    np.savez(work / "ref.npz", **ref)
    print(f"[torch] wrote {work / 'ref.npz'} ({time.time() - t0:.1f}s)")


def stage_manifest(args) -> None:
    torch, C, mods = _torch_setup(args)
    out_dir = ROOT / "uva_jax" / "convert" / "manifests"
    out_dir.mkdir(parents=True, exist_ok=True)
    commit = C.official_commit(args.repo)

    def dump(name: str, sd, source: str, note: str) -> None:
        keys = {k: {"shape": list(v.shape), "dtype": str(v.dtype).removeprefix("torch.")} for k, v in sd.items()}
        doc = {
            "source": source,
            "note": note,
            "generated_by": "benchmarks/official/parity.py --stage manifest",
            "torch": torch.__version__,
            "count": len(keys),
            "keys": keys,
        }
        (out_dir / f"{name}.json").write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {out_dir / (name + '.json')} ({len(keys)} keys)")

    cfg = C.load_cfg(args.repo)
    policy = C.build_policy(mods, cfg)
    dump(
        "uva_pusht_official",
        policy.state_dict(),
        f"ShuangLI59/unified_video_action@{commit}: UnifiedVideoActionPolicy(config/uva_pusht.yaml, "
        "predict_action=True).state_dict() = workspace state_dicts.ema_model",
        "PushT stage 2; the normalizer holds action, agent_pos and image entries",
    )
    if args.mar_src:
        sys.path.insert(0, os.path.abspath(args.mar_src))
        from models import mar as mar_mod  # noqa: E402
        from models import vae as mar_vae  # noqa: E402

        mar = mar_mod.mar_base(
            img_size=256, vae_stride=16, patch_size=1, vae_embed_dim=16, mask_ratio_min=0.7, label_drop_prob=0.1,
            class_num=1000, attn_dropout=0.1, proj_dropout=0.1, buffer_size=64, diffloss_d=6, diffloss_w=1024,
            num_sampling_steps="100", diffusion_batch_mul=4,
        )  # fmt: skip
        dump(
            "mar_base_official",
            mar.state_dict(),
            "LTH14/mar models/mar.py mar_base(diffloss_d=6, diffloss_w=1024, buffer_size=64, class_num=1000)"
            ".state_dict() = checkpoint-last.pth model_ema",
            "MAR-B as released (pretrained_models/mar/mar_base)",
        )
        vae = mar_vae.AutoencoderKL(embed_dim=16, ch_mult=(1, 1, 2, 2, 4))
        dump(
            "kl16_official",
            vae.state_dict(),
            "LTH14/mar models/vae.py AutoencoderKL(embed_dim=16, ch_mult=(1,1,2,2,4)).state_dict() = kl16.ckpt model",
            "the released file may also hold the LDM training loss (loss.*), which the converter drops",
        )


def stage_fixtures(args) -> None:
    import collections

    import torch

    out = ROOT / "tests" / "fixtures" / "convert"
    out.mkdir(parents=True, exist_ok=True)
    base = torch.arange(24, dtype=torch.float32).reshape(4, 6) / 4
    sd = collections.OrderedDict()
    sd["a.weight"] = base.clone()
    sd["a.bias"] = torch.tensor([1.5, -2.0])
    sd["half"] = torch.tensor([0.5, 1.0, -3.0], dtype=torch.float16)
    sd["bf16"] = torch.tensor([1.0, -2.5, 3.0], dtype=torch.bfloat16)
    sd["long"] = torch.tensor([[1, 2], [3, -4]], dtype=torch.int64)
    sd["flag"] = torch.tensor([True, False])
    sd["transposed"] = base.t()  # a non-contiguous view of the storage of "shared"
    sd["shared"] = base[1:3, 2:5]  # offset + strides into the same storage
    sd["scalar"] = torch.tensor(7.25)
    sd["empty"] = torch.zeros(0)
    sd["param"] = torch.nn.Parameter(torch.full((2, 2), 3.0))
    payload = {
        "cfg": argparse.Namespace(lr=1e-4, name="fixture"),
        "state_dicts": {"ema_model": sd, "optimizer": {"state": {0: {"exp_avg": torch.ones(3)}}}},
        "pickles": {"global_step": 5, "epoch": 1},
    }
    torch.save(payload, out / "torch_zip.pt")
    torch.save(payload, out / "torch_legacy.pt", _use_new_zipfile_serialization=False)
    print(f"wrote {out}/torch_zip.pt, torch_legacy.pt (torch {torch.__version__})")


# =============================================================================================
# jax side
# =============================================================================================
def stage_noise(args) -> None:
    import jax

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    # exactly the draws of UVA.sample_actions(params, obs, key): split(key) -> (k_h, k_a); the
    # posterior sample normal(k_h, (B, T, h, w, z)); _sample_rows: split(k_a) -> (k0, k1), initial
    # noise normal(k0, (B*A, act_dim)); p_sample_loop: k, sub = split(k) per step, normal(sub, x.shape)
    key = jax.random.key(args.seed)
    k_h, k_a = jax.random.split(key)
    post = jax.random.normal(k_h, (B_SAMPLE, 4, 16, 16, 16))
    k0, k = jax.random.split(k_a)
    init = jax.random.normal(k0, (B_SAMPLE * 16, 2))
    steps = []
    for _ in range(ACT_STEPS):
        k, sub = jax.random.split(k)
        steps.append(jax.random.normal(sub, (B_SAMPLE * 16, 2)))
    np.savez(work / "noise.npz", post=np.asarray(post), act_init=np.asarray(init), act_steps=np.stack(steps))
    print(f"[noise] wrote {work / 'noise.npz'}")


def _rel(ours, ref) -> dict[str, float]:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    if ours.shape != ref.shape:
        raise ValueError(f"shape {ours.shape} vs reference {ref.shape}")
    err = np.abs(ours - ref)
    scale = max(float(np.abs(ref).max()), 1e-30)
    return {
        "max_rel": float(err.max() / scale),
        "rms_rel": float(np.sqrt((err**2).mean()) / max(float(np.sqrt((ref**2).mean())), 1e-30)),
        "max_abs": float(err.max()),
        "ref_max_abs": scale,
    }


def stage_jax(args) -> dict:
    import jax
    import jax.numpy as jnp

    from uva_jax.cli.convert import convert_checkpoint
    from uva_jax.config import canonical_mode
    from uva_jax.configs_io import load_config, model_config
    from uva_jax.data.transforms import MinMaxNormalizer
    from uva_jax.models.modes import mode_spec
    from uva_jax.models.uva import UVA
    from uva_jax.utils.checkpoints import read_meta, restore_params

    work = Path(args.work)
    t0 = time.time()
    inp, ref = dict(np.load(work / "inputs.npz")), dict(np.load(work / "ref.npz"))
    conv_dir = work / "converted"
    if conv_dir.exists():
        import shutil

        shutil.rmtree(conv_dir)
    report = convert_checkpoint(
        "official", str(work / "official.ckpt"), str(conv_dir), config=args.config, reader="pickle"
    )
    print(f"[jax] converted ({report['n_copied']} arrays, dropped {len(report['dropped'])}) ({time.time() - t0:.1f}s)")
    model = UVA(model_config(load_config(args.config)))
    params = restore_params(conv_dir, target=model.abstract_params())
    meta = read_meta(conv_dir)
    res: dict[str, dict] = {}

    # VAE
    moments = jax.jit(lambda p, x: model._vae(p)[0].moments(x))
    mean, logvar = moments(params, jnp.asarray(inp["vae_x"].transpose(0, 2, 3, 1)))
    res["vae_mean"] = _rel(np.asarray(mean).transpose(0, 3, 1, 2), ref["vae_mean"])
    res["vae_logvar"] = _rel(np.asarray(logvar).transpose(0, 3, 1, 2), ref["vae_logvar"])
    dec = jax.jit(lambda p, z: model._vae(p)[0].decode(z))(params, jnp.asarray(inp["vae_z"].transpose(0, 2, 3, 1)))
    res["vae_decode"] = _rel(np.asarray(dec).transpose(0, 3, 1, 2), ref["vae_decode"])
    print(f"[jax] VAE done ({time.time() - t0:.1f}s)")

    # trunk, through the model's own mode tables (uva_jax mode names)
    hist, fut = jnp.asarray(inp["tok_c"]), jnp.asarray(inp["tok_x"])
    mask_s = jnp.asarray(inp["mask_s"] > 0.5)
    acts = jnp.asarray(inp["nact"])

    def trunk(p, h, f, m, a, mode):
        spec = mode_spec(canonical_mode(mode))
        ti, _, _ = model._mode_inputs({"actions": a}, h, f, m, None, None, spec, None)
        return model._net(p).trunk(ti)

    trunk_j = jax.jit(trunk, static_argnames="mode")
    for mode in MODES:
        res[f"trunk Z [{canonical_mode(mode)}]"] = _rel(
            trunk_j(params, hist, fut, mask_s, acts, mode=mode), ref[f"z_{mode}"]
        )
    print(f"[jax] trunk done ({time.time() - t0:.1f}s)")

    # aggregation (on the official Z) and head outputs (eps + variance channels)
    net = model._net(params)
    cond = jax.jit(lambda p, z: model._net(p).action_head.agg(z))(params, jnp.asarray(ref["z_full_dynamic_model"]))
    res["action-head aggregation"] = _rel(cond, ref["agg_cond"])
    t_, c_ = jnp.asarray(inp["head_t"].astype(np.int32)), jnp.asarray(inp["head_c"])
    res["video head out (eps, v)"] = _rel(net.video_head(jnp.asarray(inp["head_x16"]), t_, c_), ref["eps_video"])
    res["action head out (eps, v)"] = _rel(net.action_head.net(jnp.asarray(inp["head_x2"]), t_, c_), ref["eps_action"])

    # full action sample with identical noise
    idx = np.arange(0, N_OBS, N_OBS // 4) + 3  # official select_frames(eval=True): {3, 7, 11, 15}
    obs = {"history_frames": jnp.asarray(inp["obs_image"][:, idx].transpose(0, 1, 3, 4, 2))}
    key = jax.random.key(args.seed)
    k_h, _ = jax.random.split(key)
    lat = jax.jit(lambda p, o, k: model._history_tokens(p, o, k))(params, obs, k_h)  # (B, T, S, C)
    lat_nchw = np.asarray(model.unpatchify(lat)).transpose(0, 1, 4, 2, 3)
    res["sample: posterior latents"] = _rel(lat_nchw, ref["sample_latents"])
    nact = jax.jit(lambda p, o, k: model.sample_actions(p, o, k))(params, obs, key)
    res["sample: normalised actions"] = _rel(nact, ref["sample_naction"])
    inside = np.abs(ref["sample_naction"]) < 0.999  # random heads push some actions onto the x0 clip at +-1
    res[f"  of which unclipped ({int(inside.sum())}/{inside.size})"] = _rel(
        np.asarray(nact)[inside], ref["sample_naction"][inside]
    )
    norm = MinMaxNormalizer.from_dict(meta["normalizers"]["action"])
    res["sample: action_pred (env units)"] = _rel(norm.unnormalize(np.asarray(nact)), ref["sample_action_pred"])
    print(f"[jax] sample done ({time.time() - t0:.1f}s)")

    # KL-16 conversion (uva-convert vae) must give the same VAE params
    vdir = work / "converted_vae"
    if vdir.exists():
        import shutil

        shutil.rmtree(vdir)
    convert_checkpoint("vae", str(work / "kl16.ckpt"), str(vdir), config=args.config, reader="pickle", file_hash=False)
    vp = restore_params(vdir)
    same = jax.tree.all(jax.tree.map(lambda a, b_: bool(np.array_equal(a, b_)), _strkeys(params["vae"]), vp))
    res["kl16: params == official vae_model"] = {"max_rel": 0.0 if same else float("inf")}

    # MAR conversion: copied blocks / head reproduce the MAR modules
    if (work / "mar.pth").exists():
        mdir = work / "converted_mar"
        if mdir.exists():
            import shutil

            shutil.rmtree(mdir)
        mrep = convert_checkpoint(
            "mar", str(work / "mar.pth"), str(mdir), config=args.config, reader="pickle", file_hash=False
        )
        mp = restore_params(mdir)
        full = jax.tree.map(np.asarray, params)
        merged = _merge(_strkeys(full), mp)
        mnet = model._net(_intkeys(merged, params))
        x = jnp.asarray(inp["mar_x"])
        res["mar: encoder block 0"] = _rel(mnet.trunk.encoder_blocks[0](x), ref["mar_enc0"])
        res[f"mar: decoder block {MAR_TINY_DEPTH - 1}"] = _rel(
            mnet.trunk.decoder_blocks[MAR_TINY_DEPTH - 1](x), ref["mar_dec_last"]
        )
        res["mar: z_proj + z_proj_ln"] = _rel(
            mnet.trunk.z_proj_ln(mnet.trunk.z_proj(jnp.asarray(inp["head_x16"]))), ref["mar_z_proj"]
        )
        res["mar: diffloss.net -> video_head"] = _rel(
            mnet.video_head(jnp.asarray(inp["head_x16"]), t_, c_), ref["mar_eps"]
        )
        res["mar: copied / kept-initialised"] = {"copied": mrep["n_copied"], "kept": len(mrep["kept_initialised"])}

    ok = all(v.get("max_rel", 0.0) <= TOL for v in res.values())
    out = {
        "tolerance_max_rel": TOL,
        "pass": ok,
        "results": res,
        "dropped": report["dropped"],
        "noise_calls_official": int(ref["noise_calls"]),
        "device": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "seconds": time.time() - t0,
    }
    (work / "parity.json").write_text(json.dumps(out, indent=1))
    print(f"\n{'quantity':<40}{'max rel':>12}{'rms rel':>12}{'max |ref|':>12}")
    for k, v in res.items():
        if "max_rel" in v and "rms_rel" in v:
            print(f"{k:<40}{v['max_rel']:>12.2e}{v['rms_rel']:>12.2e}{v['ref_max_abs']:>12.3g}")
        else:
            print(f"{k:<40}{json.dumps(v)}")
    print(f"\nparity {'PASSED' if ok else 'FAILED'} (max rel <= {TOL}); wrote {work / 'parity.json'}")
    return out


def _strkeys(tree):
    if isinstance(tree, dict):
        return {str(k): _strkeys(v) for k, v in tree.items()}
    return np.asarray(tree)


def _merge(base, over):
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(base[k], v) if isinstance(v, dict) else np.asarray(v)
    return out


def _intkeys(tree, like):
    """String-keyed tree -> the key types of ``like`` (nnx lists use int keys)."""
    if isinstance(like, dict):
        return {k: _intkeys(tree[str(k)], v) for k, v in like.items()}
    return tree


# =============================================================================================
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stage", required=True, choices=["noise", "torch", "jax", "all", "manifest", "fixtures"])
    p.add_argument("--work", default="/tmp/uva_parity")
    p.add_argument("--repo", default=str(ROOT / ".official" / "unified_video_action"))
    p.add_argument("--mar-src", default=None, help="a LTH14/mar source tree (models/, diffusion/)")
    p.add_argument("--config", default=str(ROOT / "configs" / "uva_pusht.py") + ":paper")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--torch-python", default=sys.executable)
    p.add_argument("--jax-python", default=sys.executable)
    args = p.parse_args(argv)
    if args.stage == "all":
        common = ["--work", args.work, "--repo", args.repo, "--config", args.config, "--seed", str(args.seed)]
        common += ["--threads", str(args.threads)] + (["--mar-src", args.mar_src] if args.mar_src else [])
        me = [str(Path(__file__).resolve())]
        for py, stage in ((args.jax_python, "noise"), (args.torch_python, "torch"), (args.jax_python, "jax")):
            r = subprocess.run([py] + me + ["--stage", stage] + common, cwd=ROOT)
            if r.returncode:
                return r.returncode
        return 0
    if args.stage in ("noise", "jax"):
        sys.path.insert(0, str(ROOT))
    stages = {"noise": stage_noise, "torch": stage_torch, "manifest": stage_manifest, "fixtures": stage_fixtures}
    if args.stage == "jax":
        return 0 if stage_jax(args)["pass"] else 1
    stages[args.stage](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
