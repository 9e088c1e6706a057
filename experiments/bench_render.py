"""Render-time benchmark: each transfer field vs the reference vs the bare march.

Run:  python -m experiments.bench_render [--quick]
Out:  experiments/results/bench_render.json (atomic; ``--quick``:
      bench_render_quick.json), a printed table, and EXR/PNG images in
      experiments/results/bench_render_images/ (git-ignored).

For each scene (a procedural `sphere_cloud` and, when ``../shared/data`` has it, the
1/16 Disney cloud) and a sky-with-sun environment, at **one image size for every time
and every error** (``--size``, 96x96 in the full run; 32x32 with ``--quick``), it
times, after compilation and with the compile time apart (`_common.timed`: JAX's
compile events in the first call; the median of `_common.REPEATS` compiled calls,
their min-max spread beside it):

- ``bare_march``: camera rays through the density only (the floor every method pays;
  the fused march's own loop with no field), *interleaved* with the field renders it
  is compared to (`_common.interleaved`: round-robin repeats);
- ``dense``: trilinear lookups in a dense SH grid (`dense_grid_naive`, `DenseGrid`);
- ``fitted``: the paper's global polynomial (`shfit.fields.poly.fit_polynomial` on
  density-weighted samples) when `shfit.fields.poly` imports;
- ``local``: the partition-of-unity field (`shfit.fields.poly.fit_local`, default cells and
  degree) on the same samples;
- each field twice: ``<name>`` with the fused one-pass march (``fused=True``; the
  default for dense and global, not for local) and ``<name>_two_pass``
  (``fused=False``: march, record, shade the packed samples), side by side in one run;
- ``relight``: `relight` of the dense field's transfer images under a new sky (one
  matrix product);
- ``exact_sh`` and ``reference``: these shade every sample by marching hundreds of
  shadow rays, so they are rendered once (first call less its compile time), at the
  same size (no extrapolation).

Image errors (rel. MSE, PSNR, FLIP) of exact_sh, dense, fitted and local are against
the reference at the timed size (``timed_size`` = ``error_size`` in every row).
``ratios`` per scene: ``fitted_over_bare`` (target <= 1.25), ``dense_over_fitted``
(target >= 4; also against the two-pass dense render), ``local_over_bare``,
``dense_over_bare``, ``two_pass_over_fused`` per field. ``os.getloadavg()`` is recorded
at the start and the end (``machine``): the machine is shared, and the timings move with
its load.

Disney cloud: y-up, turned z-up by the proper rotation (x, y, z) -> (x, -z, y)
(`shfit.core.volume.y_up_to_z_up`), moved to a box whose longest axis spans [-1, 1]
(`normalized_box`), and ``sigma_scale`` set so the mean optical depth along the view
axis of the columns that hold any density is `TARGET_MEAN_TAU` (thick but not black).
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import jax
import numpy as np

from shfit.core import metrics as metrics
from shfit.core.volume import normalized_box, resampled, y_up_to_z_up
from shfit.fields.base import DenseGrid, Exact
from shfit.fields.dense import dense_grid_naive
from shfit.fields.poly import fit_local, fit_polynomial
from shfit.io.images import write_exr, write_png
from shfit.io.volumes import load_volume
from shfit.render import image as render
from shfit.sampling import density_samples
from shfit.scene import lighting as lighting
from shfit.scene.scenes import make_scene
from shfit.transport.visibility import transfer_at

from ._common import (
    REPEATS,
    WDAS,
    finish_facts,
    interleaved,
    log,
    machine_facts,
    results_path,
    timed,
    write_json,
)

TARGET_MEAN_TAU = 4.0
DISNEY = WDAS


def sky(sun_dir=(0.6, -0.5, 0.65)):
    return lighting.sky((0.25, 0.45, 1.0), (0.95, 0.95, 1.0), (0.35, 0.3, 0.25),
                        sun_dir=sun_dir, sun_size_deg=3.0, sun_strength=30.0)


def disney_volume(longest=None):
    v = normalized_box(y_up_to_z_up(load_volume(DISNEY)))
    if longest is not None:
        v = resampled(v, longest)
    d = np.asarray(v.density, np.float64)
    h = float(np.asarray(v.voxel_size)[1])
    col = d.sum(axis=1) * h  # optical depth per unit sigma along the view axis (y)
    sigma = TARGET_MEAN_TAU / col[col > 0].mean()
    return v.replace(sigma_scale=sigma, albedo=0.95)


def camera(size, fov=42.0):
    return render.Camera((0.35, -3.2, 0.45), (0.0, 0.0, 0.0), fov=fov, width=size,
                         height=size)


def save(img_dir, name, img):
    img = np.asarray(img)
    write_exr(img_dir / f"{name}.exr", img)
    write_png(img_dir / f"{name}.png", img)


def precompute_fields(volume, args):
    """The dense grid, and the global and the local fit on shared density samples:
    ``(fields, skipped)``, ``fields`` name -> ``(field, precompute_s)``, ``skipped`` the
    fits' row when they failed (else None)."""
    bands = args.bands
    fields = {}
    t = timed(lambda: dense_grid_naive(volume, (args.dense_res,) * 3, bands,
                                       directions=args.directions), 0)
    fields["dense"] = (DenseGrid(t.result, volume.bbox_min, volume.bbox_max), t.median_s)
    try:
        t0 = time.perf_counter()
        pts = density_samples(volume, args.fit_samples, seed=0)
        vals = jax.block_until_ready(transfer_at(volume, pts, bands,
                                                 directions=args.directions))
        shared_s = time.perf_counter() - t0
        tf = timed(lambda: fit_polynomial(pts, vals, args.degree), 0)
        fields["fitted"] = (tf.result, shared_s + tf.median_s)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # regularised cells are reported by bench_fit
            tl = timed(lambda: fit_local(pts, vals), 0)
        # the samples and their transfer are shared: local's precompute is theirs + its fit
        fields["local"] = (tl.result, shared_s + tl.median_s)
    except Exception as e:  # noqa: BLE001 - report and carry on
        log(f"fitted field skipped: {type(e).__name__}: {e}")
        return fields, dict(skipped=f"{type(e).__name__}: {e}")
    return fields, None


def field_renders(label, volume, fields, l_sh, env, cam, occ, args, img_dir, rows) -> dict:
    """Every render of the comparison interleaved with the bare march (a burst of load on
    the shared machine hits all of them), each the median of --repeats compiled calls;
    their rows into ``rows``, the fused images returned (name -> image)."""
    fns = {"bare_march": lambda: render.bare_march(volume, cam, occupancy=occ)}
    for name, (field, _) in fields.items():
        for fused, key in ((True, name), (False, f"{name}_two_pass")):
            fns[key] = (lambda f=field, fu=fused: render.render_image(
                volume, f, l_sh, cam, background=env, occupancy=occ, fused=fu))
    times = interleaved(fns, args.repeats)
    tb = times["bare_march"]
    rows["bare_march"] = dict(**tb.record("render_s"), timed_size=args.size,
                              mean_opacity=float(1 - np.mean(np.asarray(tb.result))))
    images = {}
    for name, (field, pre_s) in fields.items():
        t, t2 = times[name], times[f"{name}_two_pass"]
        img, img2 = np.asarray(t.result), np.asarray(t2.result)
        images[name] = img
        rows[name] = dict(**t.record("render_s"), precompute_s=pre_s, timed_size=args.size,
                          storage_bytes=int(field.storage_bytes), path="fused")
        save(img_dir, f"{label}_{name}_{args.size}", img)
        diff = float(np.abs(img2 - img).max() / max(float(np.abs(img2).max()), 1e-30))
        rows[f"{name}_two_pass"] = dict(**t2.record("render_s"), timed_size=args.size,
                                        path="two_pass", max_rel_diff_vs_fused=diff)
    log("renders (interleaved): " + ", ".join(f"{k} {v.median_s:.3f} s"
                                              for k, v in times.items()))
    return images


def relight_row(volume, dense, cam, occ, env2, args):
    """`relight` of the dense field's transfer images under the second sky:
    ``(transfer images, row)``."""
    ti = render.transfer_images(volume, dense, cam, occupancy=occ)
    l2 = lighting.project_sh(env2, args.bands)
    t = timed(lambda: render.relight(ti, l2, background=env2), max(args.repeats, REPEATS))
    row = dict(**t.record("render_s"), timed_size=args.size,
               note="relight of the dense field's transfer images (P @ l + bg)")
    log(f"relight {t.median_s * 1e3:.2f} ms")
    return ti, row


def exact_renders(label, volume, l_sh, env, cam, occ, args, img_dir, rows, images):
    """exact_sh and the reference, each rendered once; rows and images into ``rows``
    and ``images``."""
    bands = args.bands
    for name in ("exact_sh", "reference"):
        if name == "exact_sh":
            fn = lambda: render.render_image(  # noqa: E731
                volume, Exact(volume, bands, args.directions, args.shadow_step),
                l_sh, cam, background=env, occupancy=occ)
        else:
            fn = lambda: render.render_reference(  # noqa: E731
                volume, env, cam, directions=args.ref_directions,
                shadow_step=args.shadow_step, occupancy=occ)
        t = timed(fn, 0)
        images[name] = np.asarray(t.result)
        rows[name] = dict(**t.record("render_s"), timed_size=args.size,
                          note="rendered once (hundreds of shadow rays per sample): the "
                               "first call less its compile time")
        save(img_dir, f"{label}_{name}_{args.size}", t.result)
        log(f"{name} {t.median_s:.2f} s at {args.size}^2")


def render_ratios(rows, fields) -> dict:
    """The scene's ``ratios`` of render times (module docstring)."""
    t = {k: v["render_s"] for k, v in rows.items() if "render_s" in v}
    ratios = {}
    if "fitted" in t:
        ratios["fitted_over_bare"] = t["fitted"] / t["bare_march"]
        ratios["dense_over_fitted"] = t["dense"] / t["fitted"]
        ratios["dense_two_pass_over_fitted"] = t["dense_two_pass"] / t["fitted"]
    if "local" in t:
        ratios["local_over_bare"] = t["local"] / t["bare_march"]
    ratios["dense_over_bare"] = t["dense"] / t["bare_march"]
    for name in fields:
        ratios[f"{name}_two_pass_over_fused"] = t[f"{name}_two_pass"] / t[name]
    log("ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items()))
    return ratios


def bench_scene(label, volume, args, img_dir):
    env, env2 = sky(), sky(sun_dir=(-0.7, -0.3, 0.4))
    l_sh = lighting.project_sh(env, args.bands)
    cam = camera(args.size)
    occ = render.build_occupancy(volume)
    rows = {}
    log(f"\n== {label}: shape {volume.shape}, sigma_scale {float(volume.sigma_scale):.3g},"
        f" occupied bricks {occ.occupied_fraction:.2f}, {args.size}^2 timed and scored")

    fields, skipped = precompute_fields(volume, args)
    if skipped is not None:
        rows["fitted"] = skipped
    images = field_renders(label, volume, fields, l_sh, env, cam, occ, args, img_dir, rows)
    ti, rows["relight"] = relight_row(volume, fields["dense"][0], cam, occ, env2, args)
    exact_renders(label, volume, l_sh, env, cam, occ, args, img_dir, rows, images)
    ref = images["reference"]
    for name, img in images.items():
        if name != "reference":
            rows[name]["vs_reference"] = metrics.image_error(img, ref)[0]
            rows[name]["error_size"] = args.size
    ratios = render_ratios(rows, fields)
    return dict(shape=list(volume.shape), sigma_scale=float(volume.sigma_scale),
                samples=ti.samples, methods=rows, ratios=ratios)


def print_table(results):
    for label, res in results["scenes"].items():
        rows = res["methods"]
        floor = rows["bare_march"]["render_s"]
        print(f"\n{label}  (shape {res['shape']}, {res['samples']} shaded samples at "
              f"{results['size']}^2; times in s, ratio to the bare march)")
        print(f"{'method':<17}{'render_s':>10}{'x bare':>9}{'compile_s':>11}{'FLIP':>8}"
              f"{'PSNR':>8}")
        for name, r in rows.items():
            if "skipped" in r:
                print(f"{name:<17} skipped: {r['skipped']}")
                continue
            t = r["render_s"]
            est = " "
            comp = r.get("compile_s")
            comp = float("nan") if comp is None else comp
            vs = r.get("vs_reference", {})
            print(f"{name:<17}{t:>9.3f}{est}{t / floor:>9.2f}{comp:>11.2f}"
                  f"{vs.get('flip', float('nan')):>8.4f}{vs.get('psnr_db', float('nan')):>8.2f}")
        print("ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in res.get("ratios", {}).items()))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    p.add_argument("--out", default=None, help="results JSON (default"
                   " results/bench_render.json; bench_render_quick.json with --quick)")
    p.add_argument("--size", type=int, default=None,
                   help="image width = height, timed and scored (default 96; 32 quick)")
    a = p.parse_args(argv)
    q = a.quick
    # One size for every time and every error: the reference and exact SH shade each
    # sample with hundreds of shadow rays (about a minute per image at 96^2 on 2 busy
    # cores; tens of minutes at 256^2), so the full run times and scores at 96^2.
    a.size = a.size or (32 if q else 96)
    a.bands = 4
    a.directions = 128 if q else 256
    a.ref_directions = 256 if q else 512
    a.dense_res = 12 if q else 24
    a.fit_samples = 1000 if q else 4000
    a.degree = 4 if q else 6
    a.repeats = 2 if q else REPEATS
    a.cloud_res = 32 if q else 64
    out = Path(a.out) if a.out else results_path("bench_render", q)
    img_dir = out.parent / "bench_render_images"
    img_dir.mkdir(parents=True, exist_ok=True)
    vol = make_scene("sphere_cloud", a.cloud_res).volume
    a.shadow_step = float(np.min(np.asarray(vol.voxel_size)))  # one voxel
    machine = machine_facts()
    results = dict(machine=machine, loadavg_start=machine["loadavg_start"],
                   dtype="float32", size=a.size, timed_size=a.size, error_size=a.size,
                   bands=a.bands,
                   directions=a.directions, ref_directions=a.ref_directions,
                   dense_res=a.dense_res, quick=q, scenes={})
    results["scenes"]["sphere_cloud"] = bench_scene("sphere_cloud", vol, a, img_dir)
    if DISNEY.is_file():
        dv = disney_volume(64 if q else None)
        a.shadow_step = float(np.min(np.asarray(dv.voxel_size)))
        results["scenes"]["disney_cloud"] = bench_scene("disney_cloud", dv, a, img_dir)
    else:
        print(f"\n{DISNEY} absent: Disney cloud skipped")
        results["disney_cloud_skipped"] = f"{DISNEY} absent"
    results["loadavg_end"] = finish_facts(machine)["loadavg_end"]
    print_table(results)
    print(f"load average (1, 5, 15 min): start {results['loadavg_start']},"
          f" end {results['loadavg_end']}")
    write_json(out, results)
    print(f"\nwrote {out} and {img_dir}/")


if __name__ == "__main__":
    main()
