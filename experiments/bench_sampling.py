"""Sample placement benchmark: probe field error per strategy and count, the adaptive
trajectory, and optimistix refinement before/after.

    python -m experiments.bench_sampling            # full: 48^3 clouds, 100..800 samples
    python -m experiments.bench_sampling --quick    # smoke: 24^3, 50/100 samples

For each scene (``sphere_cloud`` and ``cumulus``), every strategy places the same
counts; exact SH (`transfer_at`) at the samples; the same fit models (the paper's
global cubic, `fit_polynomial(degree=3)`, and the local partition-of-unity model,
`fit_local(occupancy=volume)`); the error is the field rel. RMS on *held-out* probes
(density-distributed, drawn with their own seed, never seen by any strategy, the
adaptive one included; its own selection probes are a separate set). The adaptive
strategy runs once to the largest count, adding ``counts[0] // 2`` samples per round,
so its prefix at each count is exactly what a run with that budget would return.

Refinement: a small isosurface set, moved by `refine_samples` (LM, Gauss-Newton, BFGS)
to lower the error of the refinement's ridge-regularised global fit on its probes
(held-out errors refit it with `shfit.fields.poly.fit_polynomial_in_box`, the same fit);
each solve runs twice (the second reuses the compilation), so compile and run times
are reported apart. Errors before/after on the refinement probes and on the
held-out probes.

Writes ``experiments/results/bench_sampling.json`` (atomically; ``--quick``:
``bench_sampling_quick.json``) and prints tables.
Timings are wall seconds on this machine's CPU (float32); ``fit_s`` includes the
fit's compilation for each new sample count. ``compile_s`` of a refinement is the first
solve's wall time minus the second's, so it is ~0 when an earlier scene of the same
shapes already compiled it, and noisy on a shared, loaded machine.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import shfit
from shfit import sampling as S
from shfit.core.metrics import field_rel_rms
from shfit.fields.poly import fit_local, fit_polynomial, fit_polynomial_in_box

from ._common import finish_facts, machine_facts, results_path, timed, write_json

BASELINES = ("isosurface", "primitives", "uniform", "density", "jittered_grid")


def _timed(fn):
    """``(result, seconds)`` of one call, compilation included (`_common.timed`)."""
    t = timed(fn, repeats=0)
    return t.result, t.first_s


def _models(volume):
    return {
        "global3": lambda p, v: fit_polynomial(p, v, 3),
        "local": lambda p, v: fit_local(p, v, occupancy=volume),
    }


def baseline_rows(scene, kind, counts, bands, tkw, test, test_v, models, log) -> list:
    """Every baseline strategy at every count and model: the held-out probe error and
    the place / transfer / fit seconds."""
    vol, rows = scene.volume, []
    for strategy in BASELINES:
        for n in counts:
            pts, t_place = _timed(lambda s=strategy, n=n: S.place_samples(
                s, vol, n, seed=0, scene=scene))
            vals, t_tr = _timed(lambda p=pts: shfit.transfer_at(vol, p, bands, **tkw))
            for mname, fit in models.items():
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    field, t_fit = _timed(lambda f=fit, p=pts, v=vals: f(p, v))
                err = field_rel_rms(field.eval(test), test_v)
                row = dict(strategy=strategy, count=n, model=mname, rel_rms=err,
                           place_s=t_place, transfer_s=t_tr, fit_s=t_fit)
                rows.append(row)
                log(f"  {kind:12s} {strategy:13s} {n:5d} {mname:8s} {err:.4f}")
    return rows


def adaptive_runs(out, vol, kind, counts, bands, tkw, n_probes, test, test_v, models, log):
    """The adaptive strategy once per model to the largest count: its prefix's held-out
    error at each count into ``out["rows"]``, its trajectories into ``out["adaptive"]``."""
    step = max(1, counts[0] // 2)
    for mname, fit in models.items():
        def quiet(p, v, f=fit):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return f(p, v)

        t0 = time.perf_counter()
        r = S.adaptive_samples(vol, counts[-1], bands=bands, fit_fn=quiet, probes=n_probes,
                               initial=step, batch=step, test_probes=test,
                               test_values=test_v, transfer_kw=tkw, seed=0)
        wall = time.perf_counter() - t0
        held = dict(r.test_trajectory)
        for n in counts:
            out["rows"].append(dict(strategy="adaptive", count=n, model=mname,
                                    rel_rms=held[n], place_s=None, transfer_s=None,
                                    fit_s=None))
            log(f"  {kind:12s} {'adaptive':13s} {n:5d} {mname:8s} {held[n]:.4f}")
        out["adaptive"][mname] = dict(
            trajectory_selection=[list(t) for t in r.trajectory],
            trajectory_held_out=[list(t) for t in r.test_trajectory],
            wall_s=wall, transfer_s=r.transfer_s, fit_s=r.fit_s,
            initial=step, batch=step)


def refinement(vol, kind, test, rc, log) -> list:
    """Refinement of a small isosurface set by each method, errors before/after on the
    refinement probes and on the held-out probes."""
    pts0 = S.isosurface_samples(vol, rc["samples"], seed=0)
    pr = S.density_samples(vol, rc["probes"], seed=777)
    rtkw = dict(directions=rc["directions"])
    pv = shfit.transfer_at(vol, pr, rc["bands"], **rtkw)
    test_r = shfit.transfer_at(vol, test, rc["bands"], **rtkw)

    def held_out(points):
        vals = shfit.transfer_at(vol, points, rc["bands"], **rtkw)
        lo, hi = vol.bbox_min, vol.bbox_max
        own = fit_polynomial_in_box(points, vals, rc["degree"], (lo + hi) / 2,
                                    (hi - lo) / 2, ridge=S.REFINE_RIDGE)
        return field_rel_rms(own.eval(test), test_r)

    items = []
    for method, steps in rc["methods"].items():
        kw = dict(bands=rc["bands"], degree=rc["degree"], method=method, max_steps=steps,
                  transfer_kw=rtkw)
        first = S.refine_samples(vol, pts0, pr, pv, **kw)
        second = S.refine_samples(vol, pts0, pr, pv, **kw)
        item = dict(method=method, samples=rc["samples"], probes=rc["probes"],
                    bands=rc["bands"], degree=rc["degree"], directions=rc["directions"],
                    max_steps=steps, error_before=second.error_before,
                    error_after=second.error_after, solver_error=second.solver_error,
                    reverted=second.reverted, result=second.result,
                    num_steps=second.num_steps, run_s=second.wall_s,
                    compile_s=max(0.0, first.wall_s - second.wall_s),
                    held_out_before=held_out(pts0), held_out_after=held_out(second.points))
        items.append(item)
        log(f"  {kind:12s} refine {method:12s} {item['error_before']:.4f} ->"
            f" {item['error_after']:.4f} (held-out {item['held_out_before']:.4f} ->"
            f" {item['held_out_after']:.4f}) {item['result']} steps={item['num_steps']}"
            f" run {item['run_s']:.2f}s compile {item['compile_s']:.2f}s")
    return items


def bench_scene(kind, res, counts, bands, tkw, n_probes, refine_cfg, log):
    scene = shfit.make_scene(kind, res)
    vol = scene.volume
    test = S.density_samples(vol, n_probes, seed=12345)
    test_v, t_probe = _timed(lambda: shfit.transfer_at(vol, test, bands, **tkw))
    out = dict(scene=kind, resolution=res, occupied_fraction=vol.occupied_fraction(),
               test_probes=n_probes, probe_transfer_s=t_probe, rows=[], adaptive={},
               refine=[])
    models = _models(vol)
    out["rows"] += baseline_rows(scene, kind, counts, bands, tkw, test, test_v, models, log)
    adaptive_runs(out, vol, kind, counts, bands, tkw, n_probes, test, test_v, models, log)
    out["refine"] += refinement(vol, kind, test, refine_cfg, log)
    return out


def table(results) -> str:
    lines = []
    for sc in results["scenes"]:
        models = sorted({r["model"] for r in sc["rows"]})
        counts = sorted({r["count"] for r in sc["rows"]})
        for m in models:
            lines.append(f"\n{sc['scene']} {sc['resolution']}^3, model {m}: held-out probe"
                         " field rel. RMS")
            lines.append(f"{'strategy':14s}" + "".join(f"{n:>9d}" for n in counts))
            for s in BASELINES + ("adaptive",):
                e = {r["count"]: r["rel_rms"] for r in sc["rows"]
                     if r["strategy"] == s and r["model"] == m}
                lines.append(f"{s:14s}" + "".join(f"{e[n]:9.4f}" for n in counts))
        lines.append(f"\n{sc['scene']} refinement (rel. RMS on refinement probes;"
                     " held-out in brackets)")
        for it in sc["refine"]:
            lines.append(
                f"  {it['method']:12s} {it['error_before']:.4f} -> {it['error_after']:.4f}"
                f"  [{it['held_out_before']:.4f} -> {it['held_out_after']:.4f}]"
                f"  {it['result']}, {it['num_steps']} steps, run {it['run_s']:.2f} s,"
                f" compile {it['compile_s']:.2f} s{' (reverted)' if it['reverted'] else ''}")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small smoke-test sizes")
    ap.add_argument("--out", type=Path, default=None, help="results JSON (default"
                    " results/bench_sampling.json; bench_sampling_quick.json with --quick)")
    args = ap.parse_args(argv)
    args.out = args.out or results_path("bench_sampling", args.quick)
    if args.quick:
        cfg = dict(res=24, counts=[50, 100], bands=3, directions=32, probes=500,
                   refine=dict(samples=24, probes=64, bands=2, degree=2, directions=16,
                               methods={"lm": 5, "gauss_newton": 5, "bfgs": 10}))
    else:
        cfg = dict(res=48, counts=[100, 200, 400, 800], bands=4, directions=64, probes=2000,
                   refine=dict(samples=40, probes=256, bands=3, degree=2, directions=32,
                               methods={"lm": 10, "gauss_newton": 10, "bfgs": 20}))
    tkw = dict(directions=cfg["directions"])
    results = dict(
        config=dict(cfg, quick=args.quick, dtype="float32"),
        machine=machine_facts(),
        scenes=[])
    t0 = time.perf_counter()
    for kind in ("sphere_cloud", "cumulus"):
        results["scenes"].append(bench_scene(kind, cfg["res"], cfg["counts"], cfg["bands"],
                                             tkw, cfg["probes"], cfg["refine"], print))
        results["total_s"] = time.perf_counter() - t0
        finish_facts(results["machine"])
        write_json(args.out, results)
    print(table(results))
    print(f"\nwrote {args.out} ({results['total_s']:.0f} s)")


if __name__ == "__main__":
    main()
