"""Per-instruction text features for language-conditioned UVA (LIBERO, UMI).

The official code encodes each episode's instruction with a frozen CLIP text model (512-d features;
the model projects and repeats them). CLIP's weights cannot be downloaded here, so the features
come from a file the user computes once, offline, with the encoder of their choice:

- ``.npz``: one array per instruction, the instruction string as the key
  (``np.savez(path, **{"turn on the stove": feature, ...})``);
- ``.json``: ``{"turn on the stove": [0.1, ...], ...}``.

Each training window of an episode gets ``text`` = the feature of its ``language``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from uva_jax.data.episodes import DataError


def load_text_features(path: str | os.PathLike, dim: int) -> dict[str, np.ndarray]:
    """Read ``{instruction: (dim,) float32}``; errors name the file, the instruction and the shape."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError("text feature file not found", source=path, field="text_features")
    try:
        if path.endswith(".npz"):
            with np.load(path, allow_pickle=False) as z:
                raw: Mapping[str, Any] = {k: z[k] for k in z.files}
        elif path.endswith(".json"):
            with open(path) as f:
                raw = json.load(f)
        else:
            raise DataError("expected a .npz or .json file", source=path, field="text_features")
    except DataError:
        raise
    except Exception as e:
        raise DataError(f"cannot read text features ({e})", source=path, field="text_features") from e
    if not isinstance(raw, Mapping) or not raw:
        raise DataError("expected a non-empty {instruction: feature} mapping", source=path, field="text_features")
    out = {}
    for k, v in raw.items():
        a = np.asarray(v, np.float32)
        if a.shape != (dim,):
            raise DataError(
                f"feature of {k!r} has shape {a.shape}, expected ({dim},) (model.text_dim)",
                source=path,
                field="text_features",
            )
        if not np.isfinite(a).all():
            raise DataError(f"feature of {k!r} is not finite", source=path, field="text_features")
        out[str(k)] = a
    return out


def episode_text(table: Mapping[str, np.ndarray], episode: Mapping[str, Any], *, source: str = "?") -> np.ndarray:
    """The feature of an episode's ``language``; a missing instruction is a DataError naming it."""
    lang = episode.get("language")
    eid = episode.get("episode_id", "?")
    if not lang:
        raise DataError("episode has no 'language' but the model conditions on text", source=source, episode=eid,
                        field="language")  # fmt: skip
    if lang not in table:
        near = sorted(table)[:3]
        raise DataError(
            f"no text feature for instruction {lang!r} (the feature file has {len(table)}, e.g. {near})",
            source=source,
            episode=eid,
            field="language",
        )
    return table[lang]
