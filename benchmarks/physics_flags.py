"""The PushT physics flags shared by the fidelity benchmarks (``--solver DYN=I,L[,P]``,
``--walls DYN=segment|plane``): declared once, applied once, and printed the same way."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from uva_jax.envs import pusht_physics as phys


def add(p: argparse.ArgumentParser) -> None:
    """Declare ``--solver`` and ``--walls`` (both repeatable, one dynamics each)."""
    p.add_argument("--solver", action="append", default=[], help="DYN=I,L[,P]: MJX Newton limits (repeatable)")
    p.add_argument("--walls", action="append", default=[], help="DYN=segment|plane: wall geometry (repeatable)")


def apply(a: argparse.Namespace) -> None:
    """Set the parsed ``--solver`` / ``--walls`` overrides (``pusht_physics.set_solver`` / ``set_walls``)."""
    for spec in a.solver:
        dyn, lim = phys.parse_override(spec, "solver")
        phys.set_solver(dyn, *phys.parse_solver(lim))
    for spec in a.walls:
        phys.set_walls(*phys.parse_override(spec, "walls"))


def describe(dynamics: Sequence[str] | None = None) -> dict:
    """Print the solver limits and wall geometry in force (of ``dynamics``, default all) and return
    them as ``{"solver": {dyn: [i, l, p]}, "walls": {dyn: kind}}`` for a result JSON."""
    dyns = list(dynamics) if dynamics is not None else list(phys.SOLVER)
    print("MJX solver (iterations, ls_iterations, passes): " + ", ".join(f"{d} {phys.SOLVER[d]}" for d in dyns))
    print("walls: " + ", ".join(f"{d} {phys.WALLS[d]}" for d in dyns))
    return {"solver": {d: list(phys.SOLVER[d]) for d in dyns}, "walls": {d: phys.WALLS[d] for d in dyns}}
