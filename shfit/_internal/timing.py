"""The compile clock: JAX's own compile events summed during a call (`timed`).

`timed(fn, repeat=...)` runs ``fn()`` and returns ``(result, run_s, compile_s)``:
``compile_s`` is the duration of the ``/jax/core/compile/`` events (tracing, lowering,
backend compile; `jax.monitoring`) during the first call; with ``repeat`` ``run_s`` is a
second, compiled call, without it the first call less ``compile_s``. One listener serves
the process (`compile_clock`): `jax.monitoring` cannot remove a listener once added.
"""

from __future__ import annotations

import contextlib
import time

import jax

__all__ = ["CompileClock", "compile_clock", "block", "timed"]


class CompileClock:
    """Sums JAX's compile-event durations while `measure` is active."""

    def __init__(self):
        self.total = 0.0
        self.active = False
        jax.monitoring.register_event_duration_secs_listener(self._on_event)

    def _on_event(self, name, duration, **_):
        if self.active and name.startswith("/jax/core/compile/"):
            self.total += duration

    @contextlib.contextmanager
    def measure(self):
        self.total, self.active = 0.0, True
        try:
            yield self
        finally:
            self.active = False


_CLOCK: CompileClock | None = None


def compile_clock() -> CompileClock:
    """The process's one `CompileClock` (made, and its listener registered, on first use)."""
    global _CLOCK
    if _CLOCK is None:  # one listener per process (jax.monitoring cannot remove one)
        _CLOCK = CompileClock()
    return _CLOCK


def block(x):
    """``x`` with every `jax.Array` leaf waited for (``block_until_ready``)."""
    return jax.tree_util.tree_map(
        lambda a: a.block_until_ready() if isinstance(a, jax.Array) else a, x)


def timed(fn, *, repeat: bool):
    """Run ``fn()``; return ``(result, run_s, compile_s)``.

    ``compile_s`` is JAX's compile events during the first call. With ``repeat``,
    ``run_s`` is a second (compiled) call; without, the first call less ``compile_s``.
    """
    clock = compile_clock()
    with clock.measure():
        t0 = time.perf_counter()
        out = block(fn())
        first = time.perf_counter() - t0
    compile_s = min(clock.total, first)
    if repeat:
        t0 = time.perf_counter()
        out = block(fn())
        return out, time.perf_counter() - t0, compile_s
    return out, max(first - compile_s, 0.0), compile_s
