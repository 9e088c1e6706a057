"""Error against cost: the targets of issues 7 and 11 (`TARGETS`, `FIELD_TARGETS`;
evaluated in `experiments._targets`), the dense grids' cost at a field's FLIP, and
`spearman`.

Two rules of equal error, both interpolating log-log (`loglog_at`), that genuinely
differ:

- *per cost* (`equal_error`, applied to a result's rows by `per_cost_equal_errors`;
  bench_speed_error and bench_fields): each cost (storage, precompute, render) has its
  own front of every grid run, sorted by that cost, and the field's FLIP is crossed on
  each separately (`first_crossing`); outside the grids the ratio is a bound
  (`BRACKETS`);
- *on the storage front* (`dense_front_at`, applied by `storage_front_matches`;
  bench_paper's headline): the dense front is the grids by storage, each of lower FLIP
  than every smaller one (`dense_front`); the two of them that bracket the field's FLIP
  give every cost (storage, swept and naive build, render), interpolated between that
  one pair; outside the front there is no figure.
"""

from __future__ import annotations

import math

import numpy as np

from ._results import ratio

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
    """The per-cost rule (bench_speed_error, bench_fields): the dense grids' cost at
    ``flip``, ``front`` ``[(cost, flip), ...]`` of every grid run for *this* cost (any
    order; sorted by cost here), interpolated log-log between the first bracketing pair
    (`first_crossing`). Returns ``dense_at`` (the cost, or the bound), ``bracket`` (one
    of `BRACKETS`) and the bracketing costs ``pair``."""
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
    """The storage-front rule, bench_paper's headline, over its rows (``dense_sweep@R``
    / ``dense_naive@R``, ``sweeps`` the swept ones): the dense grid of exactly this
    FLIP: storage, swept and naive build time and render time interpolated log-log in
    FLIP (`loglog_at`) between the two grids of the dense front (`dense_front`) that
    bracket it. ``bracketed`` False (and no figures) when the FLIP lies outside the front
    (``above``: worse than the coarsest grid run; ``below``: better than the finest).
    (The per-cost rule, `equal_error`, crosses all the grids run separately per cost;
    this one brackets on the storage front and reads every cost there.)"""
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


def storage_front_matches(rows: dict) -> dict:
    """The storage-front rule applied to one bench_paper scene's rows (by name): each
    fit on the dense front (`dense_front_at`, ``interp``: the headline) and, beside it,
    the discrete equal-FLIP matches over the configurations run (``fit_matching_dense``,
    ``dense_matching_fit``); the JSON's ``equal_error``."""
    fits = {k: r for k, r in rows.items() if r["kind"] == "fitted" and _flip(r) is not None}
    sweeps = {k: r for k, r in rows.items() if r["kind"] == "dense" and r["build"] == "sweep"}
    out = dict(definition="FLIP at the error size against the reference; "
                          "fit_matching_dense: smallest-storage fitted field with FLIP <= "
                          "the grid's; dense_matching_fit: smallest dense grid with FLIP <= "
                          "the fit's (discrete: over the configurations run); interp: the "
                          "dense front (grids by storage, each with a lower FLIP than every "
                          "smaller one) interpolated log-log in FLIP to the fit's FLIP, "
                          "the headline",
               fit_matching_dense=_fit_matching_dense(rows, fits, sweeps),
               dense_matching_fit=[])
    for fk, f in fits.items():
        e = _dense_matching(rows, fk, f, sweeps)
        e["interp"] = dense_front_at(rows, sweeps, _flip(f))
        if e["interp"].get("storage_bytes") is not None:
            ip = e["interp"]
            e.update(storage_ratio_interp=ratio(ip["storage_bytes"], f["storage_bytes"]),
                     precompute_ratio_naive_interp=ratio(ip["naive_s"], f["precompute_s"]),
                     precompute_ratio_sweep_interp=ratio(ip["sweep_s"], f["precompute_s"]),
                     render_ratio_interp=ratio(ip["render_s"], f.get("render_s")))
        out["dense_matching_fit"].append(e)
    return out


def _fit_matching_dense(rows: dict, fits: dict, sweeps: dict) -> list[dict]:
    """For each swept grid (by nodes), the smallest-storage fit of no higher FLIP and
    the fastest such fit (bench_paper's discrete match)."""
    out = []
    best_fit = min(fits, key=lambda k: _flip(fits[k])) if fits else None
    for dk, d in sorted(sweeps.items(), key=lambda kv: kv[1]["longest"]):
        naive = rows[f"dense_naive@{d['longest']}"]
        ok = [k for k, f in fits.items() if _flip(f) <= _flip(d)]
        e = dict(dense=dk, dense_flip=_flip(d), dense_storage_bytes=d["storage_bytes"])
        if ok:
            k = min(ok, key=lambda k: (fits[k]["storage_bytes"], fits[k]["precompute_s"]))
            f = fits[k]
            kp = min(ok, key=lambda k: fits[k]["precompute_s"])
            e.update(fit=k, fit_flip=_flip(f), fit_storage_bytes=f["storage_bytes"],
                     storage_ratio=ratio(d["storage_bytes"], f["storage_bytes"]),
                     fastest_fit=kp,
                     precompute_ratio_naive=ratio(naive["precompute_s"],
                                                  fits[kp]["precompute_s"]),
                     precompute_ratio_sweep=ratio(d["precompute_s"], fits[kp]["precompute_s"]),
                     naive_extrapolated=naive["extrapolated"],
                     render_ratio=ratio(d["render_s"], f["render_s"]))
        else:
            e.update(fit=None, best_fit=best_fit,
                     best_fit_flip=_flip(fits[best_fit]) if best_fit else None)
        out.append(e)
    return out


def _dense_matching(rows: dict, fk: str, f: dict, sweeps: dict) -> dict:
    """The smallest swept grid of no higher FLIP than fit ``fk`` (bench_paper's discrete
    match), without the interpolated figures."""
    ok = [k for k, d in sweeps.items() if _flip(d) <= _flip(f)]
    e = dict(fit=fk, fit_flip=_flip(f))
    if ok:
        k = min(ok, key=lambda k: sweeps[k]["storage_bytes"])
        d = sweeps[k]
        naive = rows[f"dense_naive@{d['longest']}"]
        e.update(dense=k, dense_flip=_flip(d),
                 storage_ratio=ratio(d["storage_bytes"], f["storage_bytes"]),
                 precompute_ratio_naive=ratio(naive["precompute_s"], f["precompute_s"]),
                 precompute_ratio_sweep=ratio(d["precompute_s"], f["precompute_s"]),
                 naive_extrapolated=naive["extrapolated"],
                 render_ratio=ratio(d["render_s"], f["render_s"]))
    else:
        e.update(dense=None, note="no dense grid run reaches this FLIP")
    return e


#: The per-cost rule's costs: (name, row key, whether the ratio is dense over the
#: field's (storage) or the field's over the dense grid's (times)).
EQUAL_ERROR_KEYS = (("storage", "storage_bytes", True), ("precompute", "precompute_s", False),
                    ("render", "render_s", False))


def per_cost_equal_errors(rows: list[dict], light_names) -> list[dict]:
    """The per-cost rule applied to bench_speed_error's rows: each 4-band fit's
    equal-FLIP costs on the dense front (`equal_error`, each cost of `EQUAL_ERROR_KEYS`
    crossed on its own), per light, stored in ``row["equal_error"][light]``: for
    storage ``ratio`` = dense / field, for precompute and render field / dense; with
    ``bracket`` ``inside`` the ratio is interpolated, otherwise it is a bound
    (``coarser``: storage ratio at most, time ratios at least; ``finer``: the reverse).
    Returns the fits (and lights) the storage front does not bracket."""
    dense = [r for r in rows if r["kind"] == "dense" and r["bands"] == 4]
    out = []
    for r in rows:
        if r["kind"] != "fitted" or r["bands"] != 4:
            continue
        r["equal_error"] = {}
        for ln in light_names:
            f = r["image"][ln]["flip"]
            e = {}
            for name, key, dense_over in EQUAL_ERROR_KEYS:
                q = equal_error([(d.get(key), d["image"][ln]["flip"]) for d in dense], f)
                mine = r.get(key)
                q["ratio"] = (ratio(q["dense_at"], mine) if dense_over
                              else ratio(mine, q["dense_at"]))
                e[name] = q
            r["equal_error"][ln] = e
            if e["storage"]["bracket"] != "inside":
                out.append(dict(label=r["label"], light=ln, flip=f,
                                bracket=e["storage"]["bracket"]))
    return out
