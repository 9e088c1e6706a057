"""Speed against error: sweeps, the render floor, visibility throughput, relighting.

Run:  python -m experiments.bench_speed_error [--quick] [--scene default|wdas|smoke]
Out:  experiments/results/bench_speed_error.json (atomic), bench_speed_error.md, and
      bench_speed_error_{render,precompute,storage}.png (image error against render time,
      precompute time and storage, one panel per light, the dense front and the Pareto
      front of all fields drawn); ``--scene wdas`` / ``smoke`` write
      bench_speed_error_wdas.* / _smoke.*; ``--quick`` adds ``_quick`` (git-ignored).

Scenes, built by `shfit.app.run.RunSetup`: the procedural sphere cloud of
`configs/default.toml` (64^3; 32^3 with ``--quick``); the Disney cloud of
`configs/wdas_cloud.toml` (``--scene wdas``: 126x154x86; resampled to 48 with
``--quick``); OpenVDB's smoke plume ``../shared/data/smoke1.vdb`` through the same
config (``--scene smoke``, `_common.smoke_overrides`: half floats, resampled to
`SMOKE_VOXELS` on its long axis). A file scene that is absent is skipped (exit 0).
Lights (all lat-long skies):

- ``soft_sky``: the config's sky with no sun (low frequency: what 4 SH bands hold);
- ``sun12``: the config's sky and its 12-degree sun lobe (power 4);
- ``sharp_sun``: the same sky with a 3-degree sun of power 30 (high frequency: a few SH
  bands cannot hold it; this is where the approximation is expected to lose).

Every field is rendered once into per-pixel transfer images
(`shfit.render.image.transfer_images`, which do not depend on the light) and relit under each
light (`relight`); each light's image is compared with its own reference (direct
quadrature, `render_reference`): relative MSE, PSNR, HDR-FLIP. **One size** (``--size``,
64x64; 24x24 with ``--quick``) for every render that is timed and every image error
(``timed_size`` = ``error_size``): render times are of `render_image` at that size, the
median of `_common.REPEATS` compiled calls after a first one, with their min-max spread
(``render_min_s``, ``render_max_s``); compile time apart, from jax.monitoring
(`_common.timed`). Builds, sampling and fits are timed once.

Sweeps (SH bands 4 unless stated):

- model x sample count: global cubic (the paper's), local (partition of unity of
  quadratics), MLS (linear, 32 neighbours);
- polynomial degree: global 1..6 and local 1..3 at a fixed sample count;
- SH bands 2, 3, 4, 6: exact SH, the dense grid and the global/local fits;
- placement per model: the paper's isosurface placement and density sampling
  (`PLACEMENTS`) for global, local and MLS at one count; the best is recorded;
- weighted against unweighted: ``[fit] weights = "views"`` (channel weights from the
  sun12 light) beside ``"none"`` for global, local and MLS at their best placement and
  for the Tucker fields;
- the octree (``[fit] model = "octree"``, `shfit.fields.octree`: the local model's cells refined
  by the held-out weighted residual) at the fixed count and the local model's best
  placement, unweighted and weighted;
- Tucker fields in float16 (`TUCKER_RANKS`): factorised from the swept 64-node grid
  (its sweep counted in their precompute) and fitted straight from the samples;
- dense SH grids (swept build) with `DENSE_NODES` nodes on the long axis (cubic cells),
  down to 5: the dense front every fit's FLIP is located on.

Equal error (`_fronts.per_cost_equal_errors`, the per-cost rule of `_fronts.equal_error`):
each fit's FLIP interpolated log-log on the dense front of each cost, for storage
(dense / fit), precompute and render (fit / dense); a fit the front does not bracket is
listed, its ratio a bound. Issue 11's targets (`FIELD_TARGETS`) are evaluated beside
issue 7's (`TARGETS`; both in `experiments._targets`).

Then, in the same run:

- **render floor**: fitted-field render, dense-trilinear render and the bare density
  march of the same view at ``--floor-size`` (256x256; no image error is reported
  there), their repeats interleaved; ratios to the bare march;
- **visibility throughput**: `transfer_at` and the swept dense build in density lookups
  per second, against this machine's random-gather rate measured by the plain gather
  loop of `_common.gather_limit` (as in ``bench_visibility.py``) in the same run on an
  array of the same size. A trilinear lookup is 8 gathers, so ``8 x lookups/s /
  gathers/s`` is the fraction of the random-gather bound (it can exceed 1: the march's
  gathers are coherent and hit cache);
- **relighting**: `transfer_images` once, then `relight` under a new environment
  (soft_sky -> sun12), against a fresh `render_image` of the same view and, when
  `mitsuba` imports, against Mitsuba 3 rendering the new environment from scratch at
  the relit image's FLIP (`_common.mitsuba_sweep` / `mitsuba_match`: scored against the
  pixel-averaged reference, its box filter; spp interpolated log-log between the
  bracketing spp of each sampler's sweep; the best of independent, stratified,
  multijitter and ldsampler timed, median of 5, scene load apart; the timed images
  scored). The transfer-image pass is stated beside the relight, with the break-even
  number of relights. All at ``--size`` (the relit image scored is the one timed).

No timed assertions: everything is measured and reported, misses included.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from shfit.app.config import load_config
from shfit.app.plots import pareto_front
from shfit.core import metrics as metrics
from shfit.fields.dense import dense_field
from shfit.fields.poly import fit_polynomial
from shfit.fields.tucker import grid_shape
from shfit.render import image as render
from shfit.sampling import density_samples
from shfit.scene import lighting as lighting
from shfit.transport.visibility import transfer_at

from ._fits import FitInputs, fit_config, fit_timed
from ._fronts import FIELD_TARGETS, TARGETS, per_cost_equal_errors
from ._harness import (
    TUCKER_DTYPE,
    TUCKER_GRID,
    TUCKER_GRID_QUICK,
    TUCKER_RANKS,
    TUCKER_RANKS_QUICK,
    TUCKER_SAMPLE_GRID,
    TUCKER_SAMPLE_GRID_QUICK,
    BenchScene,
    exact_images,
    image_error,
    reference_at,
    smoke_overrides,
)
from ._machine import finish_facts, machine_facts
from ._relight import relighting
from ._results import (
    RESULTS,
    SMOKE,
    WDAS,
    fmt_bytes,
    fnum,
    log,
    ratio,
    results_path,
    save_figure,
    write_json,
    write_text,
)
from ._speed_md import markdown, where_it_loses
from ._targets import speed_field_targets, speed_targets, speed_weight_pairs
from ._throughput import bench_dense, bench_transfer, gather_limit
from ._timing import REPEATS, interleaved, timed

ROOT = RESULTS.parents[1]
SCENES = ("default", "wdas", "smoke")
#: Voxels on the smoke plume's long axis (it is 111x222x112 in the file): 64 gives
#: 32x32x64, a quarter of the sphere cloud's 64^3 (the full run's time fits a session).
SMOKE_VOXELS, SMOKE_VOXELS_QUICK = 64, 32
#: Sample placements measured per model: the paper's isosurface scheme and density
#: sampling (the best of `shfit.sampling.STRATEGIES` in bench_sampling).
PLACEMENTS = ("isosurface", "density")
#: Dense fronts: nodes on the long axis, down to 5 so that every fit is bracketed.
DENSE_NODES = (5, 6, 8, 12, 16, 24, 32, 48, 64)
DENSE_NODES_QUICK = (5, 8, 16, 24)


def lights(cfg) -> dict:
    lc = cfg.light
    base = dict(zenith=lc.zenith, horizon=lc.horizon, ground=lc.ground,
                height=lc.map_height, width=2 * lc.map_height)
    return {
        "soft_sky": lighting.sky(base["zenith"], base["horizon"], base["ground"],
                                 height=base["height"], width=base["width"]),
        "sun12": lighting.sky(base["zenith"], base["horizon"], base["ground"],
                              height=base["height"], width=base["width"], sun_dir=lc.sun_dir,
                              sun_size_deg=12.0, sun_strength=4.0),
        "sharp_sun": lighting.sky(base["zenith"], base["horizon"], base["ground"],
                                  height=base["height"], width=base["width"],
                                  sun_dir=lc.sun_dir, sun_size_deg=3.0, sun_strength=30.0),
    }


class Bench:
    def __init__(self, sc: BenchScene, envs: dict, a):
        self.sc, self.envs, self.a = sc, envs, a
        v = sc.volume
        self.refs = {}
        self.ref_s = {}
        for name, env in envs.items():
            t = reference_at(sc, env=env)
            r, c = t.median_s, t.compile_s
            self.refs[name] = np.asarray(t.result)
            self.ref_s[name] = dict(render_s_error_size=r, compile_s=c)
            log(f"reference {name} at {a.error_size}^2: {r:.1f} s (compile {c:.1f})")
        self.probes = density_samples(v, a.probes, seed=1)
        self.probe_t = {}
        self.inputs = FitInputs(sc)
        self.rows: list[dict] = []
        self.samples_T = None

    def probe_values(self, bands):
        if bands not in self.probe_t:
            self.probe_t[bands] = transfer_at(self.sc.volume, self.probes, bands,
                                              **self.sc.tkw)
        return self.probe_t[bands]

    def errors(self, ti, bands):
        """Image error of transfer images ``ti`` under every light."""
        out = {}
        for name, env in self.envs.items():
            img = render.relight(ti, lighting.project_sh(env, bands), background=env)
            out[name] = image_error(img, self.refs[name])
        return out

    def measure(self, field, bands, slow=False, **info):
        sc = self.sc
        l = lighting.project_sh(self.envs["sun12"], bands)
        ti = sc.error_images(field)
        extra = {}
        if slow:  # too slow to render twice at --size: time at the error size and scale
            if self.samples_T is None:
                pts = sc.samples(64)
                cheap = fit_polynomial(pts, transfer_at(sc.volume, pts, 1, **sc.tkw), 1)
                self.samples_T = render.transfer_images(sc.volume, cheap, sc.cam,
                                                        **sc.rkw).samples
            t = timed(lambda: render.relight(sc.error_images(field), l,
                                             background=self.envs["sun12"]))
            scale = self.samples_T / max(ti.samples, 1)
            timing = dict(render_s=t.median_s * scale, render_min_s=t.min_s * scale,
                          render_max_s=t.max_s * scale, compile_s=t.compile_s,
                          repeats=len(t.runs))
            extra = dict(render_extrapolated=True, render_s_error_size=t.median_s,
                         render_scale=scale)
        else:
            timing = timed(lambda: render.render_image(
                sc.volume, field, l, sc.cam, background=self.envs["sun12"], **sc.rkw)
            ).record("render_s")
        r = timing["render_s"]
        fe = float(metrics.field_rel_rms(field.eval(self.probes), self.probe_values(bands)))
        row = dict(**info, bands=bands, storage_bytes=int(field.storage_bytes),
                   **timing, field_rel_rms=fe, image=self.errors(ti, bands),
                   **extra)
        self.rows.append(row)
        log(f"{row['label']:<28} {fmt_bytes(row['storage_bytes']):>9} pre "
            f"{fnum(row.get('precompute_s'), '.2f'):>6} s render {r:.3f} s field {fe:.4f} "
            + " ".join(f"{k} {e['flip']:.4f}" for k, e in row["image"].items()))
        return row

    def fitted(self, model, count, bands=4, degree=None, sweep="", strategy=None,
               weights="none", rank=None, grid_nodes=None):
        """One `shfit.app.run.fit_model` field, measured. ``weights`` is ``[fit]
        weights`` (with ``"views"``, ``channel_weights = "light"`` of the ``sun12``
        light: it changes Tucker fields only); Tucker fields are stored in float16
        (``rank``, ``grid_nodes``: ``[fit] rank``, ``grid_resolution``)."""
        sc = self.sc
        tucker = model in ("tucker", "tucker_samples")
        cfg = fit_config(sc.cfg, model, weights, rank=rank, grid_nodes=grid_nodes,
                         degree=degree)
        light_sh = lighting.project_sh(self.envs["sun12"], bands)
        wtag = "" if weights == "none" else f" w:{weights}"
        if model == "tucker":  # from the swept grid: no samples
            grid, g_s, g_c, _ = self.inputs.swept_grid(grid_nodes, bands)
            t = fit_timed(sc, model, cfg, None, None, light_sh, grid=grid)
            field, f_s, f_c = t.result, t.median_s, t.compile_s
            tag = "x".join(map(str, rank))
            return self.measure(field, bands, label=f"tucker r{tag} g{grid_nodes}{wtag}",
                                kind="fitted", model=model, rank=list(rank),
                                grid_nodes=grid_nodes, weights=weights,
                                storage_dtype=TUCKER_DTYPE, sweep=sweep,
                                precompute_s=g_s + f_s, grid_s=g_s, fit_s=f_s,
                                precompute_compile_s=g_c + f_c), field
        pts, vals, s_s, s_c = self.inputs.samples(count, strategy, bands)
        strategy = strategy or cfg.sampling.strategy
        t = fit_timed(sc, model, cfg, pts, vals, light_sh)
        field, f_s, f_c = t.result, t.median_s, t.compile_s
        if tucker:
            label = f"tucker_samples r{'x'.join(map(str, rank))} g{grid_nodes} n{count}"
            info = dict(rank=list(rank), grid_nodes=grid_nodes, storage_dtype=TUCKER_DTYPE)
            deg = None
        else:
            deg = {"global": cfg.fit.degree, "local": cfg.fit.local_degree,
                   "octree": cfg.fit.local_degree, "mls": cfg.fit.mls_degree}[model]
            label = f"{model} d{deg} n{count}"
            info = {}
        return self.measure(field, bands, slow=model in self.a.slow_models,
                            label=f"{label} L{bands} {strategy}{wtag}",
                            kind="fitted", model=model, samples=count, degree=deg,
                            strategy=strategy, weights=weights, **info,
                            sweep=sweep, precompute_s=s_s + f_s, sampling_s=s_s, fit_s=f_s,
                            precompute_compile_s=s_c + f_c), field

    def dense(self, R, bands=4, sweep="dense"):
        """The swept dense grid with ``R`` nodes on the box's long axis (the others in
        proportion: cubic cells, `shfit.fields.tucker.grid_shape`)."""
        sc = self.sc
        res = grid_shape(sc.volume.bbox_min, sc.volume.bbox_max, R)
        t = timed(lambda: dense_field(sc.volume, res, bands, method="sweep", **sc.tkw),
                  repeats=0)
        field, pre, pre_c = t.result, t.median_s, t.compile_s
        return self.measure(field, bands, label=f"dense {R} ({'x'.join(map(str, res))}) "
                                                f"L{bands}",
                            kind="dense", model="dense", resolution=R, grid=list(res),
                            sweep=sweep, precompute_s=pre, precompute_compile_s=pre_c), field

    def exact(self, bands):
        t = exact_images(self.sc, bands)
        ti, r, c = t.result, t.median_s, t.compile_s
        row = dict(label=f"exact_sh L{bands}", kind="exact_sh", model="exact_sh",
                   bands=bands, sweep="bands", storage_bytes=None, precompute_s=0.0,
                   render_s=None, render_s_error_size=r, compile_s=c, field_rel_rms=0.0,
                   image=self.errors(ti, bands))
        self.rows.append(row)
        log(f"{row['label']:<28} render at {self.a.error_size}^2 {r:.1f} s "
            + " ".join(f"{k} {e['flip']:.4f}" for k, e in row["image"].items()))
        return row


# --------------------------------------------------------------------------------------
# Render floor, visibility throughput


def render_floor(sc: BenchScene, fields: dict, env, size: int) -> dict:
    cam = render.Camera(sc.cam.origin, sc.cam.target, fov=sc.cam.fov, width=size, height=size)
    # Interleaved rounds, so a burst of load on the shared machine hits every method.
    fns = {"bare_march": lambda: render.bare_march(sc.volume, cam, **sc.rkw)}
    for name, (field, bands) in fields.items():
        l = lighting.project_sh(env, bands)
        fns[name] = (lambda f=field, l=l: render.render_image(
            sc.volume, f, l, cam, background=env, **sc.rkw))
    times = interleaved(fns)
    out = {}
    for name, t in times.items():
        out[name] = dict(t.record("render_s"), runs=list(t.runs))
        if name in fields:
            out[name]["storage_bytes"] = int(fields[name][0].storage_bytes)
    bare = out["bare_march"]["render_s"]
    dense = next((v["render_s"] for k, v in out.items() if k.startswith("dense")), None)
    for v in out.values():
        v["x_bare"] = ratio(v["render_s"], bare)
        v["dense_over_this"] = ratio(dense, v["render_s"])
    log(f"render floor at {size}^2: " + ", ".join(f"{k} {v['render_s']:.3f} s "
                                             f"(x{v['x_bare']:.2f} bare)" for k, v in out.items()))
    reps = len(times["bare_march"].runs)
    return dict(size=size, rows=out, note=f"median of {reps} interleaved rounds")


def visibility_throughput(sc: BenchScene, quick: bool) -> dict:
    v = sc.volume
    n_pad = int(np.prod(np.asarray(v.shape) + 1))
    g = gather_limit(n_pad)
    t = bench_transfer(v, 256 if quick else 2048, "float32")
    R = 8 if quick else 32
    d = bench_dense(v, (R, R, R), "sweep", "float32")
    rows = []
    for r in (t, d):
        rows.append(dict(method=r["method"], lookups=r["lookups"], run_s=r["run_s"],
                         run_min_s=r["run_min_s"], run_max_s=r["run_max_s"],
                         compile_s=r["compile_s"], Mlookups_per_s=r["Mlookups_per_s"],
                         lookups_per_gather=r["Mlookups_per_s"] / g,
                         gather_bound_fraction=8 * r["Mlookups_per_s"] / g,
                         **({"march_equiv_Mps": r["march_equiv_Mps"]}
                            if "march_equiv_Mps" in r else {})))
    log(f"gather limit {g:.0f} M gathers/s; " + ", ".join(
        f"{r['method']} {r['Mlookups_per_s']:.1f} M lookups/s "
        f"({r['gather_bound_fraction']:.2f} of 8-gather bound)" for r in rows))
    return dict(shape=list(v.shape), gather_elems=n_pad, Mgathers_per_s=g, rows=rows,
                note="gather_bound_fraction = 8 x lookups/s / random gathers/s "
                     "(a trilinear lookup is 8 gathers)")


# --------------------------------------------------------------------------------------
# Plots, placement


def plots(rows, out_prefix: Path, light_names):
    """FLIP against render time, precompute and storage, one panel per light (4 bands):
    every field by model (filled: unweighted; hollow: ``views``-weighted; triangles: the
    paper's isosurface placement), the dense front as a line through its grids, the
    Pareto front of all fields, and the exact-SH floor."""
    # matplotlib is slow to import (a second or more): only when plotting.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = dict(global_="tab:blue", local="tab:green", mls="tab:purple", dense="tab:red",
                  tucker="tab:brown", tucker_samples="tab:olive", octree="tab:cyan")
    paths = []
    for xkey, xlabel in (("render_s", "render time s (after compile)"),
                         ("precompute_s", "precompute time s"),
                         ("storage_bytes", "storage bytes")):
        fig, axes = plt.subplots(1, len(light_names), figsize=(5 * len(light_names) + 2, 4.5),
                                 squeeze=False)
        for ax, ln in zip(axes[0], light_names, strict=True):
            pts = [(r[xkey], r["image"][ln]["flip"], r) for r in rows
                   if r.get(xkey) not in (None, 0) and r["kind"] in ("fitted", "dense")
                   and r["bands"] == 4]
            for model in ("global", "local", "octree", "mls", "tucker", "tucker_samples"):
                for weighted in (False, True):
                    for iso in (False, True):
                        sel = [(x, y) for x, y, r in pts if r["model"] == model
                               and (r.get("weights", "none") != "none") == weighted
                               and (r.get("strategy") == "isosurface") == iso]
                        if not sel:
                            continue
                        x, y = zip(*sel, strict=True)
                        c = colors["global_" if model == "global" else model]
                        ax.scatter(x, y, s=22, alpha=0.85, marker="^" if iso else "o",
                                   facecolors="none" if weighted else c, edgecolors=c,
                                   label=model + (" weighted" if weighted else "")
                                   + (" isosurface" if iso else ""))
            dense = sorted((x, y) for x, y, r in pts if r["model"] == "dense")
            if dense:
                x, y = zip(*dense, strict=True)
                ax.plot(x, y, "s-", ms=4, color=colors["dense"], lw=1, label="dense front")
            if pts:
                xs, ys = np.array([p[0] for p in pts]), np.array([p[1] for p in pts])
                f = pareto_front(xs, ys)
                ax.step(xs[f], ys[f], where="post", color="orange", lw=1.5,
                        label="Pareto front (all fields)")
            ex = [r for r in rows if r["kind"] == "exact_sh" and r["bands"] == 4]
            if ex:
                ax.axhline(ex[0]["image"][ln]["flip"], color="k", ls="--", lw=1,
                           label="exact SH (4 bands)")
            ax.axhline(FIELD_TARGETS["flip_at"], color="grey", ls=":", lw=1,
                       label=f"FLIP {FIELD_TARGETS['flip_at']:g}")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel("FLIP vs reference")
            ax.set_title(f"{ln} (4 SH bands)")
            ax.grid(True, which="both", alpha=0.3)
        axes[0][-1].legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0))
        fig.tight_layout()
        # a quick run's plots end in _quick too (git-ignored with its JSON: *_quick.*)
        stem, quick = str(out_prefix), str(out_prefix).endswith("_quick")
        stem = stem[:-len("_quick")] if quick else stem
        path = save_figure(fig, Path(f"{stem}_{xkey.split('_')[0]}"
                                     f"{'_quick' if quick else ''}.png"), dpi=100)
        paths.append(path.name)
    return paths


def _mean_flip(r, light_names) -> float:
    return float(np.mean([r["image"][ln]["flip"] for ln in light_names]))


def best_placements(rows, light_names) -> dict:
    """Per model, the placement (of `PLACEMENTS`) whose unweighted 4-band fit at the
    placement sweep's count has the lowest FLIP averaged over the lights."""
    out = {}
    for model in ("global", "local", "mls"):
        place = [r for r in rows if r["model"] == model and r.get("sweep") == "placement"]
        if not place:
            continue
        n = place[0]["samples"]
        cand = [r for r in rows if r["model"] == model and r["samples"] == n
                and r.get("sweep") in ("samples", "placement") and r["bands"] == 4
                and r.get("weights", "none") == "none"]
        out[model] = min(cand, key=lambda r: _mean_flip(r, light_names))["strategy"]
    return out


def placement_table(rows, light_names) -> list[dict]:
    """The placement sweep side by side: per model, FLIP under each light for each
    placement at one count (unweighted, 4 bands)."""
    out = []
    for model in ("global", "local", "mls"):
        place = [r for r in rows if r["model"] == model and r.get("sweep") == "placement"]
        if not place:
            continue
        n = place[0]["samples"]
        by = {r["strategy"]: r for r in rows if r["model"] == model and r["samples"] == n
              and r.get("sweep") in ("samples", "placement") and r["bands"] == 4
              and r.get("weights", "none") == "none"}
        out.append(dict(model=model, samples=n, flip={
            s: {ln: by[s]["image"][ln]["flip"] for ln in light_names} for s in by},
            labels={s: by[s]["label"] for s in by}))
    return out


# --------------------------------------------------------------------------------------


def parse_args(argv=None):
    """The command line, with what it implies (quick sizes, probes, Mitsuba's spp)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    p.add_argument("--size", type=int, help="image size of every timed render that has an "
                   "image error, and of the errors (default 64; 24 quick)")
    p.add_argument("--floor-size", type=int, help="size of the render-floor timings, which "
                   "report no image error (default 256; 64 quick)")
    p.add_argument("--scene", default="default", choices=SCENES,
                   help="default: configs/default.toml's sphere cloud; wdas: the Disney "
                        "cloud of configs/wdas_cloud.toml; smoke: OpenVDB's smoke1.vdb "
                        "through the Disney config (both need ../shared/data)")
    p.add_argument("--out", type=Path,
                   help="default results/bench_speed_error.json (_wdas.json / _smoke.json "
                        "for --scene wdas / smoke)")
    a = p.parse_args(argv)
    q = a.quick
    a.size = a.size or (24 if q else 64)
    a.error_size = a.size  # one size: the errors are of the images that are timed
    a.floor_size = a.floor_size or (64 if q else 256)
    a.probes = 500 if q else 2000
    a.relight_size = a.size
    a.repeats = 2 if q else REPEATS
    a.spps = [1, 4, 16, 64] if q else [1, 2, 4, 8, 16, 32, 64, 128, 256, 512]
    return a


def scene_config(a):
    """The config of ``a.scene`` (quick: smaller), or None when its file is absent."""
    q = a.quick
    over = ["scene.resolution=32", "render.reference_directions=128",
            "visibility.directions=128"] if q else []
    if a.scene in ("wdas", "smoke"):
        path = WDAS if a.scene == "wdas" else SMOKE
        if not path.is_file():
            log(f"--scene {a.scene}: {path} is absent (../shared/data): skipped")
            return None
        scene = ([] if a.scene == "wdas" else
                 smoke_overrides(SMOKE_VOXELS_QUICK if q else SMOKE_VOXELS))
        if q and a.scene == "wdas":
            scene = ["scene.resolution=48"]
        cfg = load_config(ROOT / "configs" / "wdas_cloud.toml", scene + over[1:])
    else:
        cfg = load_config(ROOT / "configs" / "default.toml", over)
    return cfg


def sweep(b: Bench, a, cfg) -> tuple[dict, dict, int]:
    """The fits and grids of the sweeps (module docstring), measured into ``b.rows``:
    returns the fields the render floor times (``keep``), the best placement per model
    and the fixed sample count."""
    q = a.quick
    counts = [100, 400] if q else [125, 250, 500, 1000, 2000, 4000]
    mls_counts = [400] if q else [1000, 4000]
    nfix = 400 if q else 2000
    nmls = mls_counts[0]
    own = cfg.sampling.strategy
    keep = {}
    for n in counts:
        for model in ("global", "local", "mls"):
            if model == "mls" and n not in mls_counts:
                continue
            _, f = b.fitted(model, n, sweep="samples")
            if n == nfix and model in ("global", "local"):
                keep[f"{model}@{n}"] = (f, 4)
    for d in ([2] if q else [1, 2, 4, 5, 6]):
        b.fitted("global", nfix, degree=d, sweep="degree")
    for d in ([] if q else [1, 3]):
        b.fitted("local", nfix, degree=d, sweep="degree")
    # Placement per model: the paper's isosurface placement beside density sampling,
    # at the model's fixed count (the config's own strategy is already in the sweep).
    for model, n in (("global", nfix), ("local", nfix), ("mls", nmls)):
        for strategy in PLACEMENTS:
            if strategy != own:
                b.fitted(model, n, sweep="placement", strategy=strategy)
    best_place = best_placements(b.rows, list(b.envs))
    # Weighted / unweighted pairs: [fit] weights = "views" at each model's best placement
    # (its unweighted twin is already measured).
    for model, n in (("global", nfix), ("local", nfix), ("mls", nmls)):
        b.fitted(model, n, sweep="weights", strategy=best_place[model], weights="views")
    # Tucker: factorised from the swept grid (its sweep counted in the precompute) and
    # fitted straight from the samples; each unweighted and weighted.
    tk_nodes = TUCKER_GRID_QUICK if q else TUCKER_GRID
    for rank in (TUCKER_RANKS_QUICK if q else TUCKER_RANKS):
        for w in ("none", "views"):
            _, f = b.fitted("tucker", None, sweep="tucker", weights=w, rank=rank,
                            grid_nodes=tk_nodes)
            if w == "none" and rank == (TUCKER_RANKS_QUICK if q else TUCKER_RANKS)[-1]:
                keep[f"tucker@{'x'.join(map(str, rank))}"] = (f, 4)
    # The local model's cells refined as an octree by the held-out weighted residual
    # (`shfit.fields.octree`), at the local model's best placement, unweighted and weighted.
    for w in ("none", "views"):
        b.fitted("octree", nfix, sweep="octree", strategy=best_place["local"], weights=w)
    ts_rank = TUCKER_RANKS_QUICK[-1] if q else TUCKER_RANKS[-1]
    for w in ("none", "views"):
        b.fitted("tucker_samples", nfix, sweep="tucker", strategy=best_place["local"],
                 weights=w, rank=ts_rank,
                 grid_nodes=TUCKER_SAMPLE_GRID_QUICK if q else TUCKER_SAMPLE_GRID)
    dres = DENSE_NODES_QUICK if q else DENSE_NODES
    for R in dres:
        _, f = b.dense(R)
        if R == (16 if q else 32):
            keep[f"dense@{R}"] = (f, 4)
    for L in ([2, 4] if q else [2, 3, 4, 6]):
        b.exact(L)
        if L != 4:
            b.dense(16 if q else 32, bands=L, sweep="bands")
            b.fitted("global", nfix, bands=L, sweep="bands")
            b.fitted("local", nfix, bands=L, sweep="bands")
    return keep, best_place, nfix


def main(argv=None):
    a = parse_args(argv)
    q = a.quick
    t0 = time.perf_counter()
    cfg = scene_config(a)
    if cfg is None:
        return 0
    a.out = a.out or results_path("bench_speed_error" + ("" if a.scene == "default" else
                                                         f"_{a.scene}"), q)
    sc = BenchScene(cfg, a.size, a.size)
    envs = lights(cfg)
    log(f"== {sc.name} {sc.volume.shape}; render {a.size}^2, error {a.error_size}^2")
    res = dict(machine=machine_facts(), quick=q, size=a.size, timed_size=a.size,
               error_size=a.size, floor_size=a.floor_size, scene_option=a.scene,
               scene=sc.facts(), lights=list(envs), targets_wanted=TARGETS,
               field_targets_wanted=FIELD_TARGETS)
    b = Bench(sc, envs, a)
    res["references"] = b.ref_s

    a.slow_models = ()  # every render is timed at the error size (no scaling)
    keep, best_place, nfix = sweep(b, a, cfg)
    res["best_placement"] = best_place
    res["rows"] = b.rows
    res["statements"] = where_it_loses(b.rows, list(envs))
    res["unbracketed"] = per_cost_equal_errors(b.rows, list(envs))
    res["placement"] = placement_table(b.rows, list(envs))
    res["weight_pairs"] = speed_weight_pairs(b.rows, list(envs))
    write_json(a.out, res)

    res["render_floor"] = render_floor(sc, dict(sorted(keep.items())), envs["sun12"],
                                       a.floor_size)
    res["visibility"] = visibility_throughput(sc, q)
    gl = keep.get(f"local@{nfix}") or keep.get(f"global@{nfix}")
    res["relighting"] = relighting(sc, gl[0], gl[1], envs, b.refs, a)
    res["plots"] = plots(b.rows, a.out.with_suffix(""), list(envs))
    res["targets"] = speed_targets(res) + speed_field_targets(res)
    res["loadavg_end"] = finish_facts(res["machine"])["loadavg_end"]
    res["wall_s"] = time.perf_counter() - t0
    write_json(a.out, res)
    md = markdown(res, a)
    write_text(a.out.with_suffix(".md"), md + "\n")
    print("\n" + md)
    log(f"\nwrote {a.out}, {a.out.with_suffix('.md')} and plots in {res['wall_s'] / 60:.1f} min")


if __name__ == "__main__":
    raise SystemExit(main())
