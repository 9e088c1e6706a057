"""The name of an optimistix solve's result, for records and messages."""

from __future__ import annotations

import optimistix as optx

__all__ = ["result_name", "RESULT_NAMES"]

#: The `optimistix.RESULTS` members a solve can end with, by their public names.
RESULT_NAMES = ("successful", "max_steps_reached", "nonlinear_max_steps_reached",
                "nonlinear_divergence", "singular", "breakdown", "stagnation", "conlim",
                "nonfinite_input", "nonfinite")


def result_name(result) -> str:
    """The name of an ``optx.RESULTS`` member (compared with ``==``), else its public
    message (``optx.RESULTS[result]``)."""
    for name in RESULT_NAMES:
        item = getattr(optx.RESULTS, name, None)
        if item is not None and bool(result == item):
            return name
    return str(optx.RESULTS[result])
