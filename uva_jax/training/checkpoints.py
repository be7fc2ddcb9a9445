"""The checkpoint module lives in ``uva_jax.utils.checkpoints`` (a base layer, so evaluation and
serving can read checkpoints without importing training); this name is the same module object."""

import sys

from uva_jax.utils import checkpoints as _checkpoints

sys.modules[__name__] = _checkpoints
