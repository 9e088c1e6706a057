"""Timing: a first call (compile + run; the compile time from JAX's own compile events,
`shfit.app.run.timed`), then compiled calls, their median and min-max spread.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from typing import Any

import jax

from shfit.app.run import timed as _first_call

#: Compiled calls timed after the first (compile) call, unless a script says otherwise.
REPEATS = 5


def _block(x):
    return jax.tree_util.tree_map(
        lambda a: a.block_until_ready() if isinstance(a, jax.Array) else a, x)


@dataclasses.dataclass(frozen=True)
class Timing:
    """A first (compile) call and ``runs``, the seconds of the compiled calls after it.

    ``compile_s`` is JAX's compile events during the first call; ``first_s`` the whole
    first call. With no repeats, the run time is the first call less ``compile_s``.
    """

    result: Any
    compile_s: float
    first_s: float
    runs: tuple[float, ...]

    @property
    def median_s(self) -> float:
        if not self.runs:
            return max(self.first_s - self.compile_s, 0.0)
        return statistics.median(self.runs)

    @property
    def min_s(self) -> float:
        return min(self.runs) if self.runs else self.median_s

    @property
    def max_s(self) -> float:
        return max(self.runs) if self.runs else self.median_s

    def record(self, key: str = "run_s") -> dict:
        """``{key: median, key_min, key_max, compile_s, repeats}`` for a results row."""
        stem = key[:-2] if key.endswith("_s") else key
        return {key: self.median_s, f"{stem}_min_s": self.min_s, f"{stem}_max_s": self.max_s,
                "compile_s": self.compile_s, "repeats": len(self.runs)}


def timed(fn, repeats: int = REPEATS) -> Timing:
    """Call ``fn`` once (compile), then ``repeats`` more times, each blocked until ready."""
    out, run0, compile_s = _first_call(fn, repeat=False)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = _block(fn())
        runs.append(time.perf_counter() - t0)
    return Timing(out, compile_s, run0 + compile_s, tuple(runs))


def interleaved(fns: dict, repeats: int = REPEATS) -> dict[str, Timing]:
    """`timed` for several functions, their repeats round-robin (a burst of load on a
    shared machine then hits every one of them)."""
    first = {k: _first_call(fn, repeat=False) for k, fn in fns.items()}
    runs = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            _block(fn())
            runs[k].append(time.perf_counter() - t0)
    return {k: Timing(first[k][0], first[k][2], first[k][1] + first[k][2], tuple(runs[k]))
            for k in fns}
