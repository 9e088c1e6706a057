"""The light from one image under the forward physics: HG phase, a direct sun and bounces
(issue 27, item 1).

A held-out cloud (`shfit.scene.scenes.cumulus`, albedo 0.95, not the default scene)
under a procedural sky, optionally with a direct sun, at HG g in {0, 0.6} and
``bounces`` in {1, 3, "all"}. The target is rendered at finer settings than the fit's
model, as `shfit run` renders its reference: direct quadrature of the full sky map
(`shfit.render.reference.render_reference`, ``REFERENCE_DIRECTIONS`` directions, the
exact sun march) plus the bounce light of a grid twice as fine as the model's, at the
volume's own voxels (`shfit.fields.multiscatter.bounces_transfer`, for ``"all"`` solved to
``REFERENCE_MS_TOL``), lit by the sky's SH projection. The fit
(`shfit.inverse.light.fit_light`) models the same view with its exact-SH transfer
images (``MODEL_DIRECTIONS`` directions) and the bounce light of the coarser grid
(`shfit.inverse.bounce_images`, ``"all"`` to ``MODEL_MS_TOL``): one linear solve, one
factor for the three colours.

Two models are fitted to each target: **physics** (the target's g, sun and bounces:
what ``shfit invert`` now builds from the config) and **isotropic single scattering**
(g = 0, no bounces, the sun's channel kept where there is one: the model ``shfit
invert`` used before, which refused g != 0 and ignored ``bounces``). Reported per case:
the light's relative error on bands 0-1 (the issue's target: <= 5% at g = 0.6 with 3
bounces) and on all bands against the sky's own SH projection, the DC term's relative
error, the sun strength's, the equilibrated Gram's ``cond``, the ridge, the residual,
the fitted image against the target (relative MSE on the cloud's pixels) and the time
of the model (transfer images, bounce grid, bounce images) and of the solve. The target
and the fit have a black background (``background=None`` / ``background=False``): the
image is the cloud's own light, so the sky's full-frequency radiance, which a few SH
bands cannot fit, does not enter (`bench_inverse` weighs it down instead).

Float32 by default; ``--x64`` runs the same in float64 (``*_float64.json``). In float32
the direct sun at g = 0.6 is nearly a combination of the SH columns in a narrow view
(cond above `shfit.fields.poly.gram.COND_LIMIT_F32`), so the automatic ridge trades
the light's accuracy for stability; the JSON says where.

    python -m experiments.bench_inverse_physics          # ~10 min on 2 cores
    python -m experiments.bench_inverse_physics --x64    # the same in float64
    python -m experiments.bench_inverse_physics --quick  # smoke: 16^3, 24^2, 2 cases
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

#: The sky of the cases (no sun lobe: the sun is direct where there is one).
SKY = dict(zenith_rgb=(0.25, 0.45, 1.0), horizon_rgb=(1.0, 0.9, 0.75),
           ground_rgb=(0.25, 0.2, 0.15), sun_dir=None)
SUN_DIR = (0.4, 0.3, 0.85)
SUN_E = (5.0, 4.6, 4.2)
BANDS = 4  # the default config's
#: Quadrature directions of the model's exact-SH transfer and of the target's reference.
MODEL_DIRECTIONS = 256  # the default config's [visibility] directions
REFERENCE_DIRECTIONS = 512
#: Relative residuals of the converged bounce solves (the model's: the run's default).
MODEL_MS_TOL = 1e-3
REFERENCE_MS_TOL = 1e-4
#: The issue's target: bands 0-1 within 5% at g = 0.6 with 3 bounces.
TARGET_BANDS01 = 0.05
CLOUD_T_FAR = 0.999


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _first_bands(ti, bands: int, of: int):
    """``ti`` (of ``of`` bands) cut to its first ``bands`` bands (SH orders nest), the
    sun's channel kept."""
    from shfit.render.image import TransferImages

    K, k = of * of, bands * bands
    tr = ti.transfer[..., :k]
    if ti.has_sun:
        tr = np.concatenate([tr, ti.transfer[..., K:K + 1]], axis=-1)
    return TransferImages(jax.numpy.asarray(tr), ti.t_far, ti.dirs, ti.albedo, ti.samples,
                          ti.has_sun)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run (< 2 min)")
    ap.add_argument("--x64", action="store_true", help="float64 throughout")
    args = ap.parse_args()
    if args.x64:
        jax.config.update("jax_enable_x64", True)

    import jax.numpy as jnp

    from shfit.core.volume import Volume
    from shfit.fields.base import Exact
    from shfit.fields.multiscatter import bounces_transfer
    from shfit.inverse import bounce_images, fit_light, forward_image
    from shfit.render.image import Camera, ms_image, transfer_images
    from shfit.render.reference import render_reference
    from shfit.scene import lighting as L
    from shfit.scene import scenes
    from shfit.transport.sun import Sun

    from ._common import finish_facts, log, machine_facts, results_path, write_json

    q = args.quick
    dt = jnp.float64 if args.x64 else jnp.float32
    res, width = (16, 24) if q else (32, 48)
    # the model's bounce grid half the volume's voxels (as `shfit invert` takes the run's
    # reference grid, twice [render] ms_resolution), the target's the voxels themselves
    ms_res = res // 2
    vol = scenes.cumulus(res, n_spheres=10, sigma_scale=8.0, albedo=0.95, seed=5).volume
    vol = Volume(jnp.asarray(vol.density, dt), vol.bbox_min, vol.bbox_max,
                 vol.sigma_scale, vol.albedo)
    cam = Camera((0.3, -3.4, 0.9), fov=45.0, width=width, height=width)
    full = L.sky(**SKY, height=64, width=128)
    # the band-limited sky: the full sky's BANDS-band projection as a map (non-negative
    # here), whose own projection is then the whole truth
    d = L.pixel_directions(64, 128)
    bl_map = np.asarray(L.sh_radiance(L.project_sh(full, BANDS), d), np.float32)
    assert bl_map.min() >= 0.0, bl_map.min()
    skies = {"sh": L.Environment(jnp.asarray(bl_map)), "full": full}
    sun = Sun(SUN_DIR, SUN_E)
    cases = ([("sh", 0.6, 3, True), ("full", 0.0, 1, False)] if q else
             [(k, g, n, s) for k in ("sh", "full") for s in (False, True) for g in (0.0, 0.6)
              for n in (1, 3, "all")])
    facts = machine_facts()
    facts["dtype"] = "float64" if args.x64 else "float32"
    result = dict(machine=facts, settings=dict(
        cloud=dict(kind="cumulus", resolution=res, n_spheres=10, sigma_scale=8.0,
                   albedo=0.95, seed=5),
        camera=dict(width=width, fov=45.0), bands=BANDS, model_directions=MODEL_DIRECTIONS,
        reference_directions=REFERENCE_DIRECTIONS, model_ms_resolution=ms_res,
        reference_ms_resolution=2 * ms_res, model_ms_tol=MODEL_MS_TOL,
        reference_ms_tol=REFERENCE_MS_TOL, background=None, sun_dir=SUN_DIR,
        sun_irradiance=SUN_E, target_bands01=TARGET_BANDS01), cases=[])

    field = Exact(vol, BANDS, MODEL_DIRECTIONS)
    t0 = time.perf_counter()
    ti = {False: transfer_images(vol, field, cam), True: transfer_images(vol, field, cam, sun=sun)}
    t_ti = time.perf_counter() - t0
    log(f"exact transfer images (with and without the sun's channel): {t_ti:.1f} s")
    cloud = np.asarray(ti[False].t_far) < CLOUD_T_FAR

    for sky_name, g, n, with_sun in cases:
        env = skies[sky_name]
        l_true = np.asarray(L.project_sh(env, BANDS), np.float64)
        l_sh = jnp.asarray(l_true, dt)
        s = sun if with_sun else None
        sd = None if s is None else s.direction
        name = f"sky={sky_name} g={g:g} bounces={n} sun={'direct' if with_sun else 'none'}"
        t0 = time.perf_counter()
        target = np.asarray(render_reference(vol, env, cam, directions=REFERENCE_DIRECTIONS,
                                             phase_g=g, sun=s, background=None),
                            np.float64)
        extra, ms_info, t_ms = (), {}, 0.0
        if n != 1:
            ref_b = bounces_transfer(vol, 2 * ms_res, BANDS, n, phase_g=g, sun_dir=sd,
                                     tol=REFERENCE_MS_TOL)
            for grid, gx in ((ref_b.diffuse, 0.0), (ref_b.forward, g)):
                if grid is not None:
                    target = target + np.asarray(ms_image(vol, grid, l_sh, cam, sun=s,
                                                          phase_g=gx), np.float64)
        t_target = time.perf_counter() - t0
        if n != 1:
            t0 = time.perf_counter()
            b = bounces_transfer(vol, ms_res, BANDS, n, phase_g=g, sun_dir=sd,
                                 tol=MODEL_MS_TOL)
            extra = bounce_images(vol, b, cam, phase_g=g, sun=s)
            t_ms = time.perf_counter() - t0
            if b.solve is not None:
                ms_info = b.solve.as_dict()
        img = jnp.asarray(target, dt)
        row = dict(sky=sky_name, phase_g=g, bounces=n, sun="direct" if with_sun else None,
                   target_s=t_target, model_transfer_images_s=t_ti, model_bounces_s=t_ms,
                   model_ms_solve=ms_info or None)
        for model, nb, kw in (("physics", BANDS, dict(phase_g=g, extra_images=extra)),
                              ("physics_bands2", 2, dict(phase_g=g, extra_images=tuple(
                                  (_first_bands(t, 2, BANDS), gx) for t, gx in extra))),
                              ("isotropic_single", BANDS, dict(phase_g=0.0))):
            t0 = time.perf_counter()
            fit = fit_light(img, vol, _first_bands(ti[with_sun], nb, BANDS), cam,
                            background=False, sun_dir=sd, **kw)
            jax.block_until_ready(fit.light_sh)
            t_fit = time.perf_counter() - t0
            lf = np.asarray(fit.light_sh, np.float64)
            again = np.asarray(forward_image(
                _first_bands(ti[with_sun], nb, BANDS), fit.light_sh, phase_g=kw["phase_g"],
                extra_images=kw.get("extra_images", ()), background=None,
                sun=None if s is None else Sun(s.direction, np.maximum(
                    np.asarray(fit.sun_strength, np.float64), 0.0))), np.float64)
            err = (again - target)[cloud]
            r = dict(bands=nb, bands01_rel_error=_rel(lf[:4], l_true[:4]),
                     light_rel_error=_rel(lf, l_true[:nb * nb]),
                     dc_rel_error=[float(v) for v in (lf[0] - l_true[0]) / l_true[0]],
                     sun_rel_error=None if s is None else _rel(fit.sun_strength, SUN_E),
                     cond=float(fit.cond), ridge=float(fit.ridge),
                     residual=float(fit.residual),
                     image_rel_mse_cloud=float(np.mean(err ** 2)
                                               / np.mean(target[cloud] ** 2)),
                     fit_s=t_fit)
            row[model] = r
            log(f"{name} {model}: bands 0-1 {r['bands01_rel_error']:.3g}, all"
                f" {r['light_rel_error']:.3g}, DC {np.round(r['dc_rel_error'], 3)}, sun"
                f" {r['sun_rel_error'] if s is None else round(r['sun_rel_error'], 4)},"
                f" cond {r['cond']:.3g} ridge {r['ridge']:.2g}, image rel. MSE"
                f" {r['image_rel_mse_cloud']:.2g}, fit {t_fit:.2f} s")
        if g == 0.6 and n == 3:  # the case, per sky
            row["meets_target"] = row["physics"]["bands01_rel_error"] <= TARGET_BANDS01
        result["cases"].append(row)
        finish_facts(facts)
        write_json(results_path("bench_inverse_physics" + ("_float64" if args.x64 else ""),
                             q), result)
    log(f"wrote {results_path('bench_inverse_physics' + ('_float64' if args.x64 else ''), q)}")


if __name__ == "__main__":
    main()
