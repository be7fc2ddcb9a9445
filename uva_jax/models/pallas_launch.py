"""How our Pallas kernels launch: Triton on GPUs, Pallas' interpreter elsewhere (tests)."""

from __future__ import annotations

from typing import Any

import jax


def interpret() -> bool:
    """Whether kernels run in Pallas' interpreter: on any backend but a GPU."""
    return jax.default_backend() != "gpu"


def launch_kwargs(num_warps: int, num_stages: int, interpreted: bool | None = None) -> dict[str, Any]:
    """``pallas_call`` keywords: ``interpret`` and, for Triton, its ``num_warps`` / ``num_stages``.
    ``interpreted`` None: :func:`interpret`."""
    interpreted = interpret() if interpreted is None else interpreted
    if interpreted:
        return {"interpret": True}
    from jax.experimental.pallas import triton as plgpu

    cls = getattr(plgpu, "CompilerParams", None) or plgpu.TritonCompilerParams
    return {"interpret": False, "compiler_params": cls(num_warps=num_warps, num_stages=num_stages)}
