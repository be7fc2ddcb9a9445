"""Converting official PyTorch checkpoints (UVA workspace, MAR, KL-16 VAE) to uva_jax params.

* :mod:`uva_jax.convert.torch_io` -- reading ``torch.save`` files as numpy, with or without torch;
* :mod:`uva_jax.convert.official` -- the key mapping and tensor transforms (torch-free);
* ``uva-convert`` (:mod:`uva_jax.cli.convert`) -- writes a checkpoint directory that
  ``restore_params`` / ``train.init_from`` / ``train.vae_checkpoint`` read;
* ``manifests/*.json`` -- the official keys, shapes and dtypes, generated from the official modules
  (``benchmarks/official/parity.py --stage manifest``).
"""

from __future__ import annotations

import json
from pathlib import Path

MANIFEST_DIR = Path(__file__).resolve().parent / "manifests"


def load_manifest(name: str) -> dict:
    """``manifests/<name>.json``: ``{"keys": {key: {"shape": [...], "dtype": ...}}, ...}``."""
    return json.loads((MANIFEST_DIR / f"{name}.json").read_text())


def manifest_shapes(name: str) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v["shape"]) for k, v in load_manifest(name)["keys"].items()}
