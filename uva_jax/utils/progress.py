"""Progress bars for jitted loops: the first step compiles (seconds to minutes), the rest run.

A plain tqdm bar times the first step with the others, so while (and right after) it compiles the
ETA reads like ``1:43:17``. :class:`StepBar` says "compiling" until its first :meth:`update`, then
restarts its clock there, so rate and ETA come from the steps that ran compiled.
"""

from __future__ import annotations

import time
from typing import Any

from tqdm import tqdm


class StepBar(tqdm):
    """``tqdm`` whose first update ends the compile phase (shown as "compiling ..." / "compiled in
    Ns"); rate, ETA and elapsed time count from there. Use :meth:`update`, not iteration."""

    def __init__(self, *args: Any, compile_note: str = "compiling", **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._compiling = not self.disable
        self._t_compile = time.perf_counter()
        if self._compiling:
            self.set_postfix_str(f"{compile_note} ...", refresh=True)

    @property
    def compiling(self) -> bool:
        """Whether the first update (the compiled step) is still to come."""
        return self._compiling

    def update(self, n: float = 1) -> bool | None:
        if not self._compiling:
            return super().update(n)
        self._compiling = False
        secs = time.perf_counter() - self._t_compile
        self.n += n
        # the steps so far (incl. the compile) are the new start: no rate until the next update
        self.initial = self.last_print_n = self.n
        self.last_print_t = self.start_t = self._time()
        self.set_postfix_str(f"compiled in {secs:.0f}s", refresh=True)
        return True
