"""Benchmark of the least-squares SH fields against numpy lstsq and scipy's RBF.

For each case: fit time (after compilation; compile time reported apart), evaluation
throughput (points/s, after compilation), accuracy (relative RMS on held-out points)
and storage, side by side in one run:

- ``global``: `shfit.fields.poly.fit_polynomial` (Legendre, shared LU), N x K x d grid;
- ``lstsq``: ``numpy.linalg.lstsq`` (SVD, float64) on the same samples and degree;
- ``mls``: `fit_mls` (degree 1 and 2, 32 neighbours), N <= 1e4 (brute-force
  neighbours are O(N) per query);
- ``local``: `fit_local` (degree 1 and 2; cells growing with N);
- ``rbf``: ``scipy.interpolate.RBFInterpolator(kernel="thin_plate_spline",
  neighbors=50)``, N <= 1e4.

Synthetic targets: K smooth SH-like columns (sums of Gaussian bumps, amplitude
falling with the SH band) on uniform samples in [-1, 1]^3; held-out 1e4 uniform points.
Real case: ``sphere_cloud`` 48^3, exact transfer (``transfer_at``, 4 bands, 128
directions) at samples uniform in occupied voxels, probes drawn proportional to
density (2000 points).

Grid subsampling (documented): the full N x K x d grid runs for ``global`` and
``lstsq`` (45 cases); MLS, local and RBF run at K = 16 only, d in {1, 2}. ``--quick``
keeps N in {1e3, 1e4}, K = 16, d in {1, 3}, the real case at 1000 samples.

    python -m experiments.bench_fit [--quick]    # writes experiments/results/bench_fit.json
                                                 # (--quick: bench_fit_quick.json)

Timing (`_common.timed`): fit and evaluation times are the median of `_common.REPEATS`
calls after a first (compile) call, the fit's min-max spread beside it; compile time is
JAX's own compile events in the first call (`LOCAL_FIT_REPEATS` for the slow local fit,
scipy's RBF once).

Machine and dtype are recorded in the JSON (float32 for shfit, float64 for numpy and
scipy).
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import jax
import numpy as np
from numpy.polynomial import legendre
from scipy.interpolate import RBFInterpolator

from shfit import make_scene, transfer_at
from shfit.core.metrics import field_rel_rms as rel_rms
from shfit.fields.poly import (
    IllConditionedFitWarning,
    fit_local,
    fit_mls,
    fit_polynomial,
    num_terms,
)

from ._common import REPEATS, finish_facts, machine_facts, results_path, timed, write_json

N_HELD_OUT = 10_000
EVAL_POINTS = {"global": 100_000, "local": 100_000, "mls": 10_000, "rbf": 10_000,
               "lstsq": 100_000}
#: The local fit takes seconds at 1e5 samples: timed on fewer repeats than the others.
LOCAL_FIT_REPEATS = 2
#: scipy's RBF fit and evaluation are timed once (tens of seconds at 1e4 samples).
RBF_REPEATS = 0


def sh_like_target(K, seed=0):
    """``f(x) (n, 3) -> (n, K)``: smooth bumps, amplitude ~ 1/(1 + l) for band l."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-0.8, 0.8, (6, 3))
    widths = rng.uniform(0.35, 0.7, 6)
    band = np.floor(np.sqrt(np.arange(K)))
    amps = rng.normal(size=(6, K)) / (1 + band)

    def f(x):
        x = np.asarray(x, np.float64)
        g = np.exp(-np.sum((x[:, None, :] - centres) ** 2, -1) / (2 * widths**2))
        return g @ amps + 0.5 * (band == 0)

    return f


# ----------------------------------------------------------------- the models


def run_shfit(model, pts, vals, probe, truth, degree, **kw):
    pts32, vals32 = pts.astype(np.float32), vals.astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IllConditionedFitWarning)
        if model == "global":
            fit = lambda: fit_polynomial(pts32, vals32, degree, **kw)
        elif model == "mls":
            fit = lambda: fit_mls(pts32, vals32, degree=degree, **kw)
        else:
            fit = lambda: fit_local(pts32, vals32, degree=degree, **kw)
        t = timed(fit, LOCAL_FIT_REPEATS if model == "local" else REPEATS)
        field = t.result
    ev = np.random.default_rng(1).uniform(probe.min(0), probe.max(0),
                                          (EVAL_POINTS[model], 3)).astype(np.float32)
    ev_fn = jax.jit(lambda f, x: f.eval(x))
    te = timed(lambda: ev_fn(field, ev))
    pred = np.asarray(ev_fn(field, probe.astype(np.float32)))
    return dict(fit_s=t.median_s, fit_min_s=t.min_s, fit_max_s=t.max_s,
                fit_compile_s=t.compile_s, fit_repeats=len(t.runs), eval_s=te.median_s,
                eval_compile_s=te.compile_s, eval_pts_per_s=len(ev) / te.median_s,
                rel_rms=rel_rms(pred, truth),
                storage_bytes=field.storage_bytes, cond=field.cond)


def legendre_design(x, lo, hi, degree):
    u = 2 * (x - lo) / (hi - lo) - 1
    V = legendre.legvander3d(u[:, 0], u[:, 1], u[:, 2], [degree] * 3)
    d1 = degree + 1
    i, j, k = np.meshgrid(*[np.arange(d1)] * 3, indexing="ij")
    return V[:, ((i * d1 + j) * d1 + k).ravel()[(i + j + k).ravel() <= degree]]


def run_lstsq(pts, vals, probe, truth, degree):
    lo, hi = pts.min(0), pts.max(0)

    def fit():
        return np.linalg.lstsq(legendre_design(pts, lo, hi, degree), vals, rcond=None)[0]

    t = timed(fit)
    coef = t.result
    ev = np.random.default_rng(1).uniform(probe.min(0), probe.max(0), (EVAL_POINTS["lstsq"], 3))
    ev_s = timed(lambda: legendre_design(ev, lo, hi, degree) @ coef).median_s
    pred = legendre_design(probe, lo, hi, degree) @ coef
    return dict(fit_s=t.median_s, fit_min_s=t.min_s, fit_max_s=t.max_s, fit_compile_s=0.0,
                fit_repeats=len(t.runs), eval_s=ev_s, eval_compile_s=0.0,
                eval_pts_per_s=len(ev) / ev_s, rel_rms=rel_rms(pred, truth),
                storage_bytes=int(coef.size * 4), cond=None)


def run_rbf(pts, vals, probe, truth):
    t = timed(lambda: RBFInterpolator(pts, vals, kernel="thin_plate_spline", neighbors=50),
              RBF_REPEATS)
    rbf, fit_s = t.result, t.median_s
    ev = np.random.default_rng(1).uniform(probe.min(0), probe.max(0), (EVAL_POINTS["rbf"], 3))
    ev_s = timed(lambda: rbf(ev), RBF_REPEATS).median_s
    return dict(fit_s=fit_s, fit_compile_s=0.0, eval_s=ev_s, eval_compile_s=0.0,
                eval_pts_per_s=len(ev) / ev_s, rel_rms=rel_rms(rbf(probe), truth),
                storage_bytes=int((pts.size + vals.size) * 8), cond=None)


def local_cells(n):
    """Cells along the longest axis growing like N^(1/3) (about 30-60 samples/cell)."""
    return int(np.clip(round((n / 40) ** (1 / 3) * 1.2), 3, 24))


def models_for(n, K, degree, quick, *, real=False):
    """Which (model, kw) run at this case (the documented subsampling)."""
    out = [("global", {}), ("lstsq", {})]
    if (K == 16 or real) and degree in (1, 2):
        if n <= 10_000:
            out.append(("mls", dict(neighbors=32)))
        out.append(("local", dict(cells=local_cells(n) if not real else None)))
    if (K == 16 or real) and degree == 1 and n <= 10_000:
        out.append(("rbf", {}))
    return out


def run_case(rows, case, pts, vals, probe, truth, n, K, degree, quick, real=False,
             local_kw=None):
    for model, kw in models_for(n, K, degree, quick, real=real):
        if model == "local":
            kw = dict(kw)
            if real:
                kw = dict(local_kw or {})
        if model == "lstsq":
            r = run_lstsq(pts, vals, probe, truth, degree)
        elif model == "rbf":
            r = run_rbf(pts, vals, probe, truth)
        else:
            r = run_shfit(model, pts, vals, probe, truth, degree, **kw)
        r.update(case=case, model=model, N=n, K=K, degree=degree,
                 m=num_terms(degree), **{k: v for k, v in kw.items() if v is not None})
        rows.append(r)
        print(f"  {case:10s} {model:6s} N={n:<6d} K={K:<3d} d={degree} "
              f"fit {r['fit_s'] * 1e3:8.1f} ms  eval {r['eval_pts_per_s']:10.3g} pts/s  "
              f"rel_rms {r['rel_rms']:.4f}", flush=True)


def synthetic(rows, quick):
    Ns = [1_000, 10_000] if quick else [1_000, 10_000, 100_000]
    Ks = [16] if quick else [16, 25, 49]
    ds = [1, 3] if quick else [1, 2, 3, 4, 5]
    rng = np.random.default_rng(0)
    probe = rng.uniform(-1, 1, (N_HELD_OUT, 3))
    for K in Ks:
        f = sh_like_target(K)
        truth = f(probe)
        for n in Ns:
            pts = rng.uniform(-1, 1, (n, 3))
            vals = f(pts)
            for d in ds:
                run_case(rows, "synthetic", pts, vals, probe, truth, n, K, d, quick)


def real_case(rows, quick):
    scene = make_scene("sphere_cloud", 48)
    vol = scene.volume
    dens = np.asarray(vol.density)
    lo, vs = np.asarray(vol.bbox_min, np.float64), np.asarray(vol.voxel_size, np.float64)
    rng = np.random.default_rng(1)
    occ = np.argwhere(dens > 0)
    Ns = [1_000] if quick else [500, 1_000, 2_000, 4_000]
    n_max = max(Ns)
    idx = occ[rng.integers(0, len(occ), n_max)]
    pts = lo + (idx + rng.random((n_max, 3))) * vs
    n_probe = 1000 if quick else 2000
    pidx = np.array(np.unravel_index(rng.choice(dens.size, n_probe, p=dens.ravel() / dens.sum()),
                                     dens.shape)).T
    probe = lo + (pidx + rng.random((n_probe, 3))) * vs
    t = time.perf_counter()
    vals = np.asarray(transfer_at(vol, pts.astype(np.float32), 4, directions=128), np.float64)
    truth = np.asarray(transfer_at(vol, probe.astype(np.float32), 4, directions=128), np.float64)
    print(f"  sphere_cloud transfer at {n_max + n_probe} points: {time.perf_counter() - t:.1f} s")
    for n in Ns:
        for d in ([1, 2] if quick else [1, 2, 3, 4, 6]):
            cells = 8 if n <= 1000 else 16
            run_case(rows, "sphere_cloud", pts[:n], vals[:n], probe, truth, n, 16, d, quick,
                     real=True, local_kw=dict(cells=cells))
        if not quick:  # the local model at finer cells, and with the occupancy mask
            for cells in (12, 24):
                r = run_shfit("local", pts[:n], vals[:n], probe, truth, 2, cells=cells)
                r.update(case="sphere_cloud", model="local", N=n, K=16, degree=2, m=10,
                         cells=cells)
                rows.append(r)
                print(f"  sphere_cloud local  N={n} cells={cells} rel_rms {r['rel_rms']:.4f}")
            r = run_shfit("local", pts[:n], vals[:n], probe, truth, 2, cells=16,
                          occupancy=vol)
            r.update(case="sphere_cloud", model="local", N=n, K=16, degree=2, m=10, cells=16,
                     occupancy=True)
            rows.append(r)


def table(rows, case):
    lines = [f"\n### {case}\n",
             "| model | N | K | d | fit ms | fit compile s | eval Mpts/s | rel RMS | storage kB |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        if r["case"] != case:
            continue
        extra = f" c{r['cells']}" if r.get("cells") else ""
        extra += " occ" if r.get("occupancy") else ""
        lines.append(
            f"| {r['model']}{extra} | {r['N']} | {r['K']} | {r['degree']} | "
            f"{r['fit_s'] * 1e3:.1f} | {r['fit_compile_s']:.2f} | "
            f"{r['eval_pts_per_s'] / 1e6:.3f} | {r['rel_rms']:.4f} | "
            f"{r['storage_bytes'] / 1e3:.1f} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small grid, under a minute")
    ap.add_argument("--out", type=Path, default=None, help="results JSON (default"
                    " results/bench_fit.json; bench_fit_quick.json with --quick)")
    args = ap.parse_args(argv)
    args.out = args.out or results_path("bench_fit", args.quick)
    machine = machine_facts()
    t0 = time.perf_counter()
    rows: list[dict] = []
    print("synthetic SH-like targets:")
    synthetic(rows, args.quick)
    print("sphere_cloud 48^3:")
    real_case(rows, args.quick)
    meta = dict(dtype_shfit="float32", dtype_reference="float64", quick=args.quick,
                wall_s=time.perf_counter() - t0)
    write_json(args.out, dict(machine=finish_facts(machine), meta=meta, rows=rows))
    print(table(rows, "synthetic"))
    print(table(rows, "sphere_cloud"))
    print(f"\nwrote {args.out} ({len(rows)} rows, {meta['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
