"""Error against cost: the targets of issues 7 and 11, a dense front's cost at a field's
FLIP (`equal_error`, interpolated log-log) and the dense front itself (`dense_front`,
`dense_front_at`: bench_paper's headline), and `spearman`.
"""

from __future__ import annotations

import math

import numpy as np

#: The targets of issue 7 (each a measured ratio; bench_paper and bench_speed_error).
TARGETS = dict(storage_ratio=1000.0, precompute_vs_naive=50.0, precompute_vs_sweep=10.0,
               render_vs_dense=4.0, render_vs_bare_max=1.25, flip_vs_exact_max=2.0,
               relight_vs_mitsuba=100.0)
#: Issue 11's targets for fitted fields (bench_paper and bench_speed_error): at FLIP <=
#: ``flip_at``, storage >= ``storage_ratio`` x less than the dense grid of equal FLIP,
#: precompute <= ``precompute_vs_dense_max`` x its swept build, best FLIP <=
#: ``flip_vs_exact_max`` x exact SH's, a Tucker render <= ``render_vs_bare_max`` x the
#: bare march.
FIELD_TARGETS = dict(flip_at=0.010, storage_ratio=20.0, flip_vs_exact_max=1.5,
                     precompute_vs_dense_max=1.5, render_vs_bare_max=1.25)


def loglog_at(x0: float, y0: float, x1: float, y1: float, y: float) -> float:
    """The ``x`` where the line through ``(x0, y0)``, ``(x1, y1)`` in log-log reaches
    ``y`` (all positive; ``y0 != y1``)."""
    t = (math.log(y) - math.log(y0)) / (math.log(y1) - math.log(y0))
    return math.exp(math.log(x0) + t * (math.log(x1) - math.log(x0)))


def first_crossing(points, target: float):
    """``points`` ``[(x, y), ...]`` sorted by ``x`` (cost; ``y`` an error that falls as
    ``x`` grows): the ``x`` where ``y`` first reaches ``target``, interpolated log-log
    between the bracketing pair, and that pair's indices. ``(x0, (None, 0))`` when the
    first point already reaches it; ``(None, None)`` when none does."""
    for i, (x, y) in enumerate(points):
        if y <= target:
            if i == 0:
                return float(x), (None, 0)
            xp, yp = points[i - 1]
            if yp == y:
                return float(x), (i - 1, i)
            return loglog_at(xp, yp, x, y, target), (i - 1, i)
    return None, None


#: Where a field's FLIP sits on a dense front (`equal_error`): between two grids run
#: (``inside``: the equal-error cost is interpolated), no better than the cheapest grid
#: (``coarser``: the cheapest grid's cost is an upper bound on the equal-error one), or
#: better than every grid (``finer``: the best grid's cost is a lower bound).
BRACKETS = ("inside", "coarser", "finer")


def equal_error(front, flip: float) -> dict:
    """The dense front's cost at ``flip``: ``front`` ``[(cost, flip), ...]`` of the dense
    grids run (any order; sorted by cost here), interpolated log-log between the first
    bracketing pair (`first_crossing`). Returns ``dense_at`` (the cost, or the bound),
    ``bracket`` (one of `BRACKETS`) and the bracketing costs ``pair``."""
    pts = sorted((float(c), float(f)) for c, f in front if c is not None and c > 0)
    if not pts:
        return dict(dense_at=None, bracket=None, pair=None)
    x, pair = first_crossing(pts, flip)
    if pair is None:  # better than every grid: the cheapest grid of least error bounds it
        best = min(pts, key=lambda p: (p[1], p[0]))
        return dict(dense_at=best[0], bracket="finer", pair=None)
    if pair[0] is None:  # the cheapest grid already reaches it
        return dict(dense_at=x, bracket="coarser", pair=[pts[0][0], pts[0][0]])
    return dict(dense_at=x, bracket="inside", pair=[pts[pair[0]][0], pts[pair[1]][0]])


def spearman(a, b) -> float | None:
    """Spearman rank correlation (`scipy.stats.spearmanr`), None under 3 points."""
    from scipy.stats import spearmanr

    if len(a) < 3:
        return None
    return float(spearmanr(np.asarray(a, float), np.asarray(b, float)).statistic)


# --------------------------------------------------------------------------------------
# The dense front of bench_paper's rows (grids by storage, each of lower FLIP than every
# smaller one), interpolated at a field's FLIP between the two grids that bracket it


def _flip(r):
    return r.get("image", {}).get("flip")


def dense_front(sweeps: dict) -> list[str]:
    """The dense grids on the error front: by storage, each with a lower FLIP than every
    smaller grid (a bigger grid of no lower error is off the front)."""
    front, best = [], math.inf
    for k in sorted(sweeps, key=lambda k: sweeps[k]["storage_bytes"]):
        if _flip(sweeps[k]) < best:
            front.append(k)
            best = _flip(sweeps[k])
    return front


def dense_front_at(rows: dict, sweeps: dict, flip: float) -> dict:
    """bench_paper's headline, over its rows (``dense_sweep@R`` / ``dense_naive@R``,
    ``sweeps`` the swept ones): the dense grid of exactly this FLIP: storage, swept and
    naive build time and render time interpolated log-log in FLIP (`loglog_at`) between
    the two grids of the dense front that bracket it. ``bracketed`` False (and no
    figures) when the FLIP lies outside the front (``above``: worse than the coarsest
    grid run; ``below``: better than the finest). (bench_speed_error's `equal_error`
    crosses all the grids run, per cost; this, the storage front, for every cost.)"""
    front = dense_front(sweeps)
    flips = [_flip(sweeps[k]) for k in front]
    if not front or flip > flips[0]:
        return dict(bracketed=False, side="above", front=front)
    if flip < flips[-1]:
        return dict(bracketed=False, side="below", front=front)
    for i in range(len(front) - 1):
        if flips[i] >= flip >= flips[i + 1]:
            g, d = sweeps[front[i]], sweeps[front[i + 1]]
            break
    else:  # flip equals the only grid's
        g = d = sweeps[front[0]]
    gn, dn = rows[f"dense_naive@{g['longest']}"], rows[f"dense_naive@{d['longest']}"]

    def at(key, lo=g, hi=d):
        if lo is hi or _flip(lo) == _flip(hi):
            return hi.get(key)
        if lo.get(key) is None or hi.get(key) is None:
            return None
        return loglog_at(lo[key], _flip(lo), hi[key], _flip(hi), flip)

    return dict(bracketed=True, between=[front[i] if g is not d else front[0],
                                         front[i + 1] if g is not d else front[0]],
                storage_bytes=at("storage_bytes"), sweep_s=at("precompute_s"),
                naive_s=at("precompute_s", gn, dn), render_s=at("render_s"), front=front)
