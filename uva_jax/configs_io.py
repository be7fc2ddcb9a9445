"""Loading ml_collections config files (``path/to/file.py:arg``) with dotted overrides.

This is the only place that touches ``ConfigDict``: :func:`model_config` converts to the frozen
:class:`uva_jax.config.UVAConfig` that library code uses.
"""

from __future__ import annotations

import ast
import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import ml_collections as mlc

from uva_jax.config import UVAConfig


def load_config(spec: str, overrides: Sequence[str] = ()) -> mlc.ConfigDict:
    """``"configs/uva_pusht.py:tiny"`` -> ConfigDict, then apply ``a.b=value`` overrides."""
    path, _, arg = spec.partition(":")
    file = Path(path)
    if not file.is_file():
        raise FileNotFoundError(f"config file {path!r} not found (spec {spec!r})")
    root = str(file.resolve().parent.parent)
    if root not in sys.path:
        sys.path.insert(0, root)
    mod_name = f"_uva_config_{file.stem}"
    spec_ = importlib.util.spec_from_file_location(mod_name, file)
    assert spec_ is not None and spec_.loader is not None
    module = importlib.util.module_from_spec(spec_)
    spec_.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise AttributeError(f"config file {path!r} has no get_config(arg)")
    cfg = module.get_config(arg or None)
    for ov in overrides:
        apply_override(cfg, ov)
    return cfg


def _parse_value(text: str, current: object) -> object:
    if isinstance(current, bool):
        low = text.lower()
        if low in ("true", "1", "yes"):
            return True
        if low in ("false", "0", "no"):
            return False
        raise ValueError(f"expected a bool, got {text!r}")
    if isinstance(current, str):
        return text
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        value = text
    if value is None:  # "None" resets any field (e.g. data.action_norm_dims=None: all dims)
        return None
    if isinstance(current, float) and isinstance(value, int):
        value = float(value)
    if isinstance(current, tuple) and isinstance(value, list):
        value = tuple(value)
    if isinstance(current, tuple) and not isinstance(value, tuple):
        value = (value,)
    return value


def apply_override(cfg: mlc.ConfigDict, override: str) -> None:
    """Apply ``"model.trunk.width=384"`` (a leading ``--config.`` is accepted too)."""
    text = override.removeprefix("--").removeprefix("config.")
    if "=" not in text:
        raise ValueError(f"override {override!r} must look like key.path=value")
    dotted, _, raw = text.partition("=")
    node = cfg
    keys = dotted.split(".")
    for k in keys[:-1]:
        if k not in node:
            raise KeyError(f"override {override!r}: no field {k!r} (have {sorted(node.keys())})")
        node = node[k]
    last = keys[-1]
    if last not in node:
        raise KeyError(f"override {override!r}: no field {last!r} (have {sorted(node.keys())})")
    current = node[last]
    try:
        node[last] = _parse_value(raw, current)
    except (TypeError, ValueError) as e:
        raise ValueError(f"override {override!r}: {e}") from e


def model_config(cfg: mlc.ConfigDict) -> UVAConfig | Any:
    """The frozen model dataclass of a loaded experiment config (``cfg.model``): a
    :class:`UVAConfig`, or the config of the model that ``model.name`` selects
    (:mod:`uva_jax.models.registry`, e.g. ``"dp_cnn"`` -> ``DPConfig``)."""
    if "model" not in cfg:
        raise KeyError("config has no 'model' section")
    from uva_jax.models.registry import config_from_dict  # lazy: the registry imports no model code eagerly

    return config_from_dict(cfg.model.to_dict())
