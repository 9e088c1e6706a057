"""bench_speed_error.md: the Markdown of a bench_speed_error result (its sweeps, the
statements of where the fits lose and win, equal error on the dense front, placement,
weighted pairs, the render floor, visibility throughput, relighting and the targets); a
function of the JSON and the command line alone (`where_it_loses` of its rows).
"""

from __future__ import annotations

from ._results import fmt_bytes, fnum


def where_it_loses(rows, light_names) -> list[str]:
    """Plain statements from the measured rows."""
    out = []
    ex = {r["bands"]: r for r in rows if r["kind"] == "exact_sh"}
    if 4 in ex and "soft_sky" in light_names and "sharp_sun" in light_names:
        soft, sharp = ex[4]["image"]["soft_sky"]["flip"], ex[4]["image"]["sharp_sun"]["flip"]
        out.append(f"SH truncation: exact SH at 4 bands has FLIP {soft:.4f} under the soft "
                   f"sky but {sharp:.4f} under the sharp 3-degree sun ({sharp / soft:.1f}x): "
                   "the floor no spatial fit can go under; by band count under the sharp "
                   "sun: " + ", ".join(f"{b} bands {ex[b]['image']['sharp_sun']['flip']:.4f}"
                                      for b in sorted(ex)))
    ex = {r["bands"]: r for r in rows if r["kind"] == "exact_sh"}
    dense = [r for r in rows if r["kind"] == "dense" and r["bands"] == 4]
    fits = [r for r in rows if r["kind"] == "fitted" and r["bands"] == 4]
    for ln in light_names:
        for d in sorted(dense, key=lambda r: r["storage_bytes"]):
            ok = [f for f in fits if f["image"][ln]["flip"] <= d["image"][ln]["flip"]]
            if ok:
                f = min(ok, key=lambda r: r["storage_bytes"])
                out.append(f"{ln}: {f['label']} (FLIP {f['image'][ln]['flip']:.4f}, "
                           f"{fmt_bytes(f['storage_bytes'])}) matches {d['label']} (FLIP "
                           f"{d['image'][ln]['flip']:.4f}, {fmt_bytes(d['storage_bytes'])}): "
                           f"storage dense / fit {d['storage_bytes'] / f['storage_bytes']:.3g}x, "
                           f"render time dense / fit {d['render_s'] / f['render_s']:.2f}x")
            else:
                out.append(f"{ln}: no fitted field reaches {d['label']}'s FLIP "
                           f"{d['image'][ln]['flip']:.4f} ({fmt_bytes(d['storage_bytes'])})")
                break
    for ln in light_names:
        if 4 in ex:
            e4 = ex[4]["image"][ln]["flip"]
            bestfit = min(fits, key=lambda r: r["image"][ln]["flip"]) if fits else None
            bestd = min(dense, key=lambda r: r["image"][ln]["flip"]) if dense else None
            s = f"{ln}: exact SH (4 bands) FLIP {e4:.4f}"
            if bestfit:
                s += (f"; best fit {bestfit['label']} FLIP "
                      f"{bestfit['image'][ln]['flip']:.4f} "
                      f"({bestfit['image'][ln]['flip'] / e4:.2f}x exact)")
            if bestd:
                s += (f"; best dense {bestd['label']} FLIP {bestd['image'][ln]['flip']:.4f} "
                      f"({bestd['image'][ln]['flip'] / e4:.2f}x exact)")
            top = max(ex)
            s += (f"; exact SH with {top} bands FLIP {ex[top]['image'][ln]['flip']:.4f}")
            out.append(s)
    return out


def markdown(res, a) -> str:
    m = res["machine"]
    names = res["lights"]
    L = ["# Speed against error", "",
         f"`python -m experiments.bench_speed_error{' --quick' if a.quick else ''}"
         f"{'' if a.scene == 'default' else ' --scene ' + a.scene}` on "
         f"{m['cpus']} CPU cores ({m['cpu']}), {m['dtype']}, jax {m['jax']}; load average "
         f"{' / '.join(f'{x:.1f}' for x in m['loadavg_start'])} at the start, "
         f"{' / '.join(f'{x:.1f}' for x in res['loadavg_end'])} at the end; "
         f"{res['wall_s'] / 60:.1f} min. Scene {res['scene']['name']} "
         f"{'x'.join(map(str, res['scene']['shape']))}; render times at {a.size}^2, FLIP at "
         f"{a.error_size}^2 against each light's reference.", "",
         "## Sweeps", "",
         "| field | storage | precompute s | render s | field rel RMS | "
         + " | ".join(f"FLIP {n}" for n in names) + " |",
         "|---|---:|---:|---:|---:|" + "---:|" * len(names)]
    for r in res["rows"]:
        rs = fnum(r.get("render_s"), ".3f") + ("*" if r.get("render_extrapolated") else "") \
            if r.get("render_s") is not None else \
            f"{fnum(r.get('render_s_error_size'), '.1f')} @{a.error_size}"
        L.append(f"| {r['label']} | {fmt_bytes(r.get('storage_bytes'))} |"
                 f" {fnum(r.get('precompute_s'), '.2f')} | {rs} |"
                 f" {fnum(r.get('field_rel_rms'), '.4f')} | "
                 + " | ".join(fnum(r["image"][n]["flip"], ".4f") for n in names) + " |")
    L += ["", "\\* render timed at the error size and scaled by the shaded samples (MLS "
          "evaluates slowly).", "", "Where it loses and where it wins (measured):", ""]
    L += [f"- {s}" for s in res["statements"]]
    L += equal_error_markdown(res)
    fl = res["render_floor"]["rows"]
    L += ["", f"## Render against its floor ({res['render_floor']['size']}^2, same view, "
          f"{res['render_floor']['note']})", "",
          "| method | render s | compile s | x bare march | dense / this |",
          "|---|---:|---:|---:|---:|"]
    for k, v in fl.items():
        L.append(f"| {k} | {v['render_s']:.3f} | {fnum(v['compile_s'], '.2f')} |"
                 f" {fnum(v['x_bare'], '.2f')} | {fnum(v['dense_over_this'], '.2f')} |")
    vt = res["visibility"]
    L += ["", f"## Visibility throughput (volume {'x'.join(map(str, vt['shape']))})", "",
          f"Random-gather limit of this machine (plain gather loop, same run): "
          f"{vt['Mgathers_per_s']:.0f} M gathers/s.", "",
          "| method | M lookups/s | lookups per gather | fraction of 8-gather bound |",
          "|---|---:|---:|---:|"]
    for r in vt["rows"]:
        L.append(f"| {r['method']} | {r['Mlookups_per_s']:.1f} |"
                 f" {r['lookups_per_gather']:.3f} | {r['gather_bound_fraction']:.2f} |")
    rl = res["relighting"]
    L += ["", f"## Relighting ({rl['pair'][0]} -> {rl['pair'][1]}, {rl['size']}^2, field "
          f"{rl['field']})", "",
          f"- transfer images once: {rl['transfer_images_s']:.3f} s; relight: "
          f"{rl['relight_s'] * 1e3:.2f} ms; fresh render: {rl['fresh_render_s']:.3f} s "
          f"(x{rl['fresh_over_relight']:.0f}); relit FLIP {rl['relit_image']['flip']:.4f} "
          f"(at {rl['error_size']}^2)."]
    mt = rl["mitsuba"]
    if mt.get("available"):
        m = mt["match"]
        if m.get("render_s") is not None:
            L.append(f"- Mitsuba 3 ({mt['variant']}) at FLIP {mt['flip_target']:.4f} "
                     f"(against the pixel-averaged reference): {m['sampler']}, {m['spp']} "
                     f"spp (interpolated {m['spp_interp']:.1f}), render {m['render_s']:.3f} s"
                     f" (median of {m['repeats']}, scene load {m['load_s']:.2f} s apart), "
                     f"timed FLIP {m['timed_flip']:.4f}: x{mt['mitsuba_over_relight']:.0f} "
                     f"the relight time, x{mt['mitsuba_over_fresh']:.2f} our fresh render; "
                     f"break-even {fnum(mt['break_even_relights'], '.2g')} relights.")
        else:
            L.append(f"- Mitsuba 3: {m.get('note')}.")
    else:
        L.append(f"- Mitsuba: not compared ({mt.get('reason')}).")
    L += ["", "## Targets (measured in this run)", "",
          "| target | want | measured | reached |", "|---|---|---:|---|"]
    for t in res["targets"]:
        L.append(f"| {t['target']} | {t['want']} | {fnum(t['measured'], '.3g')} |"
                 f" {'yes' if t['reached'] else ('no' if t['reached'] is False else '-')} |")
    L += ["", "Plots: " + ", ".join(f"`{p}`" for p in res["plots"])]
    return "\n".join(L)


def _bounded(q, fmt=".3g", dense_over=True) -> str:
    """An equal-error ratio with its bound: ``<=`` / ``>=`` where the front does not
    bracket the field (`equal_errors`)."""
    v = fnum(q.get("ratio"), fmt)
    if q.get("bracket") == "coarser":
        return ("<= " if dense_over else ">= ") + v
    if q.get("bracket") == "finer":
        return (">= " if dense_over else "<= ") + v
    return v


def equal_error_markdown(res) -> list[str]:
    names = res["lights"]
    rows = [r for r in res["rows"] if r["kind"] == "fitted" and r["bands"] == 4]
    L = ["", "## Equal error on the dense front (4 bands)", "",
         "Each fit's FLIP located on the dense front (swept grids of "
         + ", ".join(str(r["resolution"]) for r in res["rows"]
                     if r["kind"] == "dense" and r["bands"] == 4)
         + " nodes on the long axis), interpolated log-log (`_common.equal_error`): "
         "storage = dense / field, precompute and render = field / dense grid of equal "
         "FLIP. `<=` / `>=` mark bounds where the front does not bracket the fit "
         "(coarser: no better than the 5-node grid; finer: better than every grid).", ""]
    for ln in names:
        L += [f"### {ln}", "",
              "| field | FLIP | storage | dense storage at FLIP | storage ratio | "
              "precompute ratio | render ratio | bracket |",
              "|---|---:|---:|---:|---:|---:|---:|---|"]
        for r in sorted(rows, key=lambda r: r["image"][ln]["flip"]):
            e = r["equal_error"][ln]
            at = e["storage"]["dense_at"]
            L.append(f"| {r['label']} | {r['image'][ln]['flip']:.4f} | "
                     f"{fmt_bytes(r['storage_bytes'])} | "
                     f"{fmt_bytes(None if at is None else int(at))} | "
                     f"{_bounded(e['storage'])} | "
                     f"{_bounded(e['precompute'], dense_over=False)} | "
                     f"{_bounded(e['render'], dense_over=False)} | "
                     f"{e['storage']['bracket']} |")
        L.append("")
    ub = res.get("unbracketed", [])
    L += ["### Bracketing", "",
          ("Every fit is bracketed by the dense front under every light." if not ub else
           f"{len(ub)} (fit, light) pairs the dense front does not bracket: "
           + "; ".join(f"{u['label']} under {u['light']} (FLIP {u['flip']:.4f}, "
                       f"{u['bracket']})" for u in ub) + "."), ""]
    L += ["## Placement per model (unweighted, 4 bands)", "",
          "Best placement (lowest FLIP averaged over the lights): "
          + ", ".join(f"{m} {s}" for m, s in res["best_placement"].items()) + ".", "",
          "| model | samples | placement | " + " | ".join(f"FLIP {n}" for n in names) + " |",
          "|---|---:|---|" + "---:|" * len(names)]
    for p in res["placement"]:
        for st, fl in p["flip"].items():
            L.append(f"| {p['model']} | {p['samples']} | {st} | "
                     + " | ".join(f"{fl[n]:.4f}" for n in names) + " |")
    L += ["", "## Weighted against unweighted (`[fit] weights = \"views\"`, "
          "channel weights from the sun12 light)", "",
          "| unweighted -> weighted | precompute s | "
          + " | ".join(f"FLIP {n}" for n in names) + " | "
          + " | ".join(f"storage ratio {n}" for n in names) + " |",
          "|---|---:|" + "---:|" * (2 * len(names))]
    for w in res["weight_pairs"]:
        L.append(f"| {w['unweighted']} -> {w['weights']} | "
                 f"{w['precompute_s'][0]:.2f} -> {w['precompute_s'][1]:.2f} | "
                 + " | ".join(f"{w['flip'][n][0]:.4f} -> {w['flip'][n][1]:.4f}"
                              for n in names) + " | "
                 + " | ".join(f"{fnum(w['storage_ratio'][n][0])} -> "
                              f"{fnum(w['storage_ratio'][n][1])}" for n in names) + " |")
    return L
