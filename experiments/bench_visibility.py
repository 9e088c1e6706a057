"""Benchmark: density lookups per second of the visibility march and the dense grids.

Run:  python experiments/bench_visibility.py [--quick] [--only-new]
Writes experiments/results/bench_visibility.json (``--only-new``:
bench_visibility_thick.json; ``--quick``: ``*_quick.json``) atomically and prints a
table.

Units. A *lookup* is one trilinear density evaluation (eight gathers and seven
lerps). For `transfer_at` the count is ``Σ_rays ceil(len_inside_box / step)``
(`shfit.transport.visibility.count_lookups`): the midpoints the march actually needs; block
padding (rays of a block that finished before the block's longest) is not counted.
``full_steps`` is also given: points x directions x ceil(diag / step), the count the
naive fixed-trip march pays whatever the ray's length (the old figure). For the swept
dense grid, lookups are nodes x Σ_dirs substeps (`shfit.transport.visibility.sweep_lookups`;
plus one bilinear slice lookup per node and direction, not counted);
``march_equiv_Mps`` is the naive march's lookup count for the same grid divided by
the sweep's time.

At the paper size the naive dense grid is timed on 2048 random nodes and
extrapolated to the whole grid by the lookup count (``extrapolated: true``).

``lookups_per_gather`` divides a row's rate by the gather limit measured in the same
run on the same grid size: a figure that survives a loaded machine (a lookup costs
eight gathers, so 1/8 would be the rate of eight independent random gathers).

Timing (`_common.timed`): the first call is compile + run, its compile time JAX's own
compile events; run time is the median of ``--repeats`` later calls (default
`_common.REPEATS`), with their min-max spread (``run_min_s``, ``run_max_s``). The gather
limit (`_common.gather_limit`) is a jitted loop of random scalar gathers from a float32
array the size of the padded density grid.

Convergence (4 bands, sphere_cloud): relative RMS of ``t`` at points in the box
against a reference, (a) vs directions at the default step (reference 4096
directions), (b) vs step at 256 directions (reference step 1/8 voxel).

Thick cloud (``thick``): sphere_cloud 64^3 at sigma_scale 12 (the default) and 48, 2048
points drawn proportional to density (`shfit.sampling.density_samples`), 256
directions, 4 bands, the current march against the one of git revision
``--baseline-rev`` (loaded from git into a side module, same process, interleaved
repeats). ``lookups_done`` is `shfit.transport.visibility.march_lookups` (steps inside the
occupied box up to the cutoff; the baseline's is `count_lookups`, all steps to the box
exit); ``Mlookups_per_s`` divides each march's own lookups by its time, ``points_per_s``
is what users feel.

Reference render (``reference``): `shfit.render.image.render_reference` at 64x64 on
``make_scene("sphere_cloud", 64)``, 512 directions, the bench_render camera and sky,
with the current ``transmittance`` and the baseline's (patched into `shfit.transport.visibility`).

The machine is shared: ``os.getloadavg()`` is recorded beside the numbers.

Machine: whatever runs it (recorded in the JSON); the figures quoted in the module
docstring of `shfit.transport.visibility` come from the 2-core CPU box.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _common import (
    REPEATS,
    ROOT,
    bench_dense,
    bench_transfer,
    cloud_points,
    finish_facts,
    gather_limit,
    interleaved,
    machine_facts,
    results_path,
    write_json,
)

from shfit.core.sh import sphere_rule
from shfit.render import image as render
from shfit.sampling import density_samples
from shfit.scene import lighting as lighting
from shfit.scene.scenes import PAPER_RESOLUTION, make_scene
from shfit.transport import visibility as vis

#: The march before early termination and empty-space skipping.
BASELINE_REV = "4d3d8cd"


def load_baseline(rev):
    """`shfit.transport.visibility` as of git revision ``rev``, as module
    ``shfit._vis_baseline``."""
    src = subprocess.check_output(["git", "show", f"{rev}:shfit/transport/visibility.py"], cwd=ROOT,
                                  text=True)
    spec = importlib.util.spec_from_loader("shfit._vis_baseline", loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "shfit"
    sys.modules[mod.__name__] = mod
    exec(compile(src, f"shfit/transport/visibility.py@{rev}", "exec"), mod.__dict__)
    return mod


def bench_thick(base, repeats, n_points=2048, directions=256, bands=4, res=64,
                sigmas=(12.0, 48.0)):
    rows = []
    dirs, _ = sphere_rule(directions)
    for sigma in sigmas:
        vol = make_scene("sphere_cloud", res, sigma_scale=sigma).volume
        pts = density_samples(vol, n_points, seed=0)
        load = os.getloadavg()
        times = interleaved({
            "baseline": lambda vol=vol, pts=pts: base.transfer_at(vol, pts, bands,
                                                                  directions=directions),
            "current": lambda vol=vol, pts=pts: vis.transfer_at(vol, pts, bands,
                                                                directions=directions),
        }, repeats)
        box = vis.count_lookups(vol, pts, dirs)
        done = vis.march_lookups(vol, pts, dirs)
        V = np.asarray(vis.transmittance(vol, pts, dirs, tau_cutoff=float("inf")))
        t_cur = vis.transfer_at(vol, pts, bands, directions=directions)
        t_base = base.transfer_at(vol, pts, bands, directions=directions)
        for name, lookups in (("baseline", box), ("current", done)):
            t = times[name]
            run, comp = t.median_s, t.compile_s
            rows.append(dict(method=f"transfer_at[{name}]", sigma_scale=sigma,
                             shape=[res] * 3, points=n_points, directions=directions,
                             bands=bands, lookups_done=lookups, lookups_box=box,
                             **t.record("run_s"), points_per_s=n_points / run,
                             Mlookups_per_s=lookups / run / 1e6, loadavg=list(load)))
            print(f"thick sigma {sigma:4.0f} {name:8s} run {run:7.3f}s compile {comp:5.2f}s"
                  f" {n_points / run:9.0f} points/s {lookups / run / 1e6:7.1f} M lookups/s"
                  f" ({lookups / 1e6:.1f} M lookups; load {load[0]:.1f})", flush=True)
        rows[-1].update(
            speedup=times["baseline"].median_s / times["current"].median_s,
            frac_rays_terminated=float(np.mean(V < np.exp(-vis.TAU_CUTOFF["float32"]))),
            max_abs_diff_vs_baseline=float(jnp.max(jnp.abs(t_cur - t_base))))
    return rows


def bench_reference(base, repeats, size=64, directions=512):
    vol = make_scene("sphere_cloud", 64).volume
    env = lighting.sky((0.25, 0.45, 1.0), (0.95, 0.95, 1.0), (0.35, 0.3, 0.25),
                       sun_dir=(0.6, -0.5, 0.65), sun_size_deg=3.0, sun_strength=30.0)
    cam = render.Camera((0.35, -3.2, 0.45), (0.0, 0.0, 0.0), fov=42.0, width=size,
                        height=size)
    occ = render.build_occupancy(vol)
    current = vis.transmittance

    def run(tr):
        def fn():
            vis.transmittance = tr
            try:
                return render.render_reference(vol, env, cam, directions=directions,
                                               occupancy=occ)
            finally:
                vis.transmittance = current
        return fn

    load = os.getloadavg()
    times = interleaved({"baseline": run(base.transmittance), "current": run(current)},
                        repeats)
    a, b = np.asarray(run(base.transmittance)()), np.asarray(run(current)())
    out = dict(size=size, directions=directions, loadavg=list(load),
               max_abs_diff=float(np.abs(a - b).max()), max_value=float(np.abs(a).max()))
    for name, t in times.items():
        r, c = t.median_s, t.compile_s
        out[name] = t.record("render_s")
        print(f"render_reference {size}^2 {directions} dirs {name:8s} {r:7.2f}s"
              f" (compile {c:.1f}s; load {load[0]:.1f})", flush=True)
    out["speedup"] = times["baseline"].median_s / times["current"].median_s
    return out


@contextlib.contextmanager
def x64(on):
    prev = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", bool(on))
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", prev)


def rel_rms(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.sqrt(np.sum((a - b) ** 2) / np.sum(b**2)))


def convergence(res, n_points, dir_list, step_list, bands=4):
    vol = make_scene("sphere_cloud", res).volume
    pts = jnp.asarray(cloud_points(vol, n_points, seed=7), jnp.float32)
    vox = float(np.min(np.asarray(vol.voxel_size)))
    h = vis.default_step(vol)
    ref_d = vis.transfer_at(vol, pts, bands, directions=4096, step=h)
    by_dirs = [dict(directions=n, rel_rms=rel_rms(
        vis.transfer_at(vol, pts, bands, directions=n, step=h), ref_d)) for n in dir_list]
    ref_s = vis.transfer_at(vol, pts, bands, directions=256, step=vox / 8)
    by_step = [dict(step_voxels=s, rel_rms=rel_rms(
        vis.transfer_at(vol, pts, bands, directions=256, step=s * vox), ref_s))
        for s in step_list]
    return dict(scene="sphere_cloud", shape=list(vol.shape), bands=bands, points=n_points,
                by_directions=dict(reference="fibonacci 4096, step 0.5 voxel", rows=by_dirs),
                by_step=dict(reference="256 directions, step 1/8 voxel", rows=by_step))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small smoke run (< 1 minute)")
    ap.add_argument("--repeats", type=int, default=REPEATS,
                    help="timed calls after the compile call (median and spread reported)")
    ap.add_argument("--out", type=Path, default=None,
                    help="default results/bench_visibility.json (bench_visibility_thick.json"
                         " with --only-new; *_quick.json with --quick)")
    ap.add_argument("--baseline-rev", default=BASELINE_REV)
    ap.add_argument("--only-new", action="store_true",
                    help="only the thick-cloud and reference-render comparisons")
    args = ap.parse_args()
    q = args.quick
    args.out = args.out or results_path(
        "bench_visibility_thick" if args.only_new else "bench_visibility", q)
    machine = machine_facts()
    base = load_baseline(args.baseline_rev)
    thick = bench_thick(base, args.repeats, n_points=256 if q else 2048, res=24 if q else 64)
    reference = bench_reference(base, max(1, args.repeats - 1), size=16 if q else 64)
    if args.only_new:
        result = dict(machine=finish_facts(machine), quick=q,
                      baseline_rev=args.baseline_rev, thick=thick, reference=reference)
        write_json(args.out, result)
        print(f"wrote {args.out}")
        return
    rows, gathers = [], []
    sizes = [(24, 24, 24)] if q else [(64, 64, 64), PAPER_RESOLUTION]
    for shape in sizes:
        vol = make_scene("sphere_cloud", shape).volume
        n_pad = int(np.prod(np.asarray(shape) + 1))
        gathers.append(dict(shape=list(shape), elems=n_pad,
                            Mgathers_per_s=gather_limit(n_pad, args.repeats)))
        paper = tuple(shape) == tuple(PAPER_RESOLUTION)
        for dtype in ("float32", "float64"):
            with x64(dtype == "float64"):
                n = 64 if q else (512 if paper else 2048)
                rows.append(bench_transfer(vol, n, dtype, args.repeats))
                print(_fmt(rows[-1]), flush=True)
        grids = [(8, 8, 8)] if q else ([(32, 32, 32), (51, 43, 80)] if paper else [(16, 16, 16)])
        for res in grids:
            for method in ("sweep", "naive"):
                rows.append(bench_dense(vol, res, method, "float32", 1 if paper else
                                        args.repeats, sample=2048 if paper else None))
                print(_fmt(rows[-1]), flush=True)
    limit = {tuple(g["shape"]): g["Mgathers_per_s"] for g in gathers}
    for r in rows:  # load-independent figure: lookups per random gather of the same run
        r["lookups_per_gather"] = r["Mlookups_per_s"] / limit[tuple(r["shape"])]
    conv = convergence(24 if q else 64, 32 if q else 128,
                       [64, 256] if q else [64, 128, 256, 512, 1024],
                       [1.0, 0.5] if q else [2.0, 1.0, 0.5, 0.25])
    result = dict(machine=finish_facts(machine), quick=q, baseline_rev=args.baseline_rev,
                  gather_limit=gathers, rows=rows, convergence=conv, thick=thick,
                  reference=reference)
    write_json(args.out, result)
    print(f"wrote {args.out}")
    print()
    for g in gathers:
        print(f"gather limit {g['shape']}: {g['Mgathers_per_s']:.0f} M gathers/s "
              f"(a trilinear lookup is 8 gathers)")
    for r in conv["by_directions"]["rows"]:
        print(f"directions {r['directions']:5d}: rel RMS {r['rel_rms']:.4f}")
    for r in conv["by_step"]["rows"]:
        print(f"step {r['step_voxels']:5.2f} vox: rel RMS {r['rel_rms']:.5f}")


def _fmt(r):
    extra = (f" grid={'x'.join(map(str, r['grid']))} march-equiv {r['march_equiv_Mps']:8.1f} M/s"
             + (" (extrapolated)" if r.get("extrapolated") else "")
             if "grid" in r else f" full-steps {r['full_steps_Mps']:7.1f} M/s")
    return (f"{r['method']:13s} {'x'.join(map(str, r['shape'])):12s} {r['dtype']:7s} "
            f"run {r['run_s']:8.3f}s compile {r['compile_s']:6.2f}s "
            f"{r['Mlookups_per_s']:7.1f} M lookups/s{extra}")


if __name__ == "__main__":
    main()
