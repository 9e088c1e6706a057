"""Our reference renderer against Mitsuba 3 on the same scene (shfit.interop.mitsuba).

Conventions, each pinned by one test (see shfit/interop/mitsuba.py's docstring):

- envmap frame, handedness and texel layout: `test_envmap_matches_radiance` (Mitsuba's
  emitter evaluated in world directions equals `Environment.radiance`, any map);
- camera: `test_camera_matches_rays` (Mitsuba's pixel-centre rays are our rays);
- film orientation and the whole path without a medium:
  `test_background_matches_radiance`;
- grid layout ``(z, y, x)``, cell-centred voxels, ``to_world`` placement, a ``.vol``
  file's bbox being ignored: `test_grid_convention`, `test_vol_file_equals_memory`;
- ``volpath`` depth: `test_max_depth_semantics` (1 = attenuated background only,
  3 adds light that 2 does not, so 2 is single scattering);
- the Henyey-Greenstein phase (``hg``, the same sign of ``g``) and the direct sun
  (``directional`` with ``direction = -sun_dir``): `test_hg_agreement`,
  `test_sun_agreement`, the same invariant as `test_agreement`;
- multiple scattering, ``max_depth = N + 1`` against our single scattering plus the
  dense grid's bounces 2..N: `test_multiple_scattering_agreement` (N = 2, 8; isotropic),
  `test_multiple_scattering_hg_agreement` (N = 2, 8 at HG g = 0.6 by the similarity
  relation; N = 8 at g = -0.3 with isotropic bounces) and
  `test_multiple_scattering_cloud_agreement` (the procedural and the Disney cloud:
  N = 2 and 8 at g = 0, N = 8 at g = 0.6), the last two at 16^3 with stated, measured
  allowances for the bounces (`shfit.testing.BOUNCE_GRID_ALLOWANCE`,
  `SIMILARITY_ALLOWANCE`, `NEGATIVE_G_ALLOWANCE`).

**The agreement invariant** (`test_agreement`). Mitsuba renders ``SEEDS`` independent
images of ``SPP`` samples each; per pixel and channel we take their mean ``m`` and
standard error ``se`` (sample std over seeds / sqrt(SEEDS), 15 degrees of freedom).
Our image ``r`` is `shfit.interop.mitsuba.pixel_average_reference` (our reference on a
``SUPERSAMPLE^2`` sub-pixel grid, box-filtered like Mitsuba's film). Our own error gets
a budget ``b = REF_REL_BIAS * r + FOOTPRINT_FACTOR * |Δ r_fine| / 24`` (the relative
quadrature bias of the reference at the test's directions and steps, measured against
a converged reference, see `REF_REL_BIAS`; plus the residual pixel-footprint error of
the sub-pixel average estimated from the fine image's discrete Laplacian), Mitsuba's
``se`` is pooled (at least its 3x3 neighbourhood's largest: see
`shfit.interop.mitsuba.agreement`), and
``z = (r - m) / sqrt(se^2 + b^2)``. The test passes when

1. at least `MIN_PASS_FRACTION` of the pixel-channels have ``|z| <= Z_PASS``
   (``Z_PASS = 3``: a t-distribution with 15 dof puts 99.1% inside; the slack covers
   the heavy tails of delta tracking, whose sample variance collapses to zero in faint
   pixels where no seed happened to collide);
2. no pixel-channel is a gross outlier: ``|z| > Z_MAX`` *and* ``|r - m|`` above
   `OUTLIER_REL` of the image's mean radiance (a misplaced feature, not a rare event);
3. the image as a whole has no brightness bias: the summed difference over the pixels
   the medium covers is within ``Z_GLOBAL`` standard errors plus `GLOBAL_REL_BIAS` of
   the summed radiance plus the signed footprint residual.

Sensitivity (measured on the blob at these settings): Mitsuba at albedo 0.9 against
ours at 0.85 (a 5.6% error in the scattered light) fails check 3 (summed difference
-3.9 against a bound of 2.0); ours at 0.9 passes (0.48).

Our side of every agreement test of one medium and view shades one per-direction
visibility (`_visibility`: `shfit.testing.pixel_visibility`, computed once per process
and scene; `shfit.render.reference.shade_reference` gives each light, phase, albedo and
sun the numbers `render_reference` gives, `tests/render/test_reference.py`), so the
shadow rays are marched once per scene, not once per case.

On failure the test writes our image, Mitsuba's mean and ``|difference|`` (EXR and PNG)
under pytest's ``tmp_path`` and prints the folder.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba")

from helpers import shared_file  # noqa: E402

from shfit.core.camera import Camera  # noqa: E402
from shfit.core.volume import Volume, normalized_box, resampled, sample_density, y_up_to_z_up  # noqa: E402
from shfit.interop import mitsuba as sm  # noqa: E402
from shfit.render.reference import render_reference  # noqa: E402
from shfit.scene.lighting import Environment, constant  # noqa: E402
from shfit.scene.scenes import empty_scene, gaussian_blob, make_scene  # noqa: E402
from shfit.testing import (  # noqa: E402 - what the tests share with the benchmarks
    MIN_PASS_FRACTION,
    MS_SMALL,
    SEEDS,
    SPP,
    SUN_DIR,
    SUN_IRRADIANCE,
    SUPERSAMPLE,
    VARIANT,
    Z_PASS,
    agreement_camera,
    agreement_check,
    agreement_sky,
    bounce_allowance,
    bounces_extra,
    ms_scene,
    pixel_image,
    pixel_visibility,
)
from shfit.testing import MS_SCENES as MS_NAMES  # noqa: E402

#: Float32 round-off of Mitsuba's bilinear envmap lookup against ours (both float32).
ENV_RTOL = 1e-5
#: Background-only renders: Mitsuba's footprint average of a smooth map (64 random
#: samples a pixel) against our 8x8 sub-pixel average; the map varies by <= ~5% across a
#: pixel, so the sampling noise is well below 1%. A mirrored or rotated map is off by
#: tens of percent.
BACKGROUND_RTOL = 1e-2
#: Mitsuba's gridvolume against our trilinear lookup (float32).
GRID_ATOL = 1e-5


def _smooth_env(height=16):
    """A smooth map with no symmetry: a mirror or a quarter turn changes it a lot."""
    from shfit.scene.lighting import pixel_directions

    d = pixel_directions(height, 2 * height)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    base = 1.0 + 0.6 * x + 0.3 * y + 0.45 * z + 0.2 * x * y
    rgb = np.stack([base, 1.0 + 0.5 * y - 0.2 * z, 1.2 - 0.4 * x + 0.3 * z], -1)
    return Environment(np.asarray(rgb, np.float32))


# --------------------------------------------------------------------------------------
# Conventions


def test_envmap_matches_radiance():
    rng = np.random.default_rng(0)
    env = Environment(rng.uniform(0.1, 2.0, (6, 10, 3)).astype(np.float32))
    d = sm.to_mitsuba_dict(empty_scene(4).volume, env, agreement_camera(4), variant_hint=VARIANT)
    emitter = mi.load_dict(d["emitter"])
    dirs = rng.normal(size=(200, 3))
    dirs[:4] = [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0]]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs[4:8] = [[1e-3, 0, 1], [0, -1e-3, -1], [-1, 1e-4, 0], [-1, -1e-4, 0]]  # seam, poles
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ours = np.asarray(env.radiance(dirs.astype(np.float32)))
    si = mi.SurfaceInteraction3f()
    theirs = np.zeros_like(ours)
    for i, w in enumerate(dirs):
        si.wi = mi.Vector3f(*(-w))
        theirs[i] = np.asarray(emitter.eval(si))
    np.testing.assert_allclose(theirs, ours, rtol=ENV_RTOL, atol=ENV_RTOL)


def test_camera_matches_rays():
    cam = Camera((0.5, -3.0, 1.2), (0.1, 0.2, -0.1), fov=50.0, width=8, height=6)
    d = sm.to_mitsuba_dict(empty_scene(4).volume, constant(1.0), cam, variant_hint=VARIANT)
    sensor = mi.load_dict(d["sensor"])
    _, ours = cam.rays()
    ours = np.asarray(ours)
    origin = np.asarray(cam.origin)
    for r in range(cam.height):
        for c in range(cam.width):
            pos = mi.Point2f((c + 0.5) / cam.width, (r + 0.5) / cam.height)
            ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
            np.testing.assert_allclose(np.asarray(ray.d), ours[r, c], atol=1e-6)
            # Mitsuba starts the ray on the near-clip plane, on our ray.
            off = np.asarray(ray.o) - origin
            np.testing.assert_allclose(off - np.dot(off, ours[r, c]) * ours[r, c], 0,
                                       atol=1e-6)


@pytest.mark.parametrize("target", [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (-1.0, 0.3, -0.5),
                                    (0.2, -1.0, 0.6)])
def test_background_matches_radiance(target):
    env = _smooth_env()
    origin = np.array([0.0, 0.0, 3.0])  # outside the (empty) box
    cam = Camera(origin, origin + np.asarray(target), fov=60.0, width=12, height=8)
    img = sm.render_mitsuba(empty_scene(4).volume, env, cam, spp=64, seed=1,
                            max_depth=1, variant=VARIANT)
    s = 8
    fine = Camera(cam.origin, cam.target, fov=cam.fov, width=12 * s, height=8 * s)
    _, d = fine.rays()
    ours = np.asarray(env.radiance(d)).reshape(8, s, 12, s, 3).mean((1, 3))
    np.testing.assert_allclose(img, ours, rtol=BACKGROUND_RTOL)


def test_grid_convention(tmp_path):
    rng = np.random.default_rng(1)
    vol = Volume(rng.uniform(0, 1, (5, 4, 3)).astype(np.float32), (-1.0, -0.5, 0.2),
                 (0.8, 1.5, 0.9), sigma_scale=2.0)
    pts = rng.uniform(np.asarray(vol.bbox_min), np.asarray(vol.bbox_max), (300, 3))
    ours = np.asarray(sample_density(vol, pts.astype(np.float32)))
    for tmpdir in (None, tmp_path):
        d = sm.to_mitsuba_dict(vol, constant(1.0), agreement_camera(4), variant_hint=VARIANT,
                               tmpdir=tmpdir)
        grid = mi.load_dict(d["medium_box"]["interior"]["sigma_t"])
        it = mi.Interaction3f()
        theirs = np.empty(len(pts))
        for i, p in enumerate(pts):
            it.p = mi.Point3f(*p)
            theirs[i] = grid.eval_1(it)
        np.testing.assert_allclose(theirs, ours, atol=GRID_ATOL)
    # The boundary cube is the volume's box.
    shape = mi.load_dict(d["medium_box"])
    bb = shape.bbox()
    np.testing.assert_allclose(np.asarray(bb.min), np.asarray(vol.bbox_min), atol=1e-6)
    np.testing.assert_allclose(np.asarray(bb.max), np.asarray(vol.bbox_max), atol=1e-6)


def test_vol_file_equals_memory(tmp_path):
    vol = gaussian_blob(8, sigma_scale=4.0, albedo=(0.9, 0.7, 0.5)).volume
    cam = agreement_camera(8)
    a = sm.render_mitsuba(vol, agreement_sky(16), cam, spp=8, seed=3, variant=VARIANT)
    b = sm.render_mitsuba(vol, agreement_sky(16), cam, spp=8, seed=3, variant=VARIANT,
                          tmpdir=tmp_path)
    assert (tmp_path / "volume.vol").is_file() and (tmp_path / "envmap.exr").is_file()
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_max_depth_semantics():
    vol = gaussian_blob(12, sigma_scale=10.0, albedo=1.0).volume
    env = constant(1.0)
    cam = agreement_camera(12)
    kw = dict(spp=8, seeds=range(SEEDS), variant=VARIANT)
    d1 = sm.render_mitsuba_seeds(vol, env, cam, max_depth=1, **kw)
    # max_depth=1: the background attenuated by the medium, nothing scattered in.
    ours_t = sm.pixel_average_reference(vol.replace(albedo=0.0), env, cam,
                                        supersample=SUPERSAMPLE, directions=16)
    a = sm.agreement(ours_t, d1, bias=1e-3 * ours_t, z_pass=Z_PASS,
                     min_pass_fraction=MIN_PASS_FRACTION, z_max=math.inf)
    assert a["passed"], {k: v for k, v in a.items() if np.ndim(v) == 0}
    # max_depth=3 adds double scattering that max_depth=2 lacks (albedo 1, dense blob).
    d2 = sm.render_mitsuba_seeds(vol, env, cam, max_depth=2, **kw)
    d3 = sm.render_mitsuba_seeds(vol, env, cam, max_depth=3, **kw)
    m2, m3 = d2.mean(), d3.mean()
    se = math.sqrt((d2.mean(axis=(1, 2, 3)).var(ddof=1)
                    + d3.mean(axis=(1, 2, 3)).var(ddof=1)) / SEEDS)
    assert m3 - m2 > 10 * se, (m2, m3, se)
    assert m2 > d1.mean() + 10 * se  # and 2 adds single scattering to 1


def test_bad_input():
    vol = empty_scene(4).volume
    with pytest.raises(ValueError, match="inside the volume"):
        sm.to_mitsuba_dict(vol, constant(1.0), Camera((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match="spp"):
        sm.to_mitsuba_dict(vol, constant(1.0), agreement_camera(4), spp=0)
    with pytest.raises(ValueError, match="env"):
        sm.to_mitsuba_dict(vol, np.ones((4, 8, 3)), agreement_camera(4))
    with pytest.raises(ValueError, match="variant"):
        sm.to_mitsuba_dict(vol, constant(1.0), agreement_camera(4), variant_hint="no_such_variant")
    with pytest.raises(ValueError, match="seeds"):
        sm.render_mitsuba_seeds(vol, constant(1.0), agreement_camera(4), spp=1, seeds=[1, 1])


# --------------------------------------------------------------------------------------
# Agreement


@functools.cache
def _wdas_file():
    """The Disney cloud (sixteenth resolution), z-up in the normalised box, read once per
    process (several tests resample it); skips when ``../shared/data`` lacks it."""
    path = shared_file("wdas_cloud_sixteenth.vdb")
    from shfit.io.volumes import load_volume

    return normalized_box(y_up_to_z_up(load_volume(path)))


def _wdas():
    return resampled(_wdas_file(), 48).replace(sigma_scale=16.0, albedo=0.95)


SCENES = {
    "gaussian_blob": lambda: gaussian_blob(24, sigma_scale=8.0, albedo=0.9).volume,
    "sphere_cloud": lambda: make_scene("sphere_cloud", 32).volume,
    "wdas_cloud": _wdas,
}


def _dump(tmp_path, name, ours, mean):
    from shfit.io.images import write_exr, write_png

    out = tmp_path / f"mitsuba_{name}"
    out.mkdir(parents=True, exist_ok=True)
    diff = np.abs(ours - mean)
    for tag, img in (("ours", ours), ("mitsuba", mean), ("absdiff", diff)):
        write_exr(out / f"{tag}.exr", img)
        write_png(out / f"{tag}.png", img)
    print(f"\n[test_mitsuba] images for {name} written to {out}")
    return out


@functools.cache
def _visibility(scene: str, size: int):
    """`pixel_visibility` of ``scene`` (`SCENES`, or `MS_SCENES` at `MS_SMALL`) at the
    agreement camera of ``size`` pixels, with `SUN_DIR`'s channel, once per process:
    every light, phase, albedo and sun of these tests shades the same visibility
    (`shfit.render.reference.shade_reference`), so the tests of one scene pay for its
    shadow rays once. Returns it with the density and ``sigma_scale`` it holds."""
    vol = (MS_SCENES if size == MS_SMALL else SCENES)[scene]()
    from shfit.transport.sun import Sun

    sun_dir = Sun(SUN_DIR, SUN_IRRADIANCE).direction  # the unit vector the tests' sun has
    return (pixel_visibility(vol, agreement_camera(size), sun_dir), np.asarray(vol.density),
            float(vol.sigma_scale))


def _agree(name, vol, env, cam, tmp_path, extra=None, max_depth=2, allowance=(0.0, 0.0),
           scene=None, **light):
    """The agreement invariant (module docstring) of our reference against Mitsuba's
    seeds on one scene (any square camera); ``light`` (``phase_g``, ``sun``) goes to both
    renderers; ``extra(camera)`` adds to our image (the bounces 2..N of multiple
    scattering), and Mitsuba renders with ``max_depth``. ``allowance``: ``(per pixel,
    global)`` stated errors of the bounces as fractions of their light, added to the
    per-pixel budget ``b`` and to the global budget (`BOUNCE_GRID_ALLOWANCE`,
    `SIMILARITY_ALLOWANCE`). ``scene``: the name of ``vol``'s medium for `_visibility`
    (the sun, if any, of `SUN_DIR`)."""
    vis = None
    if scene is not None:
        vis, density, sigma_scale = _visibility(scene, cam.width)
        # the shared visibility is of this very medium (the albedo may differ)
        assert np.array_equal(density, np.asarray(vol.density)), scene
        assert sigma_scale == float(vol.sigma_scale), scene
        sun = light.get("sun")
        assert sun is None or np.allclose(sun.direction, np.asarray(SUN_DIR) / np.linalg.norm(
            SUN_DIR)), sun
    ours, fine, bounce_light = pixel_image(vol, env, cam, extra, visibility=vis, **light)
    samples = sm.render_mitsuba_seeds(vol, env, cam, spp=SPP, seeds=range(SEEDS),
                                      variant=VARIANT, max_depth=max_depth, **light)
    ok, summary, mean = agreement_check(ours, fine, bounce_light, samples, env, cam,
                                        allowance)
    print(f"\n[test_mitsuba] {name}: {summary}")
    if not ok:
        _dump(tmp_path, name, ours, mean)
        pytest.fail(f"{name}: ours and Mitsuba disagree: {summary}")
    return summary


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCENES))
def test_agreement(name, tmp_path):
    _agree(name, SCENES[name](), agreement_sky(), agreement_camera(), tmp_path, scene=name)


@pytest.mark.slow
@pytest.mark.parametrize("scene, g", [("gaussian_blob", 0.6), ("gaussian_blob", -0.3),
                                      ("sphere_cloud", 0.6), ("sphere_cloud", -0.3),
                                      ("wdas_cloud", 0.6), ("wdas_cloud", -0.3)])
def test_hg_agreement(scene, g, tmp_path):
    """Henyey-Greenstein single scattering (Mitsuba's ``hg``, the same sign of ``g``)
    on the blob, the procedural cloud and the Disney cloud (skipped without
    ``../shared/data``) under the sky with its sun lobe: the reference integrates the
    phase directly (measured on the clouds, g = 0.6 / -0.3: rel. MSE 1.5e-4 / 1.0e-3
    (procedural) and 1.4e-4 / 9.6e-4 (Disney) against Mitsuba's own 1.4e-4 / 9.4e-4 and
    1.0e-4 / 9.6e-4). Sensitivity (blob): our image with the sign
    of g flipped moves the summed
    difference over the covered pixels by +84 (g = 0.6) and -48 (g = -0.3), against a
    bound of about 1.5 to 3 (check 3)."""
    _agree(f"hg_{scene}_{g}", SCENES[scene](), agreement_sky(), agreement_camera(), tmp_path,
           scene=scene, phase_g=g)


@pytest.mark.slow
@pytest.mark.parametrize("g", [0.0, 0.6])
def test_sun_agreement(g, tmp_path):
    """A direct sun (Mitsuba's ``directional``, ``direction = -sun_dir``) behind the blob,
    so the camera sees it forward-scattered, beside the sky without its lobe.
    Sensitivity: at g = 0.6, flipping the sign of g moves the summed difference by -20
    against a bound of about 2.7."""
    from shfit.transport.sun import Sun

    sun = Sun(SUN_DIR, SUN_IRRADIANCE)
    _agree(f"sun_{g}", SCENES["gaussian_blob"](), agreement_sky(sun=False),
           agreement_camera(), tmp_path, scene="gaussian_blob", phase_g=g, sun=sun)


#: `test_pixel_definition`: Mitsuba's box-filtered pixels against our reference averaged
#: over the pixel (``s x s`` sub-pixels) and at the pixel centre. The pixel average must
#: agree within Mitsuba's own noise (RMS difference at most this factor times the RMS
#: standard error of the seeds' mean: 1 for an unbiased pair, slack for the delta-tracking
#: tails and the sub-pixel grid's residual); the centre must be off by at least
#: `PIXEL_CENTRE_MIN` times the average's RMS difference (measured 4.1x on this scene:
#: large pixels over a thick blob), the mismatch bench_vs_mitsuba avoids by scoring
#: Mitsuba against the pixel average.
PIXEL_AVERAGE_NOISE_FACTOR = 1.5
PIXEL_CENTRE_MIN = 2.0


def test_pixel_definition():
    vol = gaussian_blob(12, sigma_scale=30.0, albedo=0.0).volume
    env = constant(1.0)
    cam = agreement_camera(8)
    seeds = 8
    m = sm.render_mitsuba_seeds(vol, env, cam, spp=64, seeds=range(seeds), max_depth=1,
                                variant=VARIANT)
    mean, se = m.mean(0), m.std(0, ddof=1) / math.sqrt(seeds)
    s = 3  # odd: the middle sub-pixel of each pixel is its centre
    box = sm.pixel_average_reference(vol, env, cam, supersample=s, directions=8)
    fine = Camera(cam.origin, cam.target, fov=cam.fov, width=8 * s, height=8 * s)
    centre = np.asarray(render_reference(vol, env, fine, directions=8))[s // 2::s, s // 2::s]

    def rms(x):
        return float(np.sqrt(np.mean(np.square(x))))

    noise = rms(se)
    d_box, d_centre = rms(box - mean), rms(centre - mean)
    assert d_box <= PIXEL_AVERAGE_NOISE_FACTOR * noise, (d_box, noise)
    assert d_centre >= PIXEL_CENTRE_MIN * d_box, (d_centre, d_box)


#: The multiple-scattering tests' grid directions (the bounce operator's sphere rule).
MS_DIRECTIONS = 128


@pytest.mark.slow
@pytest.mark.parametrize("bounces", [2, 8])
def test_multiple_scattering_agreement(bounces, tmp_path):
    """Albedo 0.99, isotropic phase, the sky and a direct sun: our exact single
    scattering plus bounces 2..N from the dense multiple-scattering grid at the blob's
    own 24^3 resolution (`shfit.fields.multiscatter`) against ``volpath`` with
    ``max_depth = N + 1``, the same invariant and budgets (measured: rel. MSE 3.8e-4
    and 4.6e-4 against Mitsuba's own noise 3.6e-4 and 5.0e-4). Sensitivity: on this
    blob under a constant light, single scattering alone is 7.5% (N = 2) and 19.5%
    (N = 8) darker in total than Mitsuba, against a summed-difference bound of about
    1% of the total here (check 3)."""
    import jax.numpy as jnp

    from shfit.fields.multiscatter import multiple_scattering
    from shfit.render.image import ms_image
    from shfit.scene.lighting import project_sh
    from shfit.transport.sun import Sun, sun_transmittance_grid

    vol = gaussian_blob(24, sigma_scale=8.0, albedo=0.99).volume
    env, sun = agreement_sky(sun=False), Sun(SUN_DIR, SUN_IRRADIANCE)
    T = sun_transmittance_grid(vol, vol.shape, sun.direction)
    grid, _ = multiple_scattering(vol, vol.shape, 4, bounces, directions=MS_DIRECTIONS,
                                  sun_T=T)
    l = project_sh(env, 4)

    def extra(camera):
        return ms_image(vol, grid, jnp.asarray(l), camera, sun=sun)

    _agree(f"ms_{bounces}", vol, env, agreement_camera(), tmp_path, extra=extra,
           max_depth=bounces + 1, scene="gaussian_blob", sun=sun)


# --------------------------------------------------------------------------------------
# Multiple scattering with the HG phase (the similarity relation) and on clouds

#: The small multiple-scattering scenes (`shfit.testing.ms_scene`; the Disney cloud
#: skips without ``../shared/data``).
MS_SCENES = {name: functools.partial(ms_scene, name, _wdas_file) for name in MS_NAMES}


def _ms_agree(scene, g, bounces, tmp_path):
    from shfit.transport.sun import Sun

    vol = MS_SCENES[scene]()
    env, sun = agreement_sky(sun=False), Sun(SUN_DIR, SUN_IRRADIANCE)
    allowance = bounce_allowance(g, bounces)
    return _agree(f"ms_{scene}_{g}_{bounces}", vol, env, agreement_camera(MS_SMALL), tmp_path,
                  extra=bounces_extra(vol, env, sun, bounces, g),
                  max_depth=-1 if bounces == "all" else bounces + 1,
                  allowance=allowance, scene=scene, phase_g=g, sun=sun)


@pytest.mark.slow
@pytest.mark.parametrize(("g", "bounces"), [(0.6, 2), (0.6, 8), (-0.3, 8)])
def test_multiple_scattering_hg_agreement(g, bounces, tmp_path):
    """HG, albedo 0.99, the sky and a direct sun behind the blob: our exact single
    scattering plus bounces 2..N against ``volpath`` with ``max_depth = N + 1``; g = 0.6
    by the similarity relation (`SIMILARITY_ALLOWANCE`, its sensitivity there), g = -0.3
    with isotropic bounces (`NEGATIVE_G_ALLOWANCE`)."""
    _ms_agree("gaussian_blob", g, bounces, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["sphere_cloud", "wdas_cloud"])
@pytest.mark.parametrize(("g", "bounces"), [(0.0, 2), (0.0, "all"), (0.6, 8), (0.6, "all")])
def test_multiple_scattering_cloud_agreement(scene, g, bounces, tmp_path):
    """Two bounces (``max_depth = 3``), eight at g = 0.6 and every bounce (``"all"``
    against the unbounded ``max_depth = -1``) at albedo 0.99 on the procedural cloud and
    the Disney cloud downsampled to 16^3 (skipped without ``../shared/data``), isotropic
    (with `BOUNCE_GRID_ALLOWANCE`, `CONVERGED_ALLOWANCE`) and HG g = 0.6 (with
    `SIMILARITY_ALLOWANCE`, `CONVERGED_ALLOWANCE`), the sky and a direct sun. (N = 8 at
    g = 0 is the blob's, `test_multiple_scattering_agreement`.)

    Not tested, because they do not agree: N = 2 at g = 0.6 on these clouds. The
    similarity relation's bounce light is +53% (procedural) and +51% (Disney) off
    Mitsuba's ``max_depth = 3`` (`experiments/mitsuba_allowances.py`), while leaving the
    bounces out is -47% / -49%, so no check there could tell the bounces from none."""
    _ms_agree(scene, g, bounces, tmp_path)
