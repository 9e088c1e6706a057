"""The scale series' arithmetic (bench_scale): each method's cost at a fixed image error,
read on its own front, and log-log slopes.

- `front_at(rows, flip, keys)`: bench_paper's storage-front rule (`_fronts.dense_front`,
  `_fronts.loglog_at`) for any method's parameter sweep: the points by storage, each of
  lower FLIP than every smaller one, and every cost in ``keys`` interpolated log-log in
  FLIP between the two that bracket ``flip``; outside the front, no figure (``side``
  ``above``: ``flip`` is above every point's FLIP, so the smallest point's costs bound
  the costs at ``flip`` from above, ``bound``; ``below``: no point reaches ``flip``).
- `loglog_slope(xs, ys)`: the least-squares slope of ``log y`` on ``log x``.
"""

from __future__ import annotations

import math

import numpy as np

from ._fronts import dense_front, loglog_at


def _flip(r):
    return r.get("image", {}).get("flip")


def front_at(rows: dict, flip: float, keys) -> dict:
    """Costs ``keys`` of a method at image error ``flip``, on the front of ``rows`` (by
    name; each with ``storage_bytes`` and ``image.flip``), as the module docstring says:
    ``bracketed``, ``between`` (the two points' names) and one value per key, or
    ``side`` and, above the front, ``bound`` (the smallest point's costs)."""
    rows = {k: r for k, r in rows.items()
            if _flip(r) is not None and r.get("storage_bytes")}
    front = dense_front(rows)
    if not front:
        return dict(bracketed=False, side=None, front=front)
    flips = [_flip(rows[k]) for k in front]  # falling along the front
    if flip > flips[0]:  # every point reaches it: the smallest one's costs bound it
        lo = rows[front[0]]
        return dict(bracketed=False, side="above", front=front,
                    bound={k: lo.get(k) for k in keys})
    if flip < flips[-1]:  # no point reaches it
        return dict(bracketed=False, side="below", front=front)
    i = next(i for i in range(len(front)) if flips[min(i + 1, len(front) - 1)] <= flip)
    j = min(i + 1, len(front) - 1)
    a, b = rows[front[i]], rows[front[j]]
    out = dict(bracketed=True, between=[front[i], front[j]], front=front)
    for k in keys:
        if a.get(k) is None or b.get(k) is None or a.get(k) <= 0 or b.get(k) <= 0:
            out[k] = None
        elif i == j or _flip(a) == _flip(b):
            out[k] = b[k]
        else:
            out[k] = loglog_at(a[k], _flip(a), b[k], _flip(b), flip)
    return out


def loglog_slope(xs, ys) -> float | None:
    """The slope of the least-squares line through ``(log x, log y)`` over the pairs
    with both positive; None under two such pairs (or one distinct ``x``)."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys, strict=True)
           if x is not None and y is not None and x > 0 and y > 0]
    if len(pts) < 2 or len({p[0] for p in pts}) < 2:
        return None
    lx, ly = np.asarray(pts).T
    return float(np.polyfit(lx, ly, 1)[0])
