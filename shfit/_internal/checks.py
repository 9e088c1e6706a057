"""Argument checks shared by the layers: each names the function, the argument and what
was expected (docs/design.md, "Numerical rules")."""

from __future__ import annotations

import numpy as np

__all__ = ["check_int", "check_chunk", "check_int_range"]


def check_int(value, name: str, who: str, lo: int = 1) -> int:
    """``value`` as an int >= ``lo`` (a bool or a non-integral number is refused), the
    error reading ``who(name=value): expected an integer >= lo``."""
    if isinstance(value, bool) or int(value) != value or int(value) < lo:
        raise ValueError(f"{who}({name}={value!r}): expected an integer >= {lo}")
    return int(value)


def check_chunk(name: str, chunk, n: int | None = None) -> int:
    """A chunk size: a positive int (a numpy integer too), the error reading
    ``name=chunk: expected a positive integer``; with ``n`` (the work size), clamped to
    the next power of two >= ``n`` (at least 64), so small work does not pad to a large
    chunk."""
    if not isinstance(chunk, int | np.integer) or chunk < 1:
        raise ValueError(f"{name}={chunk!r}: expected a positive integer")
    chunk = int(chunk)
    if n is not None:
        chunk = min(chunk, max(64, 1 << max(0, int(n) - 1).bit_length()))
    return chunk


def check_int_range(value, name: str, who: str, lo: int, hi: int | None = None) -> int:
    """``value`` as an int in ``lo..hi`` (``>= lo`` when ``hi`` is None): a Python or
    numpy integer, not a bool and not a float, the error reading ``who: name=value:
    expected an int >= lo`` (or ``... an int in lo..hi``)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < lo \
            or (hi is not None and value > hi):
        rng = f">= {lo}" if hi is None else f"in {lo}..{hi}"
        raise ValueError(f"{who}: {name}={value!r}: expected an int {rng}")
    return int(value)
