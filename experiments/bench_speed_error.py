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

Equal error (`equal_errors`, `_common.equal_error`): each fit's FLIP interpolated
log-log on the dense front, for storage (dense / fit), precompute and render (fit /
dense); a fit the front does not bracket is listed, its ratio a bound. Issue 11's
targets (`FIELD_TARGETS`) are evaluated beside issue 7's (`_common.TARGETS`).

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

from shfit.app.config import config_from_dict, config_to_dict, load_config
from shfit.app.plots import pareto_front
from shfit.app.run import fit_model
from shfit.core import metrics as metrics
from shfit.fields.dense import dense_field, dense_grid_sweep
from shfit.fields.poly import fit_polynomial
from shfit.fields.tucker import grid_shape
from shfit.render import image as render
from shfit.sampling import density_samples
from shfit.scene import lighting as lighting
from shfit.transport.visibility import transfer_at

from ._common import (
    FIELD_TARGETS,
    REPEATS,
    RESULTS,
    SMOKE,
    TARGETS,
    TUCKER_DTYPE,
    TUCKER_GRID,
    TUCKER_GRID_QUICK,
    TUCKER_RANKS,
    TUCKER_RANKS_QUICK,
    TUCKER_SAMPLE_GRID,
    TUCKER_SAMPLE_GRID_QUICK,
    WDAS,
    BenchScene,
    bench_dense,
    bench_transfer,
    equal_error,
    exact_images,
    finish_facts,
    fmt_bytes,
    fnum,
    gather_limit,
    image_error,
    interleaved,
    log,
    machine_facts,
    mitsuba_match,
    mitsuba_sweep,
    pixel_reference,
    public_sweep,
    ratio,
    reference_at,
    results_path,
    save_figure,
    smoke_overrides,
    timed,
    write_json,
    write_text,
)

ROOT = RESULTS.parents[1]
#: The relighting pair: transfer images rendered once, relit from the first to the second.
RELIGHT_FROM, RELIGHT_TO = "soft_sky", "sun12"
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


def with_overrides(cfg, **sections):
    d = config_to_dict(cfg)
    d.pop("ablate", None)
    for sec, kv in sections.items():
        d[sec].update(kv)
    return config_from_dict(d, source=cfg.source, base_dir=cfg.base_dir)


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
        self.samples = {}
        self.grids = {}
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

    def sample_set(self, count, bands, strategy=None):
        strategy = strategy or self.sc.cfg.sampling.strategy
        key = (count, bands, strategy)
        if key not in self.samples:
            sc = self.sc

            def run():
                pts = sc.samples(count, strategy=strategy)
                pts = getattr(pts, "points", pts)
                return pts, transfer_at(sc.volume, pts, bands, **sc.tkw)

            t = timed(run, repeats=0)
            self.samples[key] = (*t.result, t.median_s, t.compile_s)
        return self.samples[key]

    def swept_grid(self, nodes, bands):
        """The swept SH grid a Tucker field factorises (built once; timed)."""
        key = (nodes, bands)
        if key not in self.grids:
            sc = self.sc
            res = grid_shape(sc.volume.bbox_min, sc.volume.bbox_max, nodes)
            t = timed(lambda: dense_grid_sweep(sc.volume, res, bands, **sc.tkw), repeats=0)
            self.grids[key] = (t.result, t.median_s, t.compile_s)
        return self.grids[key]

    def fitted(self, model, count, bands=4, degree=None, sweep="", strategy=None,
               weights="none", rank=None, grid_nodes=None):
        """One `shfit.app.run.fit_model` field, measured. ``weights`` is ``[fit]
        weights`` (with ``"views"``, ``channel_weights = "light"`` of the ``sun12``
        light: it changes Tucker fields only); Tucker fields are stored in float16
        (``rank``, ``grid_nodes``: ``[fit] rank``, ``grid_resolution``)."""
        sc = self.sc
        fitc = dict(weights=weights,
                    channel_weights="uniform" if weights == "none" else "light")
        if degree is not None:
            fitc[{"global": "degree", "local": "local_degree", "mls": "mls_degree"}[model]] \
                = degree
        tucker = model in ("tucker", "tucker_samples")
        if tucker:
            fitc.update(rank=list(rank), grid_resolution=grid_nodes,
                        storage_dtype=TUCKER_DTYPE)
        cfg = with_overrides(sc.cfg, fit=fitc)
        light_sh = lighting.project_sh(self.envs["sun12"], bands)
        wtag = "" if weights == "none" else f" w:{weights}"
        if model == "tucker":  # from the swept grid: no samples
            grid, g_s, g_c = self.swept_grid(grid_nodes, bands)
            t = timed(lambda: fit_model(model, cfg, None, None, sc.volume, camera=sc.cam,
                                        light_sh=light_sh, grid=grid), repeats=0)
            field, f_s, f_c = t.result, t.median_s, t.compile_s
            tag = "x".join(map(str, rank))
            return self.measure(field, bands, label=f"tucker r{tag} g{grid_nodes}{wtag}",
                                kind="fitted", model=model, rank=list(rank),
                                grid_nodes=grid_nodes, weights=weights,
                                storage_dtype=TUCKER_DTYPE, sweep=sweep,
                                precompute_s=g_s + f_s, grid_s=g_s, fit_s=f_s,
                                precompute_compile_s=g_c + f_c), field
        pts, vals, s_s, s_c = self.sample_set(count, bands, strategy)
        strategy = strategy or cfg.sampling.strategy
        t = timed(lambda: fit_model(model, cfg, pts, vals, sc.volume, camera=sc.cam,
                                    light_sh=light_sh), repeats=0)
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
# Render floor, visibility throughput, relighting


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


def relighting(sc: BenchScene, field, bands, envs, refs, a) -> dict:
    env_a, env_b = envs[RELIGHT_FROM], envs[RELIGHT_TO]
    lb = lighting.project_sh(env_b, bands)
    cam = render.Camera(sc.cam.origin, sc.cam.target, fov=sc.cam.fov, width=a.relight_size,
                        height=a.relight_size)
    t = timed(lambda: render.transfer_images(sc.volume, field, cam, **sc.rkw))
    ti, ti_s, ti_c = t.result, t.median_s, t.compile_s
    t_relight = timed(lambda: render.relight(ti, lb, background=env_b))
    best = t_relight.median_s
    t = timed(lambda: render.render_image(sc.volume, field, lb, cam, background=env_b,
                                          **sc.rkw))
    fresh_s, fresh_c = t.median_s, t.compile_s
    # The relit image scored is the one timed (a.relight_size = the error size).
    relit_err = image_error(t_relight.result, refs[RELIGHT_TO])
    out = dict(size=cam.width, timed_size=cam.width, error_size=sc.cam_err.width,
               pair=[RELIGHT_FROM, RELIGHT_TO],
               field=getattr(field, "name", type(field).__name__), bands=bands,
               transfer_images_s=ti_s, transfer_images_compile_s=ti_c, relight_s=best,
               relight_min_s=t_relight.min_s, relight_max_s=t_relight.max_s,
               fresh_render_s=fresh_s, fresh_compile_s=fresh_c,
               fresh_over_relight=ratio(fresh_s, best), relit_image=relit_err)
    log(f"relight {best * 1e3:.2f} ms vs fresh render {fresh_s:.3f} s "
        f"(x{out['fresh_over_relight']:.0f}); relit FLIP {relit_err['flip']:.4f}")
    del env_a
    out["mitsuba"] = mitsuba_compare(sc, cam, env_b, relit_err["flip"], best, fresh_s,
                                     ti_s, a)
    return out


def mitsuba_compare(sc, cam, env, flip_target, relight_s, fresh_s, ti_s, a) -> dict:
    """Mitsuba 3 rendering ``env`` from scratch at the relit image's FLIP: scored against
    the pixel-averaged reference (its box filter), the spp interpolated log-log on each
    sampler's sweep, the best sampler timed apart from its scene load
    (`_common.mitsuba_sweep`, `mitsuba_match`)."""
    try:  # Mitsuba is optional: the comparison is reported as unavailable without it
        import mitsuba  # noqa: F401

        from shfit.interop import mitsuba as sm  # noqa: F401
    except ImportError as e:
        return dict(available=False, reason=f"mitsuba does not import: {e}")
    try:
        tb = pixel_reference(sc.volume, env, cam, directions=sc.cfg.render.reference_directions,
                             shadow_step=sc.vstep)
        ref_box = np.asarray(tb.result)
        sweep = mitsuba_sweep(sc.volume, env, cam, ref_box, a.spps, seed0=0)
        m = mitsuba_match(sweep, sc.volume, env, cam, ref_box, flip_target,
                          repeats=a.repeats)
        ms = m.get("render_s")
        out = dict(available=True, variant=sweep["variant"], size=cam.width,
                   pixel_reference_s=tb.median_s, sweep=public_sweep(sweep), match=m,
                   flip_target=flip_target, reached_flip=bool(m.get("reached")),
                   mitsuba_over_relight=ratio(ms, relight_s),
                   mitsuba_over_fresh=ratio(ms, fresh_s),
                   break_even_relights=(ti_s / (ms - relight_s)
                                        if ms is not None and ms > relight_s else None))
        if ms is not None:
            log(f"mitsuba at FLIP {flip_target:.4f}: {m['sampler']} {m['spp']} spp, "
                f"{ms:.3f} s; x{out['mitsuba_over_relight']:.0f} relight, "
                f"x{out['mitsuba_over_fresh']:.2f} fresh render")
        return out
    except Exception as e:  # noqa: BLE001 - report and carry on
        return dict(available=False, reason=f"{type(e).__name__}: {e}")


# --------------------------------------------------------------------------------------
# Plots and Markdown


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


#: What each equal-error ratio is: (row key, dense cost over the field's (storage) or
#: the field's over the dense grid's (times)).
EQUAL_ERROR_KEYS = (("storage", "storage_bytes", True), ("precompute", "precompute_s", False),
                    ("render", "render_s", False))


def equal_errors(rows, light_names) -> list[dict]:
    """Each 4-band fit's equal-FLIP costs on the dense front (`_common.equal_error`,
    interpolated log-log), per light, stored in ``row["equal_error"][light]``: for
    storage ``ratio`` = dense / field, for precompute and render field / dense; with
    ``bracket`` ``inside`` the ratio is interpolated, otherwise it is a bound (``coarser``:
    storage ratio at most, time ratios at least; ``finer``: the reverse). Returns the
    fits (and lights) the storage front does not bracket."""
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


def weight_pairs(rows, light_names) -> list[dict]:
    """Each weighted fit beside its unweighted twin (same model, count, placement,
    rank): FLIP, storage ratio at equal FLIP and precompute, per light."""
    out = []
    for w in rows:
        if w.get("weights", "none") == "none" or w["bands"] != 4:
            continue
        twin = [r for r in rows if r is not w and r["model"] == w["model"]
                and r.get("weights", "none") == "none" and r["bands"] == 4
                and r.get("samples") == w.get("samples") and r.get("degree") == w.get("degree")
                and r.get("strategy") == w.get("strategy") and r.get("rank") == w.get("rank")
                and r.get("grid_nodes") == w.get("grid_nodes")]
        if not twin:
            continue
        u = twin[0]
        out.append(dict(unweighted=u["label"], weighted=w["label"], weights=w["weights"],
                        precompute_s=[u["precompute_s"], w["precompute_s"]],
                        flip={ln: [u["image"][ln]["flip"], w["image"][ln]["flip"]]
                              for ln in light_names},
                        storage_ratio={ln: [u["equal_error"][ln]["storage"]["ratio"],
                                            w["equal_error"][ln]["storage"]["ratio"]]
                                       for ln in light_names}))
    return out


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


def targets(res) -> list[dict]:
    out = []
    fl = res["render_floor"]["rows"]
    fits = {k: v for k, v in fl.items() if k not in ("bare_march",) and
            not k.startswith("dense")}
    dense = next((v for k, v in fl.items() if k.startswith("dense")), None)
    if fits and dense:
        k = min(fits, key=lambda k: fits[k]["render_s"])
        v = ratio(dense["render_s"], fits[k]["render_s"])
        out.append(dict(target=f"render: dense trilinear / fitted ({k})",
                        want=f">= {TARGETS['render_vs_dense']:g}x", measured=v,
                        reached=bool(v >= TARGETS["render_vs_dense"])))
        v = fits[k]["x_bare"]
        out.append(dict(target=f"render: fitted ({k}) / bare march",
                        want=f"<= {TARGETS['render_vs_bare_max']:g}x", measured=v,
                        reached=bool(v <= TARGETS["render_vs_bare_max"])))
    ex = next((r for r in res["rows"] if r["kind"] == "exact_sh" and r["bands"] == 4), None)
    fit4 = [r for r in res["rows"] if r["kind"] == "fitted" and r["bands"] == 4]
    if ex and fit4:
        for ln in res["lights"]:
            b = min(fit4, key=lambda r: r["image"][ln]["flip"])
            v = ratio(b["image"][ln]["flip"], ex["image"][ln]["flip"])
            out.append(dict(target=f"image error {ln}: best fit ({b['label']}) FLIP / "
                                   "exact-SH FLIP",
                            want=f"<= {TARGETS['flip_vs_exact_max']:g}x", measured=v,
                            reached=bool(v <= TARGETS["flip_vs_exact_max"])))
    mt = res["relighting"]["mitsuba"]
    if mt.get("available"):
        # Reached only when the Mitsuba images timed reach the FLIP (timed_flip).
        v = mt["mitsuba_over_relight"]
        out.append(dict(target="relight: Mitsuba at equal FLIP / relight",
                        want=f">= {TARGETS['relight_vs_mitsuba']:g}x", measured=v,
                        reached=None if v is None else
                        bool(v >= TARGETS["relight_vs_mitsuba"] and mt["reached_flip"])))
        v = mt["mitsuba_over_fresh"]
        out.append(dict(target="new view: Mitsuba at equal FLIP / fresh render",
                        want="> 1x", measured=v, reached=None if v is None else
                        bool(v > 1 and mt["reached_flip"])))
    else:
        out.append(dict(target="relight vs Mitsuba", want=">= 100x", measured=None,
                        reached=None))
    return out


def field_targets(res) -> list[dict]:
    """Issue 11's targets under each light, from this run's rows (4 bands): a field at
    FLIP <= 0.010; the largest storage ratio at equal FLIP among the fields the dense
    front brackets (at FLIP <= 0.010 when any is); that field's precompute against the
    swept dense build of equal FLIP; the best field's FLIP against exact SH; a Tucker
    field's render against the bare march (the render floor)."""
    T = FIELD_TARGETS
    rows = res["rows"]
    fits = [r for r in rows if r["kind"] == "fitted" and r["bands"] == 4]
    ex = next((r for r in rows if r["kind"] == "exact_sh" and r["bands"] == 4), None)
    out = []
    if not fits:
        return out
    for ln in res["lights"]:
        fl = {id(r): r["image"][ln]["flip"] for r in fits}
        best = min(fits, key=lambda r: fl[id(r)])
        ok = [r for r in fits if fl[id(r)] <= T["flip_at"]]
        out.append(dict(target=f"{ln}: best field FLIP ({best['label']}; "
                               f"{len(ok)} fields at <= {T['flip_at']:g})",
                        want=f"<= {T['flip_at']:g}", measured=fl[id(best)],
                        reached=bool(ok)))
        # Bracketed fits, and those better than every grid (their ratio a lower bound:
        # one of at least the target meets it).
        inside = [r for r in fits if r["equal_error"][ln]["storage"]["bracket"]
                  in ("inside", "finer")]
        pool = [r for r in inside if fl[id(r)] <= T["flip_at"]] or \
            [r for r in inside if r["equal_error"][ln]["storage"]["bracket"] == "inside"]
        if pool:
            b = max(pool, key=lambda r: r["equal_error"][ln]["storage"]["ratio"])
            e = b["equal_error"][ln]
            at = fl[id(b)] <= T["flip_at"]
            v = e["storage"]["ratio"]
            lower = e["storage"]["bracket"] == "finer"
            out.append(dict(target=f"{ln}: storage, dense at equal FLIP / field "
                                   f"({b['label']}, FLIP {fl[id(b)]:.4f}"
                                   + ("" if at else f"; none at <= {T['flip_at']:g}")
                                   + ("; a lower bound: finer than every grid" if lower
                                      else "") + ")",
                            want=f">= {T['storage_ratio']:g}x", measured=v,
                            reached=bool(at and v >= T["storage_ratio"])))
            p = e["precompute"]
            bound = {"inside": "", "coarser": " (a lower bound: coarser than every grid)",
                     "finer": " (an upper bound: finer than every grid)"}[p["bracket"]]
            out.append(dict(target=f"{ln}: precompute, that field / swept dense at equal "
                                   f"FLIP{bound}",
                            want=f"<= {T['precompute_vs_dense_max']:g}x",
                            measured=p["ratio"],
                            reached=bool(at and p["ratio"] is not None
                                         and p["ratio"] <= T["precompute_vs_dense_max"]
                                         and p["bracket"] != "coarser")))
        if ex:
            v = ratio(fl[id(best)], ex["image"][ln]["flip"])
            out.append(dict(target=f"{ln}: best field FLIP / exact-SH FLIP",
                            want=f"<= {T['flip_vs_exact_max']:g}x", measured=v,
                            reached=bool(v <= T["flip_vs_exact_max"])))
    fl = res["render_floor"]["rows"]
    for k, v in fl.items():
        if k.startswith("tucker"):
            out.append(dict(target=f"render: {k} / bare march ({res['render_floor']['size']}"
                                   "^2)", want=f"<= {T['render_vs_bare_max']:g}x",
                            measured=v["x_bare"],
                            reached=bool(v["x_bare"] <= T["render_vs_bare_max"])))
    return out


# --------------------------------------------------------------------------------------


def main(argv=None):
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
    t0 = time.perf_counter()
    over = ["scene.resolution=32", "render.reference_directions=128",
            "visibility.directions=128"] if q else []
    if a.scene in ("wdas", "smoke"):
        path = WDAS if a.scene == "wdas" else SMOKE
        if not path.is_file():
            log(f"--scene {a.scene}: {path} is absent (../shared/data): skipped")
            return 0
        scene = ([] if a.scene == "wdas" else
                 smoke_overrides(SMOKE_VOXELS_QUICK if q else SMOKE_VOXELS))
        if q and a.scene == "wdas":
            scene = ["scene.resolution=48"]
        cfg = load_config(ROOT / "configs" / "wdas_cloud.toml", scene + over[1:])
    else:
        cfg = load_config(ROOT / "configs" / "default.toml", over)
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

    counts = [100, 400] if q else [125, 250, 500, 1000, 2000, 4000]
    mls_counts = [400] if q else [1000, 4000]
    a.slow_models = ()  # every render is timed at the error size (no scaling)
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
    best_place = best_placements(b.rows, list(envs))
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
    res["best_placement"] = best_place
    res["rows"] = b.rows
    res["statements"] = where_it_loses(b.rows, list(envs))
    res["unbracketed"] = equal_errors(b.rows, list(envs))
    res["placement"] = placement_table(b.rows, list(envs))
    res["weight_pairs"] = weight_pairs(b.rows, list(envs))
    write_json(a.out, res)

    res["render_floor"] = render_floor(sc, dict(sorted(keep.items())), envs["sun12"],
                                       a.floor_size)
    res["visibility"] = visibility_throughput(sc, q)
    gl = keep.get(f"local@{nfix}") or keep.get(f"global@{nfix}")
    res["relighting"] = relighting(sc, gl[0], gl[1], envs, b.refs, a)
    res["plots"] = plots(b.rows, a.out.with_suffix(""), list(envs))
    res["targets"] = targets(res) + field_targets(res)
    res["loadavg_end"] = finish_facts(res["machine"])["loadavg_end"]
    res["wall_s"] = time.perf_counter() - t0
    write_json(a.out, res)
    md = markdown(res, a)
    write_text(a.out.with_suffix(".md"), md + "\n")
    print("\n" + md)
    log(f"\nwrote {a.out}, {a.out.with_suffix('.md')} and plots in {res['wall_s'] / 60:.1f} min")


if __name__ == "__main__":
    raise SystemExit(main())
