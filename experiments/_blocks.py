"""The report's blocks (`BLOCKS`: name -> generator and the results it reads) and the
generators of every block but bench_paper's (`experiments._paper_blocks`).
"""

from __future__ import annotations

from collections.abc import Callable

from . import _provenance as P
from ._paper_blocks import _flip, block_paper_fields, block_paper_table, block_paper_targets
from ._tables import fbytes, fnum, fspread, fx, missing, reached, source_line, table

# --------------------------------------------------------------------------------------
# bench_vs_mitsuba


def block_mitsuba(_name) -> list[str]:
    path, d = P.result("bench_vs_mitsuba")
    if d is None:
        return missing("bench_vs_mitsuba")
    if "new_view" not in d:
        return ["(bench_vs_mitsuba.json predates the fair comparison: rerun "
                "`python -m experiments.bench_vs_mitsuba`.)", "", source_line(
                    "bench_vs_mitsuba", d)]
    rows = []
    for k, rel in d["relight"].items():
        m = rel["mitsuba"]
        rows.append([f"relight ({k} transfer images)",
                     fnum(rel["relit_vs_reference"]["flip"], ".4f"),
                     f"{fnum(rel['relight']['relight_s'] * 1e3, '.2f')} ms",
                     _mitsuba_cell(m), fx(rel.get("mitsuba_over_relight")),
                     f"{fnum(rel['transfer_images']['transfer_images_s'], '.3f')} s once; "
                     f"break-even {fnum(rel.get('break_even_relights'), '.2g')} relights"])
    for k, m in d["new_view"].items():
        meth = d["methods"][k]
        rows.append([f"new view ({k}, full render)", fnum(m["flip_target"], ".4f"),
                     f"{fnum(meth['render_s'], '.3f')} s", _mitsuba_cell(m),
                     fx(m.get("mitsuba_over_ours")), "-"])
    s = d["timed_size"]
    faster = [k for k, m in d["new_view"].items() if (m.get("mitsuba_over_ours") or 0) > 1]
    slower = [k for k, m in d["new_view"].items() if m.get("mitsuba_over_ours") is not None
              and m["mitsuba_over_ours"] <= 1]
    rel = [r.get("mitsuba_over_relight") for r in d["relight"].values()
           if r.get("mitsuba_over_relight") is not None]
    above = [k for k, m in list(d["new_view"].items()) + [
        (f"relight {k}", r["mitsuba"]) for k, r in d["relight"].items()]
        if m.get("render_s") is not None and not m.get("reached")]
    summary = ("In words: relighting was " + (f"{fnum(min(rel))}x to {fnum(max(rel))}x"
                                              if rel else "not compared")
               + " faster than Mitsuba at equal FLIP; a full render from a new view was "
               + (f"faster than Mitsuba for {', '.join(faster)}" if faster else "")
               + (" and " if faster and slower else "")
               + (f"slower for {', '.join(slower)}" if slower else "")
               + (f". Mitsuba's timed images came out slightly above the target FLIP for "
                  f"{', '.join(above)} (the spp is interpolated on a noisy sweep), which "
                  "favours Mitsuba." if above else "."))
    return [f"{d['scene']['name']} ({'x'.join(map(str, d['scene']['shape']))} voxels), "
            f"{s}x{s} for every time and every FLIP; Mitsuba 3 `{d['mitsuba_variant']}` at "
            "equal FLIP: its images scored against our reference averaged over each pixel "
            "(its box filter), ours against our pixel-centre reference; spp interpolated "
            "log-log between the bracketing spp of its sweep, the best of four samplers, "
            "render timed apart from scene load (median of the timed renders, whose "
            "images are the ones scored):", "",
            *table(["ours", "FLIP", "our time", "Mitsuba at that FLIP", "Mitsuba / ours",
                    "transfer-image pass"], rows, "lrrrrl"), "", summary, "",
            source_line("bench_vs_mitsuba", d)]


def _mitsuba_cell(m: dict) -> str:
    if m.get("render_s") is None:
        return m.get("note", "not reached")
    return (f"{fnum(m['render_s'], '.3f')} s ({m['sampler']}, {m['spp']} spp; FLIP "
            f"{fnum(m['timed_flip'], '.4f')}{'' if m['reached'] else ', above the target'})")


def block_mitsuba_full(_name) -> list[str]:
    path, d = P.result("bench_vs_mitsuba")
    if d is None:
        return missing("bench_vs_mitsuba")
    if "new_view" not in d:
        return block_mitsuba(_name)
    L = block_mitsuba(_name)[:-1]
    pdx = d["pixel_definition"]
    L += [f"Pixel definition: Mitsuba at {pdx['mitsuba_spp']} spp has FLIP "
          f"{fnum(pdx['vs_pixel_average']['flip'], '.4f')} against the pixel-averaged "
          f"reference and {fnum(pdx['vs_pixel_centre']['flip'], '.4f')} against the "
          "pixel-centre one (the two references differ by FLIP "
          f"{fnum(pdx['pixel_average_vs_centre']['flip'], '.4f')}).", "",
          "Mitsuba's sweep (first sky; FLIP the mean of two seeds against the "
          "pixel-averaged reference; render s after a warm-up at that spp):", ""]
    samplers = d["mitsuba"]["samplers"]
    spps = sorted({r["spp"] for s in samplers.values() for r in s["sweep"]})
    rows = []
    for spp in spps:
        row = [str(spp)]
        for s in samplers.values():
            r = next((r for r in s["sweep"] if r["spp"] == spp), None)
            row.append("-" if r is None else
                       f"{fnum(r.get('flip', _flip(r)), '.4f')} / {fnum(r['render_s'], '.3f')} s")
        rows.append(row)
    L += table(["spp", *[f"{k} FLIP / s" for k in samplers]], rows)
    L += ["", "Our methods (renders interleaved with the bare march):", ""]
    rows = []
    for k, m in d["methods"].items():
        rows.append([k, fnum(m.get("precompute_s"), ".3g"), fspread(m), fx(m.get("x_bare")),
                     fnum((m.get("vs_reference") or {}).get("flip"), ".4f"),
                     str(m.get("timed_size", "-")), str(m.get("error_size") or "-")])
    L += table(["method", "precompute s", "render s", "x bare", "FLIP", "timed size",
                "error size"], rows)
    return [*L, "", source_line("bench_vs_mitsuba", d)]


# --------------------------------------------------------------------------------------
# bench_render, bench_speed_error


def block_render(_name) -> list[str]:
    path, d = P.result("bench_render")
    if d is None:
        return missing("bench_render")
    L = []
    for label, sc in d.get("scenes", {}).items():
        rows = []
        for k, r in sc["methods"].items():
            if "skipped" in r:
                rows.append([k, "skipped", "-", "-", "-", "-", "-"])
                continue
            ts = r.get("timed_size", r.get("size"))
            es = r.get("error_size", (r.get("vs_reference") or {}).get("size"))
            rs = fspread(r)
            if r.get("render_s_est") is not None:
                rs += f" (at {ts}; est. {fnum(r['render_s_est'], '.1f')} at {r['est_size']})"
            bare = sc["methods"]["bare_march"]["render_s"]
            rows.append([k, rs, fx(r["render_s"] / bare), fnum(r.get("compile_s"), ".2f"),
                         fnum((r.get("vs_reference") or {}).get("flip"), ".4f"),
                         str(ts), str(es or "-")])
        L += [f"{label} ({'x'.join(map(str, sc['shape']))}):", "",
              *table(["method", "render s", "x bare", "compile s", "FLIP", "timed size",
                      "error size"], rows), ""]
    return [*L, source_line("bench_render", d)]


def block_speed_error(name) -> list[str]:
    key = "bench_speed_error" + next((f"_{c}" for c in ("wdas", "smoke") if name.endswith(c)),
                                     "")
    path, d = P.result(key)
    if d is None:
        return missing(key)
    L = []
    fl = d.get("render_floor")
    if fl:
        rows = [[k, fspread(v), fnum(v.get("compile_s"), ".2f"), fx(v.get("x_bare")),
                 fx(v.get("dense_over_this"))] for k, v in fl["rows"].items()]
        L += [f"Render against its floor ({fl['size']}x{fl['size']}, {fl.get('note', '')}):",
              "", *table(["method", "render s", "compile s", "x bare march", "dense / this"],
                         rows), ""]
    rl = d.get("relighting")
    if rl:
        es = rl.get("error_size")
        L.append(f"Relighting ({rl['pair'][0]} -> {rl['pair'][1]}, field {rl['field']}): "
                 f"transfer images {fnum(rl['transfer_images_s'], '.3f')} s once, relight "
                 f"{fnum(rl['relight_s'] * 1e3, '.2f')} ms, fresh render "
                 f"{fnum(rl['fresh_render_s'], '.3f')} s, timed at {rl['size']}x{rl['size']}; "
                 f"relit FLIP {fnum(rl['relit_image']['flip'], '.4f')} at {es}x{es}.")
        mt = rl.get("mitsuba", {})
        if mt.get("available") and "match" in mt:
            m = mt["match"]
            L.append(f"Mitsuba 3 at that FLIP: {_mitsuba_cell(m)}; "
                     f"x{fnum(mt.get('mitsuba_over_relight'))} the relight, "
                     f"x{fnum(mt.get('mitsuba_over_fresh'))} our fresh render; break-even "
                     f"{fnum(mt.get('break_even_relights'), '.2g')} relights.")
        elif mt.get("available"):
            L.append(f"Mitsuba 3 ({mt['variant']}): {mt['render_spp']} spp at "
                     f"{mt['size']}x{mt['size']}, {fnum(mt['render_s'], '.3f')} s (an older "
                     "run: the next power of two of the sweep, scored at the error size "
                     "against the pixel-centre reference).")
        L.append("")
    tg = d.get("targets", [])
    if tg:
        L += table(["target", "want", "measured", "reached"],
                   [[t["target"], t["want"], fnum(t.get("measured")), reached(t.get("reached"))]
                    for t in tg], "llrl") + [""]
    s, e = d.get("size"), d.get("error_size")
    L.append(f"Sizes: sweeps timed at {s}x{s}, FLIP at {e}x{e}.")
    return [*L, "", source_line(key, d)]


# --------------------------------------------------------------------------------------
# The default run


def block_default_run(_name) -> list[str]:
    d = P.load(P.DEFAULT_METRICS)
    if d is None:
        return ["(no results: `docs/default_metrics.json` is absent; made by "
                "`python -m experiments.report --record-default`.)"]
    rows = []
    bare = (d.get("render") or {}).get("bare_march_s")
    for k, m in d["methods"].items():
        im = m.get("image", {})
        r = m.get("render_s")
        rows.append([k, fbytes(m.get("storage_bytes")), fnum(m.get("precompute_s"), ".2f"),
                     fnum(r, ".3f"), fnum(None if r is None or not bare else r / bare, ".2f"),
                     fnum(m.get("compile_s"), ".2f"),
                     fnum(m.get("field_rel_rms"), ".4f"),
                     fnum(im.get("psnr_db"), ".2f", none="inf"), fnum(im.get("flip"), ".4f")])
    s, img, lt = d["scene"], d["image"], d.get("lighting") or {}
    light = []
    if lt.get("sun_mode") == "direct":
        light.append("a direct sun")
    if lt.get("phase_g"):
        light.append(f"Henyey-Greenstein g = {lt['phase_g']:g}")
    p = P.provenance(d)
    src = ("Source: `docs/default_metrics.json` (`shfit run configs/default.toml`), "
           + (f"commit `{p['commit'][:9]}`" + (" with uncommitted changes" if p["dirty"]
                                               else "") if p["commit"] else
              "no recorded commit")
           + f"; {d['machine'].get('cpus', '?')}-core CPU, {d['machine'].get('dtype')}"
           + (f", load average {p['load'][0]:.1f} at the start" if p["load"][0] is not None
              else "")
           + f"; {fnum(d.get('wall_s'), '.0f')} s wall; times are CPU wall seconds.")
    return [f"{s['name']} {'x'.join(map(str, s['shape']))}, {img['width']}x{img['height']}, "
            f"{d.get('sh_bands')} SH bands" + (", " + ", ".join(light) if light else "")
            + "; render times exclude compilation"
            + (f" (x bare march: over the same march with no field, {bare:.3f} s)" if bare
               else "") + ", FLIP is HDR-FLIP against the reference:",
            "", *table(["method", "storage", "precompute s", "render s", "x bare march",
                        "compile s", "field rel RMS", "PSNR dB", "FLIP"], rows), "", src]


# --------------------------------------------------------------------------------------
# Provenance of everything the blocks read


def block_provenance(_name) -> list[str]:
    rows = []
    for name in SOURCES:
        path, d = P.result(name)
        rel = str(path.relative_to(P.ROOT))
        if d is None:
            rows.append([f"`{rel}`", "absent", "-", "-", "-", "-"])
            continue
        p = P.provenance(d)
        rows.append([f"`{rel}`", f"`{p['commit'][:9]}`" if p["commit"] else "none recorded",
                     "-" if p["dirty"] is None else ("yes" if p["dirty"] else "no"),
                     f"`{p['command']}`" if p["command"] else "-",
                     f"{p['cpus'] or '?'}-core CPU" + (f" ({p['backend']})" if p["backend"]
                                                      else ""),
                     " / ".join(fnum(x, ".1f") for x in p["load"])])
    return [*table(["result", "commit", "dirty", "command", "device", "load start / end"],
                   rows, "llllll"), "",
            "Every absolute time is CPU wall seconds on that machine (no GPU was lent for "
            "these runs); `python -m experiments.report` also prints which results are "
            "stale (a `shfit` definition its script reaches changed in code since its "
            "commit)."]


# --------------------------------------------------------------------------------------
# bench_bounces


#: The bounce counts the bounces block shows (those a run measured among them).
BOUNCE_COLUMNS = (1, 2, 3, 4, 8, 16)


def block_bounces(name) -> list[str]:
    """Per cloud and g: the truncation error of N bounces against the converged image,
    the fields' own error, the bounces a cloud needs, and what a bounce costs."""
    path, d = P.result("bench_bounces")
    if d is None:
        return missing("bench_bounces")
    clouds = [c for c in d.get("clouds", []) if "rows" in c]
    if not clouds:
        return ["(no cloud measured in `experiments/results/bench_bounces.json`.)"]
    ns = [n for n in BOUNCE_COLUMNS if any(r["N"] == n for c in clouds for r in c["rows"])]
    head = (["cloud", "g"] + [f"N = {n}" for n in ns]
            + ["dense / local own FLIP", "N needed (dense / global / local)",
               "one bounce s", "grid vs 2x grid FLIP"])
    rows = []
    for c in clouds:
        by_n = {r["N"]: r for r in c["rows"]}
        own, need = c.get("own_error", {}), c.get("bounces_needed", {})
        rg = c.get("reference_grid") or {}
        vs = (rg.get("methods_grid_vs_reference_grid") or {}).get("flip")
        rows.append([
            f"{c['scene']} ({'x'.join(map(str, c['shape']))}, grid "
            f"{'x'.join(map(str, c['grid']))})", f"{c['phase_g']:g}",
            *[fnum(by_n[n]["truncation"]["flip"], ".4f") if n in by_n else "-" for n in ns],
            " / ".join(fnum(own.get(m, {}).get("flip"), ".4f") for m in ("dense", "local")),
            " / ".join(fnum(need.get(m, {}).get("flip"), "d", "> " + str(max(by_n)))
                       for m in ("dense", "global", "local")),
            fnum(c["bounce"]["bounce_s"], ".2f"),
            fnum(vs, ".4f") + (f" (N = {rg['bounces']})" if vs is not None else "")])
    m = d.get("machine", {})
    return [f"HDR-FLIP of exact single scattering plus bounces 2..N against the converged "
            f"image (bench_bounces: albedo {d.get('albedo')}, sky and direct sun, "
            f"{clouds[0]['size'][0]}x{clouds[0]['size'][1]}); a field's own error is its "
            "single scattering against the reference's; *N needed*: the smallest N whose "
            "truncation FLIP is below the field's own:", "",
            *table(head, rows, "ll" + "r" * (len(head) - 2)), "",
            f"Source: `{path.relative_to(P.ROOT)}`; {m.get('cpus', '?')}-core CPU, "
            f"{m.get('dtype', '?')}; each cloud's commit and load in its own `machine`."]


# --------------------------------------------------------------------------------------
# bench_scale

#: The image errors the scale block shows (those the series measured among them).
SCALE_FLIPS = ("0.02", "0.03")
#: The methods in the scale block's storage table, in order.
SCALE_METHODS = ("dense", "tucker", "local", "octree", "global", "exact_sh")


def _scale_cell(e) -> str:
    if not e:
        return ""
    if e.get("bracketed"):
        return fbytes(e.get("storage_bytes"))
    if e.get("side") == "above":
        return "<= " + fbytes((e.get("bound") or {}).get("storage_bytes"))
    return "none"


def block_scale(_name) -> list[str]:
    """bench_scale: the answer to the paper's claim, each method's storage at equal FLIP
    against the cloud's size, and every stage's log-log slope against occupied voxels."""
    _path, d = P.result("bench_scale")
    if d is None:
        return missing("bench_scale")
    out = [f"- {a['text']}" for a in d.get("answer", {}).values() if a.get("verdict")]
    flips = [t for t in SCALE_FLIPS if t in map(str, d.get("flips", []))]
    for cloud, c in d.get("clouds", {}).items():
        lv = c["levels"]
        for t in flips:
            head = ["method"] + [f"{x['level']} ({x['occupied_voxels'] / 1e6:.2g} M occ.)"
                                 for x in lv] + ["slope vs voxels"]
            rows = []
            for m in SCALE_METHODS:
                cells = [_scale_cell(x["fronts"].get(m, {}).get(t)) for x in lv]
                if not any(cells):
                    continue
                sl = (c["slopes"]["at_flip"].get(m, {}).get(t, {})
                      .get("storage_bytes", {}).get("vs_voxels"))
                rows.append([m] + cells + [fnum(sl, ".2f")])
            out += ["", f"Storage at FLIP {t}, {cloud} cloud (each method's front"
                    " interpolated log-log; `<=`: every point is better, the smallest"
                    " bounds it; `none`: no point reaches it):", "", *table(head, rows)]
        if len(lv) < 2:
            out += ["", f"{cloud} cloud: one size measured ({lv[0]['level'] if lv else '-'}),"
                    " so no slopes."]
            continue
        rows = []
        for n, sl in c["slopes"]["stages"].items():
            key = "compute_s" if sl.get("compute_s", {}).get("vs_occupied") is not None \
                else "seconds"
            rows.append([n, fnum(sl[key]["vs_occupied"], ".2f")
                         + ("" if key == "compute_s" else " (with compiles)"),
                         fnum(sl["added_rss_bytes"]["vs_occupied"], ".2f"),
                         fnum(sl["peak_rss_bytes"]["vs_occupied"], ".2f")])
        peaks = ", ".join(
            f"{x['level']} " + fbytes(max((st.get("peak_rss_bytes") or 0)
                                          for st in x["stages"].values()))
            for x in lv)
        out += ["", f"Per stage, {cloud} cloud: log-log slope against occupied voxels of"
                " the stage's time (the method's precompute + render, compiles excluded)"
                " and of the resident memory it added and peaked at; the largest stage"
                f" peak per size: {peaks}.", "",
                *table(["stage", "time slope", "added RSS slope", "peak RSS slope"], rows)]
    commits = ", ".join(f"`{c[:9]}`" for c in d.get("commits", []) if c) or "-"
    out += ["", source_line("bench_scale", d)
            + f" Points measured at {commits}; images {d.get('size')}x{d.get('size')},"
            f" {d.get('directions')} reference and visibility directions,"
            f" {d.get('samples')} samples, {d.get('machine', {}).get('dtype', '?')}."]
    return out


def block_devices(_name) -> list[str]:
    """bench_devices: each workload's time on one and two CPU devices and the speed-up,
    per size, against issue 22's target."""
    _path, d = P.result("bench_devices")
    if d is None:
        return missing("bench_devices")
    target, work = d.get("target_speedup"), d.get("target_work", [])
    rows = []
    for r in d.get("rows", []):
        runs = r["runs"]
        for w, sp in r["speedup"].items():
            ok = (r.get("target") or {}).get(w)
            rows.append([f"{r['resolution']}^3", w,
                         fnum(runs["1dev_threads"][w]["run_s"], ".3f"),
                         fnum(runs["1dev"][w]["run_s"], ".3f"),
                         fnum(runs["2dev"][w]["run_s"], ".3f"),
                         f"{sp['vs_1dev']:.2f}x", f"{sp['vs_1dev_threads']:.2f}x",
                         reached(ok) if w in work else "-"])
    head = ["size", "work", "1 device, XLA threads s", "1 device s", "2 devices s",
            "speed-up", "vs threaded", f"target >= {fnum(target)}x"]
    return [f"Median of {d.get('repeats')} compiled calls per configuration, each in its"
            " own process (`--xla_force_host_platform_device_count`; *1 device*: Eigen"
            " single-threaded, `--xla_cpu_multi_thread_eigen=false`):", "",
            *table(head, rows, "ll" + "r" * 6), "", source_line("bench_devices", d)]


def block_viewer(_name) -> list[str]:
    """bench_viewer: each method in the page's orbit mode: its data, its agreement with
    render_image at the run's camera and at unseen ones, and its frame time in software
    WebGL beside the Python render of the same view, against issue 24's targets."""
    _path, d = P.result("bench_viewer")
    if d is None:
        return missing("bench_viewer")
    t = d["settings"]["targets"]
    rows = []
    for r in d["methods"]:
        f2, f5 = r["frame"]["256"], r["frame"]["512"]
        kind = "polynomial (uniforms)" if all(x == "poly" for x in r["terms"]) else (
            f"grid {r['terms'][0].removeprefix('grid')}"
            + (f" resampled, rel. RMS {100 * r['resample_rel_rms']:.1f}%" if r["resampled"]
               else "") + (", downsampled" if r["downsampled"] else ""))
        rows.append([r["name"], kind, fbytes(r["orbit_bytes"]),
                     f"{r['run_camera']['flip']:.4f} ({r['run_camera']['max_levels']})",
                     f"{r['unseen_flip_max']:.4f}",
                     f"{f2['page_ms']:.0f} ({f2['page_fps']:.2f} fps)",
                     fnum(f2.get("page_bare_ms"), ".0f"), f"{f2['python_ms']:.0f}",
                     fnum(f2.get("python_bare_ms"), ".0f"), f"{f5['page_ms']:.0f}",
                     f"{f5['python_ms']:.0f}",
                     reached(f2["page_fps"] >= t["fps_256"]),
                     reached(r["unseen_flip_max"] <= t["flip"])])
    head = ["method", "field in the page", "its data", "LDR-FLIP, run's camera (max levels)",
            "LDR-FLIP, unseen cameras (max)", "page 256² ms", "its bare march ms",
            "Python 256² ms", "its bare march ms", "page 512² ms", "Python 512² ms",
            f">= {fnum(t['fps_256'])} fps at 256²", f"FLIP <= {fnum(t['flip'])}"]
    page = d["page"]
    return [f"Orbit mode in headless Chromium with software WebGL (SwiftShader) on the CPU;"
            f" the page {fbytes(page['bytes'])} (target <= {fbytes(t['page_bytes'])}"
            + (f"; {'; '.join(page['notes'])}" if page["notes"] else "") + "):", "",
            *table(head, rows, "ll" + "r" * 11), "", source_line("bench_viewer", d)]


#: The converged-bounce comparison's results against Mitsuba, one per albedo (0.9 and
#: 0.999 were measured before the sweep interpolated the mean source and are to be
#: measured again, then listed here: `python -m experiments.mitsuba_allowances
#: --bounces all --g 0,0.6,0.85 --albedo A --name mitsuba_converged_aA`).
CONVERGED_MITSUBA = ("mitsuba_converged_a0.99",)


def block_converged(_name) -> list[str]:
    """bench_converged: the solvers' sweeps to each residual per cloud, and
    mitsuba_converged_*: the converged image against Mitsuba's unbounded volpath, with
    issue 23's targets (mean |diff| / mean <= 2% and FLIP <= 0.02 at g = 0 and 0.6)."""
    _path, d = P.result("bench_converged")
    if d is None:
        return missing("bench_converged")
    rows = []
    for c in d.get("solvers", []):
        by = {(r["solver"], r["tol"]): r for r in c["rows"]}
        for tol in d.get("tols", []):
            def sw(solver, by=by, tol=tol):
                r = by.get((solver, tol))
                return "-" if r is None else (f"{r['sweeps']}" if r["converged"]
                                              else f"> {r['sweeps']}")
            ratio = c.get("neumann_over_gmres", {}).get(f"{tol:g}")
            rows.append([c["scene"], f"{c['phase_g']:g}", "x".join(map(str, c["grid"])),
                         f"{tol:g}", sw("gmres"), sw("bicgstab"), sw("extrapolated"),
                         sw("neumann"), "-" if ratio is None else f"{ratio:.1f}x",
                         fnum(c["sweep_s"], ".2f")])
    head = ["cloud", "g", "grid", "residual", "GMRES", "BiCGStab", "extrapolated",
            "Neumann", "Neumann / GMRES", "one sweep s"]
    out = [f"Sweeps to each relative residual after the first bounce (albedo {d.get('albedo')},"
           " sky and direct sun, the methods' grid; issue 23's target: Neumann / GMRES >= 5"
           " at albedo 0.99):", "", *table(head, rows, "llll" + "r" * 6), "",
           source_line("bench_converged", d)]
    mrows, src = [], []
    for name in CONVERGED_MITSUBA:
        _p, m = P.result(name)
        if m is None:
            continue
        src.append(source_line(name, m))
        for r in m.get("rows", []):
            ok = (r["mean_abs_rel"] <= 0.02 and r["flip"] <= 0.02) \
                if r["g"] in (0.0, 0.6) and abs(r["albedo"] - 0.99) < 1e-6 else None
            mrows.append([r["scene"], f"{r['g']:g}", f"{r['albedo']:.3g}",
                          f"{r['global']:+.3f}", f"{r['mean_abs_rel']:.4f}",
                          f"{r['noise_mean_abs_rel']:.4f}", f"{r['flip']:.4f}",
                          f"{r['noise_flip_halves']:.4f}", reached(ok)])
    if mrows:
        head = ["scene (16^3)", "g", "albedo", "bounce light, ours - Mitsuba",
                "mean abs diff / mean", "Mitsuba noise", "FLIP", "FLIP of Mitsuba's halves",
                "target"]
        out += ["", "Converged (`bounces = \"all\"`) against Mitsuba's `volpath` with"
                " `max_depth = -1` (16 seeds x 256 spp, 16x16 pixels; the bounce light's"
                " summed difference as a fraction of ours):", "",
                *table(head, mrows, "lll" + "r" * 6), "", *src]
    return out


#: The results the blocks read (the provenance table lists them in this order).
SOURCES = ("bench_paper", "bench_vs_mitsuba", "bench_render", "bench_speed_error",
           "bench_speed_error_wdas", "bench_speed_error_smoke", "bench_bounces",
           "bench_scale", "bench_devices", "bench_converged", *CONVERGED_MITSUBA,
           "default_metrics", "bench_viewer")

#: Block name -> (generator, the results it reads).
BLOCKS: dict[str, tuple[Callable[[str], list[str]], tuple[str, ...]]] = {
    "default_run": (block_default_run, ("default_metrics",)),
    "paper_table": (block_paper_table, ("bench_paper",)),
    "paper_targets": (block_paper_targets, ("bench_paper",)),
    "paper_fields": (block_paper_fields, ("bench_paper",)),
    "mitsuba": (block_mitsuba, ("bench_vs_mitsuba",)),
    "mitsuba_full": (block_mitsuba_full, ("bench_vs_mitsuba",)),
    "render": (block_render, ("bench_render",)),
    "speed_error": (block_speed_error, ("bench_speed_error",)),
    "speed_error_wdas": (block_speed_error, ("bench_speed_error_wdas",)),
    "speed_error_smoke": (block_speed_error, ("bench_speed_error_smoke",)),
    "bounces": (block_bounces, ("bench_bounces",)),
    "scale": (block_scale, ("bench_scale",)),
    "devices": (block_devices, ("bench_devices",)),
    "converged": (block_converged, ("bench_converged", *CONVERGED_MITSUBA)),
    "viewer": (block_viewer, ("bench_viewer",)),
    "provenance": (block_provenance, SOURCES),
}
