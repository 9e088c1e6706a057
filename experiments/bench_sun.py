"""The direct sun and the Henyey-Greenstein phase: what they cost, and re-lighting a
fixed view under a new sun against Mitsuba 3's re-render at equal FLIP (issue 14).

Run:  python -m experiments.bench_sun [--quick] [--size N]
Out:  experiments/results/bench_sun.json (``--quick``: bench_sun_quick.json) and a
      printed summary.

Scene: ``configs/default.toml`` (64^3 sphere cloud, sky + direct sun, g = 0.6), at
``--size`` pixels square (64 by default; 32 with ``--quick``).

1. **Render cost of each term** (`_common.interleaved`, the median of `_common.REPEATS`
   compiled calls, round-robin): the dense grid and the global polynomial rendered
   isotropic without a sun (the light folded into the field, 3 channels a step), with
   the phase only (per-ray effective light, ``K`` channels a step; the global
   polynomial folds it into its per-ray Chebyshev coefficients), with the sun only
   (one more scalar lookup a step) and with both; ``bare_march`` beside them.
2. **Re-lighting under a new sun direction**: the time to build the dense grid's sun
   transmittance for the new direction (one sweep) plus the render, and the FLIP of
   that image against our pixel-averaged reference (`_common.pixel_reference`) for the
   new sun; then Mitsuba 3 (``volpath`` max_depth 2, ``hg``, ``directional``) swept over
   spp and timed at the spp where its FLIP against the same reference first reaches
   ours (`_common.mitsuba_match`, ``independent`` sampler).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from shfit.app.config import load_config
from shfit.app.run import RunSetup, dense_resolution
from shfit.fields.dense import dense_field
from shfit.fields.poly import fit_polynomial
from shfit.render import image as render
from shfit.sampling import density_samples
from shfit.transport.sun import Sun, sun_grid
from shfit.transport.visibility import transfer_at

from . import _common as C

#: The second sun of the re-lighting test (the config's is [0.5, -0.4, 0.75]).
NEW_SUN_DIR = (-0.6, 0.3, 0.55)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--size", type=int, default=None)
    args = ap.parse_args(argv)
    size = args.size or (32 if args.quick else 64)
    repeats = 2 if args.quick else C.REPEATS
    facts = C.machine_facts()
    cfg = load_config(C.ROOT / "configs" / "default.toml",
                      [f"camera.width={size}", f"camera.height={size}"])
    setup = RunSetup.from_config(cfg, probes=False)
    vol, cam, g = setup.volume, setup.camera, setup.phase_g
    sun = setup.sun
    kw = dict(background=setup.env, **setup.render_kw)
    res = dense_resolution(cfg, vol)
    dense = dense_field(vol, res, setup.bands, **setup.transfer_kw)
    pts = density_samples(vol, cfg.sampling.count, seed=0)
    glob = fit_polynomial(pts, transfer_at(vol, pts, setup.bands, **setup.transfer_kw),
                          cfg.fit.degree)
    T_dense = sun_grid(vol, res, sun.direction)
    T_vox = sun_grid(vol, vol.shape, sun.direction)
    l = setup.light_sh

    def r(field, T, **lit):
        return lambda: render.render_image(vol, field, l, cam, sun_field=T, **lit, **kw)

    fns = {"bare_march": lambda: render.bare_march(vol, cam, **setup.render_kw)}
    for name, field, T in (("dense", dense, T_dense), ("global", glob, T_vox)):
        fns[f"{name}_iso"] = r(field, None)
        fns[f"{name}_phase"] = r(field, None, phase_g=g)
        fns[f"{name}_sun"] = r(field, T, sun=sun)
        fns[f"{name}_phase_sun"] = r(field, T, phase_g=g, sun=sun)
    C.log(f"render costs ({size}x{size}, {repeats} repeats, interleaved) ...")
    tm = C.interleaved(fns, repeats=repeats)
    costs = {k: t.record("render_s") for k, t in tm.items()}
    for k, t in tm.items():
        C.log(f"  {k:18s} {t.median_s * 1e3:8.1f} ms (compile {t.compile_s:.1f} s)")

    # Re-lighting a fixed view under a new sun direction.
    new_sun = Sun(NEW_SUN_DIR, sun.irradiance)
    lit = dict(phase_g=g, sun=new_sun)
    C.log("pixel-averaged reference for the new sun ...")
    ref = C.pixel_reference(vol, setup.env, cam, directions=cfg.render.reference_directions,
                            shadow_step=setup.vis_step, step=setup.render_step, **lit)
    sweep_t = C.timed(lambda: sun_grid(vol, res, new_sun.direction), repeats=repeats)
    T_new = sweep_t.result
    rend_t = C.timed(lambda: render.render_image(vol, dense, l, cam, sun_field=T_new, **lit,
                                                 **kw), repeats=repeats)
    ours = C.image_error(np.asarray(rend_t.result), ref.result)
    relight = dict(sun_dir=list(NEW_SUN_DIR), sweep=sweep_t.record("sweep_s"),
                   render=rend_t.record("render_s"),
                   total_s=sweep_t.median_s + rend_t.median_s, image=ours,
                   sun_grid_resolution=list(res), reference_s=ref.median_s)
    C.log(f"  ours: sweep {sweep_t.median_s * 1e3:.1f} ms + render"
          f" {rend_t.median_s * 1e3:.1f} ms, FLIP {ours['flip']:.4f}")
    spps = [1, 2, 4, 8, 16, 32] if args.quick else [1, 2, 4, 8, 16, 32, 64, 128]
    mit = None
    try:
        sw = C.mitsuba_sweep(vol, setup.env, cam, ref.result, spps, samplers=("independent",),
                             **lit)
        mit = dict(sweep=C.public_sweep(sw),
                   match=C.mitsuba_match(sw, vol, setup.env, cam, ref.result, ours["flip"],
                                         repeats=repeats, **lit))
    except ImportError as e:
        C.log(f"  mitsuba unavailable: {e}")
    out = dict(config="configs/default.toml", size=[size, size], phase_g=g,
               sun=dict(direction=np.asarray(sun.direction).tolist(),
                        irradiance=np.asarray(sun.irradiance).tolist()),
               render_costs=costs, relight=relight, mitsuba=mit,
               machine=C.finish_facts(facts), finished=time.strftime("%Y-%m-%d %H:%M:%S"))
    path = C.results_path("bench_sun", args.quick)
    C.write_json(path, out)
    C.log(f"wrote {path}")


if __name__ == "__main__":
    main()
