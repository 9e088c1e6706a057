"""Pareto fronts: error against a cost, one panel (bench_paper; the style of
bench_speed_error's).
"""

from __future__ import annotations

import numpy as np

from shfit.app.models import MODELS

#: Colours of what is not a fitted model (the dense grids); a fitted model's colour is
#: its entry's in `shfit.app.models.MODELS`.
MODEL_COLORS = dict(dense="tab:red")


def model_color(model: str) -> str:
    """The plot colour of ``model``: `shfit.app.models.MODELS`'s, else `MODEL_COLORS`'s,
    else grey."""
    entry = MODELS.get(model)
    return entry.color if entry is not None else MODEL_COLORS.get(model, "tab:gray")


def front_panel(ax, points, xkey: str, *, ykey: str = "flip", floor: float | None = None,
                floor_label: str = "exact SH") -> None:
    """Draw error against ``xkey`` on ``ax`` (log-log) for ``points``: dicts with
    ``model`` (``"dense"`` for the dense grids), ``xkey``, the error (``ykey``, or
    ``image.flip``), and optionally ``weights`` (not ``"none"``: drawn hollow) and
    ``paper_placement`` (true: a triangle). The dense grids are joined by a line (the
    dense front, by cost), the Pareto front of every point is a step line
    (`shfit.app.plots.pareto_front`) and ``floor`` a dashed horizontal line. Points without
    a positive cost or an error are left out."""
    from shfit.app.plots import pareto_front

    def err(p):
        return p.get(ykey, (p.get("image") or {}).get("flip"))

    pts = [p for p in points if (p.get(xkey) or 0) > 0 and err(p) is not None]
    for model in dict.fromkeys(p["model"] for p in pts if p["model"] != "dense"):
        c = model_color(model)
        for weighted in (False, True):
            for iso in (False, True):
                sel = [p for p in pts if p["model"] == model
                       and (p.get("weights", "none") != "none") == weighted
                       and bool(p.get("paper_placement")) == iso]
                if sel:
                    ax.scatter([p[xkey] for p in sel], [err(p) for p in sel], s=24,
                               alpha=0.85, marker="^" if iso else "o",
                               facecolors="none" if weighted else c, edgecolors=c,
                               label=model + (" weighted" if weighted else "")
                               + (" (paper placement)" if iso else ""))
    dense = sorted((p[xkey], err(p)) for p in pts if p["model"] == "dense")
    if dense:
        x, y = zip(*dense, strict=True)
        ax.plot(x, y, "s-", ms=4, lw=1, color=MODEL_COLORS["dense"], label="dense grids")
    if pts:
        xs = np.array([p[xkey] for p in pts], float)
        ys = np.array([err(p) for p in pts], float)
        f = pareto_front(xs, ys)
        ax.step(xs[f], ys[f], where="post", color="orange", lw=1.5,
                label="Pareto front (all fields)")
    if floor is not None:
        ax.axhline(floor, color="k", ls="--", lw=1, label=floor_label)
    from matplotlib.ticker import NullFormatter

    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.xaxis.set_minor_formatter(NullFormatter())  # decades only: minor labels overlap
    ax.grid(True, which="both", alpha=0.3)
