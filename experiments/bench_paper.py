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
(dense / row). *At equal image error* (`_fronts.storage_front_matches`: the storage-front
rule; the targets in `experiments._targets`), over dense grids from 5 nodes on the long axis up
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

import numpy as np

from shfit.app.config import load_config
from shfit.app.models import field_degree
from shfit.core import metrics as metrics
from shfit.fields.dense import dense_field
from shfit.render import image as render
from shfit.sampling import density_samples
from shfit.transport.visibility import transfer_at

from ._fits import FitInputs, fit_config, fit_timed, grid_res, naive_dense_time, with_sections
from ._fronts import FIELD_TARGETS, TARGETS, _flip, storage_front_matches
from ._harness import (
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
)
from ._machine import finish_facts, machine_facts
from ._paper_md import PAPER, markdown
from ._plots import front_panel
from ._results import (
    RESULTS,
    WDAS,
    fmt_bytes,
    log,
    ratio,
    results_path,
    save_figure,
    write_json,
    write_text,
)
from ._targets import paper_field_targets, paper_targets, paper_weight_pairs
from ._timing import REPEATS, interleaved, timed

ROOT = RESULTS.parents[1]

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


# --------------------------------------------------------------------------------------
# One scene


def fit_name(model: str, n, strategy: str | None, weights: str, rank=None) -> str:
    """``model@n``, with ``/strategy`` unless the paper's placement (or none: Tucker from
    the grid) and ``+weights`` unless unweighted; Tucker from the grid is
    ``tucker@<rank>`` (``tucker@8x8x8x6``)."""
    head = "x".join(map(str, rank)) if model == "tucker" else n
    return (f"{model}@{head}" + ("" if strategy in (None, PAPER_PLACEMENT) else f"/{strategy}")
            + ("" if weights == "none" else f"+{weights}"))


class PaperScene:
    """One scene's measurements: its rows by name, the images scored (``err_img``) and
    the fields whose renders are timed at the end (``renders``). Every render's first
    call (the compile) is made as its field is built, and its image is the one scored:
    the error is of the very image that is timed."""

    def __init__(self, sc: BenchScene, a):
        self.sc, self.a = sc, a
        self.rows: dict[str, dict] = {}
        self.err_img: dict[str, np.ndarray] = {}
        self.renders: dict[str, object] = {}
        self.render_compile: dict[str, float] = {}
        self.inputs = FitInputs(sc)
        self.probes = density_samples(sc.volume, a.probes, seed=1)
        self.probe_t = transfer_at(sc.volume, self.probes, sc.bands, **sc.tkw)

    def ferr(self, field) -> float:
        return float(metrics.field_rel_rms(field.eval(self.probes), self.probe_t))

    def image_of(self, name, field):
        sc = self.sc
        t = timed(lambda: render.render_image(sc.volume, field, sc.light_sh, sc.cam,
                                              background=sc.env, **sc.rkw), repeats=0)
        self.renders[name] = field
        self.render_compile[name] = t.compile_s
        self.err_img[name] = np.asarray(t.result)

    def floors(self):
        """The bare march (timed with the renders), the reference and exact SH."""
        sc, rows, a = self.sc, self.rows, self.a
        v = sc.volume
        rows["bare_march"] = dict(kind="floor", storage_bytes=None, precompute_s=None)
        t = reference_at(sc)
        r, c = t.median_s, t.compile_s
        self.err_img["reference"] = np.asarray(t.result)
        density_bytes = int(v.density.size * v.density.dtype.itemsize)
        rows["reference"] = dict(kind="reference", storage_bytes=density_bytes,
                                 precompute_s=0.0, render_s_once=r, compile_s=c,
                                 field_rel_rms=None)
        log(f"reference at {a.size}^2: {r:.1f} s (compile {c:.1f})")
        t = exact_images(sc)
        ti, r, c = t.result, t.median_s, t.compile_s
        del t
        self.err_img["exact_sh"] = np.asarray(render.relight(ti, sc.light_sh,
                                                             background=sc.env))
        rows["exact_sh"] = dict(kind="exact_sh", storage_bytes=density_bytes,
                                precompute_s=0.0, render_s_once=r, compile_s=c,
                                field_rel_rms=0.0, samples=ti.samples)
        log(f"exact_sh at {a.size}^2: {r:.1f} s (compile {c:.1f})")

    def dense(self, R):
        """The swept grid with ``R`` nodes on the long axis and the naive build beside
        it (extrapolated from a node subset above ``a.naive_max_nodes``)."""
        sc, rows, a = self.sc, self.rows, self.a
        v = sc.volume
        res = grid_res(v, R)
        t = timed(lambda: dense_field(v, res, sc.bands, method="sweep", **sc.tkw), repeats=0)
        field, pre, pre_c = t.result, t.median_s, t.compile_s
        name = f"dense_sweep@{R}"
        self.image_of(name, field)
        rows[name] = dict(kind="dense", build="sweep", longest=R, resolution=list(res),
                          storage_bytes=int(field.storage_bytes), precompute_s=pre,
                          precompute_compile_s=pre_c, field_rel_rms=self.ferr(field),
                          extrapolated=False)
        log(f"{name} {res}: build {pre:.2f} s (compile {pre_c:.1f}), "
            f"field {rows[name]['field_rel_rms']:.4f}")
        nname = f"dense_naive@{R}"
        if int(np.prod(res)) <= a.naive_max_nodes:
            t = timed(lambda: dense_field(v, res, sc.bands, method="naive", **sc.tkw),
                      repeats=0)
            nf, npre, npre_c = t.result, t.median_s, t.compile_s
            self.image_of(nname, nf)
            diff = float(metrics.field_rel_rms(nf.eval(self.probes), field.eval(self.probes)))
            rows[nname] = dict(kind="dense", build="naive", longest=R, resolution=list(res),
                               storage_bytes=int(nf.storage_bytes), precompute_s=npre,
                               precompute_compile_s=npre_c, field_rel_rms=self.ferr(nf),
                               extrapolated=False, naive_vs_sweep_rel_rms=diff)
        else:
            npre, npre_c, detail = naive_dense_time(sc, res, a.naive_sample,
                                                    repeats=a.repeats)
            self.err_img[nname] = self.err_img[name]
            rows[nname] = dict(kind="dense", build="naive", longest=R, resolution=list(res),
                               storage_bytes=int(field.storage_bytes), precompute_s=npre,
                               precompute_compile_s=npre_c, render_of=name,
                               field_rel_rms=rows[name]["field_rel_rms"], extrapolated=True,
                               extrapolation=detail,
                               note="precompute timed on a node subset, extrapolated by "
                                    "lookups; field, render and image are the swept grid's")
        log(f"{nname}: build {npre:.1f} s"
            + (" (extrapolated)" if rows[nname]["extrapolated"] else ""))

    def fitted(self, model, n, strategy, weights, rank=None) -> str:
        """Fit, render (its first call: the image scored) and record one field (a
        weighted one with the light's channel weights too, `_fits.fit_config`)."""
        sc, a = self.sc, self.a
        name = fit_name(model, n, strategy, weights, rank)
        if name in self.rows:
            return name
        cfg = fit_config(sc.cfg, model, weights, rank=rank,
                         grid_nodes=a.tucker_grid if model == "tucker"
                         else a.tucker_sample_grid)
        if model == "tucker":  # from the swept grid: no samples
            grid, s_s, s_c, res = self.inputs.swept_grid(a.tucker_grid, verbose=True)
            pts = vals = None
            inputs = {"grid_s": s_s, "grid": res}
        else:
            grid = None
            pts, vals, s_s, s_c = self.inputs.samples(n, strategy)
            inputs = {"sampling_s": s_s}
        t = fit_timed(sc, model, cfg, pts, vals, sc.light_sh, grid=grid)
        field, f_s, f_c = t.result, t.median_s, t.compile_s
        self.image_of(name, field)
        cond = getattr(field, "cond", None)
        self.rows[name] = row = dict(
            kind="fitted", model=model, samples=None if model == "tucker" else int(n),
            strategy=strategy, weights=weights,
            twin=fit_name(model, n, strategy, "none", rank), degree=field_degree(model, cfg),
            rank=None if rank is None else list(rank),
            grid_nodes=cfg.fit.grid_resolution if rank is not None else None,
            storage_dtype=cfg.fit.storage_dtype, storage_bytes=int(field.storage_bytes),
            precompute_s=s_s + f_s, fit_s=f_s, **inputs, precompute_compile_s=s_c + f_c,
            field_rel_rms=self.ferr(field),
            cond=None if cond is None else float(np.max(np.asarray(cond))))
        if hasattr(field, "n_cells"):  # the octree's leaves
            row["cells"] = int(field.n_cells)
        # FLIP now (for the best placement); the row's full image error comes at the end.
        row["image"] = image_error(self.err_img[name], self.err_img["reference"])
        log(f"{name}: {fmt_bytes(field.storage_bytes)}, precompute {s_s + f_s:.2f} s, "
            f"field {row['field_rel_rms']:.4f}, FLIP {_flip(row):.4f}")
        return name

    def counts_of(self, model):
        return self.a.mls_counts if model == "mls" else self.a.counts

    def fits(self) -> dict:
        """The fitted fields: the paper's placement (isosurface) at every count, each
        model; the placements of ``a.placements`` at the probe count; the best placement
        per model at every count; each of those unweighted and with ``a.weights`` (the
        pairs); then issue 11's fields (`issue11_fits`). Returns the placement per model."""
        a, fitted = self.a, self.fitted
        ladder = [m for m in a.models if m in LADDER_MODELS]
        for model in ladder:
            for n in self.counts_of(model):
                fitted(model, n, PAPER_PLACEMENT, "none")
        placement = {}
        for model in ladder:
            counts = self.counts_of(model)
            n = a.placement_count if a.placement_count in counts else counts[0]
            cand = {PAPER_PLACEMENT: fit_name(model, n, PAPER_PLACEMENT, "none")}
            for strategy in a.placements:
                cand[strategy] = fitted(model, n, strategy, "none")
            best = min(cand, key=lambda k: _flip(self.rows[cand[k]]))
            placement[model] = dict(count=n, flip={k: _flip(self.rows[c])
                                                   for k, c in cand.items()}, best=best)
            log(f"{model}: best placement at {n} samples: {best} ("
                + ", ".join(f"{k} {f:.4f}" for k, f in placement[model]["flip"].items())
                + ")")
            for m in counts:
                fitted(model, m, best, "none")
        for model in ladder:
            for strategy in dict.fromkeys((PAPER_PLACEMENT, placement[model]["best"])):
                for n in self.counts_of(model):
                    if n in a.weight_counts:
                        for w in a.weights:
                            fitted(model, n, strategy, w)
        self.issue11_fits(placement.get("local", {}).get("best", PLACEMENTS[0]))
        return placement

    def issue11_fits(self, local_best: str):
        """Issue 11's fields at the probe count, each unweighted and with each of
        ``a.weights``: the octree (the local model's cells refined by the held-out
        weighted residual) and Tucker fitted straight from the samples, both at the local
        model's best placement; Tucker factorised from the swept grid (its sweep in the
        precompute) at each of ``a.tucker_ranks``, stored in float16 as the Tucker
        samples' field."""
        a = self.a
        for w in a.weights:
            if "octree" in a.models:
                self.fitted("octree", a.placement_count, local_best, w)
            if "tucker_samples" in a.models:
                self.fitted("tucker_samples", a.placement_count, local_best, w,
                            rank=a.tucker_ranks[-1])
            if "tucker" in a.models:
                for rank in a.tucker_ranks:
                    self.fitted("tucker", None, None, w, rank=rank)

    def time_renders(self):
        """Every field's render and the bare march's, their repeats interleaved (a burst
        of load on the shared machine hits all of them), at the size the errors are
        measured; then every image's error against the reference."""
        sc, rows = self.sc, self.rows
        v = sc.volume
        fns = {"bare_march": lambda: render.bare_march(v, sc.cam, **sc.rkw)}
        for name, field in self.renders.items():
            fns[name] = (lambda f=field: render.render_image(v, f, sc.light_sh, sc.cam,
                                                             background=sc.env, **sc.rkw))
        log(f"timing {len(fns)} renders interleaved ({self.a.repeats} rounds)...")
        times = interleaved(fns, self.a.repeats)
        for name, t in times.items():
            rows[name].update(t.record("render_s"))
            if name in self.render_compile:  # compiled when the field was built
                rows[name]["compile_s"] = self.render_compile[name]
        for r in rows.values():
            if r.get("render_of"):
                r.update({k: rows[r["render_of"]][k] for k in
                          ("render_s", "render_min_s", "render_max_s", "repeats")})
        log("renders: " + ", ".join(f"{k} {t.median_s:.3f} s" for k, t in times.items()))
        ref = self.err_img["reference"]
        for name, img in self.err_img.items():
            if name != "reference" and "image" not in rows[name]:
                rows[name]["image"] = image_error(img, ref)


def bench_scene(sc: BenchScene, a) -> dict:
    """One scene, measured: the floors, the dense grids, the fits, the renders timed;
    its ratios, equal-FLIP matches (`_fronts.storage_front_matches`), weighted pairs and
    targets (`experiments._targets`)."""
    t_scene = time.perf_counter()
    v = sc.volume
    log(f"\n== {sc.name}: shape {v.shape}, occupied {v.occupied_fraction():.3f}, "
        f"{a.size}^2 for every time and error")
    s = PaperScene(sc, a)
    s.floors()
    for R in a.dense:
        s.dense(R)
    placement = s.fits()
    s.time_renders()
    rows = s.rows
    base = a.dense_baseline if a.dense_baseline in a.dense else a.dense[-1]
    add_ratios(rows, base)
    eq = storage_front_matches(rows)
    grid = s.inputs.grids.get((a.tucker_grid, sc.bands))
    return dict(scene=sc.facts(), dense_baseline=base, rows=rows,
                timed_size=a.size, error_size=a.size, equal_error=eq,
                placement=placement, weight_pairs=paper_weight_pairs(rows, eq),
                targets=paper_targets(rows, eq), field_targets=paper_field_targets(rows, eq),
                tucker_grid=None if grid is None else grid[3],
                wall_s=time.perf_counter() - t_scene)


def add_ratios(rows, base_R):
    d_s, d_n = rows[f"dense_sweep@{base_R}"], rows[f"dense_naive@{base_R}"]
    bare = rows["bare_march"]["render_s"]
    for r in rows.values():
        r["storage_ratio"] = ratio(d_s["storage_bytes"], r.get("storage_bytes"))
        r["precompute_ratio_naive"] = ratio(d_n["precompute_s"], r.get("precompute_s"))
        r["precompute_ratio_sweep"] = ratio(d_s["precompute_s"], r.get("precompute_s"))
        r["render_ratio"] = ratio(d_s.get("render_s"), r.get("render_s"))
        r["render_vs_bare"] = ratio(r.get("render_s"), bare)

# --------------------------------------------------------------------------------------
# Plot and Markdown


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
        # quick: a quarter of the paper's resolution
        return with_sections(cfg, scene=dict(resolution=[51, 43, 80])) if q else cfg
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


def parse_args(argv=None):
    """The command line, with what it implies (quick sizes, counts, the dense ladder
    ``a.ladder`` and whether it is the command line's own, ``a.own_ladder``)."""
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
    a.sizes = _sizes(a.size, q)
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
    a.ladder = [5, 20] if q else [5, 8, 12, 20, 40]  # and each config's grid
    a.own_ladder = bool(a.dense)
    if a.own_ladder:
        try:
            a.ladder = sorted({int(x) for x in a.dense.split(",")})
        except ValueError:
            p.error(f"--dense {a.dense!r}: expected a comma list of ints")
    a.scenes = a.scenes or ("paper" if q else ",".join(SCENES))
    a.keys = [k.strip() for k in a.scenes.split(",") if k.strip()]
    for key in a.keys:
        if key not in SCENES:
            p.error(f"--scenes: unknown scene {key!r}; expected one of {', '.join(SCENES)}")
    return a


def main(argv=None):
    a = parse_args(argv)
    q, sizes, keys, ladder = a.quick, a.sizes, a.keys, a.ladder
    t0 = time.perf_counter()
    args = dict(models=a.models, ladder=ladder, own_ladder=a.own_ladder,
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
        if a.own_ladder and a.dense_baseline not in ladder:  # --dense: that ladder only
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



if __name__ == "__main__":
    main()
