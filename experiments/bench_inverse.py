"""Inverse rendering: the light from one image, the density from several views, beside
Mitsuba 3 (issue 15).

Light. A cloud under a procedural sky with a sun, seen by a fitting view and a held-out
view. The target is our reference render (direct quadrature of the full map, no SH) of
the fitting view; `shfit.inverse.light.fit_light` solves for the SH light on that view's
exact-SH transfer images (`shfit.fields.base.Exact`). Reported per band count: the light's
relative error against the map's own SH projection, ``cond`` and the ridge, the change
under 1% Gaussian noise beside its bound ``sqrt(cond) * 1%`` (equilibrated coordinates),
and the held-out view relit with the recovered light against the reference (FLIP,
rel. MSE), beside the same view relit with the true projection (the SH floor).

Density. A sphere cloud at ``resolution^3`` rendered by our reference from N views
(the targets, for both methods). Ours: `shfit.inverse.light.fit_density` (Adam on
``softplus^-1(density)``, the transfer of the current density differentiated at a
16^3 grid, coarse to fine 8 -> 16 -> 32). Mitsuba 3: its volumetric inverse-rendering
tutorial's method, ``prbvolpath`` (``max_depth=2``: single scattering, as our export's
``volpath``) in ``llvm_ad_rgb``, ``mi.ad.Adam`` (lr 0.02) stepping after every view's
render, the ``sigma_t`` grid clamped at ``[1e-6, DENSITY_CLAMP]``, ``spp`` samples per
pixel at the coarse levels and 8x at the finest (as the tutorial), upsampled
trilinearly (``dr.resample``; the tutorial's ``dr.upsample``) at the same iterations as
ours; same views, same iterations. Both start from the same constant density.
Reported: per-iteration loss (each its own: ours exact MSE, Mitsuba's a Monte Carlo
estimate), time per iteration (median after the first of each level),
the recovered density's relative L2 error and mass against the truth, and, with one
common evaluator (our reference renderer), the image error of each recovered density
on the fitting views and on a held-out view.

Memory. The density fit's gradient step at 32^3 (both modes), 1 and N views (quick: N
only), with and without ``jax.checkpoint`` per view: XLA's compiled memory analysis and
the peak RSS growth of one step.

Sun. A direct sun's direction and strength from the fitting view's reference render
(`fit_light(..., fit_sun_dir=True)`): from the coarse scan's guess, from a guess 20
degrees off, and under 1% noise; the held-out view relit with the recovered sky and sun.

    python -m experiments.bench_inverse            # full: 41 min at load 20 -> 11
                                                   # (2 cores; the memory part's four
                                                   # 32^3 compiles: 13 min of it)
    python -m experiments.bench_inverse --quick    # smoke (16^3, 2 views, 4 iterations):
                                                   # *_quick.json
"""

from __future__ import annotations

import argparse
import math
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

from shfit.core.volume import Volume
from shfit.fields.base import Exact
from shfit.inverse.light import (
    DEFAULT_TRANSFER_RESOLUTION,
    default_schedule,
    fit_density,
    fit_light,
    image_loss,
    sun_channel_image,
    transfer_grid,
    volume_mass,
    with_sun_channel,
)
from shfit.render.image import Camera, TransferImages, relight, render_reference, transfer_images
from shfit.scene import lighting as L
from shfit.scene import scenes as scenes
from shfit.transport.sun import Sun

from ._common import (
    finish_facts,
    image_error,
    log,
    machine_facts,
    results_path,
    write_json,
)

#: Mitsuba's tutorial clamps its grid to ``[1e-6, 1]`` (densities of O(1)); ours too.
DENSITY_CLAMP = 1.0
#: The tutorial's Adam step on the grid values (one step after each view's render).
MITSUBA_LR = 0.02
#: The tutorial renders its finest level with 8x the coarse levels' samples per pixel.
FINEST_SPP_FACTOR = 8
#: Pixel weights of the light fit, of the cloud's coverage ``1 - T_far``: every pixel
#: alike, or the sky discounted (its full-frequency radiance is what a few SH bands
#: cannot fit; `shfit.inverse.light.fit_light`'s ``weights``).
LIGHT_WEIGHTS = {"all": None, "coverage^2": lambda c: c * c}
SKY = dict(zenith_rgb=(0.25, 0.45, 1.0), horizon_rgb=(1.0, 0.9, 0.75),
           ground_rgb=(0.25, 0.2, 0.15), sun_dir=(0.4, 0.3, 0.85), sun_strength=6.0,
           sun_size_deg=6.0)
#: The density fit's default resolution, at which its gradient step's memory is measured
#: in both modes.
MEMORY_RESOLUTION = 32
#: The direct sun of the sun-direction part (the sky then has no sun lobe).
SUN_DIR = (0.4, 0.3, 0.85)
SUN_E = (5.0, 4.6, 4.2)


def ring(n, width, *, radius=3.5, elevations=(1.2, -0.4), fov=55.0, phase=0.0):
    az = np.linspace(0.0, 2 * np.pi, n, endpoint=False) + phase
    return [Camera((radius * np.cos(a), radius * np.sin(a), elevations[i % len(elevations)]),
                   fov=fov, width=width, height=width) for i, a in enumerate(az)]


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


# --------------------------------------------------------------------------------------
# Light


def _first_bands(ti: TransferImages, bands: int) -> TransferImages:
    """The transfer images of the first ``bands`` bands (SH orders nest)."""
    return TransferImages(ti.transfer[..., :bands * bands], ti.t_far, ti.dirs, ti.albedo,
                          ti.samples)


def bench_light(vol, env, fit_cam, held_cam, bands_list, directions, rng) -> list:
    out = []
    ref_fit = np.asarray(render_reference(vol, env, fit_cam))
    ref_held = np.asarray(render_reference(vol, env, held_cam))
    field = Exact(vol, max(bands_list), directions)
    t0 = time.perf_counter()
    ti_fit_all = transfer_images(vol, field, fit_cam)
    ti_held_all = transfer_images(vol, field, held_cam)
    t_ti = time.perf_counter() - t0
    log(f"light: exact transfer images ({max(bands_list)} bands, {directions} directions)"
        f" of 2 views in {t_ti:.1f} s")
    noise = rng.standard_normal(ref_fit.shape)
    noise *= 0.01 * np.linalg.norm(ref_fit) / np.linalg.norm(noise)
    coverage = 1.0 - np.asarray(ti_fit_all.t_far, np.float64)
    for bands in bands_list:
        ti_fit, ti_held = _first_bands(ti_fit_all, bands), _first_bands(ti_held_all, bands)
        l_true = L.project_sh(env, bands)
        floor = np.asarray(relight(ti_held, l_true, background=env))
        for wname, w in LIGHT_WEIGHTS.items():
            wts = None if w is None else w(coverage)
            t0 = time.perf_counter()
            fit = fit_light(ref_fit, vol, ti_fit, fit_cam, weights=wts)
            t_fit = time.perf_counter() - t0
            fit_n = fit_light((ref_fit + noise).astype(np.float32), vol, ti_fit, fit_cam,
                              weights=wts)
            # The bound is about the perturbation: around the clean image's solution.
            z = np.asarray(fit_n.column_norms)[:, None]
            noisy_err = rel(z * np.asarray(fit_n.light_sh), z * np.asarray(fit.light_sh))
            relit = np.asarray(relight(ti_held, fit.light_sh, background=env))
            row = dict(bands=bands, weights=wname, cond=fit.cond, ridge=fit.ridge,
                       residual=fit.residual, light_rel_error=rel(fit.light_sh, l_true),
                       noisy_1pct_rel_change_equilibrated=noisy_err,
                       noisy_1pct_bound=fit_n.error_bound(0.01),
                       held_out_relit=image_error(relit, ref_held),
                       held_out_true_sh=image_error(floor, ref_held), fit_s=t_fit)
            log(f"light bands={bands} weights={wname}: cond {fit.cond:.3g} light err"
                f" {row['light_rel_error']:.3g}; 1% noise {noisy_err:.3g} <= bound"
                f" {row['noisy_1pct_bound']:.3g}; held-out FLIP relit"
                f" {row['held_out_relit']['flip']:.4f} (true SH"
                f" {row['held_out_true_sh']['flip']:.4f})")
            out.append(row)
    return out


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def bench_sun(vol, sky, fit_cam, held_cam, bands, directions, rng) -> dict:
    """The direct sun's direction and strength from one image (`fit_light`,
    ``fit_sun_dir=True``), from the coarse scan's guess and from a guess 20 degrees off.
    The target is our reference render (direct quadrature of the sky map, the exact
    shadow march for the sun) of the fitting view; the model is the view's exact-SH
    transfer images (``Exact``) and the re-marched sun channel. Reported: the
    direction's angular error, the strength's relative error, the solve's steps and
    wall time, the same under 1% noise (with the first-order bound
    ``1% / sigma_min``), and the held-out view relit with the recovered sky and sun
    against its reference. Pixel weights: ``coverage^2`` (the sky discounted)."""
    sun = Sun(SUN_DIR, SUN_E)
    ref_fit = np.asarray(render_reference(vol, sky, fit_cam, sun=sun))
    ref_held = np.asarray(render_reference(vol, sky, held_cam, sun=sun))
    field = Exact(vol, bands, directions)
    ti_fit = transfer_images(vol, field, fit_cam)
    ti_held = transfer_images(vol, field, held_cam)
    noise = rng.standard_normal(ref_fit.shape)
    noise *= 0.01 * np.linalg.norm(ref_fit) / np.linalg.norm(noise)
    off = np.cross(sun.direction, (0.0, 0.0, 1.0))
    off /= np.linalg.norm(off)
    a = math.radians(20.0)
    guess20 = math.cos(a) * sun.direction + math.sin(a) * off
    # The sky pixels discounted (what a few SH bands cannot fit; LIGHT_WEIGHTS).
    wts = LIGHT_WEIGHTS["coverage^2"](1.0 - np.asarray(ti_fit.t_far, np.float64))
    rows = []
    for name, img, init in (("scan", ref_fit, None), ("given_20deg", ref_fit, guess20),
                            ("scan_noise_1pct", (ref_fit + noise).astype(np.float32), None)):
        t0 = time.perf_counter()
        fit = fit_light(img, vol, ti_fit, fit_cam, fit_sun_dir=True, sun_dir=init,
                        weights=wts)
        wall = time.perf_counter() - t0
        sf = fit.sun_fit
        ti_h = with_sun_channel(ti_held, sun_channel_image(vol, held_cam, fit.sun_dir))
        relit = np.asarray(relight(ti_h, fit.light_sh, background=sky,
                                   sun=Sun(np.asarray(fit.sun_dir, np.float64),
                                           np.maximum(np.asarray(fit.sun_strength), 0.0))))
        row = dict(start=name, init_dir=list(sf.init_dir), dir=np.asarray(fit.sun_dir).tolist(),
                   angle_error_deg=_angle_deg(fit.sun_dir, sun.direction),
                   strength=np.asarray(fit.sun_strength).tolist(),
                   strength_rel_error=rel(fit.sun_strength, sun.irradiance),
                   light_rel_error=rel(fit.light_sh, L.project_sh(sky, bands)),
                   num_steps=sf.num_steps, result=sf.result, moved_deg=sf.moved_deg,
                   residual_init=sf.residual_init, residual=sf.residual,
                   sigma_min=sf.sigma_min,
                   first_order_bound_1pct_deg=math.degrees(sf.direction_sensitivity(0.01)),
                   cond=fit.cond, wall_s=wall, solve_s=sf.wall_s,
                   held_out_relit=image_error(relit, ref_held))
        log(f"sun [{name}]: angle error {row['angle_error_deg']:.4f} deg, strength err"
            f" {row['strength_rel_error']:.3g}, {sf.num_steps} LM steps, {wall:.1f} s;"
            f" held-out FLIP {row['held_out_relit']['flip']:.4f}")
        rows.append(row)
    return dict(sun_dir=sun.direction.tolist(), sun_irradiance=list(SUN_E), bands=bands,
                directions=directions, weights="coverage^2", rows=rows)


# --------------------------------------------------------------------------------------
# Density: memory of the gradient step


def bench_memory(env, res, width, bands, directions, views_list, sigma_scale) -> list:
    """Compiled memory of `fit_density`'s gradient step (loss and gradient of the image
    loss through the renderer and the differentiated transfer grid) at ``res^3`` (the
    default 32^3 in both modes), with and without ``jax.checkpoint`` per view, for
    several view counts of ``width^2`` pixels: XLA's ``memory_analysis()`` of the
    compiled step (temporaries, arguments, outputs; shapes only, so the targets are
    zeros), and the process's peak RSS growth over one run of the checkpointed step
    with the most views (``ru_maxrss``: a lower bound, the peak may have been reached
    before)."""
    dt = jnp.float32
    truth = scenes.sphere_cloud(res, n_spheres=12, sigma_scale=sigma_scale, albedo=0.9,
                                seed=3).volume
    cams = ring(max(views_list), width)
    lo, hi = jnp.asarray(truth.bbox_min, dt), jnp.asarray(truth.bbox_max, dt)
    l_sh = L.project_sh(env, bands).astype(dt)
    theta = jnp.full(truth.shape, -3.0, dt)
    rows = []
    for n in views_list:
        tg = [(c, jnp.zeros((width, width, 3), dt)) for c in cams[:n]]
        for ckpt in (True, False):
            def loss(th, tg=tg, ckpt=ckpt):
                vol = Volume(jax.nn.softplus(th), lo, hi, truth.sigma_scale, truth.albedo)
                field = transfer_grid(vol, min(res, DEFAULT_TRANSFER_RESOLUTION), bands,
                                      directions=directions)
                return image_loss(vol, field, l_sh, tg, background=env, checkpoint=ckpt)

            t0 = time.perf_counter()
            compiled = jax.jit(jax.value_and_grad(loss)).lower(theta).compile()
            t_c = time.perf_counter() - t0
            m = compiled.memory_analysis()
            row = dict(resolution=res, width=width, views=n, checkpoint=ckpt, compile_s=t_c,
                       temp_bytes=int(m.temp_size_in_bytes),
                       argument_bytes=int(m.argument_size_in_bytes),
                       output_bytes=int(m.output_size_in_bytes),
                       generated_code_bytes=int(m.generated_code_size_in_bytes))
            if ckpt and n == max(views_list):
                before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                t0 = time.perf_counter()
                jax.block_until_ready(compiled(theta))
                row["step_s"] = time.perf_counter() - t0
                row["ru_maxrss_growth_bytes"] = 1024 * int(
                    resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before)
            log(f"memory: {n} views, checkpoint={ckpt}: temporaries"
                f" {row['temp_bytes'] / 2**20:.1f} MiB (compiled in {t_c:.1f} s)")
            rows.append(row)
    return rows


# --------------------------------------------------------------------------------------
# Density: Mitsuba 3


def mitsuba_fit(truth: Volume, env, cams, targets, sched, *, spp, lr, init_density,
                variant="llvm_ad_rgb"):
    import drjit as dr

    from shfit.interop.mitsuba import set_variant, to_mitsuba_dict

    mi = set_variant(variant)
    r0 = sched[0][0]
    start = Volume(np.full((r0,) * 3, init_density, np.float32), truth.bbox_min,
                   truth.bbox_max, truth.sigma_scale, truth.albedo)
    d = to_mitsuba_dict(start, env, cams[0], spp=spp, max_depth=2, variant_hint=variant)
    d["integrator"] = {"type": "prbvolpath", "max_depth": 2}
    scene = mi.load_dict(d)
    sensors = [mi.load_dict(to_mitsuba_dict(start, env, c, spp=spp, variant_hint=variant)
                            ["sensor"]) for c in cams]
    refs = [mi.TensorXf(np.asarray(t, np.float32)) for t in targets]
    params = mi.traverse(scene)
    key = next(k for k in params.keys() if k.endswith("sigma_t.data"))
    opt = mi.ad.Adam(lr=lr)
    opt[key] = params[key]
    params.update(opt)
    losses, seconds = [], []
    for level, (res, n_it) in enumerate(sched):
        if level > 0:
            opt[key] = dr.resample(opt[key], (res, res, res, 1), filter="linear",
                                   boundary="nearest")
            params.update(opt)
        # The tutorial's schedule: spp at the coarse levels, 8 x spp at the finest.
        level_spp = spp * (FINEST_SPP_FACTOR if level == len(sched) - 1 else 1)
        for _ in range(n_it):
            t0 = time.perf_counter()
            total = 0.0
            for i, (s, ref) in enumerate(zip(sensors, refs, strict=True)):
                img = mi.render(scene, params, sensor=s, spp=level_spp,
                                seed=len(losses) * len(cams) + i)
                loss = dr.mean(dr.square(img - ref))
                dr.backward(loss)
                total += (float(loss.array[0]) if hasattr(loss, "array")
                          else float(loss[0])) / len(cams)
                opt.step()  # the tutorial steps after every view
                opt[key] = dr.clip(opt[key], 1e-6, DENSITY_CLAMP)
                params.update(opt)
            dr.eval(params[key])
            seconds.append(time.perf_counter() - t0)
            losses.append(total)
            log(f"  mitsuba it {len(losses)}: loss {total:.4g} ({seconds[-1]:.2f} s)")
    zyx = np.array(params[key], np.float32)[..., 0]
    dens = np.ascontiguousarray(zyx.transpose(2, 1, 0))
    return dict(volume=Volume(dens, truth.bbox_min, truth.bbox_max, truth.sigma_scale,
                              truth.albedo), loss=losses, seconds=seconds)


def per_iteration(seconds, sched) -> float:
    """Median seconds of the iterations that are not the first of a level."""
    starts, i = set(), 0
    for _, n in sched:
        starts.add(i)
        i += n
    s = [t for j, t in enumerate(seconds) if j not in starts]
    return float(np.median(s)) if s else float("nan")


def evaluate(vol, truth, env, cams, targets, held_cam, held_ref) -> dict:
    """One evaluator for both methods: our reference render of the recovered density."""
    fit_err = [image_error(np.asarray(render_reference(vol, env, c)), t)
               for c, t in zip(cams, targets, strict=True)]
    held = image_error(np.asarray(render_reference(vol, env, held_cam)), held_ref)
    d = np.asarray(vol.density, np.float64)
    t = np.asarray(truth.density, np.float64)
    return dict(density_rel_l2=rel(d, t), mass_rel_error=volume_mass(vol) / volume_mass(truth) - 1,
                fit_views_flip=float(np.mean([e["flip"] for e in fit_err])),
                fit_views_rel_mse=float(np.mean([e["rel_mse"] for e in fit_err])),
                held_out=held)


def bench_density(args, env) -> dict:
    res = args.resolution
    truth = scenes.sphere_cloud(res, n_spheres=12, sigma_scale=args.sigma_scale,
                                albedo=0.9, seed=3).volume
    cams = ring(args.views, args.width)
    held_cam = ring(1, args.width, elevations=(0.5,), phase=math.pi / args.views)[0]
    t0 = time.perf_counter()
    targets = [np.asarray(render_reference(truth, env, c)) for c in cams]
    held_ref = np.asarray(render_reference(truth, env, held_cam))
    log(f"density: {args.views} targets {args.width}^2 rendered in"
        f" {time.perf_counter() - t0:.1f} s")
    sched = default_schedule(res, args.iterations)
    memory = bench_memory(env, MEMORY_RESOLUTION, args.width, args.bands,
                          args.transfer_directions, args.memory_views, args.sigma_scale)
    ours = fit_density(list(zip(cams, targets, strict=True)), env,
                       bbox=(truth.bbox_min, truth.bbox_max), resolution=res,
                       iterations=args.iterations, learning_rate=args.lr,
                       sigma_scale=float(truth.sigma_scale), albedo=float(truth.albedo),
                       bands=args.bands, init_density=args.init_density,
                       transfer_directions=args.transfer_directions,
                       on_iteration=lambda st: log(f"  ours it {len(st.loss)}: loss"
                                                   f" {st.loss[-1]:.4g}"
                                                   f" ({st.seconds[-1]:.2f} s)"))
    out = dict(resolution=res, views=args.views, width=args.width,
               iterations=args.iterations, schedule=sched, init_density=args.init_density,
               sigma_scale=args.sigma_scale, truth_mass=volume_mass(truth),
               memory=memory)
    out["ours"] = dict(loss=ours.loss.tolist(), seconds=ours.seconds.tolist(),
                       time_per_iteration_s=ours.time_per_iteration,
                       final_loss=ours.final_loss, learning_rate=args.lr, bands=args.bands,
                       transfer_directions=args.transfer_directions,
                       **evaluate(ours.volume, truth, env, cams, targets, held_cam, held_ref))
    o = out["ours"]
    log(f"ours: loss {ours.loss[0]:.3g} -> {ours.final_loss:.3g}, {o['time_per_iteration_s']:.3f}"
        f" s/it, density err {o['density_rel_l2']:.3f}, mass {o['mass_rel_error']:+.3f},"
        f" held-out FLIP {o['held_out']['flip']:.4f}")
    try:
        mit = mitsuba_fit(truth, env, cams, targets, sched, spp=args.spp, lr=MITSUBA_LR,
                          init_density=args.init_density)
    except Exception as e:  # noqa: BLE001 - record why Mitsuba could not run
        out["mitsuba"] = dict(error=f"{type(e).__name__}: {e}")
        log(f"mitsuba: {out['mitsuba']['error']}")
        return out
    out["mitsuba"] = dict(loss=mit["loss"], seconds=mit["seconds"], spp=args.spp,
                          spp_finest=args.spp * FINEST_SPP_FACTOR,
                          learning_rate=MITSUBA_LR, variant="llvm_ad_rgb",
                          integrator="prbvolpath max_depth=2",
                          time_per_iteration_s=per_iteration(mit["seconds"], sched),
                          **evaluate(mit["volume"], truth, env, cams, targets, held_cam,
                                     held_ref))
    m = out["mitsuba"]
    log(f"mitsuba: loss {m['loss'][0]:.3g} -> {m['loss'][-1]:.3g},"
        f" {m['time_per_iteration_s']:.3f} s/it, density err {m['density_rel_l2']:.3f},"
        f" mass {m['mass_rel_error']:+.3f}, held-out FLIP {m['held_out']['flip']:.4f}")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run (< 3 min)")
    args = ap.parse_args()
    q = args.quick
    args.resolution = 16 if q else 32
    # quick: 2 views (the compile of the gradient step, the quick run's largest cost,
    # grows with the views it unrolls)
    args.views = 2 if q else 4
    args.width = 16 if q else 32
    args.iterations = 4 if q else 30
    args.spp = 2 if q else 8
    args.bands = 3
    args.lr = 0.2
    args.init_density = 0.02
    args.sigma_scale = 4.0
    args.transfer_directions = 16 if q else 32
    # Compiled memory of the gradient step: 1 and N views, with and without checkpoint
    # (quick: N views only, each of its four compiles being a third to half of the quick
    # run's compile time; both checkpoint modes and the RSS step still run).
    args.memory_views = (args.views,) if q else (1, args.views)
    facts = machine_facts()
    rng = np.random.default_rng(15)
    env = L.sky(**SKY, height=64, width=128)
    lres = 16 if q else 32
    lvol = scenes.sphere_cloud(lres, n_spheres=12, sigma_scale=6.0, albedo=0.9, seed=1).volume
    lw = 24 if q else 64
    ldirs = 32 if q else 256
    fit_cam, held_cam = ring(2, lw, elevations=(0.8, 0.2), fov=45.0)
    result = dict(facts=facts, light=dict(
        resolution=lres, width=lw, directions=ldirs,
        rows=bench_light(lvol, env, fit_cam, held_cam, (2, 3) if q else (2, 3, 4), ldirs,
                         rng)))
    sky = L.sky(**dict(SKY, sun_dir=None), height=64, width=128)  # the sun: direct
    result["light"]["sun"] = bench_sun(lvol, sky, fit_cam, held_cam, 3, ldirs, rng)
    finish_facts(facts)
    write_json(results_path("bench_inverse", q), result)
    result["density"] = bench_density(args, env)
    path = results_path("bench_inverse", q)
    finish_facts(facts)
    write_json(path, result)
    log(f"wrote {path} (dtype {jnp.zeros(()).dtype}, jax {jax.__version__})")


if __name__ == "__main__":
    main()
