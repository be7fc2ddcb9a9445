"""Test setup: CPU only, 8 simulated devices, fast (unoptimised) XLA compiles.

Must run before JAX initialises its backend, hence at conftest import time.
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    _flags += " --xla_force_host_platform_device_count=8"
if "xla_backend_optimization_level" not in _flags:
    _flags += " --xla_backend_optimization_level=0"  # halves CPU compile time of the tiny models
os.environ["XLA_FLAGS"] = _flags.strip()
# persistent XLA cache shared by the test workers and the subprocesses they start (resume tests)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", "/tmp/uva_jax_test_xla_cache")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


def load_script(rel: str):
    """A repo script that is not in a package (``launch/``, ``docs/``, ``benchmarks/``) as a module."""
    import importlib.util

    path = ROOT / rel
    spec = importlib.util.spec_from_file_location(path.stem, path)
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


def tiny_model_config(**overrides):
    from uva_jax.configs_io import apply_override, load_config, model_config

    cfg = load_config(str(ROOT / "configs/uva_pusht.py:tiny"))
    for k, v in overrides.items():
        apply_override(cfg, f"model.{k}={v}")
    return model_config(cfg)


def make_batch(cfg, key, batch: int = 2, frames: bool = True):
    """A random batch in the model's input format (frames in [0, 1], normalised actions)."""
    ks = jax.random.split(key, 6)
    h = cfg.image_size
    out = {"actions": jax.random.uniform(ks[0], (batch, cfg.n_actions, cfg.act_dim), minval=-1, maxval=1)}
    if frames:
        out["history_frames"] = jax.random.uniform(ks[1], (batch, cfg.n_history, h, h, 3))
        out["future_frames"] = jax.random.uniform(ks[2], (batch, cfg.n_future, h, h, 3))
    else:
        g, z = cfg.vae.latent_size, cfg.vae.z_channels
        lv = -4.0 * jax.numpy.ones((batch, cfg.n_history, g, g, z))
        out["history_moments"] = jax.numpy.concatenate(
            [jax.random.normal(ks[1], (batch, cfg.n_history, g, g, z)) * 4, lv], -1
        )
        lv = -4.0 * jax.numpy.ones((batch, cfg.n_future, g, g, z))
        out["future_moments"] = jax.numpy.concatenate(
            [jax.random.normal(ks[2], (batch, cfg.n_future, g, g, z)) * 4, lv], -1
        )
    if cfg.text_dim:
        out["text"] = jax.random.normal(ks[3], (batch, cfg.text_dim))
    if cfg.proprio_dim:
        out["proprio"] = jax.random.normal(ks[4], (batch, cfg.proprio_steps, cfg.proprio_dim))
    if cfg.proprio_pred_dim:
        out["proprio_target"] = jax.random.uniform(
            ks[5], (batch, cfg.n_actions, cfg.proprio_pred_dim), minval=-1, maxval=1
        )
    return out


def perturb_heads(params, key, scale: float = 0.1):
    """Randomise the zero-initialised adaLN / output layers of the diffusion heads, so that head
    outputs depend on their conditioning (at the official init they ignore it)."""
    import jax.numpy as jnp

    def visit(tree, key):
        for name, sub in tree.items():
            key, k = jax.random.split(key)
            if name in ("adaLN_modulation", "linear") and isinstance(sub, dict) and "kernel" in sub:
                sub["kernel"] = jax.random.normal(k, sub["kernel"].shape, jnp.float32) * scale
            elif isinstance(sub, dict):
                visit(sub, k)

    out = jax.tree_util.tree_map(lambda x: x, params)
    for head in ("video_head", "action_head", "proprio_head"):
        if head in out:
            key, k = jax.random.split(key)
            visit(out[head], k)
    return out


@pytest.fixture
def export_for_cuda(monkeypatch):
    """``jax.export`` for the cuda platform on this CPU with our Pallas kernels compiled (not interpreted);
    the lowering asks for the local GPU's compute capability, so pretend an H100 (9.0)."""
    try:  # a private hook: if a jax release moves it, skip with the reason rather than fail
        from jax._src.pallas.triton import pallas_call_registration as reg

        monkeypatch.setattr(reg.gpu_info_lib, "get_gpu_info", lambda *a, **k: type("G", (), {"compute_capability": 90}))
    except (ImportError, AttributeError) as e:
        pytest.skip(f"jax {jax.__version__} has no Pallas-Triton compute-capability hook to fake an H100 ({e})")
    from uva_jax.models import pallas_launch

    monkeypatch.setattr(pallas_launch, "interpret", lambda: False)
    ok = [jax.export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
    return lambda fn, *args: jax.export.export(jax.jit(fn), platforms=["cuda"], disabled_checks=ok)(*args)
