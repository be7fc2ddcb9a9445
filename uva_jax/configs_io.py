"""Loading ml_collections config files (``path/to/file.py:arg``) with dotted overrides.

This is the only place that touches ``ConfigDict``: :func:`model_config` converts to the frozen
:class:`uva_jax.config.UVAConfig` that library code uses.

A spec names a file as written (relative to the current directory, or absolute: a user's own
config) or, when no such file exists, one of the project's configs by name from any directory:
``configs/uva_pusht.py:tiny``, ``uva_pusht.py:tiny`` and ``uva_pusht:tiny`` are the same file.
The path fields of a loaded config (:data:`PATH_FIELDS`, ``data.sources``) are made absolute.
"""

from __future__ import annotations

import ast
import difflib
import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import ml_collections as mlc

from uva_jax.config import UVAConfig
from uva_jax.utils.paths import absolute

# config fields that hold a path (relative ones are made absolute when the config is loaded)
PATH_FIELDS = (
    "data.path",
    "data.latent_cache",
    "data.val_latent_cache",
    "data.text_features",
    "train.init_from",
    "train.vae_checkpoint",
)


class ConfigError(KeyError):
    """A config spec or override names no file / field (the message says which, with suggestions)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


def project_configs_dir() -> Path:
    """The project's ``configs/`` (next to the ``uva_jax`` package: the source tree of an editable
    install, or site-packages, where the wheel installs it)."""
    return Path(__file__).resolve().parent.parent / "configs"


def available_configs() -> list[str]:
    """The names of the project's config files (``uva_pusht.py``, ...)."""
    d = project_configs_dir()
    skip = {"__init__.py", "common.py"}
    return sorted(f.name for f in d.glob("*.py") if f.name not in skip) if d.is_dir() else []


def find_config_file(path: str) -> Path:
    """The file of a spec's path part: as written if it exists, else the project's config of that
    name (``[configs/]NAME[.py]``). Raises FileNotFoundError naming what exists."""
    file = Path(path).expanduser()
    if file.is_file():
        return file.resolve()
    parts = Path(path).parts
    if len(parts) == 1 or (len(parts) == 2 and parts[0] == "configs"):
        name = parts[-1] if parts[-1].endswith(".py") else parts[-1] + ".py"
        candidate = project_configs_dir() / name
        if candidate.is_file():
            return candidate
    have = available_configs()
    near = difflib.get_close_matches(Path(path).name, have, n=1)
    hint = f"; did you mean configs/{near[0]}?" if near else ""
    raise FileNotFoundError(
        f"config file {path!r} not found (not in {Path.cwd()}, nor among the project's configs: "
        f"{', '.join(have) or 'none'}){hint}"
    )


def _importable_configs_package() -> None:
    """Configs import ``configs.common``: make the project's package importable from anywhere."""
    root = str(project_configs_dir().parent)
    if importlib.util.find_spec("configs") is None and root not in sys.path:
        sys.path.append(root)


def load_config(spec: str, overrides: Sequence[str] = ()) -> mlc.ConfigDict:
    """``"configs/uva_pusht.py:tiny"`` -> ConfigDict, then apply ``a.b=value`` overrides; relative
    paths in its path fields become absolute (against the current directory)."""
    path, _, arg = spec.partition(":")
    try:
        file = find_config_file(path)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{e} (spec {spec!r})") from None
    root = str(file.parent.parent)
    if root not in sys.path:
        sys.path.insert(0, root)
    _importable_configs_package()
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
    return resolve_paths(cfg)


def resolve_paths(cfg: mlc.ConfigDict) -> mlc.ConfigDict:
    """Make the config's path fields (:data:`PATH_FIELDS` and ``data.sources`` entries: path and
    optional latent cache) absolute, in place; returns ``cfg``. Unset (``""``) fields and URLs stay."""
    for dotted in PATH_FIELDS:
        node: Any = cfg
        *parents, last = dotted.split(".")
        for k in parents:
            node = node.get(k) if isinstance(node, mlc.ConfigDict) else None
            if node is None:
                break
        if isinstance(node, mlc.ConfigDict) and isinstance(node.get(last), str):
            node[last] = absolute(node[last])
    data = cfg.get("data")
    if isinstance(data, mlc.ConfigDict) and data.get("sources"):
        srcs = []
        for s in data.sources:
            s = list(s)
            s[0] = absolute(str(s[0]))
            if len(s) > 2 and s[2]:
                s[2] = absolute(str(s[2]))
            srcs.append(tuple(s))
        data.sources = tuple(srcs)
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
    for i, k in enumerate(keys):
        if not isinstance(node, mlc.ConfigDict):
            raise ConfigError(f"override {override!r}: {'.'.join(keys[:i])} is a value, not a section")
        if k not in node:
            where = ".".join(keys[: i + 1])
            raise ConfigError(f"override {override!r}: no field {where!r}{_suggest(k, node, keys[:i])}")
        if i < len(keys) - 1:
            node = node[k]
    last = keys[-1]
    current = node[last]
    try:
        node[last] = _parse_value(raw, current)
    except (TypeError, ValueError) as e:
        raise ValueError(f"override {override!r}: {e}") from e


def _suggest(name: str, node: mlc.ConfigDict, prefix: Sequence[str]) -> str:
    """``"; did you mean train.batch_size?"`` (or the fields there are, when none is close)."""
    have = sorted(node.keys())
    near = difflib.get_close_matches(name, have, n=3, cutoff=0.7)
    if near:
        return "; did you mean " + " or ".join(".".join([*prefix, n]) for n in near) + "?"
    return f" (have {have})"


def model_config(cfg: mlc.ConfigDict) -> UVAConfig | Any:
    """The frozen model dataclass of a loaded experiment config (``cfg.model``): a
    :class:`UVAConfig`, or the config of the model that ``model.name`` selects
    (:mod:`uva_jax.models.registry`, e.g. ``"dp_cnn"`` -> ``DPConfig``)."""
    if "model" not in cfg:
        raise KeyError("config has no 'model' section")
    from uva_jax.models.registry import config_from_dict  # lazy: the registry imports no model code eagerly

    return config_from_dict(cfg.model.to_dict())
