"""Why the dense front plateaus above the exact-SH floor (issue 11): the dense SH grid's
convergence in its node count, in field error and in image error, on the default scene
at two optical thicknesses.

Run:  python -m experiments.bench_dense_convergence [--quick] [--sigma 12,3]
Out:  experiments/results/bench_dense_convergence.json (``--quick``: ``_quick.json``)
      and a printed table.

Scene: ``configs/default.toml``'s 64^3 sphere cloud (binary sphere edges, one voxel
wide), single scattering, isotropic phase, the config's sky without a sun (the soft sky
of `bench_speed_error`), at each ``--sigma`` (``[scene] sigma_scale``; 12 is the
config's: 0.375 optical depth per voxel at density 1). For R = 16, 32, 64, 96 nodes a
side (cubic cells; 96 is finer than the volume's voxels) the swept dense grid
(`shfit.fields.dense.dense_field`, 256 directions), and at R <= 32 also the naive build (exact
transfer at each node), are:

- evaluated at 3000 random points inside the medium (density > 0.05) against the exact
  transfer there (`shfit.transport.visibility.transfer_at`, the same 256 directions): the relative
  RMS error of the DC coefficient (``dc_rel_rms``), and the trilinear lookup checked
  against scipy's ``RegularGridInterpolator`` on the same node values (``lookup_max_abs``);
- rendered at 48x48 (`shfit.render.image.render_image`): HDR-FLIP against the reference
  (384 directions) beside exact SH's (the floor).

No timed assertions; build and render seconds are recorded for orientation only.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from . import _common as C

ROOT = Path(__file__).resolve().parents[1]
NODES, NODES_QUICK = (16, 32, 64, 96), (16, 32)
SIZE, SIZE_QUICK = 48, 24
DIRECTIONS, REFERENCE_DIRECTIONS = 256, 384
POINTS = 3000


def one_sigma(sigma: float, nodes, size: int) -> dict:
    from scipy.interpolate import RegularGridInterpolator

    from shfit.app.config import load_config
    from shfit.app.run import build_camera, build_scene
    from shfit.core import metrics as metrics
    from shfit.core.volume import sample_density
    from shfit.fields.base import Exact
    from shfit.fields.dense import dense_field, grid_points
    from shfit.render import image as render
    from shfit.render.reference import render_reference
    from shfit.scene import lighting as lighting
    from shfit.transport.visibility import transfer_at

    cfg = load_config(ROOT / "configs" / "default.toml",
                      [f"scene.sigma_scale={sigma}", "scene.phase_g=0.0",
                       'light.sun_mode="map"', "light.sun_strength=0.0",
                       f"camera.width={size}", f"camera.height={size}", "render.bounces=1"])
    vol, cam, lc = build_scene(cfg).volume, build_camera(cfg), cfg.light
    env = lighting.sky(lc.zenith, lc.horizon, lc.ground, height=lc.map_height,
                       width=2 * lc.map_height)
    light = jnp.asarray(lighting.project_sh(env, 4))
    ref = np.asarray(render_reference(vol, env, cam, directions=REFERENCE_DIRECTIONS,
                                      background=env))
    exact = np.asarray(render.render_image(vol, Exact(vol, 4, DIRECTIONS), light, cam,
                                           background=env))
    floor = metrics.flip(exact, ref)[0]
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.95, 0.95, (40 * POINTS, 3)).astype(np.float32)
    pts = pts[np.asarray(sample_density(vol, jnp.asarray(pts))) > 0.05][:POINTS]
    ex = np.asarray(transfer_at(vol, jnp.asarray(pts), 4, directions=DIRECTIONS), np.float64)
    rows = []
    for R in nodes:
        for method in ("sweep", "naive") if R <= 32 else ("sweep",):
            t0 = time.perf_counter()
            f = dense_field(vol, (R, R, R), 4, method=method, directions=DIRECTIONS)
            t1 = time.perf_counter()
            img = np.asarray(render.render_image(vol, f, light, cam, background=env))
            t2 = time.perf_counter()
            ours = np.asarray(f.eval(jnp.asarray(pts)), np.float64)
            gp = np.asarray(grid_points(vol, (R, R, R)))
            axes = [gp[:, 0, 0, 0], gp[0, :, 0, 1], gp[0, 0, :, 2]]
            sp = RegularGridInterpolator(axes, np.asarray(f.values, np.float64),
                                         bounds_error=False, fill_value=None)(pts)
            dc = float(np.sqrt(np.mean((ours[:, 0] - ex[:, 0]) ** 2))
                       / np.sqrt(np.mean(ex[:, 0] ** 2)))
            r = dict(nodes=R, method=method, dc_rel_rms=dc,
                     lookup_max_abs=float(np.abs(ours - sp).max()),
                     flip=metrics.flip(img, ref)[0], flip_vs_exact_sh=metrics.flip(img, exact)[0],
                     build_s=t1 - t0, render_s=t2 - t1)
            r["x_floor"] = r["flip"] / floor
            rows.append(r)
            C.log(f"sigma {sigma:g} {method}@{R}: DC rel RMS {dc:.4f}, FLIP {r['flip']:.4f}"
                  f" ({r['x_floor']:.1f}x the floor {floor:.4f}); lookup vs scipy"
                  f" {r['lookup_max_abs']:.1e}")
    return dict(sigma_scale=sigma, points=int(pts.shape[0]), exact_sh_flip=floor, rows=rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--sigma", default="12,3")
    a = ap.parse_args(argv)
    facts = C.machine_facts()
    size = SIZE_QUICK if a.quick else SIZE
    out = dict(size=size, timed_size=size, error_size=size, directions=DIRECTIONS,
               reference_directions=REFERENCE_DIRECTIONS,
               cases=[one_sigma(float(s), NODES_QUICK if a.quick else NODES, size)
                      for s in a.sigma.split(",")])
    out["machine"] = C.finish_facts(facts)
    path = C.results_path("bench_dense_convergence", a.quick)
    C.write_json(path, out)
    C.log(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
