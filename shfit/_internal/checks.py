"""Argument checks shared by the layers: each names the function, the argument and what
was expected (docs/design.md, "Numerical rules")."""

from __future__ import annotations

__all__ = ["check_int"]


def check_int(value, name: str, who: str, lo: int = 1) -> int:
    """``value`` as an int >= ``lo`` (a bool or a non-integral number is refused), the
    error reading ``who(name=value): expected an integer >= lo``."""
    if isinstance(value, bool) or int(value) != value or int(value) < lo:
        raise ValueError(f"{who}({name}={value!r}): expected an integer >= {lo}")
    return int(value)

