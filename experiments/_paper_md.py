"""bench_paper.md: the Markdown of a bench_paper result (``experiments/results/
bench_paper.json``), per scene its rows, the equal-FLIP tables, the placement and
weighted pairs, the plots and the targets of issues 7 and 11; a function of the JSON
alone.
"""

from __future__ import annotations

from ._fronts import FIELD_TARGETS
from ._results import fmt_bytes, fnum

#: The paper's figures (Bin Zafar et al. 2006): dense 30 MB -> fitted 28 kB, precompute
#: 47 min -> 55 s, render 4x faster than trilinear lookups in the dense grid (``paper``
#: in bench_paper's JSON).
PAPER = dict(storage_ratio=30e6 / 28e3, precompute_ratio=47 * 60 / 55, render_ratio=4.0)


def scene_markdown(res: dict, a) -> str:
    s = res["scene"]
    L = [f"### {s['name']} ({'x'.join(map(str, s['shape']))} voxels, {s['bands']} SH bands)",
         "", *([f"Note: {res['note']}.", ""] if res.get("note") else []),
         f"Render times and image error (FLIP, PSNR) both at {s['size'][0]}x{s['size'][1]}"
         " (timed_size = error_size), against the reference "
         f"({s['reference_directions']} directions). Ratios are to the dense grid with "
         f"{res['dense_baseline']} nodes along the longest axis (x: dense / row; render "
         "x bare: row / bare march); compile s: precompute + render compilation, apart "
         "from the times; render s: median of the compiled calls, interleaved with the bare"
         " march. † naive build timed on a node subset and extrapolated by lookups.",
         "",
         "| method | storage | precompute s | render s | compile s | field rel RMS | FLIP |"
         " PSNR dB | storage x | precompute x naive | precompute x sweep | render x |"
         " render x bare |",
         "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    L += _row_lines(res["rows"])
    L += _equal_error_lines(res["equal_error"])
    L += _fit_lines(res)
    L += _target_lines(res)
    return "\n".join(L)


def _row_lines(rows: dict) -> list[str]:
    """The scene's rows, one a line of its table."""
    L = []
    for name, r in rows.items():
        im = r.get("image", {})
        rs = r.get("render_s")
        rs_txt = fnum(rs, ".3f") if rs is not None else (
            f"{fnum(r.get('render_s_once'), '.1f')} (once)"
            if r.get("render_s_once") is not None else "-")
        pre = fnum(r.get("precompute_s"), ".2f") + ("†" if r.get("extrapolated") else "")
        L.append(
            f"| {name} | {fmt_bytes(r.get('storage_bytes'))} | {pre} | {rs_txt}"
            f" | {fnum(_compile(r), '.1f')} | {fnum(r.get('field_rel_rms'), '.4f')}"
            f" | {fnum(im.get('flip'), '.4f')} | {fnum(im.get('psnr_db'), '.2f')}"
            f" | {fnum(r.get('storage_ratio'), '.3g')}"
            f" | {fnum(r.get('precompute_ratio_naive'), '.3g')}"
            f" | {fnum(r.get('precompute_ratio_sweep'), '.3g')}"
            f" | {fnum(r.get('render_ratio'), '.2f')} | {fnum(r.get('render_vs_bare'), '.2f')} |")
    return L


def _equal_error_lines(eq: dict) -> list[str]:
    """The equal-FLIP tables: each grid's smallest fit, each fit's dense grid (the dense
    front interpolated, the headline, and the discrete match)."""
    L = ["", "**At equal image error** (" + eq["definition"] + "):", "",
          "| dense grid | its FLIP | smallest fit with FLIP <= | its FLIP | storage x |"
          " fastest such fit | precompute x naive | precompute x sweep | render x |",
          "|---|---:|---|---:|---:|---|---:|---:|---:|"]
    for e in eq["fit_matching_dense"]:
        if e.get("fit"):
            L.append(f"| {e['dense']} | {fnum(e['dense_flip'], '.4f')} | {e['fit']} |"
                     f" {fnum(e['fit_flip'], '.4f')} | {fnum(e['storage_ratio'], '.3g')} |"
                     f" {e['fastest_fit']} | {fnum(e['precompute_ratio_naive'], '.3g')}"
                     f"{'†' if e['naive_extrapolated'] else ''} |"
                     f" {fnum(e['precompute_ratio_sweep'], '.3g')} |"
                     f" {fnum(e['render_ratio'], '.2f')} |")
        else:
            L.append(f"| {e['dense']} | {fnum(e['dense_flip'], '.4f')} | none (best: "
                     f"{e['best_fit']}, FLIP {fnum(e['best_fit_flip'], '.4f')}) | - | - | - |"
                     " - | - | - |")
    L += ["", "(interp, the headline: the dense grid of exactly the fit's FLIP, its storage, "
          "build and render times interpolated log-log in FLIP between the two grids of the"
          " dense front that bracket it; discrete: the smallest grid run with FLIP <= the "
          "fit's.)", "",
          "| fitted field | its FLIP | storage x interp | precompute x naive interp |"
          " precompute x sweep interp | render x interp | between |"
          " smallest dense grid with FLIP <= | its FLIP |"
          " storage x | precompute x naive | precompute x sweep | render x |",
          "|---|---:|---:|---:|---:|---:|---|---|---:|---:|---:|---:|---:|"]
    for e in eq["dense_matching_fit"]:
        ip = e.get("interp") or {}
        between = " / ".join(ip["between"]) if ip.get("bracketed") else (
            "not bracketed (" + ("worse than the coarsest grid"
                                 if ip.get("side") == "above" else
                                 "better than the finest grid") + ")")
        head = (f"| {e['fit']} | {fnum(e['fit_flip'], '.4f')} |"
                f" {fnum(e.get('storage_ratio_interp'), '.3g')} |"
                f" {fnum(e.get('precompute_ratio_naive_interp'), '.3g')} |"
                f" {fnum(e.get('precompute_ratio_sweep_interp'), '.3g')} |"
                f" {fnum(e.get('render_ratio_interp'), '.2f')} | {between} |")
        if e.get("dense"):
            L.append(head + f" {e['dense']} | {fnum(e['dense_flip'], '.4f')} |"
                     f" {fnum(e['storage_ratio'], '.3g')} |"
                     f" {fnum(e['precompute_ratio_naive'], '.3g')}"
                     f"{'†' if e['naive_extrapolated'] else ''} |"
                     f" {fnum(e['precompute_ratio_sweep'], '.3g')} |"
                     f" {fnum(e['render_ratio'], '.2f')} |")
        else:
            L.append(head + " none of the grids run | - | - | - | - | - |")
    return L


def _fit_lines(res: dict) -> list[str]:
    """The placement per model, the weighted pairs and the plots."""
    s = res["scene"]
    L = []
    pl = res.get("placement") or {}
    if pl:
        names = list(dict.fromkeys(k for e in pl.values() for k in e["flip"]))
        L += ["", "**Placement per model** (unweighted, FLIP at the probe count; the best "
              "is run at every count beside the paper's isosurface placement):", "",
              "| model | samples | " + " | ".join(names) + " | best |",
              "|---|---:|" + "---:|" * len(names) + "---|"]
        for m, e in pl.items():
            L.append(f"| {m} | {e['count']} | " + " | ".join(
                fnum(e["flip"].get(k), ".4f") for k in names) + f" | {e['best']} |")
    wp = res.get("weight_pairs") or []
    if wp:
        L += ["", "**Weighted against unweighted** (`[fit] weights`; each pair: same model, "
              "samples and placement; storage x interp: the dense grid of the fit's FLIP "
              "on the dense front / the fit):", "",
              "| fit | weights | FLIP unweighted | FLIP weighted | weighted / unweighted |"
              " field rel RMS (u / w) | precompute s (u / w) | storage x interp (u / w) |",
              "|---|---|---:|---:|---:|---|---|---|"]
        for e in wp:
            L.append(f"| {e['unweighted']} | {e['weights']} | {fnum(e['flip'][0], '.4f')} |"
                     f" {fnum(e['flip'][1], '.4f')} | {fnum(e['flip_ratio'], '.3f')} |"
                     f" {fnum(e['field_rel_rms'][0], '.3f')} /"
                     f" {fnum(e['field_rel_rms'][1], '.3f')} |"
                     f" {fnum(e['precompute_s'][0], '.2f')} /"
                     f" {fnum(e['precompute_s'][1], '.2f')} |"
                     f" {fnum(e['storage_ratio_interp'][0], '.3g')} /"
                     f" {fnum(e['storage_ratio_interp'][1], '.3g')} |")
    for png in res.get("plots", []):
        L += ["", f"![Pareto fronts, {s['name']}]({png})"]
    return L


def _target_lines(res: dict) -> list[str]:
    """Issue 7's targets and issue 11's."""
    L = ["", "**Targets** (measured in this run; at equal FLIP the interpolated figure is "
          "the measurement, the discrete match beside it; reached only by the former):", "",
          "| target | want | measured | reached | pair | discrete | discrete pair |",
          "|---|---|---:|---|---|---:|---|"]
    for t in res["targets"]:
        L.append(f"| {t['target']} | {t['want']} | {fnum(t['measured'], '.3g')} |"
                 f" {_yes(t['reached'])} |"
                 f" {t.get('pair') or '-'} | {fnum(t.get('discrete'), '.3g')} |"
                 f" {t.get('discrete_pair') or '-'} |")
    ft = res.get("field_targets") or []
    if ft:
        L += ["", "**Issue 11's targets** (fitted fields; at FLIP <= "
              f"{FIELD_TARGETS['flip_at']:g} where a field reaches it; the dense front "
              "interpolated log-log):", "",
              "| target | want | measured | reached | field |", "|---|---|---:|---|---|"]
        for t in ft:
            L.append(f"| {t['target']} | {t['want']} | {fnum(t['measured'], '.3g')} |"
                     f" {_yes(t['reached'])} | {t.get('pair') or '-'} |")
    return L


def _yes(reached) -> str:
    return "yes" if reached else ("no" if reached is False else "-")


def _compile(r):
    c = [x for x in (r.get("compile_s"), r.get("precompute_compile_s")) if x is not None]
    return sum(c) if c else None


def _runs_lines(result: dict) -> list[str]:
    """The processes a merged result came from (``runs``), each with its commit, command,
    wall time and load; nothing for a single run."""
    runs = result.get("runs") or []
    if not runs:
        return []
    return ["Scenes measured as separate processes on the same machine (each scene's "
            "own commit and load are in its `scene_machine`):", ""] + [
        f"- `{r['command']}` at `{r['git'][:9]}`{' (dirty)' if r['dirty'] else ''}: "
        f"{', '.join(r['scenes'])}, {r['wall_s'] / 60:.1f} min, load "
        f"{r['loadavg_start'][0]:.1f} -> {r['loadavg_end'][0]:.1f}" for r in runs] + [""]


def markdown(result: dict, a) -> str:
    m = result["machine"]
    L = ["# The paper's table, measured", "",
         f"`python -m experiments.bench_paper{' --quick' if a.quick else ''}` on "
         f"{m['cpus']} CPU cores ({m['cpu']}), {m['dtype']}, jax {m['jax']}"
         f" ({m['backend']}); load average "
         f"{' / '.join(f'{x:.1f}' for x in m['loadavg_start'])} at the start, "
         f"{' / '.join(f'{x:.1f}' for x in result['loadavg_end'])} at the end; "
         f"{result['wall_s'] / 60:.1f} min wall ("
         + ", ".join(f"{k} {r['wall_s'] / 60:.1f} min" for k, r in result["scenes"].items()
                     if "wall_s" in r) + ").", "",
         *_runs_lines(result),
         f"Paper (2006): storage {PAPER['storage_ratio']:.0f}x smaller (30 MB -> 28 kB), "
         f"precompute {PAPER['precompute_ratio']:.0f}x faster (47 min -> 55 s), render "
         f"{PAPER['render_ratio']:.0f}x faster than trilinear lookups in the dense grid.", ""]
    for key, res in result["scenes"].items():
        if "skipped" in res:
            L += [f"### {key}", "", f"Skipped: {res['skipped']}", ""]
        else:
            L += [scene_markdown(res, a), ""]
    return "\n".join(L)


# --------------------------------------------------------------------------------------
