"""What tests and benchmarks share: the agreement of our renderer with Mitsuba 3.

``tests/interop/test_mitsuba.py`` checks our reference (plus the bounces of multiple
scattering) against Mitsuba's ``volpath`` with these budgets and allowances, and
``experiments/mitsuba_allowances.py`` measures where the allowances come from with the
same scenes, light, camera and our image computed the same way; both import them from
here. The invariant itself is stated in the test module's docstring.

- the settings: `VARIANT`, `SEEDS`, `SPP`, `SIZE`, `SUPERSAMPLE`, `DIRECTIONS`, the
  budgets (`REF_REL_BIAS`, `GLOBAL_REL_BIAS`, `FOOTPRINT_FACTOR`) and the pass rule
  (`Z_PASS`, `MIN_PASS_FRACTION`, `Z_MAX`, `OUTLIER_REL`, `Z_GLOBAL`); the direct sun
  (`SUN_DIR`, `SUN_IRRADIANCE`); the small multiple-scattering cases (`MS_SMALL`,
  `MS_SMALL_DIRECTIONS`, `MS_SCENES`, `ms_scene`) and their allowances
  (`BOUNCE_GRID_ALLOWANCE`, `SIMILARITY_ALLOWANCE`, `NEGATIVE_G_ALLOWANCE`,
  `bounce_allowance`);
- the scene pieces: `agreement_sky`, `agreement_camera`;
- our side: `pixel_image` (our reference in Mitsuba's pixels, plus ``extra``),
  `pixel_visibility` (its costly part, shared by every light of a medium and view),
  `fine_camera`,
  `bounces_extra` (our bounces 2..N as that ``extra``), `footprint_residual`,
  `reference_budget`, `covered_pixels`;
- the check: `agreement_check` (the three conditions of the invariant, a summary).

Import-cheap: nothing here imports Mitsuba (the caller renders Mitsuba's side with
`shfit.interop.mitsuba`), and jax-using layers are imported inside the functions.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

VARIANT = "scalar_rgb"

#: Mitsuba renders per scene and samples per pixel in each (independent seeds).
SEEDS = 16
SPP = 16
#: Image size of the agreement tests, and our sub-pixel grid per pixel.
SIZE = 24
SUPERSAMPLE = 2
#: Our reference's directions in the agreement tests.
DIRECTIONS = 128
#: Relative bias budget of our reference per pixel at ``DIRECTIONS`` directions and the
#: default half-voxel steps. Measured (2-core CPU, float32, this test's scenes, camera
#: and sky, 24^2 with 2x2 sub-pixels) against the same reference at 1024 directions:
#: per-pixel relative difference p99 0.27% (blob), 1.85% (sphere_cloud), 0.80%
#: (wdas_cloud at 48 voxels), max 2.9%. With the phase integrated directly (blob, the same
#: measurement against 1024 directions): hg g = 0.6 p99 0.72% (max 0.93%),
#: g = -0.3 p99 0.21%; the direct sun behind the blob at g = 0.6 p99 0.53% (max 0.78%),
#: at g = 0 p99 0.10%; sphere_cloud at g = 0.6 p99 1.32% (max 2.4%).
REF_REL_BIAS = 0.02
#: The same for the image as a whole (the signed sum over the pixels): measured
#: -0.009% (blob), -0.009% (sphere_cloud), -0.015% (wdas_cloud); the budget is 13 times
#: the largest. HG and the direct sun (blob): +0.023% (g = 0.6), -0.012% (g = -0.3),
#: +0.018% (sun, g = 0.6), -0.001% (sun, g = 0); sphere_cloud at g = 0.6 +0.010%:
#: within the same budget.
GLOBAL_REL_BIAS = 2e-3
#: Safety factor on the Laplacian estimate of the residual footprint error (the
#: estimate is exact for a quadratic image and rough at silhouettes).
FOOTPRINT_FACTOR = 2.0
Z_PASS = 3.0
MIN_PASS_FRACTION = 0.97
Z_MAX = 6.0
OUTLIER_REL = 0.05
Z_GLOBAL = 4.0

#: The direct sun of the sun and multiple-scattering tests: behind the blob as the
#: camera sees it (``sun_dir · d ≈ 0.7`` for the camera's rays), irradiance of the sky's
#: lobe.
SUN_DIR = (-0.3, 0.8, 0.4)
SUN_IRRADIANCE = 3.0

#: The small multiple-scattering tests: volumes and the bounce grid at 16^3, 16^2 images
#: (every such test compiles the same kernels), the bounce operator's sphere rule.
MS_SMALL = 16
MS_SMALL_DIRECTIONS = 64

#: Allowances of the bounces as ``(per pixel, global)`` fractions of our bounces' light
#: (`agreement_check`), measured against long Mitsuba runs by
#: ``experiments/mitsuba_allowances.py`` (16 seeds x 256 spp: its noise 16x below the
#: tests'; results in ``experiments/results/mitsuba_allowances.json``) on the 16^3
#: scenes of the tests (albedo 0.99, the sky and the direct sun, 64-direction bounce grid
#: at the volume's own 16^3): *global* the summed difference over the covered pixels,
#: *per pixel* the 97th percentile of the smallest allowance with which a pixel passes
#: the z-test (its bounce light floored at 5% of the mean). Each allowance is the largest
#: figure over the scenes and bounce counts its tests run on, plus 25%.
#:
#: The bounce grid's own error (g = 0; the sweep's diffusion on a 16^3 grid; the sweep
#: interpolates the mean source ``I / (1 − T)``, which conserves a uniform field, so
#: no light is lost per bounce): global N = 2 +2.5% (blob), +5.7% (sphere_cloud), +2.1%
#: (wdas_cloud); N = 8 +0.7%, +4.9%, +3.3%; per pixel at most 0.004. (Interpolating the
#: radiance itself lost light at every bounce: N = 2 -0.8%, -3.6%, -4.2%, N = 8 -2.2%,
#: -4.1%, -3.0%, and the converged sum -3.8% to -9.5%; before the sweep took the transfer
#: linear in optical depth, N = 2 was -39% / -11% on the clouds.)
BOUNCE_GRID_ALLOWANCE = (0.005, 0.072)
#: The similarity relation (`shfit.fields.multiscatter`: HG bounces 2..N in the reduced
#: medium, the forward part shaded with HG), g = 0.6, grid error included. N = 8: global
#: -14.2% (blob), +8.1% (sphere_cloud), +2.0% (wdas_cloud); per pixel 0.036, 0.102, 0.025.
#: N = 2 (the blob only): +35.3%, per pixel 0.131; N counts the reduced medium's
#: isotropic events, so at N = 2 our bounces hold paths of more true events than
#: Mitsuba's ``max_depth = 3`` (on sphere_cloud and wdas_cloud +55% / +52% at N = 2,
#: measured, not tested). Sensitivity: leaving the bounces out is -65% (N = 2, blob) and
#: -92% to -114% (N = 8) of our bounce light in the global check.
SIMILARITY_ALLOWANCE = {2: (0.164, 0.442), 8: (0.128, 0.178)}
#: HG g < 0: bounces 2..N with the isotropic phase in the medium as it is (no negative
#: forward peak), single scattering exact HG; measured the same way at g = -0.3: global
#: N = 2 +9.8% (blob), +14.6% (sphere_cloud), +8.5% (wdas_cloud); N = 8 +9.1%, +15.0%,
#: +12.4%; per pixel at most 0.048 (the isotropic phase sends more light deeper than
#: the backward one; the sweep's former loss per bounce hid part of it: +6.5% to +6.8%).
#: Sensitivity: leaving the bounces out is -85% to -92%.
NEGATIVE_G_ALLOWANCE = (0.06, 0.187)

#: The small multiple-scattering scenes (`ms_scene`), in the tests' order.
MS_SCENES = ("gaussian_blob", "sphere_cloud", "wdas_cloud")


#: Converged bounces (``bounces = "all"``, GMRES to the residual 1e-3) against
#: ``volpath`` with ``max_depth = -1`` (unbounded, Russian roulette), measured the same
#: way (experiments/results/mitsuba_converged_a0.99.json, 16 seeds x 256 spp). Isotropic:
#: global -1.1% (blob), +0.5% (sphere_cloud), +0.3% (wdas_cloud), per pixel 0 (the grid's
#: 0.005 kept as the floor). Before the sweep interpolated the mean source ``I / (1 − T)``
#: it lost light at every bounce and the converged sum was -3.8%, -9.5%, -6.1% off.
#: g = 0.6 by the similarity relation: global -16.3%, -20.8%, -19.0%, per pixel 0.039,
#: 0.084, 0.076 (the reduced medium's converged transport under-counts what HG's forward
#: peak carries deep into these small clouds). Sensitivity: leaving the bounces out is
#: -100% to -121% of our bounce light.
CONVERGED_ALLOWANCE = {0.0: (0.005, 0.015), 0.6: (0.105, 0.261)}


def bounce_allowance(g: float, bounces) -> tuple[float, float]:
    """The ``(per pixel, global)`` allowance of the bounces at HG ``g`` and ``bounces``
    (an int, or ``"all"`` at g = 0 or 0.6)."""
    if bounces == "all":
        return CONVERGED_ALLOWANCE[0.0 if g == 0 else 0.6]
    return (SIMILARITY_ALLOWANCE[bounces] if g > 0 else
            NEGATIVE_G_ALLOWANCE if g < 0 else BOUNCE_GRID_ALLOWANCE)


def agreement_sky(height: int = 48, sun: bool = True):
    """The agreement tests' sky (`shfit.scene.lighting.sky`, ``2 height`` wide), with its
    10-degree sun lobe unless ``sun`` is False."""
    from shfit.scene.lighting import sky

    lobe = dict(sun_dir=(0.3, -0.5, 0.6), sun_size_deg=10.0, sun_strength=3.0) if sun else {}
    return sky((0.2, 0.4, 1.0), (0.9, 0.8, 0.7), (0.3, 0.2, 0.1), height=height,
               width=2 * height, **lobe)


def agreement_camera(size: int = SIZE):
    """The agreement tests' camera, ``size`` pixels square."""
    from shfit.core.camera import Camera

    return Camera((0.0, -3.5, 0.8), (0.0, 0.0, 0.0), fov=40.0, width=size, height=size)


def ms_scene(name: str, wdas: Callable | None = None):
    """The small multiple-scattering scene ``name`` (one of `MS_SCENES`) at `MS_SMALL`
    voxels, albedo 0.99. ``wdas``: a function returning the Disney cloud z-up in the
    normalised box (needed for ``"wdas_cloud"`` only; it may raise or skip when the
    file is absent)."""
    from shfit.core.volume import resampled
    from shfit.scene.scenes import gaussian_blob, make_scene

    if name == "gaussian_blob":
        return gaussian_blob(MS_SMALL, sigma_scale=8.0, albedo=0.99).volume
    if name == "sphere_cloud":
        return make_scene("sphere_cloud", MS_SMALL, albedo=0.99).volume
    if name == "wdas_cloud":
        if wdas is None:
            raise ValueError("ms_scene(name='wdas_cloud') needs wdas, a function that "
                             "loads the Disney cloud")
        return resampled(wdas(), MS_SMALL).replace(sigma_scale=16.0, albedo=0.99)
    raise ValueError(f"ms_scene(name={name!r}): expected one of {', '.join(MS_SCENES)}")


def footprint_residual(fine: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray]:
    """Residual footprint error of an ``s x s`` sub-pixel average: the midpoint rule
    over a sub-pixel misses ``h^2/24 ∇²I``, i.e. ``Δ fine / 24`` with the fine image's
    discrete Laplacian. Returns its per-pixel mean of ``|.|`` and its signed mean."""
    p = np.pad(fine, ((1, 1), (1, 1), (0, 0)), mode="edge")
    lap = (p[2:, 1:-1] + p[:-2, 1:-1] + p[1:-1, 2:] + p[1:-1, :-2] - 4 * p[1:-1, 1:-1]) / 24
    H, W = fine.shape[0] // s, fine.shape[1] // s
    return (np.abs(lap).reshape(H, s, W, s, 3).mean(axis=(1, 3)),
            lap.reshape(H, s, W, s, 3).mean(axis=(1, 3)))


def fine_camera(cam):
    """``cam`` at `SUPERSAMPLE` times its pixels (our side of a Mitsuba pixel)."""
    from shfit.core.camera import Camera

    s = SUPERSAMPLE
    return Camera(cam.origin, cam.target, fov=cam.fov, width=cam.width * s,
                  height=cam.height * s)


def pixel_visibility(vol, cam, sun_dir=None):
    """The reference's per-direction visibility images of ``cam``'s `fine_camera` at
    `DIRECTIONS` (`shfit.render.reference.reference_visibility_images`, with the sun
    channel of ``sun_dir``): the costly part of `pixel_image`, which depends on the
    medium's density and ``sigma_scale`` and the view alone, so one serves every light,
    phase, albedo and sun of that direction (``pixel_image(..., visibility=...)``)."""
    from shfit.render.reference import reference_visibility_images

    return reference_visibility_images(vol, fine_camera(cam), directions=DIRECTIONS,
                                       sun_dir=sun_dir)


def pixel_image(vol, env, cam, extra=None, *, visibility=None, phase_g=0.0, sun=None):
    """Our image in Mitsuba's pixels (`SUPERSAMPLE` x `SUPERSAMPLE` sub-pixel means of
    the reference at `DIRECTIONS`, plus ``extra(camera)``): ``(ours, fine,
    bounce_light)``, the fine image and the pixel means of ``extra`` alone.
    ``visibility``: `pixel_visibility` of ``vol`` and ``cam`` (with the sun channel when
    ``sun`` is given), shaded here under ``env``, ``phase_g``, ``sun`` and ``vol``'s
    albedo (`shfit.render.reference.shade_reference`), in place of
    `shfit.render.reference.render_reference`."""
    from shfit.render.reference import render_reference, shade_reference
    from shfit.render.transfer import compose, resolve_background

    s, size = SUPERSAMPLE, cam.width
    fine_cam = fine_camera(cam)
    if visibility is None:
        fine = render_reference(vol, env, fine_cam, directions=DIRECTIONS, phase_g=phase_g,
                                sun=sun)
    else:
        ti = shade_reference(visibility, env, directions=DIRECTIONS, phase_g=phase_g,
                             sun=sun, albedo=vol.albedo_rgb)
        fine = compose(ti, np.eye(3, dtype=ti.transfer.dtype), resolve_background("light", env))
    fine = np.asarray(fine, np.float64)
    bounce_light = np.zeros((size, size, 3))
    if extra is not None:
        more = np.asarray(extra(fine_cam), np.float64)
        fine = fine + more
        bounce_light = more.reshape(size, s, size, s, 3).mean(axis=(1, 3))
    return fine.reshape(size, s, size, s, 3).mean(axis=(1, 3)), fine, bounce_light


def bounces_extra(vol, env, sun, bounces: int, g: float, grid=None):
    """Our bounces 2..N (`shfit.fields.multiscatter.bounces_transfer` on the volume's own
    grid, or ``grid`` nodes a side) as `pixel_image`'s ``extra``: the diffuse part
    shaded isotropically, the forward part (g > 0) with HG."""
    import jax.numpy as jnp

    from shfit.fields.multiscatter import bounces_transfer
    from shfit.render.image import ms_image
    from shfit.scene.lighting import project_sh

    b = bounces_transfer(vol, vol.shape if grid is None else grid, 4, bounces, phase_g=g,
                         sun_dir=sun.direction, directions=MS_SMALL_DIRECTIONS)
    l = jnp.asarray(project_sh(env, 4))

    def extra(camera):
        img = ms_image(vol, b.diffuse, l, camera, sun=sun)
        if b.forward is not None:
            img = img + ms_image(vol, b.forward, l, camera, sun=sun, phase_g=g)
        return img

    return extra


def reference_budget(ours: np.ndarray, foot_abs: np.ndarray) -> np.ndarray:
    """Our image's own per-pixel error budget ``b_0``: `REF_REL_BIAS` of it plus
    `FOOTPRINT_FACTOR` times the footprint residual (`footprint_residual`)."""
    return REF_REL_BIAS * np.abs(ours) + FOOTPRINT_FACTOR * foot_abs


def covered_pixels(ours: np.ndarray, env, cam) -> np.ndarray:
    """The pixel-channels the medium covers: ours differs from the background seen
    through the pixel centre by more than 1e-3 of our mean."""
    _, d = cam.rays()
    return np.abs(ours - np.asarray(env.radiance(d))) > 1e-3 * np.mean(ours)


def agreement_check(ours, fine, bounce_light, samples, env, cam,
                    allowance=(0.0, 0.0)) -> tuple[bool, dict, np.ndarray]:
    """The agreement invariant (``tests/interop/test_mitsuba.py``'s docstring) of our
    image (`pixel_image`: ``ours``, ``fine``, ``bounce_light``) against Mitsuba's
    ``samples`` (``[seeds, H, W, 3]``) of the same ``env`` and ``cam``. ``allowance``:
    ``(per pixel, global)`` stated errors of the bounces as fractions of their light
    (`bounce_allowance`), added to the per-pixel and the global budget. Returns whether
    it holds, a summary of scalars, and Mitsuba's mean image."""
    from shfit.interop.mitsuba import agreement

    foot_abs, foot = footprint_residual(fine, SUPERSAMPLE)
    budget = reference_budget(ours, foot_abs) + allowance[0] * np.abs(bounce_light)
    a = agreement(ours, samples, bias=budget, z_pass=Z_PASS,
                  min_pass_fraction=MIN_PASS_FRACTION, z_max=math.inf)
    diff = ours - a["mean"]
    gross = (np.abs(a["z"]) > Z_MAX) & (np.abs(diff) > OUTLIER_REL * np.mean(ours))
    # Global brightness over the pixels the medium covers (background pixels excluded).
    covered = covered_pixels(ours, env, cam)
    g_diff = float(np.sum(diff[covered]))
    g_se = float(np.sqrt(np.sum(a["se"][covered] ** 2)))
    g_budget = float(GLOBAL_REL_BIAS * np.sum(ours[covered])
                     + FOOTPRINT_FACTOR * abs(np.sum(foot[covered]))
                     + allowance[1] * np.sum(np.abs(bounce_light[covered])))
    ok_global = abs(g_diff) <= Z_GLOBAL * g_se + g_budget
    summary = {k: v for k, v in a.items() if np.ndim(v) == 0}
    summary.update(gross=int(gross.sum()), global_diff=g_diff, global_se=g_se,
                   global_budget=g_budget, covered=int(covered.sum()),
                   mean_abs_diff_over_mean=float(np.mean(np.abs(diff[covered]))
                                                 / np.mean(ours[covered])),
                   global_rel=g_diff / float(np.sum(ours[covered])),
                   global_rel_of_bounces=g_diff / max(float(np.sum(bounce_light[covered])),
                                                      1e-30))
    return bool(a["passed"] and not gross.any() and ok_global), summary, a["mean"]
