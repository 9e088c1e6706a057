"""Benchmark: density lookups per second of the visibility march and the dense grids.

Run:  python -m experiments.bench_visibility [--quick] [--only-new]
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
``--baseline-rev``: the same measurement (`experiments._march_side`) run in a
subprocess on each code, the baseline's in a temporary ``git worktree`` of that
revision (first on ``PYTHONPATH``), one after the other, joined here.
``lookups_done`` is `shfit.transport.visibility.march_lookups` (steps inside the
occupied box up to the cutoff; the baseline's is `count_lookups`, all steps to the box
exit); ``Mlookups_per_s`` divides each march's own lookups by its time, ``points_per_s``
is what users feel.

Reference render (``reference``): `shfit.render.render_reference` at 64x64 on
``make_scene("sphere_cloud", 64)``, 512 directions, the bench_render camera and sky,
each code's own renderer in its own process (results written before the worktree
comparison patched the baseline's ``transmittance`` into the current renderer).

The machine is shared: ``os.getloadavg()`` is recorded beside the numbers.

Machine: whatever runs it (recorded in the JSON); the figures quoted in the module
docstring of `shfit.transport.visibility` come from the 2-core CPU box.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from shfit.core.sh import sphere_rule
from shfit.sampling import density_samples
from shfit.scene.scenes import PAPER_RESOLUTION, make_scene
from shfit.transport import visibility as vis

from ._common import (
    REPEATS,
    ROOT,
    bench_dense,
    bench_transfer,
    cloud_points,
    finish_facts,
    gather_limit,
    machine_facts,
    results_path,
    write_json,
)

#: The march before early termination and empty-space skipping.
BASELINE_REV = "4d3d8cd"
#: The side measurement run on each code (the current tree and the baseline's worktree).
SIDE = Path(__file__).resolve().with_name("_march_side.py")


@contextlib.contextmanager
def worktree(rev: str):
    """A temporary ``git worktree`` of ``rev`` (detached), removed afterwards."""
    path = Path(tempfile.mkdtemp(prefix="shfit_baseline_")) / "tree"
    subprocess.run(["git", "worktree", "add", "--detach", str(path), rev], cwd=ROOT,
                   check=True, capture_output=True, text=True)
    try:
        yield path
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(path)], cwd=ROOT,
                       capture_output=True, text=True)
        shutil.rmtree(path.parent, ignore_errors=True)


def side(tree: Path, out: Path, quick: bool, repeats: int) -> dict:
    """`experiments._march_side` run on the ``shfit`` of ``tree`` (a subprocess, ``tree``
    first on ``PYTHONPATH`` and its working directory): its JSON, arrays loaded."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(tree)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    cmd = [sys.executable, str(SIDE), "--out", str(out), "--repeats", str(repeats)]
    subprocess.run(cmd + (["--quick"] if quick else []), cwd=tree, env=env, check=True)
    res = json.loads((out / "side.json").read_text())
    for r in res["thick"]:
        r["values"] = np.load(out / r["values"])
    res["reference"]["image"] = np.load(out / res["reference"]["image"])
    return res


def _record(t: dict, key: str) -> dict:
    stem = key[:-2]
    return {key: t["median_s"], f"{stem}_min_s": t["min_s"], f"{stem}_max_s": t["max_s"],
            "compile_s": t["compile_s"], "repeats": t["repeats"]}


def compare(rev: str, quick: bool, repeats: int) -> tuple[list[dict], dict]:
    """The thick-cloud march and the reference render, measured by `side` on the
    current tree and on a worktree of ``rev``, one after the other (not interleaved:
    two processes), joined: per cloud a row for each code with its lookups (the
    baseline's `count_lookups`, all steps to the box exit; the current
    `march_lookups`), the speedup and the largest transfer difference."""
    with tempfile.TemporaryDirectory(prefix="shfit_side_") as tmp:
        with worktree(rev) as tree:
            base = side(tree, Path(tmp) / "baseline", quick, repeats)
            if not Path(base["shfit"]).is_relative_to(tree.resolve()):
                raise RuntimeError(f"the baseline side imported {base['shfit']}, not the "
                                   f"worktree of {rev} at {tree}")
        cur = side(ROOT, Path(tmp) / "current", quick, repeats)
    rows = []
    for b, c in zip(base["thick"], cur["thick"], strict=True):
        vol = make_scene("sphere_cloud", c["res"], sigma_scale=c["sigma_scale"]).volume
        pts = density_samples(vol, c["points"], seed=0)
        dirs, _ = sphere_rule(c["directions"])
        box = vis.count_lookups(vol, pts, dirs)
        done = vis.march_lookups(vol, pts, dirs)
        V = np.asarray(vis.transmittance(vol, pts, dirs, tau_cutoff=float("inf")))
        for name, t, lookups in (("baseline", b, box), ("current", c, done)):
            run = t["median_s"]
            rows.append(dict(method=f"transfer_at[{name}]", sigma_scale=c["sigma_scale"],
                             shape=[c["res"]] * 3, points=c["points"],
                             directions=c["directions"], bands=c["bands"],
                             lookups_done=lookups, lookups_box=box,
                             **_record(t, "run_s"), points_per_s=c["points"] / run,
                             Mlookups_per_s=lookups / run / 1e6))
            print(f"thick sigma {c['sigma_scale']:4.0f} {name:8s} run {run:7.3f}s compile "
                  f"{t['compile_s']:5.2f}s {c['points'] / run:9.0f} points/s "
                  f"{lookups / run / 1e6:7.1f} M lookups/s", flush=True)
        rows[-1].update(
            speedup=b["median_s"] / c["median_s"],
            frac_rays_terminated=float(np.mean(V < np.exp(-vis.TAU_CUTOFF["float32"]))),
            max_abs_diff_vs_baseline=float(np.max(np.abs(c["values"] - b["values"]))))
    rb, rc = base["reference"], cur["reference"]
    a, b = rb["image"], rc["image"]
    ref = dict(size=rc["size"], directions=rc["directions"],
               max_abs_diff=float(np.abs(a - b).max()), max_value=float(np.abs(a).max()),
               baseline=_record(rb, "render_s"), current=_record(rc, "render_s"),
               speedup=rb["median_s"] / rc["median_s"],
               note="each code's own render_reference, in its own process")
    print(f"render_reference {rc['size']}^2 {rc['directions']} dirs: baseline "
          f"{rb['median_s']:.2f}s, current {rc['median_s']:.2f}s", flush=True)
    return rows, ref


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
    thick, reference = compare(args.baseline_rev, q, args.repeats)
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
