"""bench_scale's tables and plot (`markdown`, `plot`), from the result dict that
`experiments.bench_scale.analyse` and its ``main`` build."""

from __future__ import annotations

from pathlib import Path

from ._results import fmt_bytes, fnum, save_figure

__all__ = ["markdown", "plot"]


def markdown(res: dict, methods, directions: int) -> str:
    """bench_scale.md: the answer, per cloud the sizes, each cost at each FLIP target
    per method with its slopes, the stages, and every point."""
    L = ["# The scale series (bench_scale)", ""]
    m = res["machine"]
    L.append(f"Machine: {m['cpu']} ({m['cpus']} CPUs), {m['backend']}, {m['dtype']};"
             f" commit {str(m['git'])[:10]}{' (dirty)' if m['dirty'] else ''};"
             f" commits measured: {', '.join(c[:10] for c in res['commits'] if c) or '-'}."
             f" Images {res['size']}x{res['size']}, {directions} reference and visibility"
             f" directions, {res['samples']} samples. Wall {res['wall_s'] / 60:.1f} min"
             f" (the points' runs: {res['points_wall_s'] / 60:.1f} min, resumed ones"
             " included).")
    L += ["", "## The answer", ""]
    L += [f"- {v['text']}" for v in res["answer"].values()] or ["- (no data)"]
    floors = [f"{c} {lv['level']}: {fnum(p.get('flip'), '.4f')}"
              for c, cl in res["clouds"].items() for lv in cl["levels"]
              for p in [{"flip": ((lv["fronts"].get("exact_sh") or {}).get("flip"))}]]
    if floors:
        L += ["", "Exact SH's FLIP (the SH truncation floor no field goes below): "
              + "; ".join(floors) + "."]
    for cloud, c in res["clouds"].items():
        lv = c["levels"]
        L += ["", f"## {cloud}", "", "| size | shape | voxels | occupied | octaves | points |",
              "|---|---|---:|---:|---:|---:|"]
        L += [f"| {x['level']} | {'x'.join(map(str, x['shape']))} | {x['voxels']:,} |"
              f" {x['occupied_voxels']:,} ({x['occupied_fraction']:.3f}) |"
              f" {x['octaves'] if x['octaves'] is not None else '-'} | {x['points']} |"
              for x in lv]
        for t in res["flips"]:
            for key, label, f in (("storage_bytes", "storage", fmt_bytes),
                                  ("precompute_s", "precompute s", lambda v: fnum(v)),
                                  ("render_s", "render s", lambda v: fnum(v)),
                                  ("stage_added_rss_bytes", "RSS the stage added",
                                   fmt_bytes)):
                L += ["", f"**{label} at FLIP {t}** (interpolated on each method's front;"
                      " `<=`: every point is better, the smallest point's figure bounds it;"
                      " `none`: no point reaches it)", "",
                      "| method | " + " | ".join(x["level"] for x in lv)
                      + " | slope vs voxels | vs occupied |",
                      "|---|" + "---:|" * (len(lv) + 2)]
                for meth in methods:
                    cells = []
                    for x in lv:
                        e = x["fronts"].get(meth, {}).get(str(t))
                        if e is None:
                            cells.append("")
                        elif e.get("bracketed"):
                            cells.append(f(e.get(key)))
                        elif e.get("side") == "above":
                            cells.append("<= " + f((e.get("bound") or {}).get(key)))
                        else:
                            cells.append("none")
                    s = c["slopes"]["at_flip"].get(meth, {}).get(str(t), {}).get(key, {})
                    L.append(f"| {meth} | " + " | ".join(cells)
                             + f" | {fnum(s.get('vs_voxels'), '.2f')}"
                             f" | {fnum(s.get('vs_occupied'), '.2f')} |")
        L += ["", "**Stages** (seconds, JAX's compiles included; compute: the method's"
              " precompute + render, compiles excluded; the peak RSS of the process during"
              " the stage and what the stage added to it; each slope log-log against"
              " voxels / occupied voxels)", "",
              "| stage | " + " | ".join(f"{x['level']} s" for x in lv)
              + " | s slope vox / occ | compute slope vox / occ | "
              + " | ".join(f"{x['level']} added" for x in lv)
              + " | added slope vox / occ | peak slope vox / occ |",
              "|---|" + "---:|" * (2 * len(lv) + 4)]
        for n, sl in c["slopes"]["stages"].items():
            row = [fnum(x["stages"].get(n, {}).get("seconds")) for x in lv]
            add = [fmt_bytes(x["stages"].get(n, {}).get("added_rss_bytes")) for x in lv]

            def two(k, sl=sl):
                return (f"{fnum(sl[k]['vs_voxels'], '.2f')} /"
                        f" {fnum(sl[k]['vs_occupied'], '.2f')}")

            L.append(f"| {n} | " + " | ".join(row) + f" | {two('seconds')} |"
                     f" {two('compute_s')} | "
                     + " | ".join(add) + f" | {two('added_rss_bytes')} |"
                     f" {two('peak_rss_bytes')} |")
    L += ["", "## Points", "", "| cloud | size | point | storage | precompute s | render s |"
          " stage s | stage peak | FLIP |", "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for p in res["points"]:
        L.append(f"| {p['cloud']} | {p['level']} | {p['name']} | {fmt_bytes(p['storage_bytes'])}"
                 f" | {fnum(p['precompute_s'])} | {fnum(p['render_s'])} | {fnum(p['stage_s'])}"
                 f" | {fmt_bytes(p['stage_peak_rss_bytes'])}"
                 f" | {fnum((p.get('image') or {}).get('flip'), '.4f')} |")
    return "\n".join(L)


def plot(res: dict, path: Path, methods) -> str:
    """Storage at each FLIP target against voxels per method (log-log; hollow markers: a
    bound, every point better), and each stage's seconds against occupied voxels (the
    method's own, compiles excluded, where known)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    flips = [str(t) for t in res["flips"]]
    fig, axes = plt.subplots(1, len(flips) + 1, figsize=(6 * (len(flips) + 1), 5))
    marks = dict(noise="o", wdas="s")
    colours = dict(zip(methods, plt.rcParams["axes.prop_cycle"].by_key()["color"],
                       strict=False))
    for ax, t in zip(axes, flips, strict=False):
        for cloud, c in res["clouds"].items():
            for m in methods:
                xs, ys, bx, by = [], [], [], []
                for lv in c["levels"]:
                    e = lv["fronts"].get(m, {}).get(t) or {}
                    if e.get("bracketed") and e.get("storage_bytes"):
                        xs.append(lv["voxels"])
                        ys.append(e["storage_bytes"])
                    elif e.get("side") == "above" and (e.get("bound") or {}).get(
                            "storage_bytes"):
                        bx.append(lv["voxels"])
                        by.append(e["bound"]["storage_bytes"])
                if xs:
                    ax.plot(xs, ys, marker=marks[cloud], color=colours[m],
                            ls="-" if cloud == "noise" else "--", label=f"{m} ({cloud})")
                if bx:
                    ax.scatter(bx, by, marker=marks[cloud], facecolors="none",
                               edgecolors=colours[m])
        ax.set(xscale="log", yscale="log", xlabel="voxels", ylabel="storage (bytes)",
               title=f"storage at FLIP {t} (hollow: at most)")
        ax.legend(fontsize=7)
    ax = axes[-1]
    for cloud, c in res["clouds"].items():
        for n in c["slopes"]["stages"]:
            lvs = [lv for lv in c["levels"] if n in lv["stages"]]
            comp = all(lv["stages"][n].get("compute_s") for lv in lvs)
            key = "compute_s" if comp else "seconds"
            xs = [lv["occupied_voxels"] for lv in lvs]
            ys = [lv["stages"][n][key] for lv in lvs]
            if not xs:
                continue
            s = c["slopes"]["stages"][n][key]["vs_occupied"]
            ax.plot(xs, ys, marker=marks[cloud], ls="-" if cloud == "noise" else "--",
                    label=f"{n}{'' if comp else ' (+compile)'} ({cloud}; slope"
                          f" {fnum(s, '.2f')})")
    ax.set(xscale="log", yscale="log", xlabel="occupied voxels",
           ylabel="stage seconds (the method's, compiles excluded where marked)",
           title="time per stage")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    return path.name
