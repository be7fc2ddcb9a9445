"""Shared glue for the official-UVA benchmarks (train_step.py, policy_latency.py).

Builds the official PyTorch `UnifiedVideoActionPolicy` for PushT straight from the official yaml files
(config/model/uva.yaml + config/task/pusht.yaml, read with PyYAML, `${...}` resolved like OmegaConf), with
random weights, and without importing the official workspace / dataset / env modules. The official code is
fetched by fetch_official.sh into an ignored folder and imported from there; nothing of it is copied here.

What is patched, and why it does not change the measured compute:
- `zarr` (only used in type hints and one `isinstance` in model/common/normalizer.py) is replaced by an empty
  module if it is not installed.
- `transformers` / `scipy` are stubbed only if missing (CLIP is never loaded: language_emb_model=None for
  PushT; scipy.stats.truncnorm only draws the per-batch mask ratio, which changes which tokens count in the
  video loss, not the amount of work: UVA's encoder keeps all tokens).
- on CPU only, `torch.Tensor.cuda` becomes a no-op (the samplers hard-code `.cuda()`).
- pretrained-weight paths are set to None (random init; the official constructor skips missing files anyway).
- the `--tiny` config (CPU smoke tests only) registers a smaller MAR factory and a ch=32 VAE.
"""

from __future__ import annotations

import copy
import importlib
import json
import os
import random
import re
import statistics
import sys
import time
import types
from functools import partial

import numpy as np
import torch

OFFICIAL_MODES = ["video_model", "dynamic_model", "policy_model", "inverse_model", "full_dynamic_model"]
STUBBED: list[str] = []


# ----------------------------------------------------------------------------------------------- imports
def _stub_zarr() -> None:
    try:
        import zarr  # noqa: F401
    except ImportError:
        m = types.ModuleType("zarr")

        class Array:  # only used in isinstance checks and type hints
            pass

        m.Array = Array
        sys.modules["zarr"] = m
        STUBBED.append("zarr")


def _stub_transformers() -> None:
    try:
        import transformers  # noqa: F401
    except ImportError:
        m = types.ModuleType("transformers")

        class _Missing:
            def __init__(self, *a, **k):
                raise ImportError("transformers is not installed (only needed for language-conditioned tasks)")

            from_pretrained = classmethod(lambda cls, *a, **k: cls())

        for name in ("T5Tokenizer", "T5EncoderModel", "AutoTokenizer", "CLIPModel"):
            setattr(m, name, _Missing)
        sys.modules["transformers"] = m
        STUBBED.append("transformers")


def _stub_scipy() -> None:
    try:
        import scipy.stats  # noqa: F401
    except ImportError:
        scipy_m = types.ModuleType("scipy")
        stats_m = types.ModuleType("scipy.stats")

        class truncnorm:  # noqa: N801  (same API subset as scipy.stats.truncnorm: rvs)
            def __init__(self, a, b, loc=0.0, scale=1.0):
                self.lo, self.hi, self.loc, self.scale = a * scale + loc, b * scale + loc, loc, scale

            def rvs(self, size=1):
                out = []
                while len(out) < size:
                    v = np.random.normal(self.loc, self.scale)
                    if self.lo <= v <= self.hi:
                        out.append(v)
                return np.array(out)

        stats_m.truncnorm = truncnorm
        scipy_m.stats = stats_m
        sys.modules["scipy"] = scipy_m
        sys.modules["scipy.stats"] = stats_m
        STUBBED.append("scipy")


def setup_official(repo: str, device: str) -> dict:
    """Put the official repo on sys.path, add the stubs, import the policy module. Returns the modules."""
    repo = os.path.abspath(repo)
    if not os.path.isdir(os.path.join(repo, "unified_video_action", "policy")):
        raise SystemExit(f"{repo} does not hold the official code: run benchmarks/official/fetch_official.sh")
    sys.path.insert(0, repo)
    _stub_zarr()
    _stub_transformers()
    _stub_scipy()
    if device == "cpu":
        torch.Tensor.cuda = lambda self, *a, **k: self  # samplers hard-code .cuda()
    mods = {
        "policy": importlib.import_module("unified_video_action.policy.unified_video_action_policy"),
        "mar": importlib.import_module("unified_video_action.model.autoregressive.mar_con_unified"),
        "vaekl": importlib.import_module("unified_video_action.vae.vaekl"),
        "data_utils": importlib.import_module("unified_video_action.utils.data_utils"),
        "normalizer": importlib.import_module("unified_video_action.model.common.normalizer"),
        "normalize_util": importlib.import_module("unified_video_action.common.normalize_util"),
        "ema": importlib.import_module("unified_video_action.model.autoregressive.ema_model"),
        "diffusion": importlib.import_module("unified_video_action.model.autoregressive.diffusion"),
    }
    return mods


# ----------------------------------------------------------------------------------------------- config
class AttrDict(dict):
    """dict with attribute access, like the DictConfig that hydra.utils.instantiate passes."""

    def __getattr__(self, k):
        try:
            return self[k]
        except KeyError as e:
            raise AttributeError(k) from e

    def __setattr__(self, k, v):
        self[k] = v

    def __deepcopy__(self, memo):
        return AttrDict({k: copy.deepcopy(v, memo) for k, v in self.items()})


def _to_attr(x):
    if isinstance(x, dict):
        return AttrDict({k: _to_attr(v) for k, v in x.items()})
    if isinstance(x, list):
        return [_to_attr(v) for v in x]
    return x


_INTERP = re.compile(r"\$\{([^}]+)\}")


def _resolve(node, root):
    if isinstance(node, dict):
        return {k: _resolve(v, root) for k, v in node.items()}
    if isinstance(node, list):
        return [_resolve(v, root) for v in node]
    if isinstance(node, str):
        m = _INTERP.fullmatch(node)
        if m:
            val = root
            for part in m.group(1).split("."):
                val = val[part]
            return _resolve(copy.deepcopy(val), root)
        if _INTERP.search(node):
            raise ValueError(f"unsupported interpolation {node!r}")
    return node


def load_cfg(repo: str, task: str = "pusht") -> AttrDict:
    """Compose config/uva_<task>.yaml with its defaults (task/<task>.yaml, model/uva.yaml) as hydra does."""
    import yaml

    base = os.path.join(os.path.abspath(repo), "unified_video_action", "config")

    def rd(p):
        with open(os.path.join(base, p)) as f:
            return yaml.safe_load(f)

    top = rd(f"uva_{task}.yaml")
    top.pop("defaults", None)
    cfg = dict(top)
    cfg["task"] = rd(f"task/{task}.yaml")
    cfg["model"] = rd("model/uva.yaml")
    return _to_attr(_resolve(cfg, cfg))


# ----------------------------------------------------------------------------------------------- policy
TINY = dict(width=64, depth=1, heads=4, head_w=64, head_d=1, vae_ch=32)


def build_policy(mods, cfg: AttrDict, tiny: bool = False, act_steps: str | None = None):
    """Instantiate the stage-2 PushT policy exactly as TrainUnifiedVideoActionWorkspace does (random weights)."""
    pcfg = copy.deepcopy(cfg.model.policy)
    pcfg.pop("_target_")
    pcfg.vae_model_params.autoencoder_path = None  # random VAE (checkpoint cannot be downloaded)
    pcfg.autoregressive_model_params.pretrained_model_path = None  # random MAR init
    pcfg.action_model_params.predict_action = True  # stage 2: the policy that predicts actions
    if act_steps is not None:
        pcfg.autoregressive_model_params.act_diff_testing_steps = str(act_steps)
    if tiny:
        mar = mods["mar"]
        t = TINY
        mar.mar_bench_tiny = partial(
            mar.MAR,
            encoder_embed_dim=t["width"],
            encoder_depth=t["depth"],
            encoder_num_heads=t["heads"],
            decoder_embed_dim=t["width"],
            decoder_depth=t["depth"],
            decoder_num_heads=t["heads"],
            mlp_ratio=4,
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
        )
        ar = pcfg.autoregressive_model_params
        ar.model_size = "mar_bench_tiny"
        ar.diffloss_w = ar.diffloss_act_w = t["head_w"]
        ar.diffloss_d = ar.diffloss_act_d = t["head_d"]
    policy = mods["policy"].UnifiedVideoActionPolicy(
        **pcfg,
        task_name=cfg.task.name,
        task_modes=cfg.task.task_modes,
        normalizer_type=cfg.task.dataset.normalizer_type,
        language_emb_model=cfg.task.dataset.language_emb_model,
    )
    if tiny:  # smaller VAE (the official AutoencoderKL has no `ch` argument; Encoder/Decoder do)
        vk, dd = mods["vaekl"], pcfg.vae_model_params.ddconfig
        policy.vae_model.encoder = vk.Encoder(ch=TINY["vae_ch"], ch_mult=dd.ch_mult, z_channels=dd.vae_embed_dim)
        policy.vae_model.decoder = vk.Decoder(ch=TINY["vae_ch"], ch_mult=dd.ch_mult, z_channels=dd.vae_embed_dim)
        policy.vae_model.requires_grad_(False)
        policy.vae_model.eval()
    policy.set_normalizer(make_normalizer(mods))
    return policy


def make_normalizer(mods):
    """Like PushTImageDataset.get_normalizer (limits mode), fitted on random PushT-range data."""
    g = torch.Generator().manual_seed(0)
    data = {"action": torch.rand(4096, 2, generator=g) * 512, "agent_pos": torch.rand(4096, 2, generator=g) * 512}
    n = mods["normalizer"].LinearNormalizer()
    n.fit(data=data, last_n_dims=1, mode="limits")
    n["image"] = mods["normalize_util"].get_image_range_normalizer()
    return n


def set_action_steps(mods, policy, steps: int) -> None:
    """Same object DiffActLoss.__init__ builds from act_diff_testing_steps (create_diffusion(str(steps), cosine))."""
    policy.model.diffactloss.gen_diffusion = mods["diffusion"].create_diffusion(
        timestep_respacing=str(steps), noise_schedule="cosine"
    )


def param_counts(policy) -> dict:
    m = policy.model
    groups = {
        "trainable (policy.model)": sum(p.numel() for p in m.parameters() if p.requires_grad),
        "encoder_blocks": sum(p.numel() for p in m.encoder_blocks.parameters()),
        "decoder_blocks": sum(p.numel() for p in m.decoder_blocks.parameters()),
        "video head (diffloss)": sum(p.numel() for p in m.diffloss.parameters()),
        "action head (diffactloss)": sum(p.numel() for p in m.diffactloss.parameters()),
        "vae (frozen)": sum(p.numel() for p in policy.vae_model.parameters()),
    }
    groups["total policy params"] = sum(p.numel() for p in policy.parameters())
    return groups


def seed_all(seed: int = 42) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


# ----------------------------------------------------------------------------------------------- timing
class Clock:
    """Marks on the device stream (CUDA events, no host sync) or host time on CPU."""

    def __init__(self, device: str):
        self.cuda = device.startswith("cuda")

    def mark(self):
        if self.cuda:
            e = torch.cuda.Event(enable_timing=True)
            e.record()
            return e
        return time.perf_counter()

    def ms(self, a, b) -> float:
        if self.cuda:
            return a.elapsed_time(b)
        return (b - a) * 1e3

    def sync(self):
        if self.cuda:
            torch.cuda.synchronize()


class Phases:
    """Accumulates per-call device time of wrapped functions (e.g. the VAE encode) without adding syncs."""

    def __init__(self, clock: Clock):
        self.clock, self.pending, self.acc = clock, [], {}

    def wrap(self, owner, attr: str, name: str):
        fn = getattr(owner, attr)

        def wrapped(*a, **k):
            s = self.clock.mark()
            out = fn(*a, **k)
            self.pending.append((name, s, self.clock.mark()))
            return out

        setattr(owner, attr, wrapped)
        return fn

    def collect(self) -> dict:
        """Call after a sync; returns {name: ms} summed over the calls since the last collect."""
        out = {}
        for name, s, e in self.pending:
            out[name] = out.get(name, 0.0) + self.clock.ms(s, e)
        self.pending = []
        return out


def stats(xs: list[float]) -> dict:
    xs = sorted(xs)
    if not xs:
        return {}
    p90 = xs[min(len(xs) - 1, int(np.ceil(0.9 * len(xs))) - 1)]
    return {
        "n": len(xs),
        "median": statistics.median(xs),
        "p90": p90,
        "mean": statistics.fmean(xs),
        "min": xs[0],
        "max": xs[-1],
    }


def env_info(device: str) -> dict:
    import timm

    info = {
        "torch": torch.__version__,
        "timm": timm.__version__,
        "device": torch.cuda.get_device_name() if device.startswith("cuda") else "cpu",
        "cpu_threads": torch.get_num_threads(),
        "stubbed_modules": list(STUBBED),
    }
    try:  # timm 0.9.7's fused path passes attn_drop.p to SDPA even in eval mode
        from timm.layers import use_fused_attn

        info["timm_fused_attn"] = use_fused_attn()
    except ImportError:
        pass
    if device.startswith("cuda"):
        info["cuda"] = torch.version.cuda
        info["tf32_matmul"] = torch.backends.cuda.matmul.allow_tf32
        info["tf32_cudnn"] = torch.backends.cudnn.allow_tf32
    return info


def official_commit(repo: str) -> str | None:
    p = os.path.join(repo, "OFFICIAL_COMMIT")
    return open(p).read().strip() if os.path.exists(p) else None


def write_json(path: str | None, payload: dict) -> None:
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            json.dump(payload, f, indent=2)
        print(f"wrote {path}")


def print_table(rows: list[tuple], header: tuple) -> None:
    cols = list(zip(header, *rows, strict=False))
    w = [max(len(str(c)) for c in col) for col in cols]
    line = lambda r: "  ".join(str(c).rjust(w[i]) if i else str(c).ljust(w[i]) for i, c in enumerate(r))
    print(line(header))
    print("  ".join("-" * x for x in w))
    for r in rows:
        print(line(r))
