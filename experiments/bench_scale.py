"""The scale series (issue 22, item 4): how each method's cost at a fixed image error
grows with the cloud's resolution, and each stage's time and memory against voxels.

Run:  python -m experiments.bench_scale [--quick] [--clouds noise,wdas] [--max-res N]
          [--big] [--size 64] [--work DIR] [--fresh] [--estimate]
Out:  experiments/results/bench_scale.json (with the git commit and the machine),
      bench_scale.md (the tables) and bench_scale.png (the plot); ``--quick`` writes
      bench_scale_quick.* (git-ignored). The run folders, the shared cache and the
      points measured so far (``points.jsonl``) are under ``--work`` (default
      ``runs/bench_scale[_quick]/``, git-ignored).

Clouds (``--clouds``):

- ``noise``: `shfit.scene.scenes.noise_cloud`, the sphere heap displaced and textured by
  value noise in world units with octaves down to 2 voxels at every resolution (its
  detail grows with the resolution; one seed is the same cloud at every size), at
  `NOISE_RES` voxels on every axis (``--big`` adds `NOISE_RES_BIG`; quick:
  `NOISE_RES_QUICK`);
- ``wdas``: the Disney cloud at its native 1/16 resolution (126x86x154, from
  ``../shared/data``; skipped when absent) and upsampled x2 by
  `shfit.scene.scenes.upsample_detail` (procedural detail at the new voxels, its box
  downsample the original; ``--big`` adds x4), written once as ``.npz`` under ``--work``.

``--max-res N`` keeps the sizes of at most N voxels on the long axis.

Methods, each with its own parameter swept (`PARAMS`; quick: `PARAMS_QUICK`): the dense
SH grid (``[dense] resolution``, nodes on the long axis, at most the cloud's voxels),
the global polynomial (``[fit] degree``), the local partition of unity (``[fit] cells``),
the octree (``[fit] octree_max_cells``), Tucker from the swept grid (``[fit] rank``, its
grid `TUCKER_GRID` nodes, at most the voxels) and exact SH (no parameter: the SH
truncation floor). Every point is one real run, `shfit.app.run.run_experiment`, with the
lighting of ``configs/paper.toml`` (sky with a sun lobe, single scattering), the camera
at ``--size`` pixels square (`SIZE`), `DIRECTIONS` reference and visibility directions,
`SAMPLES` density-placed samples; a cloud size's runs share one cache (reference,
exact SH, probes: computed by its first run, read back by the others).

Read from each run's ``metrics.json``: the method's ``storage_bytes``, ``precompute_s``,
``render_s`` (compile excluded) and FLIP against the reference (``image.flip``); its
stage's ``stages.<name>.seconds`` (compile included) and ``peak_rss_bytes`` (the process's
resident peak during the stage, `shfit.app.memory.peak_during`) with ``rss_start_bytes``
(the stage's growth is their difference, ``added_rss_bytes``).

At fixed image error (`FLIPS`: FLIP 0.01 and 0.02): each method's front over its
parameter (`_scale.front_at`, bench_paper's storage-front rule: the points by storage,
each of lower FLIP than every smaller one; storage, precompute, render and the stage's
peak interpolated log-log in FLIP between the bracketing pair); none outside the front
(``above``: every point is better, the smallest point bounds the costs; ``below``: none
reaches it). Exact SH has one point: its costs where its FLIP reaches the target.

Per stage (`STAGE_PARAM`: each method's stage read at one parameter of both ladders):
seconds, peak and added RSS at every size, and the fitted log-log slope
(`_scale.loglog_slope`) against voxels and against occupied voxels. The answer to the
paper's claim (``answer`` in the JSON, first in the Markdown) is written from the
slopes of storage at equal FLIP against voxels (flat: `FLAT_SLOPE`).

Resumable: every finished (cloud, size, method, parameter) point is appended to
``points.jsonl`` under ``--work`` and skipped when the series runs again with the same
settings (``--fresh``: measure everything again); each point records its commit, and the
JSON lists the commits measured. ``--estimate`` prints the time the series would take
(from the points measured so far, quick ones included, extrapolated in voxels) and stops.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from shfit.app.ablation import read_results as read_points
from shfit.app.config import config_from_dict, config_to_dict, load_config
from shfit.app.memory import peak_during, rss_bytes
from shfit.app.run import run_experiment
from shfit.io.volumes import load_volume, save_volume
from shfit.scene.scenes import noise_octaves, upsample_detail

from ._machine import ROOT, finish_facts, machine_facts
from ._results import (
    WDAS,
    fmt_bytes,
    fnum,
    log,
    results_path,
    write_json,
    write_text,
)
from ._scale import front_at, loglog_slope
from ._scale_report import markdown, plot

CLOUDS = ("noise", "wdas")
NOISE_RES = (64, 96, 128, 192, 256)
NOISE_RES_BIG = (384, 512)
NOISE_RES_QUICK = (64, 96)
#: The Disney cloud's upsampling factors (1: its own voxels).
WDAS_FACTORS, WDAS_FACTORS_BIG = (1, 2), (4,)
#: Image size (pixels square) of every render and error; quick: `SIZE_QUICK`.
SIZE, SIZE_QUICK = 64, 32
#: Reference and visibility (exact SH) directions: the issue's 128.
DIRECTIONS = 128
#: Samples of every fitted field, placed by density (the placement that beat the paper's
#: in bench_sampling and bench_paper); probes of the field error.
SAMPLES, SAMPLES_QUICK = 2000, 1000
PROBES, PROBES_QUICK = 2000, 500
#: The image errors the costs are read at.
FLIPS = (0.01, 0.02)
#: Tucker's swept grid (nodes on the long axis; at most the cloud's voxels).
TUCKER_GRID, TUCKER_GRID_QUICK = 64, 32
#: Each method's swept parameter: the config key and its values (full series, quick).
PARAMS = {
    "dense": ("dense.resolution", (8, 16, 32, 64, 128)),
    "global": ("fit.degree", (2, 4, 6)),
    "local": ("fit.cells", (4, 8, 12)),
    "octree": ("fit.octree_max_cells", (64, 256, 1024)),
    "tucker": ("fit.rank", ((4, 4, 4, 4), (8, 8, 8, 8), (16, 16, 16, 12))),
    "exact_sh": (None, (None,)),
}
PARAMS_QUICK = {
    "dense": ("dense.resolution", (8, 32)),
    "global": ("fit.degree", (2, 4)),
    "local": ("fit.cells", (4, 8)),
    "octree": ("fit.octree_max_cells", (64, 256)),
    "tucker": ("fit.rank", ((4, 4, 4, 4), (8, 8, 8, 8))),
    "exact_sh": (None, (None,)),
}
METHODS = tuple(PARAMS)
FITTED = ("global", "local", "octree", "tucker")
#: The parameter each method's stage is read at for the per-stage series (in both
#: ladders, so a quick run's stages extend a full run's).
STAGE_PARAM = {"dense": 32, "global": 4, "local": 8, "octree": 256, "tucker": (8, 8, 8, 8),
               "exact_sh": None}
#: Stages computed by a size's first run and read from the cache by the others: their
#: figures are the largest over the size's runs (the computing one).
ONCE_STAGES = ("probes", "reference")
#: A storage slope against voxels below this is "flat": over the 64x range of voxels
#: from 64^3 to 256^3 it is a change of at most 64^0.15 = 1.9x.
FLAT_SLOPE = 0.15
#: Slope assumed per method for the time estimate where fewer than two sizes were
#: measured, and the range a measured one is clamped to.
EST_SLOPE, EST_SLOPE_RANGE = 1.2, (1.0, 1.6)


# --------------------------------------------------------------------------------------
# The plan: clouds and sizes, points


def plan_sizes(a) -> list[dict]:
    """The cloud sizes of the series: ``cloud``, ``level`` (its label: voxels on the long
    axis, or ``native``/``x2``/``x4``), ``long_axis``."""
    out = []
    if "noise" in a.clouds:
        res = NOISE_RES_QUICK if a.quick else NOISE_RES + (NOISE_RES_BIG if a.big else ())
        out += [dict(cloud="noise", level=str(n), long_axis=n, factor=None) for n in res]
    if "wdas" in a.clouds:
        fs = (1,) if a.quick else WDAS_FACTORS + (WDAS_FACTORS_BIG if a.big else ())
        out += [dict(cloud="wdas", level="native" if f == 1 else f"x{f}", long_axis=154 * f,
                     factor=f) for f in fs]
    if a.max_res:
        out = [s for s in out if s["long_axis"] <= a.max_res]
    return out


def plan_points(size: dict, a) -> list[dict]:
    """The (method, parameter) points of one cloud size, in run order (`METHODS`; the
    first run computes the shared reference and probes)."""
    params = PARAMS_QUICK if a.quick else PARAMS
    out = []
    for m in a.methods:
        key, vals = params[m]
        for v in vals:
            if m == "dense" and v > size["long_axis"]:
                continue
            out.append(dict(method=m, key=key, param=list(v) if isinstance(v, tuple) else v))
    return out


def point_id(cloud: str, level: str, method: str, param) -> str:
    return f"{cloud}/{level}/{method}@{json.dumps(param, separators=(',', ''))}"


def _name(method: str, param) -> str:
    if param is None:
        return method
    return f"{method}@{'x'.join(map(str, param)) if isinstance(param, list) else param}"


# --------------------------------------------------------------------------------------
# Configs and runs


def _wdas_volume(factor: int, work: Path) -> Path | str:
    """The Disney cloud's file at ``factor`` (the native VDB, or an ``.npz`` under
    ``work`` written once), or why it is absent."""
    if not WDAS.is_file():
        return f"{WDAS} absent (../shared/data)"
    if factor == 1:
        return WDAS.resolve()
    path = work / "volumes" / f"wdas_x{factor}_seed0.npz"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        save_volume(path, upsample_detail(load_volume(WDAS), factor, seed=0))
        log(f"wrote {path} (upsample_detail x{factor}, {time.perf_counter() - t:.1f} s)")
    return path


def base_config(size: dict, a, work: Path):
    """The run config of a cloud size (before its method's keys), or why it is skipped:
    ``configs/paper.toml``'s light and render, the cloud's scene (the Disney cloud's scene
    and camera from ``configs/wdas_cloud.toml``), the series' image size, directions,
    samples and probes."""
    common = [f"camera.width={a.size}", f"camera.height={a.size}",
              f"render.reference_directions={DIRECTIONS}",
              f"visibility.directions={DIRECTIONS}", 'sampling.strategy="density"',
              f"sampling.count={a.samples}", f"probes.count={a.probes}",
              "output.viewer=false"]
    cfg = load_config(ROOT / "configs" / "paper.toml", common)
    d = config_to_dict(cfg)
    d.pop("ablate", None)
    if size["cloud"] == "noise":
        # noise_cloud's own 40 spheres (paper.toml's 60 are the paper cloud's)
        d["scene"].update(kind="noise_cloud", resolution=size["long_axis"], n_spheres=40)
    else:
        path = _wdas_volume(size["factor"], work)
        if isinstance(path, str):
            return path
        w = config_to_dict(load_config(ROOT / "configs" / "wdas_cloud.toml"))
        d["scene"] = dict(w["scene"], path=str(path), resolution=0, phase_g=0.0)
        d["camera"] = dict(w["camera"], width=a.size, height=a.size)
    return config_from_dict(d, source=f"bench_scale {size['cloud']}/{size['level']}",
                            base_dir=str(ROOT / "configs"))


def point_config(base, size: dict, pt: dict, a):
    """``base`` with the point's method and parameter."""
    d = config_to_dict(base)
    m, v = pt["method"], pt["param"]
    if m == "dense":
        d["render"]["methods"] = ["reference", "dense"]
        d["dense"]["resolution"] = v
    elif m == "exact_sh":
        d["render"]["methods"] = ["reference", "exact_sh"]
    else:
        d["render"]["methods"] = ["reference", "fitted"]
        d["fit"]["model"] = [m]
        d["fit"][pt["key"].split(".")[1]] = v
        if m == "tucker":
            d["fit"]["grid_resolution"] = min(a.tucker_grid, size["long_axis"])
    return config_from_dict(d, source=f"{base.source} {_name(m, v)}", base_dir=base.base_dir)


def _stage_name(method: str) -> str:
    return f"fit {method}" if method in FITTED else method


def measure_point(size: dict, pt: dict, base, a, work: Path, git: str | None) -> dict:
    """One run of the real pipeline; the point's record (see the module docstring)."""
    cfg = point_config(base, size, pt, a)
    level_dir = work / "runs" / size["cloud"] / size["level"]
    run_dir = level_dir / _name(pt["method"], pt["param"]).replace("@", "_")
    started = time.strftime("%Y-%m-%dT%H:%M:%S")
    rss0 = rss_bytes()
    t0 = time.perf_counter()
    with peak_during() as peak:
        m = run_experiment(cfg, run_dir, cache_dir=level_dir / "cache", viewer=False)
    wall = time.perf_counter() - t0
    meth = m["methods"][pt["method"]]
    stages = m.get("stages") or {}
    st = stages.get(_stage_name(pt["method"]), {})
    shape = m["scene"]["shape"]
    voxels = int(np.prod(shape))
    occ = float(m["scene"]["occupied_fraction"])
    ref_cached = bool(m["methods"]["reference"].get("cached"))
    return dict(
        id=point_id(size["cloud"], size["level"], pt["method"], pt["param"]),
        cloud=size["cloud"], level=size["level"], long_axis=size["long_axis"],
        shape=shape, voxels=voxels, occupied_fraction=occ,
        occupied_voxels=int(round(occ * voxels)), method=pt["method"], key=pt["key"],
        param=pt["param"], name=_name(pt["method"], pt["param"]),
        storage_bytes=meth.get("storage_bytes"), precompute_s=meth.get("precompute_s"),
        render_s=meth.get("render_s"), compile_s=meth.get("compile_s"),
        sampling_s=meth.get("sampling_s"),
        field_rel_rms=meth.get("field_rel_rms"), image=meth.get("image"),
        cached=bool(meth.get("cached")), reference_cached=ref_cached,
        reference_render_s=None if ref_cached else m["methods"]["reference"]["render_s"],
        stage=_stage_name(pt["method"]), stage_s=st.get("seconds"),
        stage_peak_rss_bytes=st.get("peak_rss_bytes"),
        stage_added_rss_bytes=(None if st.get("peak_rss_bytes") is None
                               or st.get("rss_start_bytes") is None
                               else st["peak_rss_bytes"] - st["rss_start_bytes"]),
        stages=stages, run_peak_rss_bytes=m.get("peak_rss_bytes", peak.bytes),
        run_peak_rss_measured=peak.bytes, rss_before_bytes=rss0, wall_s=wall,
        run_dir=str(run_dir.relative_to(work)), started=started, git=git,
        settings=a.settings)


def append_point(path: Path, rec: dict) -> None:
    from shfit.app.cache import to_json

    with open(path, "a") as f:
        f.write(to_json(rec, indent=None) + "\n")
        f.flush()


# --------------------------------------------------------------------------------------
# Analysis


def level_fronts(points: list[dict], flips=FLIPS) -> dict:
    """Per method, its costs at each of ``flips`` (`_scale.front_at`), and exact SH's
    FLIP (``exact_sh.flip``)."""
    keys = ("storage_bytes", "precompute_s", "render_s", "stage_peak_rss_bytes",
            "stage_added_rss_bytes")
    out = {}
    for m in METHODS:
        rows = {p["name"]: p for p in points if p["method"] == m}
        if not rows:
            continue
        if m == "exact_sh":
            (p,) = rows.values()
            f = (p.get("image") or {}).get("flip")
            out[m] = {"flip": f, **{str(t): (dict(bracketed=True, between=[p["name"]] * 2,
                                    **{k: p.get(k) for k in keys})
                               if f is not None and f <= t else
                               dict(bracketed=False, side="below", front=[p["name"]]))
                      for t in flips}}
            continue
        out[m] = {str(t): front_at(rows, t, keys) for t in flips}
    return out


def stage_table(points: list[dict]) -> dict:
    """One cloud size's stages: seconds, peak and added RSS (see `STAGE_PARAM`,
    `ONCE_STAGES`)."""
    runs: dict[str, list[dict]] = {}
    for p in points:
        for name, st in (p.get("stages") or {}).items():
            if name in ONCE_STAGES or name in ("scene", "samples", "write"):
                pass
            elif name != p["stage"] or p["param"] != _stage_param(p["method"]):
                continue
            added = (None if st.get("rss_start_bytes") is None
                     else st["peak_rss_bytes"] - st["rss_start_bytes"])
            # the stage's work less JAX's compiles: its method's precompute + render
            # (a fit's sampling is the samples stage's)
            compute = None
            if name == p["stage"] and not p.get("cached"):
                compute = ((p.get("precompute_s") or 0.0) - (p.get("sampling_s") or 0.0)
                           + (p.get("render_s") or 0.0))
            elif name == "reference":
                compute = p.get("reference_render_s")
            runs.setdefault(name, []).append(dict(st, added_rss_bytes=added,
                                                  compute_s=compute))
    out = {}
    for name, rs in runs.items():
        if name in ONCE_STAGES:
            r = max(rs, key=lambda r: r["seconds"])
            out[name] = dict(seconds=r["seconds"], peak_rss_bytes=r["peak_rss_bytes"],
                             added_rss_bytes=r["added_rss_bytes"],
                             compute_s=r["compute_s"], runs=len(rs))
        else:
            cs = [r["compute_s"] for r in rs if r["compute_s"] is not None]
            out[name] = dict(seconds=statistics.median(r["seconds"] for r in rs),
                             peak_rss_bytes=max(r["peak_rss_bytes"] for r in rs),
                             added_rss_bytes=max((r["added_rss_bytes"] or 0) for r in rs),
                             compute_s=statistics.median(cs) if cs else None, runs=len(rs))
    return out


def _stage_param(method: str):
    v = STAGE_PARAM.get(method)
    return list(v) if isinstance(v, tuple) else v


def analyse(points: list[dict], sizes: list[dict], flips=FLIPS) -> dict:
    """Everything the JSON holds beyond the points: per cloud, its sizes (voxels,
    occupancy, fronts, stages) and the slopes."""
    clouds = {}
    for cloud in CLOUDS:
        levels = []
        for s in sizes:
            if s["cloud"] != cloud:
                continue
            pts = [p for p in points if p["cloud"] == cloud and p["level"] == s["level"]]
            if not pts:
                continue
            p0 = pts[0]
            levels.append(dict(level=s["level"], long_axis=s["long_axis"], shape=p0["shape"],
                               voxels=p0["voxels"], occupied_voxels=p0["occupied_voxels"],
                               occupied_fraction=p0["occupied_fraction"],
                               octaves=noise_octaves(s["long_axis"]) if cloud == "noise"
                               else None, points=len(pts),
                               fronts=level_fronts(pts, flips),
                               stages=stage_table(pts)))
        if not levels:
            continue
        clouds[cloud] = dict(levels=levels, slopes=slopes(levels, flips))
    return clouds


def slopes(levels: list[dict], flips=FLIPS) -> dict:
    """Log-log slopes against voxels and occupied voxels: each stage's seconds, peak and
    added RSS; each method's costs at each of `FLIPS`."""
    vox = [lv["voxels"] for lv in levels]
    occ = [lv["occupied_voxels"] for lv in levels]
    out = dict(stages={}, at_flip={})
    names = sorted({n for lv in levels for n in lv["stages"]})
    for n in names:
        e = {}
        for k in ("seconds", "compute_s", "peak_rss_bytes", "added_rss_bytes"):
            ys = [lv["stages"].get(n, {}).get(k) for lv in levels]
            e[k] = dict(vs_voxels=loglog_slope(vox, ys), vs_occupied=loglog_slope(occ, ys),
                        sizes=sum(y is not None and y > 0 for y in ys))
        out["stages"][n] = e
    for m in METHODS:
        for t in flips:
            for k in ("storage_bytes", "precompute_s", "render_s", "stage_peak_rss_bytes",
                      "stage_added_rss_bytes"):
                ys = [lv["fronts"].get(m, {}).get(str(t), {}).get(k) for lv in levels]
                out["at_flip"].setdefault(m, {}).setdefault(str(t), {})[k] = dict(
                    vs_voxels=loglog_slope(vox, ys), vs_occupied=loglog_slope(occ, ys),
                    sizes=sum(y is not None for y in ys))
    return out


def answer(clouds: dict, flips=FLIPS) -> dict:
    """The paper's claim, per cloud and FLIP target, in words from the slopes of storage
    at equal FLIP against voxels (`FLAT_SLOPE`)."""
    out = {}
    for cloud, c in clouds.items():
        for t in flips:
            sl = {m: c["slopes"]["at_flip"].get(m, {}).get(str(t), {}).get("storage_bytes", {})
                  for m in METHODS if m != "exact_sh"}
            levels = c["levels"]

            def span(m, levels=levels, t=t):
                vals = [(lv["level"], lv["fronts"].get(m, {}).get(str(t), {})
                         .get("storage_bytes")) for lv in levels]
                vals = [(lv, v) for lv, v in vals if v is not None]
                return (f"{fmt_bytes(vals[0][1])} at {vals[0][0]} to {fmt_bytes(vals[-1][1])}"
                        f" at {vals[-1][0]}") if vals else ""

            def word(s):
                if s is None:
                    return None
                return ("stays flat" if abs(s) < FLAT_SLOPE
                        else ("grows" if s > 0 else "falls"))

            parts, verdict = [], None
            d = sl["dense"].get("vs_voxels")
            fitted = {m: sl[m].get("vs_voxels") for m in FITTED}
            measured = {m: s for m, s in fitted.items() if s is not None}
            if d is None:
                text = (f"{cloud}, FLIP {t}: not answered: the dense grid reaches FLIP {t}"
                        " on its front at fewer than two sizes")
            else:
                parts.append(f"the dense grid's storage {word(d)} (slope {d:.2f} against"
                             f" voxels, {span('dense')})")
                for m in FITTED:
                    s = fitted[m]
                    parts.append(f"{m} {word(s)} (slope {s:.2f}, {span(m)})" if s is not None
                                 else f"{m} not bracketed at two sizes")
                flat = [m for m, s in measured.items() if abs(s) < FLAT_SLOPE]
                if d >= FLAT_SLOPE and measured and len(flat) == len(measured):
                    verdict = "yes"
                elif d >= FLAT_SLOPE and flat:
                    verdict = "partly"
                else:
                    verdict = "no"
                lead = {"yes": "Yes", "partly": "Partly", "no": "No"}[verdict]
                text = (f"{lead}: on the {cloud} cloud at FLIP {t}, "
                        + "; ".join(parts) + ".")
            out[f"{cloud}@{t}"] = dict(verdict=verdict, text=text, dense_slope=d,
                                       fitted_slopes=fitted)
    return out


# --------------------------------------------------------------------------------------
# Time estimate


def estimate(sizes: list[dict], a, known: list[dict]) -> dict:
    """Seconds the planned points not yet in ``known`` would take: each from the points
    measured of its method (any settings, quick included), their wall time less the
    shared stages (`ONCE_STAGES`, counted once per size) extrapolated in voxels by the
    method's log-log slope (`EST_SLOPE` where fewer than two sizes were measured, else
    clamped to `EST_SLOPE_RANGE`)."""
    done = {p["id"] for p in known if p.get("settings") == a.settings}

    def cost(p):
        shared = sum((p.get("stages") or {}).get(n, {}).get("seconds", 0.0)
                     for n in ONCE_STAGES) if not p.get("reference_cached") else 0.0
        return max(p["wall_s"] - shared, 0.1), shared

    by_method: dict[str, list[tuple[int, float]]] = {}
    shared_pts = []
    for p in known:
        c, sh = cost(p)
        by_method.setdefault(p["method"], []).append((p["voxels"], c))
        if sh:
            shared_pts.append((p["voxels"], sh))

    def extrapolate(pts, vox):
        if not pts:
            return None
        s = loglog_slope([v for v, _ in pts], [c for _, c in pts])
        s = EST_SLOPE if s is None else min(max(s, EST_SLOPE_RANGE[0]), EST_SLOPE_RANGE[1])
        v0 = max(v for v, _ in pts if v <= vox) if any(v <= vox for v, _ in pts) else \
            min(v for v, _ in pts)
        c0 = statistics.mean(c for v, c in pts if v == v0)
        return c0 * (vox / v0) ** s

    total, missing, n = 0.0, set(), 0
    for s in sizes:
        vox = _voxels_of(s)
        pts = plan_points(s, a)
        todo = [p for p in pts if point_id(s["cloud"], s["level"], p["method"], p["param"])
                not in done]
        if not todo:
            continue
        if len(todo) == len(pts):
            e = extrapolate(shared_pts, vox)
            total += e or 0.0
        for p in todo:
            e = extrapolate(by_method.get(p["method"], []), vox)
            if e is None:
                missing.add(p["method"])
            total += e or 0.0
            n += 1
    return dict(seconds=total, points=n, unmeasured_methods=sorted(missing))


def _voxels_of(s: dict) -> int:
    if s["cloud"] == "noise":
        return s["long_axis"] ** 3
    return 126 * 86 * 154 * s["factor"] ** 3


# --------------------------------------------------------------------------------------


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true",
                   help=f"noise cloud at {', '.join(map(str, NOISE_RES_QUICK))} only, fewer"
                        f" parameters, {SIZE_QUICK}^2 images (a few minutes)")
    p.add_argument("--clouds", default=None,
                   help=f"comma list of {', '.join(CLOUDS)} (default both; noise quick)")
    p.add_argument("--max-res", type=int, default=None,
                   help="keep the sizes of at most this many voxels on the long axis")
    p.add_argument("--big", action="store_true",
                   help=f"add the noise cloud at {', '.join(map(str, NOISE_RES_BIG))} and"
                        " the Disney cloud x4")
    p.add_argument("--methods", default=",".join(METHODS),
                   help=f"comma list of {', '.join(METHODS)} (default all)")
    p.add_argument("--size", type=int, default=None,
                   help=f"image size, pixels square (default {SIZE}; {SIZE_QUICK} quick)")
    p.add_argument("--work", type=Path, default=None,
                   help="run folders, cache and points.jsonl (default"
                        " runs/bench_scale[_quick])")
    p.add_argument("--out", type=Path, default=None,
                   help="results JSON (default results/bench_scale[_quick].json)")
    p.add_argument("--fresh", action="store_true",
                   help="measure every point again (default: skip those in points.jsonl)")
    p.add_argument("--flips", default=",".join(map(str, FLIPS)),
                   help="the image errors the costs are read at, a comma list (default"
                        f" {','.join(map(str, FLIPS))})")
    p.add_argument("--estimate", action="store_true",
                   help="print the time estimate of the series and stop")
    a = p.parse_args(argv)
    q = a.quick
    a.clouds = [c.strip() for c in (a.clouds or ("noise" if q else ",".join(CLOUDS)))
                .split(",") if c.strip()]
    for c in a.clouds:
        if c not in CLOUDS:
            p.error(f"--clouds: unknown cloud {c!r}; expected a comma list of"
                    f" {', '.join(CLOUDS)}")
    a.methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    if not a.methods or any(m not in METHODS for m in a.methods):
        p.error(f"--methods {','.join(a.methods)!r}: expected a comma list of"
                f" {', '.join(METHODS)}")
    if a.max_res is not None and a.max_res < 2:
        p.error(f"--max-res {a.max_res}: expected voxels on the long axis, >= 2")
    if a.size is not None and a.size < 4:
        p.error(f"--size {a.size}: expected an image size of at least 4 pixels")
    try:
        a.flips = tuple(float(x) for x in a.flips.split(",") if x.strip())
    except ValueError:
        p.error(f"--flips {a.flips!r}: expected a comma list of numbers in (0, 1)")
    if not a.flips or any(not 0 < t < 1 for t in a.flips):
        p.error(f"--flips {a.flips!r}: expected a comma list of numbers in (0, 1)")
    a.size = a.size or (SIZE_QUICK if q else SIZE)
    a.samples = SAMPLES_QUICK if q else SAMPLES
    a.probes = PROBES_QUICK if q else PROBES
    a.tucker_grid = TUCKER_GRID_QUICK if q else TUCKER_GRID
    a.work = a.work or ROOT / "runs" / f"bench_scale{'_quick' if q else ''}"
    a.out = a.out or results_path("bench_scale", q)
    # a point is reused only under the same settings (what its numbers depend on)
    a.settings = dict(size=a.size, directions=DIRECTIONS, samples=a.samples,
                      probes=a.probes, tucker_grid=a.tucker_grid)
    return a


def main(argv=None):
    a = parse_args(argv)
    t0 = time.perf_counter()
    sizes = plan_sizes(a)
    a.work.mkdir(parents=True, exist_ok=True)
    jsonl = a.work / "points.jsonl"
    if a.fresh and jsonl.is_file():
        jsonl.rename(jsonl.with_suffix(f".jsonl.{time.strftime('%Y%m%d-%H%M%S')}"))
    known = [p for f in {jsonl, ROOT / "runs" / "bench_scale_quick" / "points.jsonl",
                         ROOT / "runs" / "bench_scale" / "points.jsonl"}
             for p in read_points(f)]
    est = estimate(sizes, a, known)
    log(f"bench_scale: {len(sizes)} cloud sizes"
        f" ({', '.join(s['cloud'] + '/' + s['level'] for s in sizes)}), {est['points']} points"
        f" to measure; estimate {est['seconds'] / 60:.0f} min on this machine"
        + (f" (no measurement yet of {', '.join(est['unmeasured_methods'])})"
           if est["unmeasured_methods"] else ""))
    if a.estimate:
        full = argparse.Namespace(**{**vars(a), "quick": False, "big": False,
                                     "max_res": None, "clouds": list(CLOUDS),
                                     "settings": None})
        for big in (False, True):
            full.big = big
            e = estimate(plan_sizes(full), full, known)
            log(f"the full series{' with --big' if big else ''}: {e['points']} points,"
                f" about {e['seconds'] / 60:.0f} min")
        return
    machine = machine_facts()
    done = {p["id"]: p for p in read_points(jsonl) if p.get("settings") == a.settings}
    if done:
        log(f"resuming: {len(done)} points in {jsonl} (--fresh to measure them again)")
    points, skipped = [], {}
    for s in sizes:
        base = base_config(s, a, a.work)
        if isinstance(base, str):
            skipped[f"{s['cloud']}/{s['level']}"] = base
            log(f"{s['cloud']}/{s['level']} skipped: {base}")
            continue
        for pt in plan_points(s, a):
            pid = point_id(s["cloud"], s["level"], pt["method"], pt["param"])
            if pid in done:
                points.append(done[pid])
                continue
            rec = measure_point(s, pt, base, a, a.work, machine["git"])
            append_point(jsonl, rec)
            points.append(rec)
            flip = (rec.get("image") or {}).get("flip")
            log(f"{pid}: {fmt_bytes(rec['storage_bytes'])}, precompute"
                f" {fnum(rec['precompute_s'])} s, render {fnum(rec['render_s'])} s, stage"
                f" {fnum(rec['stage_s'])} s / {fmt_bytes(rec['stage_peak_rss_bytes'])},"
                f" FLIP {fnum(flip, '.4f')} ({rec['wall_s']:.0f} s)")
    clouds = analyse(points, sizes, a.flips)
    res = dict(machine=finish_facts(machine), quick=a.quick, size=a.size,
               samples=a.samples, directions=DIRECTIONS, flips=list(a.flips),
               params={m: [k, [list(v) if isinstance(v, tuple) else v for v in vs]]
                       for m, (k, vs) in (PARAMS_QUICK if a.quick else PARAMS).items()},
               stage_param={m: _stage_param(m) for m in METHODS}, flat_slope=FLAT_SLOPE,
               sizes=sizes, skipped=skipped,
               commits=sorted({p.get("git") or "" for p in points}),
               clouds=clouds, answer=answer(clouds, a.flips), points=points,
               wall_s=time.perf_counter() - t0,
               points_wall_s=sum(p.get("wall_s") or 0.0 for p in points),
               resumed=len([p for p in points if p["id"] in done]))
    res["plot"] = plot(res, a.out.with_suffix(".png"), METHODS)
    write_json(a.out, res)
    md = markdown(res, METHODS, DIRECTIONS)
    write_text(a.out.with_suffix(".md"), md + "\n")
    print("\n" + md)
    full = argparse.Namespace(**{**vars(a), "quick": False, "big": False, "max_res": None,
                                 "clouds": list(CLOUDS), "settings": None})
    known = known + [p for p in points if p["id"] not in {k["id"] for k in known}]
    e = estimate(plan_sizes(full), full, known)
    log(f"\nwrote {a.out}, {a.out.with_suffix('.md')}, {a.out.with_suffix('.png')} in"
        f" {res['wall_s'] / 60:.1f} min; the full series (python -m"
        f" experiments.bench_scale) would take about {e['seconds'] / 60:.0f} min here"
        f" ({e['points']} points)")


if __name__ == "__main__":
    main()
