"""matplotlib figures and the run's gallery. Plotting reads only from results
(``results.jsonl`` rows, run folders' images), never recomputes.

- `ablation_plots`: field and image error against sample count (a line per model and its
  own degree), error against each model's own degree (a model whose degree the sweep did
  not change is named, not drawn as loose dots), and size and speed against image error
  (storage, precompute time and render time: the fitted runs and their Pareto front, the
  dense grid's points and front over its resolution, the exact-SH truncation floor),
  plus the best fitted run's gallery. Drawn so that no text overlaps another or runs into
  a neighbouring panel at the default size (constrained layout, legends below the
  panels, log-axis labels only at ticks that leave room).
- `gallery`: one row per method at the run's own resolution (pixels repeated by one
  integer factor, never resampled): the render, its FLIP error map (the reference row
  holds the FLIP colour scale) and its storage / precompute / render time / FLIP written
  beside them.
"""

from __future__ import annotations

import io as _io
from collections import defaultdict
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from shfit.app.cache import format_bytes
from shfit.app.config import FIT_MODELS as FITTED
from shfit.app.models import MODELS
from shfit.io.volumes import atomic_write

__all__ = ["ablation_plots", "gallery", "pareto_front", "GALLERY_TARGET_PX", "DEGREE_KEYS"]

#: The gallery repeats each pixel ``GALLERY_TARGET_PX // max(H, W)`` times (at least
#: once): images up to this many pixels a side, by an integer factor only.
GALLERY_TARGET_PX = 256
#: Each fitted model's own degree key (`shfit.app.models.FitModel.degree_key`; a model
#: without one, Tucker, is not listed).
DEGREE_KEYS = {name: m.degree_key for name, m in MODELS.items() if m.degree_key is not None}
#: Mantissas of labelled log-axis ticks, coarsest first (`_log_ticks` takes the first
#: that labels at least three ticks in view).
_LOG_SUBS = ((1.0,), (1.0, 2.0, 5.0), (1.0, 2.0, 3.0, 5.0, 7.0),
             (1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0))
_MARKERS = {name: m.marker for name, m in MODELS.items()}
_GALLERY_PAD = 10
_GALLERY_TEXT_W = 250
_GALLERY_FONT_PX = 13


def _plt():
    # matplotlib is slow to import (a second or more): only when a figure is drawn.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path):
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)  # constrained layout: nothing cut, no overlap
    atomic_write(path, buf.getvalue())
    _plt().close(fig)


def pareto_front(x, y):
    """Indices of the points not dominated in (smaller ``x``, smaller ``y``), by ``x``."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    order = np.lexsort((y, x))
    front, best = [], np.inf
    for i in order:
        if y[i] < best:
            front.append(int(i))
            best = y[i]
    return front


def _flip(m):
    im = m.get("image") or {}
    return im.get("flip")


def _fitted_points(rows):
    """One record per (run, fitted model), with its image FLIP as ``flip``."""
    pts = []
    for r in rows:
        for name, m in r["metrics"]["methods"].items():
            if name in FITTED:
                pts.append({**m, "run": r["run_id"], "params": r["params"], "model": name,
                            "flip": _flip(m)})
    return pts


def _baseline_points(rows, name):
    """The distinct records of a baseline method over the runs (one per configuration,
    e.g. per dense resolution; a cached baseline repeats across runs)."""
    seen, out = set(), []
    for r in rows:
        m = r["metrics"]["methods"].get(name)
        if m is None or _flip(m) is None:
            continue
        key = (tuple(m.get("resolution") or ()), m.get("storage_bytes"), _flip(m))
        if key not in seen:
            seen.add(key)
            out.append(m)
    return out


# --------------------------------------------------------------------------------------
# Readable axes


def _tick_label(v, _pos=None):
    if v == 0:
        return "0"
    e = int(np.floor(np.log10(abs(v)) + 1e-9))
    if -3 <= e <= 4:
        return f"{v:g}"
    m = v / 10.0 ** e
    return f"1e{e}" if abs(m - 1) < 1e-9 else f"{m:g}e{e}"


def _bytes_label(v, _pos=None):
    for unit, f in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if v >= f:
            return f"{v / f:g} {unit}"
    return f"{v:g} B"


def _log_ticks(ax, which, values=None, fmt=None):
    """A log axis a reader can use: labels at ``m x 10^n`` for the coarsest mantissa set
    that still labels three ticks in view (or at ``values``, the swept ones, when there
    are few), plain numbers, and no labels on minor ticks (they are what collide)."""
    from matplotlib import ticker

    axis = ax.xaxis if which == "x" else ax.yaxis
    lo, hi = ax.get_xlim() if which == "x" else ax.get_ylim()
    if values is not None and 1 < len(set(values)) <= 8:
        axis.set_major_locator(ticker.FixedLocator(sorted(set(values))))
    else:
        e0, e1 = int(np.floor(np.log10(lo))), int(np.ceil(np.log10(hi)))
        for subs in _LOG_SUBS:
            n = sum(1 for e in range(e0, e1 + 1) for m in subs if lo <= m * 10.0 ** e <= hi)
            if n >= 3:
                break
        axis.set_major_locator(ticker.LogLocator(base=10, subs=subs))
    axis.set_major_formatter(ticker.FuncFormatter(fmt or _tick_label))
    axis.set_minor_formatter(ticker.NullFormatter())


def _legend_below(fig, axes):
    """One legend for all panels, below them (never over the data or a neighbour)."""
    handles, labels = [], []
    for ax in np.atleast_1d(axes):
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 5),
                   fontsize=8, frameon=False)


def _group_lines(ax, pts, xkey, ykey, group_keys, label):
    groups = defaultdict(list)
    for p in pts:
        if p.get(xkey) is not None and p.get(ykey) is not None and p[ykey] > 0:
            groups[tuple(p.get(k) for k in group_keys)].append((p[xkey], p[ykey], p["model"]))
    for g, xy in sorted(groups.items(), key=lambda kv: str(kv[0])):
        xy = sorted(xy)
        ax.plot([a for a, _, _ in xy], [b for _, b, _ in xy],
                marker=_MARKERS.get(xy[0][2], "o"), ms=4, lw=1.2, label=label(g))
    return groups


_ERRORS = (("field_rel_rms", "field rel. RMS on the probes"),
           ("flip", "image FLIP against the reference"))


# --------------------------------------------------------------------------------------
# Ablation figures


def _error_vs_samples(pts):
    fig, axes = _plt().subplots(1, 2, figsize=(10, 4.4), layout="constrained")
    counts = sorted({p["samples"] for p in pts if p.get("samples") is not None})
    for ax, (key, label) in zip(axes, _ERRORS, strict=True):
        drawn = _group_lines(ax, pts, "samples", key, ("model", "degree"),
                             lambda g: f"{g[0]}, degree {g[1]}")
        ax.set_xlabel("scattered samples")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        if drawn:
            ax.set_xscale("log")
            ax.set_yscale("log")
            _log_ticks(ax, "x", counts)
            _log_ticks(ax, "y")
    fig.suptitle("error against sample count (a line per model and its own degree)")
    _legend_below(fig, axes)
    return fig


def _error_vs_degree(pts):
    fig, axes = _plt().subplots(1, 2, figsize=(10, 4.4), layout="constrained")
    degrees = defaultdict(set)
    for p in pts:
        if p.get("degree") is not None:
            degrees[p["model"]].add(p["degree"])
    swept = sorted(m for m, d in degrees.items() if len(d) > 1)
    fixed = {m: sorted(d) for m, d in sorted(degrees.items()) if len(d) == 1}
    use = [p for p in pts if p["model"] in swept]
    for ax, (key, label) in zip(axes, _ERRORS, strict=True):
        drawn = _group_lines(ax, use, "degree", key, ("model", "samples"),
                             lambda g: f"{g[0]}, {g[1]} samples")
        ax.set_xlabel("the model's own polynomial degree")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        ticks = sorted({d for m in swept for d in degrees[m]})
        if ticks:
            ax.set_xticks(ticks)
        if drawn:
            ax.set_yscale("log")
            _log_ticks(ax, "y")
    title = "error against polynomial degree"
    notes = [f"{m}: degree fixed at {d[0]} ({DEGREE_KEYS.get(m, 'its degree key')} not swept)"
             for m, d in fixed.items()]
    if not swept:
        notes.append("no model's degree was swept")
    if notes:
        title += "\n" + "; ".join(notes)
    fig.suptitle(title, fontsize=11)
    _legend_below(fig, axes)
    return fig


def _speed_vs_error(rows, pts):
    fig, axes = _plt().subplots(1, 3, figsize=(14, 4.6), layout="constrained")
    dense = _baseline_points(rows, "dense")
    exact = _baseline_points(rows, "exact_sh")
    for ax, key, label in zip(axes, ("storage_bytes", "precompute_s", "render_s"),
                              ("storage", "precompute (s)", "render (s, compiled)"),
                              strict=True):
        by_model = defaultdict(list)
        for p in pts:
            if p.get(key) and p.get("flip"):
                by_model[p["model"]].append((p[key], p["flip"]))
        allxy = [xy for v in by_model.values() for xy in v]
        for model, xy in sorted(by_model.items()):
            ax.scatter([a for a, _ in xy], [b for _, b in xy], s=16, alpha=0.8,
                       marker=_MARKERS.get(model, "o"), label=f"{model} (fitted runs)")
        if allxy:
            front = pareto_front([a for a, _ in allxy], [b for _, b in allxy])
            ax.plot([allxy[i][0] for i in front], [allxy[i][1] for i in front], "k--",
                    lw=1, label="front of the fitted runs")
        dxy = sorted((m[key], _flip(m), tuple(m.get("resolution") or ())) for m in dense
                     if m.get(key))
        if dxy:
            ax.scatter([a for a, _, _ in dxy], [b for _, b, _ in dxy], marker="s", s=40,
                       color="tab:red", edgecolor="k", zorder=4, label="dense grid")
            df = pareto_front([a for a, _, _ in dxy], [b for _, b, _ in dxy])
            ax.plot([dxy[i][0] for i in df], [dxy[i][1] for i in df], "-", color="tab:red",
                    lw=1.2, label="dense front (over its resolution)")
            for a, b, res in dxy:
                if res:
                    ax.annotate(f"{res[0]}³" if len(set(res)) == 1 else "×".join(map(str, res)),
                                (a, b), textcoords="offset points", xytext=(4, 4),
                                fontsize=7, color="tab:red")
        if exact:
            ax.axhline(min(_flip(m) for m in exact), color="tab:green", lw=1.2, ls=":",
                       label="exact SH: the SH truncation floor")
            ex = [m for m in exact if m.get(key)]
            if ex:
                ax.scatter([ex[0][key]], [_flip(ex[0])], marker="*", s=110, zorder=5,
                           color="tab:green", edgecolor="k", label="exact SH")
        ax.set_xlabel(label)
        ax.set_ylabel("image FLIP against the reference")
        ax.grid(True, which="both", alpha=0.3)
        if allxy or dxy:
            ax.set_xscale("log")
            ax.set_yscale("log")
            _log_ticks(ax, "x", fmt=_bytes_label if key == "storage_bytes" else None)
            _log_ticks(ax, "y")
    fig.suptitle("size and speed against image error (lower left is better)")
    _legend_below(fig, axes)
    return fig


def ablation_plots(rows, plots_dir, *, runs_dir=None) -> list[Path]:
    """Draw the ablation's figures into ``plots_dir``; returns the files written."""
    plots_dir = Path(plots_dir)
    plots_dir.mkdir(parents=True, exist_ok=True)
    pts = _fitted_points(rows)
    written = []
    for name, fig in (("error_vs_samples.png", _error_vs_samples(pts)),
                      ("error_vs_degree.png", _error_vs_degree(pts)),
                      ("speed_vs_error.png", _speed_vs_error(rows, pts))):
        _save(fig, plots_dir / name)
        written.append(plots_dir / name)

    if runs_dir is not None and rows:
        best = min(rows, key=lambda r: min(
            (_flip(m) or np.inf) for n, m in r["metrics"]["methods"].items() if n in FITTED)
            if any(n in FITTED for n in r["metrics"]["methods"]) else np.inf)
        run = Path(runs_dir) / best["run_id"]
        if (run / "images").is_dir():
            gallery(run / "images", plots_dir / "gallery.png",
                    title=f"best fitted run: {best['run_id']}",
                    methods=best["metrics"]["methods"])
            written.append(plots_dir / "gallery.png")
    return written


# --------------------------------------------------------------------------------------
# Gallery


def _fonts(size: int):
    """DejaVu Sans (matplotlib's own font files), regular and bold."""
    import matplotlib  # slow to import: only when the gallery is drawn

    d = Path(matplotlib.get_data_path()) / "fonts" / "ttf"
    return (ImageFont.truetype(str(d / "DejaVuSans.ttf"), size),
            ImageFont.truetype(str(d / "DejaVuSans-Bold.ttf"), size))




def _figures(name: str, m: dict) -> list[str]:
    """The lines written beside a method's row."""
    out = ["the truth (direct quadrature)"] if name == "reference" else []
    img = m.get("image") or {}
    if name != "reference" and img.get("flip") is not None:
        out.append(f"FLIP: {img['flip']:.4f}")
    if m.get("storage_bytes") is not None:
        out.append(f"storage: {format_bytes(m['storage_bytes'])}")
    if name != "reference" and m.get("precompute_s") is not None:
        out.append(f"precompute: {m['precompute_s']:.2f} s")
    if m.get("render_s") is not None:
        out.append(f"render: {m['render_s']:.3f} s")
    if name != "reference" and img.get("psnr_db") is not None:
        out.append(f"PSNR: {img['psnr_db']:.1f} dB")
    if "model" in m:
        deg = f", degree {m['degree']}" if m.get("degree") is not None else ""
        samples = f", {m['samples']:,} samples" if m.get("samples") is not None else ""
        out.append(f"{m['model']}{deg}{samples}")
    return out


def _repeat(a: np.ndarray, s: int) -> Image.Image:
    return Image.fromarray(np.repeat(np.repeat(a, s, axis=0), s, axis=1))


def gallery(images_dir, out_path, *, title: str | None = None,
            methods: dict | None = None) -> Path | None:
    """One row per method of ``images_dir``'s ``<method>.png`` renders (reference first):
    the render and its ``<method>_flip.png`` FLIP map, each pixel repeated by one integer
    factor (`GALLERY_TARGET_PX`), and beside them the method's figures from ``methods``
    (``metrics.json``'s ``methods``: FLIP, storage, precompute, render time). The
    reference row shows the FLIP colour scale in place of an error map.

    Returns:
        ``out_path`` (written atomically), or None when there is no render.
    """
    from matplotlib import colormaps

    images_dir = Path(images_dir)
    methods = methods or {}
    names = sorted(p.stem for p in images_dir.glob("*.png")
                   if not p.stem.endswith("_flip") and p.stem != "gallery")
    order = ["reference", "exact_sh", "dense"]
    names = [n for n in order if n in names] + [n for n in names if n not in order]
    if not names:
        return None
    renders = {}
    for n in names:
        with Image.open(images_dir / f"{n}.png") as im:
            renders[n] = np.asarray(im.convert("RGB"))
    H, W = renders[names[0]].shape[:2]
    s = max(1, GALLERY_TARGET_PX // max(H, W))
    cw, ch = W * s, H * s
    pad = _GALLERY_PAD
    font, bold = _fonts(_GALLERY_FONT_PX)
    _, tbold = _fonts(_GALLERY_FONT_PX + 2)
    line = _GALLERY_FONT_PX + 4
    title_h = 2 * pad + line if title else pad
    head_h = line + 2
    cols = (pad, 2 * pad + cw, 3 * pad + 2 * cw)
    row_h = max(ch, line * 8)
    width = cols[2] + _GALLERY_TEXT_W + pad
    height = title_h + head_h + len(names) * (row_h + pad)
    canvas = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(canvas)
    if title:
        draw.text((pad, pad), title, fill="black", font=tbold)
    heads = (("render",), ("FLIP error against the reference", "FLIP vs reference", "FLIP"),
             ("figures",))
    for x, width_px, texts in zip(cols, (cw, cw, _GALLERY_TEXT_W), heads, strict=True):
        fits = [t for t in texts if draw.textlength(t, font=font) <= width_px] or [texts[-1]]
        draw.text((x, title_h), fits[0], fill=(90, 90, 90), font=font)
    y = title_h + head_h
    for n in names:
        if renders[n].shape[:2] != (H, W):
            raise ValueError(f"{images_dir / (n + '.png')}: {renders[n].shape[:2]} pixels,"
                             f" the other renders have {(H, W)}")
        canvas.paste(_repeat(renders[n], s), (cols[0], y))
        fp = images_dir / f"{n}_flip.png"
        if fp.is_file():
            with Image.open(fp) as im:
                canvas.paste(_repeat(np.asarray(im.convert("RGB")), s), (cols[1], y))
        else:  # the reference: the colour scale of the FLIP maps below it
            bar_w = max(12, cw // 8)
            v = np.linspace(1.0, 0.0, ch)
            bar = (colormaps["magma"](v)[:, None, :3] * 255 + 0.5).astype(np.uint8)
            canvas.paste(Image.fromarray(np.repeat(bar, bar_w, axis=1)), (cols[1], y))
            for frac, text in ((0.0, "1 (large error)"), (0.5, "0.5"), (1.0, "0 (none)")):
                ty = min(max(y + int(frac * (ch - 1)) - line // 2, y), y + ch - line)
                draw.text((cols[1] + bar_w + 6, ty), text, fill="black", font=font)
        draw.text((cols[2], y), n, fill="black", font=bold)
        for i, text in enumerate(_figures(n, methods.get(n) or {})):
            draw.text((cols[2], y + (i + 1) * line), text, fill="black", font=font)
        y += row_h + pad
    buf = _io.BytesIO()
    canvas.save(buf, format="PNG")
    out_path = Path(out_path)
    atomic_write(out_path, buf.getvalue())
    return out_path
