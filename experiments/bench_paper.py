"""The paper's table: dense SH grid (naive and swept) against fitted fields, side by side.

Run:  python -m experiments.bench_paper [--quick] [--scenes paper,wdas,smoke] [--size N]
Out:  experiments/results/bench_paper.json (atomic), bench_paper.md (the tables) and
      bench_paper_<scene>_fronts.png (the Pareto fronts), and a printed copy of the
      Markdown; ``--quick`` writes bench_paper_quick.* and bench_paper_<scene>_fronts_quick.png
      (git-ignored) instead.

Scenes (each from its config in ``configs/``, built by `shfit.app.run.RunSetup`):

- ``paper``: `configs/paper.toml`, the paper's 204x173x321 sphere-primitive cloud;
- ``wdas``: `configs/wdas_cloud.toml`, the real 1/16 Disney cloud from ``../shared/data``;
- ``smoke``: OpenVDB's smoke plume ``../shared/data/smoke1.vdb`` (half floats, Houdini
  y-up) through the Disney cloud's config (`SMOKE_OVERRIDES`: the file, ``up = "y"``,
  its own extinction scale, resampled to `SMOKE_VOXELS` on its long axis).

A file scene that is absent is skipped, with a message in the JSON and the table.

Methods, all in one run on the same machine, same view, same renderer:

- ``bare_march``: camera rays through the density, no lighting (the render floor);
- ``reference``: direct quadrature of ``∫ L_env V dω`` at every camera sample (truth);
- ``exact_sh``: exact SH transfer at every camera sample (the SH truncation floor);
- ``dense_sweep@R``: the dense SH grid with R nodes along the longest axis (5 up to the
  config's grid and beyond: a ladder coarse enough that every fit is bracketed), built
  by the swept optical-depth volume (`dense_grid_sweep`, our best dense build);
- ``dense_naive@R``: the paper's naive build (`transfer_at` at every node). When the grid
  has more than ``--naive-max-nodes`` nodes it is timed on a random subset of
  ``--naive-sample`` nodes and extrapolated to the grid by the number of density lookups
  (`shfit.transport.visibility.count_lookups`), marked ``extrapolated``; its field, render and
  image are then those of the swept grid of the same nodes (same nodes, same quadrature;
  the two builds agree to discretisation error);
- fitted fields ``global`` (the paper's global polynomial, degree 3), ``local``
  (partition of unity of quadratics) and ``mls`` (moving least squares), named
  ``model@count[/placement][+weights]``:

  - the paper's placement (`PAPER_PLACEMENT`, on and around the isosurface) at every
    count of the ladder (MLS at one count);
  - each placement of `PLACEMENTS` at the probe count (1000), per model; the best by
    FLIP (``placement`` in the JSON) is run at every count too;
  - both placements (the paper's and the best) each with ``[fit] weights = "views"``
    (`WEIGHTS`, `shfit.fields.weights`: sigma_t times the transmittance averaged over 12 views)
    beside the unweighted fit (``weight_pairs``, side by side in the table).

- issue 11's fields at the probe count, each unweighted and ``+views`` (a weighted fit
  also takes ``[fit] channel_weights = "light"``, which changes these fields only):
  ``octree@count/placement`` (`shfit.fields.octree`: the local model's cells refined by the
  held-out weighted residual) and ``tucker_samples@count/placement`` (Tucker fitted
  straight from the samples on a `TUCKER_SAMPLE_GRID`-node grid, rank the last of
  `TUCKER_RANKS`), both at the local model's best placement; ``tucker@<rank>`` at each of
  `TUCKER_RANKS` (`shfit.fields.tucker`: HOSVD and weighted ALS of the SH grid swept at
  `TUCKER_GRID` nodes on the long axis). Tucker fields are stored in float16
  (`TUCKER_DTYPE`), the others in float32.

  Precompute = sample placement + exact SH at the samples + the weights + the fit; for
  ``tucker@<rank>``, the grid's sweep (timed once, counted in each) + the factorisation.

Timing (`_common.timed`): compile time is JAX's own compile events during the first
call (jax.monitoring) and is reported apart; render times are the median of
`_common.REPEATS` compiled calls with their min-max spread (``render_min_s``,
``render_max_s``), every field's renders *interleaved* with the bare march's
(`_common.interleaved`, after all fields are built), so a burst of load on the shared
machine hits all of them. Builds, sampling and fits are timed once (the first call less
its compile time). **One image size per scene** for every render time and every image
error (``timed_size`` = ``error_size`` in each scene of the JSON): each field's image
error is of its first `render_image` call, the very render then timed. The default size
(`SIZES`) is the paper's 256x256 for every scene; the reference and exact-SH renders
shade every sample with hundreds of shadow rays (on the paper's cloud and 2 idle cores:
28 s and 14 s at 64x64, 489 s and 240 s at 256x256; ``render_s_once`` in
results/bench_paper_64.json and bench_paper.json), so ``--size 64`` (or
``scene=int,...``) is the cheaper run. Image error:
`shfit.core.metrics.image_error` against the reference (relative MSE, PSNR, HDR-FLIP of the
image clamped at zero, and the negative fraction and minimum); ``field_rel_rms`` is
against exact SH at density-weighted probe points.

Pareto fronts (``front_plots``, `_common.front_panel`): FLIP against storage,
precompute and render time, every fit by model (hollow: weighted; triangles: the
paper's placement), the dense grids as a line (the dense front), the Pareto front of
all fields and the exact-SH floor.

Quick mode (``--quick``, a smoke run of every code path, not a result): the sphere
cloud alone unless ``--scenes`` names more (each scene costs about as much: its own
compiles), each at a quarter resolution (48-80 voxels on the long axis), 24x24 pixels,
128 directions, dense grids 5 and 20, one sample count (256, the probe count and the
naive subset too, so `transfer_at` compiles for one shape), 2 timed rounds. It is
compile-bound: its wall time is in the JSON (``wall_s``, per scene too) beside the load average.

Ratios. Each row gets ratios to the config's dense grid (``[dense] resolution``): storage
(dense / row), precompute (dense naive / row and dense sweep / row) and render
(dense / row). *At equal image error*, over dense grids from 5 nodes on the long axis up
(so that every fit is bracketed):

- the headline, ``dense_matching_fit[].interp``: for each fitted field, the dense grid
  of exactly its FLIP, interpolated log-log in FLIP between the two grids of the dense
  front (grids by storage, each with a lower FLIP than every smaller grid) that bracket
  it: storage, swept and naive build time and render time, and their ratios to the fit
  (``*_interp``); none when the fit lies outside the front;
- beside it, discrete matches over the configurations run: ``fit_matching_dense`` (for
  each dense grid, the smallest-storage fitted field with FLIP <= the grid's) and
  ``dense_matching_fit`` (for each fit, the smallest grid with FLIP <= the fit's).

A target at equal FLIP is reached only by the interpolated figure (``measured``), the
best discrete ratio is recorded beside it (``discrete``). Issue 7's targets (`TARGETS`,
the paper's ratios) and issue 11's (`FIELD_TARGETS`: at FLIP <= 0.010, storage >= 20x,
precompute <= 1.5x the swept build of equal FLIP, best FLIP <= 1.5x exact SH's, a Tucker
render <= 1.25x the bare march) are each a table per scene.

Resuming: the JSON is written after each scene (``complete`` false until the last); a
run of the same commit (clean) and arguments started again reuses the scenes the
interrupted one finished (``resumed`` in the JSON); ``--fresh`` measures them again.

No timed assertions: the script measures and reports; the targets table states each
ratio and whether it reaches the target.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from shfit.app.config import config_from_dict, config_to_dict, load_config
from shfit.app.run import fit_model
from shfit.core import metrics as metrics
from shfit.core.sh import sphere_rule
from shfit.fields.dense import dense_field, dense_grid_sweep, grid_points
from shfit.fields.tucker import grid_shape
from shfit.render import image as render
from shfit.sampling import density_samples
from shfit.transport.visibility import count_lookups, transfer_at

from ._common import (
    FIELD_TARGETS,
    REPEATS,
    RESULTS,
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
    dense_front_at,
    exact_images,
    finish_facts,
    fmt_bytes,
    fnum,
    front_panel,
    image_error,
    interleaved,
    log,
    machine_facts,
    ratio,
    reference_at,
    results_path,
    save_figure,
    timed,
    write_json,
    write_text,
)

ROOT = RESULTS.parents[1]

#: The paper's figures (Bin Zafar et al. 2006): dense 30 MB -> fitted 28 kB, precompute
#: 47 min -> 55 s, render 4x faster than trilinear lookups in the dense grid.
PAPER = dict(storage_ratio=30e6 / 28e3, precompute_ratio=47 * 60 / 55, render_ratio=4.0)
#: The paper's sample placement (on and around the isosurface), run at every count.
PAPER_PLACEMENT = "isosurface"
#: The other placements measured per model at the probe count; the best of them and the
#: paper's, by FLIP, is run at every count too. Density sampling is the one that beat the
#: paper's placement in bench_sampling and bench_speed_error (the local field's FLIP
#: about halved); the others of `shfit.sampling.STRATEGIES` did not, and each placement
#: costs a fit per model (minutes for the local model on the paper's cloud).
PLACEMENTS = ("density",)
#: The weighted fits run beside the unweighted (`[fit] weights`, `shfit.fields.weights`):
#: sigma_t times the transmittance averaged over 12 views around the volume.
WEIGHTS = ("none", "views")
SCENES = ("paper", "wdas", "smoke")
#: Fitted models (``--models``): the paper's global cubic, the local partition of unity
#: and MLS on the sample-count ladder; the octree, Tucker from samples and Tucker
#: factorised from the swept grid (issue 11's fields) at the probe count, the last at
#: `TUCKER_RANKS` instead of a count.
MODELS = ("global", "local", "mls", "octree", "tucker", "tucker_samples")
LADDER_MODELS = ("global", "local", "mls")
#: OpenVDB's smoke plume (half floats, Houdini y-up), never committed; skipped when absent.
SMOKE = WDAS.parent / "smoke1.vdb"
#: Overrides of `configs/wdas_cloud.toml` that make it the smoke scene: the file, its up
#: axis, resampled to this many voxels on its long axis (222 in the file), and an
#: extinction scale for its density (0..5.7, mean 0.062 against the cloud's 0..1).
SMOKE_OVERRIDES = (f"scene.path={SMOKE}", 'scene.up="y"', "scene.sigma_scale=8.0")
SMOKE_VOXELS, SMOKE_VOXELS_QUICK = 112, 48
#: Image size (pixels square, for every time and every error) per scene, full run and
#: quick: the paper's 256x256 for the full run (the reference and exact-SH images cost
#: minutes each there on 2 idle cores; see the module docstring).
SIZES = dict(paper=256, wdas=256, smoke=256)
SIZE_QUICK = 24


def naive_dense_time(sc: BenchScene, res, sample: int, seed: int = 5,
                     repeats: int = REPEATS):
    """Time of the naive build (`transfer_at` at every node) on ``sample`` random nodes,
    extrapolated to all nodes by the lookup count: ``(seconds, compile_s, detail)``."""
    v = sc.volume
    g = np.asarray(grid_points(v, res)).reshape(-1, 3)
    dirs, _ = sphere_rule(sc.cfg.visibility.directions)
    sub = g[np.random.default_rng(seed).choice(len(g), min(sample, len(g)), replace=False)]
    sub = jnp.asarray(sub, v.density.dtype)
    t = timed(lambda: transfer_at(v, sub, sc.bands, **sc.tkw), repeats)
    run_s = t.median_s
    l_all = count_lookups(v, g, dirs, step=sc.vstep)
    l_sub = count_lookups(v, sub, dirs, step=sc.vstep)
    return run_s * l_all / l_sub, t.compile_s, dict(
        timed_nodes=int(sub.shape[0]), nodes=int(len(g)), lookups=int(l_all),
        timed_lookups=int(l_sub), timed_s=run_s, timed_min_s=t.min_s, timed_max_s=t.max_s,
        node_ratio=len(g) / sub.shape[0], lookup_ratio=l_all / l_sub)


def grid_res(volume, longest: int) -> tuple[int, int, int]:
    shape = np.asarray(volume.shape, float)
    return tuple(max(2, int(round(s * longest / shape.max()))) for s in shape)


# --------------------------------------------------------------------------------------
# One scene


def fit_name(model: str, n, strategy: str | None, weights: str, rank=None) -> str:
    """``model@n``, with ``/strategy`` unless the paper's placement (or none: Tucker from
    the grid) and ``+weights`` unless unweighted; Tucker from the grid is
    ``tucker@<rank>`` (``tucker@8x8x8x6``)."""
    head = "x".join(map(str, rank)) if model == "tucker" else n
    return (f"{model}@{head}" + ("" if strategy in (None, PAPER_PLACEMENT) else f"/{strategy}")
            + ("" if weights == "none" else f"+{weights}"))


def bench_scene(sc: BenchScene, a) -> dict:
    t_scene = time.perf_counter()
    v = sc.volume
    log(f"\n== {sc.name}: shape {v.shape}, occupied {v.occupied_fraction():.3f}, "
        f"{a.size}^2 for every time and error")
    rows: dict[str, dict] = {}
    err_img: dict[str, np.ndarray] = {}

    probes = density_samples(v, a.probes, seed=1)
    probe_t = transfer_at(v, probes, sc.bands, **sc.tkw)

    def ferr(field):
        return float(metrics.field_rel_rms(field.eval(probes), probe_t))

    # Every render is timed at the end, interleaved with the bare march (renders[name]);
    # its first call (the compile) is made as each field is built, and its image is the
    # one scored: the error is of the very image that is timed.
    renders: dict[str, object] = {}
    render_compile: dict[str, float] = {}

    def image_of(name, field):
        t = timed(lambda: render.render_image(v, field, sc.light_sh, sc.cam,
                                              background=sc.env, **sc.rkw), repeats=0)
        renders[name] = field
        render_compile[name] = t.compile_s
        err_img[name] = np.asarray(t.result)

    rows["bare_march"] = dict(kind="floor", storage_bytes=None, precompute_s=None)

    t = reference_at(sc)
    r, c = t.median_s, t.compile_s
    err_img["reference"] = np.asarray(t.result)
    density_bytes = int(v.density.size * v.density.dtype.itemsize)
    rows["reference"] = dict(kind="reference", storage_bytes=density_bytes, precompute_s=0.0,
                             render_s_once=r, compile_s=c, field_rel_rms=None)
    log(f"reference at {a.size}^2: {r:.1f} s (compile {c:.1f})")

    t = exact_images(sc)
    ti, r, c = t.result, t.median_s, t.compile_s
    del t
    err_img["exact_sh"] = np.asarray(render.relight(ti, sc.light_sh, background=sc.env))
    rows["exact_sh"] = dict(kind="exact_sh", storage_bytes=density_bytes, precompute_s=0.0,
                            render_s_once=r, compile_s=c, field_rel_rms=0.0,
                            samples=ti.samples)
    log(f"exact_sh at {a.size}^2: {r:.1f} s (compile {c:.1f})")

    # Dense grids.
    for R in a.dense:
        res = grid_res(v, R)
        t = timed(lambda res=res: dense_field(v, res, sc.bands, method="sweep", **sc.tkw),
                  repeats=0)
        field, pre, pre_c = t.result, t.median_s, t.compile_s
        name = f"dense_sweep@{R}"
        image_of(name, field)
        rows[name] = dict(kind="dense", build="sweep", longest=R, resolution=list(res),
                          storage_bytes=int(field.storage_bytes), precompute_s=pre,
                          precompute_compile_s=pre_c, field_rel_rms=ferr(field),
                          extrapolated=False)
        log(f"{name} {res}: build {pre:.2f} s (compile {pre_c:.1f}), "
            f"field {rows[name]['field_rel_rms']:.4f}")
        nname = f"dense_naive@{R}"
        nodes = int(np.prod(res))
        if nodes <= a.naive_max_nodes:
            t = timed(lambda res=res: dense_field(v, res, sc.bands, method="naive",
                                                  **sc.tkw), repeats=0)
            nf, npre, npre_c = t.result, t.median_s, t.compile_s
            image_of(nname, nf)
            diff = float(metrics.field_rel_rms(nf.eval(probes), field.eval(probes)))
            rows[nname] = dict(kind="dense", build="naive", longest=R, resolution=list(res),
                               storage_bytes=int(nf.storage_bytes), precompute_s=npre,
                               precompute_compile_s=npre_c, field_rel_rms=ferr(nf),
                               extrapolated=False, naive_vs_sweep_rel_rms=diff)
        else:
            npre, npre_c, detail = naive_dense_time(sc, res, a.naive_sample,
                                                    repeats=a.repeats)
            err_img[nname] = err_img[name]
            rows[nname] = dict(kind="dense", build="naive", longest=R, resolution=list(res),
                               storage_bytes=int(field.storage_bytes), precompute_s=npre,
                               precompute_compile_s=npre_c, render_of=name,
                               field_rel_rms=rows[name]["field_rel_rms"], extrapolated=True,
                               extrapolation=detail,
                               note="precompute timed on a node subset, extrapolated by "
                                    "lookups; field, render and image are the swept grid's")
        log(f"{nname}: build {npre:.1f} s"
            + (" (extrapolated)" if rows[nname]["extrapolated"] else ""))

    # Fitted fields: the paper's placement (isosurface) at every count, each model; the
    # placements of `a.placements` at the probe count; the best placement per model at
    # every count; each of those unweighted and with `a.weights` (the pairs).
    samples: dict[tuple[str, int], tuple] = {}

    def sample_set(strategy, n):
        if (strategy, n) not in samples:
            def run(n=n, strategy=strategy):
                pts = sc.samples(n, strategy=strategy)
                pts = getattr(pts, "points", pts)  # adaptive placement returns a result
                return pts, transfer_at(v, pts, sc.bands, **sc.tkw)

            t = timed(run, repeats=0)
            samples[strategy, n] = (*t.result, t.median_s, t.compile_s)
        return samples[strategy, n]

    tucker_grid: dict = {}

    def swept_grid():
        """The SH grid Tucker factorises (`a.tucker_grid` nodes on the long axis), swept
        once and timed: ``(grid, seconds, compile_s)``, counted in each Tucker field's
        precompute."""
        if not tucker_grid:
            res = grid_shape(v.bbox_min, v.bbox_max, a.tucker_grid)
            t = timed(lambda: dense_grid_sweep(v, res, sc.bands, **sc.tkw), repeats=0)
            tucker_grid.update(grid=t.result, s=t.median_s, c=t.compile_s, res=list(res))
            log(f"tucker grid {res}: swept in {t.median_s:.2f} s (compile {t.compile_s:.1f})")
        return tucker_grid["grid"], tucker_grid["s"], tucker_grid["c"]

    def fitted(model, n, strategy, weights, rank=None):
        """Fit, render (its first call: the image scored) and record one field. A
        weighted fit (``weights`` not ``"none"``) takes the light's channel weights too
        (``[fit] channel_weights = "light"``: it changes the octree's refinement and the
        Tucker fields only; the per-channel fits of the others do not depend on it)."""
        name = fit_name(model, n, strategy, weights, rank)
        if name in rows:
            return name
        fitc = dict(weights=weights,
                    channel_weights="uniform" if weights == "none" else "light")
        if model in ("tucker", "tucker_samples"):
            fitc.update(rank=list(rank), storage_dtype=TUCKER_DTYPE,
                        grid_resolution=a.tucker_grid if model == "tucker"
                        else a.tucker_sample_grid)
        cfg = _with_fit(sc.cfg, **fitc)
        if model == "tucker":  # from the swept grid: no samples
            grid, s_s, s_c = swept_grid()
            pts = vals = None
        else:
            grid = None
            pts, vals, s_s, s_c = sample_set(strategy, n)
        t = timed(lambda: fit_model(model, cfg, pts, vals, v, camera=sc.cam,
                                    light_sh=sc.light_sh, grid=grid), repeats=0)
        field, f_s, f_c = t.result, t.median_s, t.compile_s
        image_of(name, field)
        cond = getattr(field, "cond", None)
        rows[name] = dict(kind="fitted", model=model,
                          samples=None if model == "tucker" else int(n), strategy=strategy,
                          weights=weights, twin=fit_name(model, n, strategy, "none", rank),
                          degree={"global": cfg.fit.degree, "local": cfg.fit.local_degree,
                                  "octree": cfg.fit.local_degree,
                                  "mls": cfg.fit.mls_degree}.get(model),
                          rank=None if rank is None else list(rank),
                          grid_nodes=cfg.fit.grid_resolution if rank is not None else None,
                          storage_dtype=cfg.fit.storage_dtype,
                          storage_bytes=int(field.storage_bytes),
                          precompute_s=s_s + f_s, fit_s=f_s,
                          **({"grid_s": s_s, "grid": tucker_grid["res"]} if model == "tucker"
                             else {"sampling_s": s_s}),
                          precompute_compile_s=s_c + f_c, field_rel_rms=ferr(field),
                          cond=None if cond is None else float(np.max(np.asarray(cond))))
        if hasattr(field, "n_cells"):  # the octree's leaves
            rows[name]["cells"] = int(field.n_cells)
        # FLIP now (for the best placement); the row's full image error comes at the end.
        rows[name]["image"] = image_error(err_img[name], err_img["reference"])
        log(f"{name}: {fmt_bytes(field.storage_bytes)}, precompute {s_s + f_s:.2f} s, "
            f"field {rows[name]['field_rel_rms']:.4f}, FLIP {_flip(rows[name]):.4f}")
        return name

    def counts_of(model):
        return a.mls_counts if model == "mls" else a.counts

    ladder = [m for m in a.models if m in LADDER_MODELS]
    for model in ladder:
        for n in counts_of(model):
            fitted(model, n, PAPER_PLACEMENT, "none")
    placement = {}
    for model in ladder:
        n = a.placement_count if a.placement_count in counts_of(model) else \
            counts_of(model)[0]
        cand = {PAPER_PLACEMENT: fit_name(model, n, PAPER_PLACEMENT, "none")}
        for strategy in a.placements:
            cand[strategy] = fitted(model, n, strategy, "none")
        best = min(cand, key=lambda k: _flip(rows[cand[k]]))
        placement[model] = dict(count=n, flip={k: _flip(rows[c]) for k, c in cand.items()},
                                best=best)
        log(f"{model}: best placement at {n} samples: {best} ("
            + ", ".join(f"{k} {f:.4f}" for k, f in placement[model]["flip"].items()) + ")")
        for m in counts_of(model):
            fitted(model, m, best, "none")
    for model in ladder:
        for strategy in dict.fromkeys((PAPER_PLACEMENT, placement[model]["best"])):
            for n in counts_of(model):
                if n in a.weight_counts:
                    for w in a.weights:
                        fitted(model, n, strategy, w)
    # Issue 11's fields at the probe count, each unweighted and with each of `a.weights`:
    # the octree (the local model's cells refined by the held-out weighted residual) and
    # Tucker fitted straight from the samples, both at the local model's best placement;
    # Tucker factorised from the swept grid (`swept_grid`, its sweep in the precompute)
    # at each of `a.tucker_ranks`, stored in float16 as the Tucker samples' field.
    local_best = placement.get("local", {}).get("best", PLACEMENTS[0])
    for w in a.weights:
        if "octree" in a.models:
            fitted("octree", a.placement_count, local_best, w)
        if "tucker_samples" in a.models:
            fitted("tucker_samples", a.placement_count, local_best, w,
                   rank=a.tucker_ranks[-1])
        if "tucker" in a.models:
            for rank in a.tucker_ranks:
                fitted("tucker", None, None, w, rank=rank)

    # Renders: every field and the bare march, their repeats interleaved (a burst of
    # load on the shared machine hits all of them), at the size the errors are measured.
    fns = {"bare_march": lambda: render.bare_march(v, sc.cam, **sc.rkw)}
    for name, field in renders.items():
        fns[name] = (lambda f=field: render.render_image(v, f, sc.light_sh, sc.cam,
                                                         background=sc.env, **sc.rkw))
    log(f"timing {len(fns)} renders interleaved ({a.repeats} rounds)...")
    times = interleaved(fns, a.repeats)
    for name, t in times.items():
        rows[name].update(t.record("render_s"))
        if name in render_compile:  # compiled when the field was built
            rows[name]["compile_s"] = render_compile[name]
    for r in rows.values():
        if r.get("render_of"):
            r.update({k: rows[r["render_of"]][k] for k in
                      ("render_s", "render_min_s", "render_max_s", "repeats")})
    log("renders: " + ", ".join(f"{k} {t.median_s:.3f} s" for k, t in times.items()))

    ref = err_img["reference"]
    for name, img in err_img.items():
        if name != "reference" and "image" not in rows[name]:
            rows[name]["image"] = image_error(img, ref)
    base = a.dense_baseline if a.dense_baseline in a.dense else a.dense[-1]
    add_ratios(rows, base)
    eq = equal_flip_matches(rows)
    return dict(scene=sc.facts(), dense_baseline=base, rows=rows,
                timed_size=a.size, error_size=a.size, equal_error=eq,
                placement=placement, weight_pairs=weight_pairs(rows, eq),
                targets=targets(rows, eq), field_targets=field_targets(rows, eq),
                tucker_grid=tucker_grid.get("res"),
                wall_s=time.perf_counter() - t_scene)


# --------------------------------------------------------------------------------------
# Ratios, equal error, targets


def add_ratios(rows, base_R):
    d_s, d_n = rows[f"dense_sweep@{base_R}"], rows[f"dense_naive@{base_R}"]
    bare = rows["bare_march"]["render_s"]
    for r in rows.values():
        r["storage_ratio"] = ratio(d_s["storage_bytes"], r.get("storage_bytes"))
        r["precompute_ratio_naive"] = ratio(d_n["precompute_s"], r.get("precompute_s"))
        r["precompute_ratio_sweep"] = ratio(d_s["precompute_s"], r.get("precompute_s"))
        r["render_ratio"] = ratio(d_s.get("render_s"), r.get("render_s"))
        r["render_vs_bare"] = ratio(r.get("render_s"), bare)


def _flip(r):
    return r.get("image", {}).get("flip")


def equal_flip_matches(rows) -> dict:
    """The equal-FLIP matches of one scene's rows: discrete (``fit_matching_dense``,
    ``dense_matching_fit``: over the configurations run) and, the headline, each fit on
    the dense front (`dense_front_at`, ``interp``); the JSON's ``equal_error``."""
    fits = {k: r for k, r in rows.items() if r["kind"] == "fitted" and _flip(r) is not None}
    sweeps = {k: r for k, r in rows.items() if r["kind"] == "dense" and r["build"] == "sweep"}
    out = dict(definition="FLIP at the error size against the reference; "
                          "fit_matching_dense: smallest-storage fitted field with FLIP <= "
                          "the grid's; dense_matching_fit: smallest dense grid with FLIP <= "
                          "the fit's (discrete: over the configurations run); interp: the "
                          "dense front (grids by storage, each with a lower FLIP than every "
                          "smaller one) interpolated log-log in FLIP to the fit's FLIP, "
                          "the headline",
               fit_matching_dense=[], dense_matching_fit=[])
    best_fit = min(fits, key=lambda k: _flip(fits[k])) if fits else None
    for dk, d in sorted(sweeps.items(), key=lambda kv: kv[1]["longest"]):
        naive = rows[f"dense_naive@{d['longest']}"]
        ok = [k for k, f in fits.items() if _flip(f) <= _flip(d)]
        e = dict(dense=dk, dense_flip=_flip(d), dense_storage_bytes=d["storage_bytes"])
        if ok:
            k = min(ok, key=lambda k: (fits[k]["storage_bytes"], fits[k]["precompute_s"]))
            f = fits[k]
            kp = min(ok, key=lambda k: fits[k]["precompute_s"])
            e.update(fit=k, fit_flip=_flip(f), fit_storage_bytes=f["storage_bytes"],
                     storage_ratio=ratio(d["storage_bytes"], f["storage_bytes"]),
                     fastest_fit=kp,
                     precompute_ratio_naive=ratio(naive["precompute_s"],
                                                  fits[kp]["precompute_s"]),
                     precompute_ratio_sweep=ratio(d["precompute_s"], fits[kp]["precompute_s"]),
                     naive_extrapolated=naive["extrapolated"],
                     render_ratio=ratio(d["render_s"], f["render_s"]))
        else:
            e.update(fit=None, best_fit=best_fit,
                     best_fit_flip=_flip(fits[best_fit]) if best_fit else None)
        out["fit_matching_dense"].append(e)
    for fk, f in fits.items():
        ok = [k for k, d in sweeps.items() if _flip(d) <= _flip(f)]
        e = dict(fit=fk, fit_flip=_flip(f))
        if ok:
            k = min(ok, key=lambda k: sweeps[k]["storage_bytes"])
            d = sweeps[k]
            naive = rows[f"dense_naive@{d['longest']}"]
            e.update(dense=k, dense_flip=_flip(d),
                     storage_ratio=ratio(d["storage_bytes"], f["storage_bytes"]),
                     precompute_ratio_naive=ratio(naive["precompute_s"], f["precompute_s"]),
                     precompute_ratio_sweep=ratio(d["precompute_s"], f["precompute_s"]),
                     naive_extrapolated=naive["extrapolated"],
                     render_ratio=ratio(d["render_s"], f["render_s"]))
        else:
            e.update(dense=None, note="no dense grid run reaches this FLIP")
        e["interp"] = dense_front_at(rows, sweeps, _flip(f))
        if e["interp"].get("storage_bytes") is not None:
            ip = e["interp"]
            e.update(storage_ratio_interp=ratio(ip["storage_bytes"], f["storage_bytes"]),
                     precompute_ratio_naive_interp=ratio(ip["naive_s"], f["precompute_s"]),
                     precompute_ratio_sweep_interp=ratio(ip["sweep_s"], f["precompute_s"]),
                     render_ratio_interp=ratio(ip["render_s"], f.get("render_s")))
        out["dense_matching_fit"].append(e)
    return out


def weight_pairs(rows, eq) -> list[dict]:
    """Each weighted fit beside its unweighted twin (same model, count, placement): FLIP,
    field rel RMS, precompute and the interpolated equal-FLIP storage ratio of both."""
    interp = {e["fit"]: e.get("storage_ratio_interp") for e in eq["dense_matching_fit"]}
    out = []
    for k, r in rows.items():
        if r["kind"] != "fitted" or r.get("weights", "none") == "none":
            continue
        twin = r["twin"]
        u = rows.get(twin)
        if u is None:
            continue
        out.append(dict(model=r["model"], samples=r["samples"], strategy=r["strategy"],
                        weights=r["weights"], unweighted=twin, weighted=k,
                        flip=[_flip(u), _flip(r)],
                        field_rel_rms=[u.get("field_rel_rms"), r.get("field_rel_rms")],
                        precompute_s=[u.get("precompute_s"), r.get("precompute_s")],
                        storage_ratio_interp=[interp.get(twin), interp.get(k)],
                        flip_ratio=ratio(_flip(r), _flip(u))))
    return out


def front_plots(res: dict, path: Path) -> list[str]:
    """``path`` (a PNG): FLIP against storage, precompute and render time
    (`_common.front_panel`: each fit by model, hollow when weighted, a triangle at the
    paper's placement; the dense front through its grids; the Pareto front of all
    fields; the exact-SH floor)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # slow to import: plots only

    rows = res["rows"]
    pts = []
    for k, r in rows.items():
        if r["kind"] == "dense" and r.get("build") == "sweep":
            pts.append(dict(r, model="dense", name=k))
        elif r["kind"] == "fitted":
            pts.append(dict(r, name=k, paper_placement=r["strategy"] == PAPER_PLACEMENT))
    s = res["scene"]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6))
    for ax, (key, label) in zip(axes, (("storage_bytes", "storage (bytes)"),
                                       ("precompute_s", "precompute s (after compile)"),
                                       ("render_s", "render s (median, after compile)")),
                                strict=True):
        front_panel(ax, pts, key, floor=_flip(rows["exact_sh"]),
                    floor_label=f"exact SH ({s['bands']} bands)")
        ax.set_xlabel(label)
        ax.set_title(f"{s['name']}: FLIP against {label.split(' ')[0]}")
    axes[0].set_ylabel(f"FLIP vs reference ({res['error_size']}x{res['error_size']})")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), fontsize=7,
               frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    path = save_figure(fig, path, dpi=90)
    return [path.name]


def targets(rows, eq) -> list[dict]:
    """Each issue-7 target as a measured ratio (and whether it is reached)."""
    out = []
    exact_flip = _flip(rows["exact_sh"])
    fits = {k: r for k, r in rows.items() if r["kind"] == "fitted"}
    # Storage / precompute at equal error: the best over the definitions and grids.
    both = [e for e in eq["fit_matching_dense"] if e.get("fit")] + \
        [e for e in eq["dense_matching_fit"] if e.get("dense")]

    def best(key):
        vals = [(e[key], e) for e in both if e.get(key) is not None]
        return max(vals, key=lambda t: t[0]) if vals else (None, None)

    # The headline is the dense front interpolated to each fit's FLIP (the best fit for
    # the ratio); the best discrete match, over both definitions, goes beside it. A
    # target is reached only by the interpolated figure.
    for key, tkey, short, what in (
            ("storage_ratio", "storage_ratio", "storage",
             "storage: dense / fitted at equal FLIP"),
            ("precompute_ratio_naive", "precompute_vs_naive", "precompute_naive",
             "precompute: naive dense / fitted at equal FLIP"),
            ("precompute_ratio_sweep", "precompute_vs_sweep", "precompute_sweep",
             "precompute: swept (best) dense / fitted at equal FLIP")):
        v, e = best(key + "_interp")
        dv, de = best(key)
        out.append(dict(key=short, target=what + " (dense front interpolated log-log)",
                        want=f">= {TARGETS[tkey]:g}x", measured=v,
                        reached=None if v is None else bool(v >= TARGETS[tkey]),
                        pair=None if e is None else
                        f"{e['fit']} vs {' / '.join(e['interp']['between'])}",
                        discrete=dv, discrete_pair=None if de is None else
                        f"{de.get('fit')} vs {de.get('dense')}"))
    # Render: fastest fitted vs the baseline dense grid; vs bare march.
    if fits:
        k = min(fits, key=lambda k: fits[k]["render_s"])
        out.append(dict(key="render_dense",
                        target="render: dense trilinear / fitted (baseline grid)",
                        want=f">= {TARGETS['render_vs_dense']:g}x",
                        measured=fits[k]["render_ratio"], pair=k,
                        reached=bool(fits[k]["render_ratio"] >= TARGETS["render_vs_dense"])))
        out.append(dict(key="render_bare", target="render: fitted / bare march", pair=k,
                        want=f"<= {TARGETS['render_vs_bare_max']:g}x",
                        measured=fits[k]["render_vs_bare"],
                        reached=bool(fits[k]["render_vs_bare"]
                                     <= TARGETS["render_vs_bare_max"])))
        kf = min(fits, key=lambda k: _flip(fits[k]))
        v = ratio(_flip(fits[kf]), exact_flip)
        out.append(dict(key="flip_exact",
                        target="image error: best fitted FLIP / exact-SH FLIP", pair=kf,
                        want=f"<= {TARGETS['flip_vs_exact_max']:g}x", measured=v,
                        reached=None if v is None else bool(v <= TARGETS["flip_vs_exact_max"])))
    return out


def field_targets(rows, eq) -> list[dict]:
    """Issue 11's targets (`FIELD_TARGETS`) from this scene's rows: a field at FLIP <=
    ``flip_at``; the largest storage ratio at equal FLIP (the dense front interpolated)
    among the fields at that FLIP (among all the front brackets when none is), a field
    finer than the finest grid counting with the finest grid's storage (a lower bound);
    that field's precompute against the swept dense build of equal FLIP; the best FLIP
    against exact SH's; the fastest Tucker render against the bare march."""
    T = FIELD_TARGETS
    fits = {k: r for k, r in rows.items() if r["kind"] == "fitted" and _flip(r) is not None}
    if not fits:
        return []
    out = []
    best = min(fits, key=lambda k: _flip(fits[k]))
    ok = [k for k in fits if _flip(fits[k]) <= T["flip_at"]]
    out.append(dict(key="flip_at", target=f"best field FLIP ({len(ok)} fields at <= "
                                          f"{T['flip_at']:g})",
                    want=f"<= {T['flip_at']:g}", measured=_flip(fits[best]), pair=best,
                    reached=bool(ok)))
    cand = []
    for e in eq["dense_matching_fit"]:  # every fit with a FLIP, its dense front beside it
        ip = e["interp"]
        if ip.get("bracketed"):
            cand.append((e["fit"], ip["storage_bytes"], ip["sweep_s"], False))
        elif ip.get("side") == "below":  # finer than every grid: a lower bound
            g = rows[ip["front"][-1]]
            cand.append((e["fit"], g["storage_bytes"], g["precompute_s"], True))
    pool = [c for c in cand if _flip(fits[c[0]]) <= T["flip_at"]] or \
        [c for c in cand if not c[3]]
    if pool:
        k, d_bytes, d_s, lower = max(pool, key=lambda c: c[1] / fits[c[0]]["storage_bytes"])
        f = fits[k]
        at = _flip(f) <= T["flip_at"]
        v = ratio(d_bytes, f["storage_bytes"])
        note = ("" if at else f"; none at <= {T['flip_at']:g}") + (
            "; finer than every grid: a lower bound" if lower else "")
        out.append(dict(key="storage", target=f"storage: dense at equal FLIP / field (FLIP "
                                               f"{_flip(f):.4f}{note})",
                        want=f">= {T['storage_ratio']:g}x", measured=v, pair=k,
                        reached=bool(at and v >= T["storage_ratio"])))
        pv = ratio(f["precompute_s"], d_s)
        out.append(dict(key="precompute", target="precompute: that field / swept dense at "
                                                 "equal FLIP" + (" (an upper bound)"
                                                                 if lower else ""),
                        want=f"<= {T['precompute_vs_dense_max']:g}x", measured=pv, pair=k,
                        reached=bool(at and pv is not None
                                     and pv <= T["precompute_vs_dense_max"])))
    v = ratio(_flip(fits[best]), _flip(rows["exact_sh"]))
    out.append(dict(key="flip_exact", target="best field FLIP / exact-SH FLIP", pair=best,
                    want=f"<= {T['flip_vs_exact_max']:g}x", measured=v,
                    reached=None if v is None else bool(v <= T["flip_vs_exact_max"])))
    tk = [k for k, r in fits.items() if r["model"] == "tucker" and r.get("render_vs_bare")]
    if tk:
        k = min(tk, key=lambda k: fits[k]["render_vs_bare"])
        out.append(dict(key="render_bare", target="render: fastest Tucker field / bare march",
                        pair=k, want=f"<= {T['render_vs_bare_max']:g}x",
                        measured=fits[k]["render_vs_bare"],
                        reached=bool(fits[k]["render_vs_bare"] <= T["render_vs_bare_max"])))
    return out


# --------------------------------------------------------------------------------------
# Markdown


def scene_markdown(res: dict, a) -> str:
    s = res["scene"]
    rows = res["rows"]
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
    eq = res["equal_error"]
    L += ["", "**At equal image error** (" + eq["definition"] + "):", "",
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
    L += ["", "**Targets** (measured in this run; at equal FLIP the interpolated figure is "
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
    return "\n".join(L)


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


def _sizes(text: str | None, quick: bool) -> dict[str, int]:
    """``--size``: one int for every scene, or ``scene=int,...`` over `SIZES`."""
    out = {k: SIZE_QUICK for k in SCENES} if quick else dict(SIZES)
    if not text:
        return out
    try:
        if "=" not in text:
            return {k: int(text) for k in SCENES}
        for item in text.split(","):
            k, n = item.split("=")
            if k.strip() not in SCENES:
                raise ValueError(k)
            out[k.strip()] = int(n)
    except ValueError:
        raise SystemExit(f"bench_paper: --size {text!r}: expected an int or scene=int,... "
                         f"over {', '.join(SCENES)}") from None
    return out


def scene_config(key: str, q: bool):
    """The config of scene ``key`` (full run, or ``q`` quick), or a reason it is skipped."""
    rq = ["render.reference_directions=128", "visibility.directions=128"] if q else []
    if key == "paper":
        cfg = load_config(ROOT / "configs" / "paper.toml", rq)
        return _with_resolution(cfg, [51, 43, 80]) if q else cfg  # quick: a quarter
    path = WDAS if key == "wdas" else SMOKE
    if not path.is_file():
        return f"{path} absent (../shared/data)"
    over = list(rq)
    if key == "wdas":
        over += ["scene.resolution=48"] if q else []
    else:
        over += [*SMOKE_OVERRIDES,
                 f"scene.resolution={SMOKE_VOXELS_QUICK if q else SMOKE_VOXELS}"]
    return load_config(ROOT / "configs" / "wdas_cloud.toml", over)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    p.add_argument("--scenes", default=None,
                   help=f"comma list of {', '.join(SCENES)} (default all; paper with "
                        "--quick)")
    p.add_argument("--size", default=None,
                   help="image size of every render time and every image error: an int, "
                        "or scene=int,... (default " + ", ".join(
                            f"{k} {n}" for k, n in SIZES.items()) + f"; {SIZE_QUICK} quick)")
    p.add_argument("--naive-max-nodes", type=int, default=None,
                   help="build the naive grid in full up to this many nodes, else "
                        "extrapolate (4000; 0 quick: every naive build extrapolated)")
    p.add_argument("--naive-sample", type=int,
                   help="nodes the naive build is timed on when extrapolated (2048; 256 quick)")
    p.add_argument("--models", default=",".join(MODELS),
                   help=f"fitted models, a comma list of {', '.join(MODELS)} (default all)")
    p.add_argument("--dense", default=None,
                   help="dense grids' nodes on the long axis, a comma list (default "
                        "5,8,12,20,40 and the config's grid; 5,20 quick)")
    p.add_argument("--out", type=Path, default=None,
                   help="results JSON (default results/bench_paper.json;"
                        " bench_paper_quick.json with --quick)")
    p.add_argument("--fresh", action="store_true",
                   help="measure every scene again (default: an interrupted run of the "
                        "same commit and arguments resumes after its last finished scene)")
    a = p.parse_args(argv)
    q = a.quick
    a.out = a.out or results_path("bench_paper", q)
    sizes = _sizes(a.size, q)
    a.repeats = 2 if q else REPEATS
    # Quick: one count for samples, probes and the naive subset, so that transfer_at
    # compiles once for all of them (a shared shape); the fits of a model share theirs.
    a.probes = 256 if q else 2000
    a.naive_sample = a.naive_sample or (256 if q else 2048)
    a.naive_max_nodes = (0 if q else 4000) if a.naive_max_nodes is None else \
        a.naive_max_nodes
    a.models = [m.strip() for m in a.models.split(",") if m.strip()]
    if not a.models or any(m not in MODELS for m in a.models):
        p.error(f"--models: {a.models!r}; expected a comma list of {', '.join(MODELS)}")
    a.tucker_ranks = TUCKER_RANKS_QUICK if q else TUCKER_RANKS
    a.tucker_grid = TUCKER_GRID_QUICK if q else TUCKER_GRID
    a.tucker_sample_grid = TUCKER_SAMPLE_GRID_QUICK if q else TUCKER_SAMPLE_GRID
    a.counts = [256] if q else [250, 1000, 4000]
    a.mls_counts = [256] if q else [1000]
    a.placement_count = a.counts[0] if q else 1000
    a.placements = list(PLACEMENTS)
    a.weight_counts = [256] if q else [1000]  # the weighted pairs: at this count
    a.weights = list(WEIGHTS)
    ladder = [5, 20] if q else [5, 8, 12, 20, 40]  # and each config's grid
    own_ladder = bool(a.dense)
    if own_ladder:
        try:
            ladder = sorted({int(x) for x in a.dense.split(",")})
        except ValueError:
            p.error(f"--dense {a.dense!r}: expected a comma list of ints")
    t0 = time.perf_counter()
    a.scenes = a.scenes or ("paper" if q else ",".join(SCENES))
    keys = [k.strip() for k in a.scenes.split(",") if k.strip()]
    for key in keys:
        if key not in SCENES:
            p.error(f"--scenes: unknown scene {key!r}; expected one of {', '.join(SCENES)}")
    args = dict(models=a.models, ladder=ladder, own_ladder=own_ladder,
                naive_max_nodes=a.naive_max_nodes, naive_sample=a.naive_sample)
    result = dict(machine=machine_facts(), quick=q, sizes=sizes, paper=PAPER,
                  targets=TARGETS, field_targets=FIELD_TARGETS, args=args, scenes={},
                  complete=False,
                  note="one image size per scene for its every time and every error "
                       "(timed_size = error_size in each scene)")
    done = {} if a.fresh else {k: r for k, r in resumable(a.out, result).items()
                               if k in keys and r.get("timed_size") == sizes[k]}
    if done:
        log(f"resuming {a.out}: {', '.join(done)} measured by the interrupted run "
            f"(started {done[next(iter(done))].get('started', '?')}); --fresh to redo them")
        result["resumed"] = {k: r.get("started") for k, r in done.items()}
    for key in keys:
        if key in done:
            result["scenes"][key] = done[key]
            continue
        cfg = scene_config(key, q)
        if isinstance(cfg, str):
            result["scenes"][key] = dict(skipped=cfg)
            log(f"\n{key} skipped: {cfg}")
            continue
        a.size = sizes[key]
        a.dense_baseline = 20 if q else cfg.dense.resolution
        if own_ladder and a.dense_baseline not in ladder:  # --dense: that ladder only
            a.dense_baseline = max(ladder)
        a.dense = sorted({*ladder, a.dense_baseline})
        sc = BenchScene(cfg, a.size, a.size)
        started = time.strftime("%Y-%m-%dT%H:%M:%S")
        res = bench_scene(sc, a)
        res["started"] = started
        stem = a.out.stem.removesuffix("_quick")  # bench_paper_<scene>_fronts[_quick].png
        res["plots"] = front_plots(res, a.out.with_name(
            f"{stem}_{key}_fronts{'_quick' if q else ''}.png"))
        result["scenes"][key] = res
        result["loadavg_end"] = finish_facts(result["machine"])["loadavg_end"]
        result["wall_s"] = time.perf_counter() - t0
        write_json(a.out, result)  # after each scene, so a partial run leaves a record
    result["loadavg_end"] = finish_facts(result["machine"])["loadavg_end"]
    result["wall_s"] = time.perf_counter() - t0 + sum(
        result["scenes"][k].get("wall_s", 0.0) for k in done)
    result["complete"] = True
    write_json(a.out, result)
    md = markdown(result, a)
    write_text(a.out.with_suffix(".md"), md + "\n")
    print("\n" + md)
    log(f"\nwrote {a.out} and {a.out.with_suffix('.md')} in {result['wall_s'] / 60:.1f} min")


def resumable(out: Path, result: dict) -> dict:
    """The finished scenes of an interrupted run (``complete`` false) at ``out`` that
    measured the same commit, clean, with the same arguments as ``result`` (models,
    dense ladder, naive build; the caller keeps those of its scenes at its sizes), or
    nothing."""
    try:
        prev = json.loads(out.read_text())
    except (OSError, ValueError):
        return {}
    m, pm = result["machine"], prev.get("machine") or {}
    if (prev.get("complete", True) or not m["git"] or m["dirty"] or pm.get("dirty")
            or pm.get("git") != m["git"] or prev.get("quick") != result["quick"]
            or prev.get("args") != result["args"]):
        return {}
    return {k: r for k, r in (prev.get("scenes") or {}).items() if "rows" in r}


def _with_fit(cfg, **fit):
    """``cfg`` with ``[fit]`` keys replaced (validated again)."""
    if all(getattr(cfg.fit, k) == v for k, v in fit.items()):
        return cfg
    d = config_to_dict(cfg)
    d.pop("ablate", None)
    d["fit"].update(fit)
    return config_from_dict(d, source=cfg.source, base_dir=cfg.base_dir)


def _with_resolution(cfg, res):
    d = config_to_dict(cfg)
    d.pop("ablate", None)
    d["scene"]["resolution"] = list(res)
    return config_from_dict(d, source=cfg.source, base_dir=cfg.base_dir)


if __name__ == "__main__":
    main()
