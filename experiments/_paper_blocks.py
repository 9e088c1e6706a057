"""bench_paper's blocks of the report: the paper's table, its targets (issues 7 and 11)
and the placement and weighted-fit tables, from ``experiments/results/bench_paper.json``.
"""

from __future__ import annotations

import math

from . import _provenance as P
from ._tables import fbytes, fnum, fspread, fx, missing, reached, source_line, table


def _flip(r):
    return (r.get("image") or {}).get("flip")


def paper_sizes(d: dict, sc: dict | None = None) -> str:
    """The image sizes of a bench_paper result (of scene ``sc``, else the run's)."""
    src = sc if sc is not None and "timed_size" in sc else d
    s, e = src.get("timed_size", src.get("size")), src.get("error_size")
    if s == e:
        return f"times and FLIP both at {s}x{s}" + (
            " (not the paper's 256x256: a reference image there costs tens of minutes on "
            "the shared 2-core CPU)" if s < 256 else "")
    return (f"times at {s}x{s} but FLIP at {e}x{e} (an older run: the sizes differ, see "
            "experiments/README.md)")


def _scene_sizes(d: dict) -> str:
    """Each measured scene's size (one per scene: every time and error at it)."""
    per = [(s["scene"]["name"], s.get("timed_size"), s.get("error_size"))
           for s in d.get("scenes", {}).values() if "rows" in s]
    if not per or any(t is None for _, t, _ in per):
        return paper_sizes(d)
    if len({(t, e) for _, t, e in per}) == 1:
        return paper_sizes(d, next(s for s in d["scenes"].values() if "rows" in s))
    return "; ".join(f"{n}: {paper_sizes(d, dict(timed_size=t, error_size=e))}"
                     for n, t, e in per)


def _paper_fit(r: dict) -> bool:
    """A fit at the paper's placement, unweighted (older results: every fit)."""
    return r.get("strategy", "isosurface") == "isosurface" and \
        r.get("weights", "none") == "none"


def _fit_label(r: dict) -> str:
    extra = [x for x in (None if r.get("strategy", "isosurface") in (None, "isosurface")
                         else f"{r['strategy']} placement",
                         None if r.get("weights", "none") == "none"
                         else f"{r['weights']}-weighted") if x]
    if r.get("model") == "tucker":  # from the swept grid: a rank, no samples
        head = (f"Tucker rank {'x'.join(map(str, r.get('rank') or []))} of the "
                f"{r.get('grid_nodes')}-node swept grid, {r.get('storage_dtype', 'float32')}")
    elif r.get("rank"):  # Tucker fitted from the samples
        head = (f"{r['model']} rank {'x'.join(map(str, r['rank']))}, {r['samples']} samples,"
                f" {r.get('storage_dtype', 'float32')}")
    else:
        head = f"{r['model']} degree {r.get('degree')}, {r['samples']} samples"
    return head + (", " + ", ".join(extra) if extra else "")


def block_paper_table(_name) -> list[str]:
    path, d = P.result("bench_paper")
    if d is None:
        return missing("bench_paper")
    sc = d.get("scenes", {}).get("paper")
    if not sc or "rows" not in sc:
        return ["(bench_paper.json has no paper scene.)"]
    rows = sc["rows"]
    base = sc.get("dense_baseline")
    dense = sorted((r["longest"], k) for k, r in rows.items()
                   if r.get("kind") == "dense" and r.get("build") == "sweep")
    fits = {k: r for k, r in rows.items() if r.get("kind") == "fitted"}
    pick = [("bare march (floor)", "bare_march")]
    if dense:
        b = f"dense_sweep@{base}" if f"dense_sweep@{base}" in rows else dense[-1][1]
        R = rows[b]["longest"]
        pick += [(f"dense grid, {R} nodes on the long axis, swept", b),
                 ("same grid, naive build" + (" (extrapolated)" if rows.get(
                     f"dense_naive@{R}", {}).get("extrapolated") else ""),
                  f"dense_naive@{R}")]
        if dense[0][1] != b:
            pick.append((f"dense grid, {dense[0][0]} nodes on the long axis", dense[0][1]))
    g = [k for k in fits if fits[k].get("model") == "global" and _paper_fit(fits[k])]
    if g:
        k = min(g, key=lambda k: abs(math.log(fits[k]["samples"] / 1000)))
        pick.append((f"global cubic, {fits[k]['samples']} samples (the paper)", k))
    if fits:
        k = min(fits, key=lambda k: (_flip(fits[k]) or math.inf))
        r = fits[k]
        pick.append((_fit_label(r) + " (lowest FLIP of the fits)", k))
    pick.append(("exact SH (truncation floor)", "exact_sh"))
    out = []
    for label, k in pick:
        r = rows.get(k)
        if r is None:
            continue
        once = r.get("render_s_once", r.get("render_s_error_size"))
        rs = fspread(r) if r.get("render_s") is not None else (
            f"{fnum(once, '.1f')} (once)" if once is not None else "-")
        out.append([label, fbytes(r.get("storage_bytes")) if k != "exact_sh" else "-",
                    fnum(r.get("precompute_s"), ".3g") if k != "exact_sh" else "-", rs,
                    fnum(_flip(r), ".4f")])
    s = sc.get("scene", {})
    shape = "x".join(map(str, s.get("shape", [])))
    return [f"{shape} sphere cloud, {s.get('bands')} SH bands; {paper_sizes(d, sc)}; "
            "render s is the median of the compiled calls (min–max):", "",
            *table(["method", "storage", "precompute s", "render s", "FLIP"], out), "",
            floor_sentence(rows), "", *_fronts_line(sc),
            *([f"Note: {sc['note']}.", ""] if sc.get("note") else []),
            source_line("bench_paper", d)]


def _fronts_line(sc: dict) -> list[str]:
    pngs = sc.get("plots") or []
    if not pngs:
        return []
    return ["Pareto fronts (FLIP against storage, precompute and render): "
            + ", ".join(f"`experiments/results/{x}`" for x in pngs) + ".", ""]


def block_paper_fields(_name) -> list[str]:
    """Per scene of bench_paper: the placement per model and the weighted/unweighted
    pairs (FLIP, and the equal-FLIP storage ratio interpolated on the dense front)."""
    path, d = P.result("bench_paper")
    if d is None:
        return missing("bench_paper")
    L = []
    for key, sc in d.get("scenes", {}).items():
        if "skipped" in sc:
            L += [f"{key}: skipped ({sc['skipped']}).", ""]
            continue
        pl, wp = sc.get("placement"), sc.get("weight_pairs")
        if not pl and not wp:
            continue
        s = sc["scene"]
        L += [f"{s['name']} ({'x'.join(map(str, s['shape']))}), {sc['timed_size']}x"
              f"{sc['timed_size']}:", ""]
        if pl:
            names = list(dict.fromkeys(k for e in pl.values() for k in e["flip"]))
            L += table(["model", "samples", *[f"FLIP {k}" for k in names], "best"],
                       [[m, str(e["count"]), *[fnum(e["flip"].get(k), ".4f") for k in names],
                         e["best"]] for m, e in pl.items()], "lr" + "r" * len(names) + "l")
            L.append("")
        if wp:
            L += table(["fit", "weights", "FLIP unweighted", "FLIP weighted",
                        "weighted / unweighted", "storage x interp (u / w)"],
                       [[e["unweighted"], e["weights"], fnum(e["flip"][0], ".4f"),
                         fnum(e["flip"][1], ".4f"), fnum(e["flip_ratio"], ".3f"),
                         f"{fx(e['storage_ratio_interp'][0])} / "
                         f"{fx(e['storage_ratio_interp'][1])}"] for e in wp], "llrrrr")
            L.append("")
        L += _fronts_line(sc)
    if not L:
        return ["(bench_paper.json predates the placement and weight measurements.)", "",
                source_line("bench_paper", d)]
    return [*L, "storage x interp: the dense grid of the fit's FLIP, interpolated log-log "
            "on the dense front, over the fit (- when the front does not bracket it).", "",
            source_line("bench_paper", d)]


#: "At the bare-march floor" is said of a field only when its render measured within
#: this factor of the bare march (the issue-7 target for the fitted render).
FLOOR_FACTOR = 1.25


def floor_sentence(rows: dict) -> str:
    """Which fields rendered within `FLOOR_FACTOR` of the bare march, and how far the
    others are (each field's own measured ``render_vs_bare``)."""
    near, far = [], []
    for k, r in rows.items():
        x = r.get("render_vs_bare")
        if r.get("kind") not in ("dense", "fitted") or x is None or r.get("render_of") or \
                r.get("build") == "naive":
            continue
        (near if x <= FLOOR_FACTOR else far).append(f"{k} {fnum(x, '.2f')}x")
    return (f"Render against the bare march (measured, x floor): within {FLOOR_FACTOR:g}x, "
            + (", ".join(near) or "none") + "; slower, " + (", ".join(far) or "none") + ".")


#: The bench_paper targets the README's summary shows, by key, in this order.
PAPER_TARGETS = (
    ("storage", "storage, dense / fitted at equal FLIP", ">= 1000x"),
    ("precompute_naive", "precompute, naive dense / fitted at equal FLIP", ">= 50x"),
    ("precompute_sweep", "precompute, best (swept) dense / fitted at equal FLIP", ">= 10x"),
    ("render_dense", "render, dense trilinear / fitted", ">= 4x"),
    ("render_bare", "render, fitted / bare march", "<= 1.25x"),
    ("flip_exact", "image error, best fitted / exact SH", "<= 2x"))


def _target_key(t: dict) -> str | None:
    if t.get("key"):
        return t["key"]
    name = t.get("target", "")
    if "interpolated" in name:
        return None  # the older runs' interpolated rows; their headline is the discrete
    for key, words in (("storage", "storage"), ("precompute_naive", "naive"),
                       ("precompute_sweep", "swept"), ("render_dense", "dense trilinear"),
                       ("render_bare", "bare march"), ("flip_exact", "exact-SH")):
        if words in name:
            return key
    return None


def _paper_target_cell(t: dict | None) -> str:
    if t is None:
        return "-"
    v = fx(t.get("measured"))
    if t.get("discrete") is not None:
        v += f" (discrete {fx(t['discrete'])})"
    return f"{v}, {reached(t.get('reached'))}"


def block_paper_targets(_name) -> list[str]:
    path, d = P.result("bench_paper")
    if d is None:
        return missing("bench_paper")
    scenes = [(k, s) for k, s in d.get("scenes", {}).items() if "targets" in s]
    if not scenes:
        return ["(bench_paper.json has no measured scene.)"]
    by = {k: {_target_key(t): t for t in s["targets"]} for k, s in scenes}
    hdr = ["target", "want"] + [s["scene"]["name"] for _, s in scenes]
    rows = [[what, want] + [_paper_target_cell(by[k].get(key)) for k, _ in scenes]
            for key, what, want in PAPER_TARGETS]
    interp = any(t.get("discrete") is not None for s in scenes for t in s[1]["targets"])
    note = ("Each cell: the measured ratio, and whether it reaches the target. At equal "
            "FLIP the headline is the dense grid interpolated log-log on the dense front "
            "to the fitted field's FLIP (the discrete match, the next grid run whose FLIP "
            "is at most the fit's, in brackets); a target is reached only by the "
            "interpolated figure." if interp else
            "Each cell: the measured ratio at equal FLIP over the configurations run "
            "(discrete matches: an older run, before the interpolated headline), and "
            "whether it reaches the target.")
    skipped = [f"{k}: {s['skipped']}" for k, s in d.get("scenes", {}).items()
               if "skipped" in s]
    for key, what in (("wdas", "the Disney cloud"), ("smoke", "the smoke plume")):
        if key not in d.get("scenes", {}) and (key == "wdas" or "sizes" in d):
            skipped.append(f"{what} was not run for this result")
    return [*table(hdr, rows, "ll" + "r" * len(scenes)), "", note
            + (" Skipped: " + "; ".join(skipped) + "." if skipped else ""), "",
            *_field_targets(scenes), f"Sizes: {_scene_sizes(d)}.", "",
            source_line("bench_paper", d)]


#: Issue 11's targets (bench_paper's ``field_targets``), by key, in this order.
FIELD_TARGET_ROWS = (
    ("flip_at", "best field FLIP"),
    ("storage", "storage, dense / field at equal FLIP"),
    ("precompute", "precompute, that field / swept dense at equal FLIP"),
    ("flip_exact", "best field FLIP / exact SH"),
    ("render_bare", "render, fastest Tucker field / bare march"))


def _field_targets(scenes) -> list[str]:
    """Issue 11's targets per scene (each cell: measured, reached, and the field), or
    nothing for a result that predates them."""
    have = [(k, s) for k, s in scenes if s.get("field_targets")]
    if not have:
        return []
    by = {k: {t["key"]: t for t in s["field_targets"]} for k, s in have}
    want = {t["key"]: t["want"] for _, s in have for t in s["field_targets"]}

    def cell(t):
        if t is None:
            return "-"
        v = fnum(t["measured"], ".4f") if t["key"] == "flip_at" else fx(t.get("measured"))
        return f"{v}, {reached(t.get('reached'))} ({t.get('pair') or '-'})"

    rows = [[what, want.get(key, "-")] + [cell(by[k].get(key)) for k, _ in have]
            for key, what in FIELD_TARGET_ROWS if key in want]
    return ["Fitted fields against issue 11's targets (storage and precompute at the "
            "largest storage ratio among the fields at FLIP <= 0.01, among all the fields "
            "the dense front brackets when none is; the field in brackets):", "",
            *table(["target", "want"] + [s["scene"]["name"] for _, s in have], rows,
                   "ll" + "r" * len(have)), ""]
