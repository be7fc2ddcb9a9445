"""Model selection by ``model.name``: a config mapping -> frozen config -> model object.

``"uva"`` (the default when the mapping has no ``name``, e.g. every UVA checkpoint's meta) builds
:class:`uva_jax.models.uva.UVA` from a :class:`uva_jax.config.UVAConfig`; ``"dp_cnn"`` builds the
Diffusion Policy CNN baseline :class:`uva_jax.models.dp_cnn.DiffusionPolicyCNN` from a
:class:`uva_jax.models.dp_cnn.DPConfig`. Both models share the contract the trainer, checkpoints,
serving and evaluation use (``init`` / ``abstract_params`` / ``compute_loss`` / ``sample_actions`` /
``config``). Imports are lazy so that config handling stays light.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

MODEL_NAMES = ("uva", "dp_cnn")
DEFAULT_MODEL = "uva"


def model_name(d: Mapping[str, Any]) -> str:
    name = str(d.get("name", DEFAULT_MODEL))
    if name not in MODEL_NAMES:
        raise ValueError(f"model.name: unknown model {name!r} (expected one of {MODEL_NAMES})")
    return name


def config_from_dict(d: Mapping[str, Any]) -> Any:
    """The frozen model config of a plain mapping (``ConfigDict.to_dict()`` or checkpoint meta)."""
    d = dict(d.to_dict() if hasattr(d, "to_dict") else d)
    name = model_name(d)
    if name == "dp_cnn":
        from uva_jax.models.dp_cnn import dp_config_from_dict

        return dp_config_from_dict(d)
    from uva_jax.config import uva_config_from_dict

    return uva_config_from_dict({k: v for k, v in d.items() if k != "name"})


def build_model(config: Any) -> Any:
    """The model object of a frozen config (or of a mapping, via :func:`config_from_dict`)."""
    if isinstance(config, Mapping):
        config = config_from_dict(config)
    if getattr(config, "name", DEFAULT_MODEL) == "dp_cnn":
        from uva_jax.models.dp_cnn import DiffusionPolicyCNN

        return DiffusionPolicyCNN(config)
    from uva_jax.models.uva import UVA

    return UVA(config)
