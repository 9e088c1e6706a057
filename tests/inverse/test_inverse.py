"""Inverse rendering (`shfit.inverse`: `shfit.inverse.light`, `shfit.inverse.density`).

Invariants:

- the light fit is exact on its own model: an image relit from the view's transfer
  images by a known SH light gives that light back, to the normal equations' float32
  round-off (``cond * eps``); with an RGB albedo (one factor per channel) as well;
- with 1% Gaussian noise the recovered light moves by no more than the perturbation
  bound of the least-squares problem, ``||dz|| / ||z|| <= sqrt(cond) ||db|| / ||b||``
  in the equilibrated coordinates (`LightFit.error_bound`);
- density recovery on an 8^3 Gaussian blob from 4 views lowers the image loss
  monotonically over the first iterations and recovers the blob's mass within 5%
  (starting 80% short of it, so the test cannot pass by standing still);
- the gradient `fit_density` follows (image loss through the differentiable renderer
  *and* the transfer of the same density) agrees with central finite differences at
  three voxels of a 6^3 blob seen by one view (float64);
- a direct sun's direction is recovered by `fit_light(..., fit_sun_dir=True)` from a
  guess 20 degrees away (and by the CLI from its coarse scan) to the float32 round-off
  of the projected residual over its sensitivity, the light and the sun's strength then
  to the light fit's own round-off;
- the light with the forward physics (HG g = 0.6, a direct sun, 3 bounces as extra
  transfer images): `phase_columns` is the renderer's phase; in float64 the light and
  the sun's strength come back to ``LIGHT_ROUNDOFF_ULPS * eps * cond`` while the
  isotropic single-scattering model of the same image is far off; in float32 the
  Gram's condition passes `COND_LIMIT_F32` and the automatic ridge is bounded and
  reported; ``shfit invert`` fits with the config's physics and records it;
- ``shfit invert``: a light run writes ``light_sh.json`` (``bands``, ``sh`` in
  ``sh_basis`` order; with ``fit_sun_dir`` also ``sun``) and ``light.exr`` and fits the
  target better than its guess; bad
  input (a missing target, an unknown ``what``, a target of another size than the
  camera, no target) exits 2 with one line naming the key or file; a density run killed
  mid-way resumes from its checkpoint and does only the rest.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shfit.core.volume import Volume
from shfit.fields.base import Exact
from shfit.inverse import (
    SUN_SCAN_DIRECTIONS,
    fit_density,
    fit_light,
    image_loss,
    sun_channel_image,
    transfer_grid,
    volume_mass,
    with_sun_channel,
)
from shfit.render.image import (
    Camera,
    TransferImages,
    full_occupancy,
    relight,
    render_image,
    transfer_images,
)
from shfit.scene import lighting as L
from shfit.scene import scenes as scenes
from shfit.transport.sun import Sun

#: Noise-free light fit: normal equations in float32 lose ``log10 cond`` digits, so the
#: forward error is about ``cond * eps``; measured ratio ~1 (16^3 blob, 3 bands,
#: cond 4.4e3, error 5.6e-4), the factor 8 is headroom for the summation order.
LIGHT_ROUNDOFF_ULPS = 8.0
EPS32 = float(np.finfo(np.float32).eps)
EPS64 = float(np.finfo(np.float64).eps)
#: Relative noise of the noisy-light test (the issue's 1%).
NOISE = 0.01
#: Mass recovery of the blob (the issue's 5%).
MASS_TOL = 0.05
#: Blob extinction: peak optical depth through the centre ~1.1, so the views see
#: through it (the mass is then fixed by the attenuation of the sky behind it).
SIGMA_SCALE = 1.5
#: Adam at `DENSITY_LR` from density 0.01 overshoots the mass (+46% at iteration 20,
#: -10% at 30) and settles within 1% from iteration ~45 (measured: -0.9% at 45, +0.7%
#: at 50, +1.0% at 70; the loss at 50 is 0.9% of the first). At 0.1 it took ~75.
DENSITY_ITERATIONS = 50
DENSITY_LR = 0.2
#: Iterations over which the loss must fall monotonically.
MONOTONE_ITERATIONS = 10
#: Central differences in float64 with step 1e-5 on densities of O(1): truncation
#: ``O(h^2 f''') ~ 1e-10`` and round-off ``eps64 / h ~ 2e-11`` relative, so 1e-6 only
#: fails on a wrong gradient.
FD_STEP = 1e-5
FD_RTOL = 1e-6

#: The direct sun of the sun-direction tests (towards the sun; RGB irradiance).
SUN_TRUE = (0.4, 0.3, 0.85)
SUN_E = (5.0, 4.5, 4.0)
#: The given starting guess's angle from the true sun: about the covering radius of the
#: coarse scan's `SUN_SCAN_DIRECTIONS` Fibonacci directions (~22 degrees at 32), i.e.
#: as far as the scan's best candidate can be.
SUN_INIT_OFFSET_DEG = 20.0
#: A noise-free image gives the direction to the projected residual's float32 round-off
#: over the residual's sensitivity: ``SUN_DIR_ULPS * eps32 / sigma_min`` radians
#: (`SunDirFit.direction_sensitivity`); measured ratio 0.02-0.12 (8^3 and 12^3 blobs,
#: given and scanned guesses), the factor 8 is headroom as for the light.
SUN_DIR_ULPS = 8.0
#: `sun_channel_image` against the sun channel of `transfer_images` (the same samples
#: and shadow march, evaluated in other chunks): the march's early termination at
#: ``tau = 16.6`` falls on the unrolled step grid, so a deeply shadowed sample can differ
#: by up to ``exp(-16.6)`` in ``T`` (one pixel of the 8^3 blob: 1e-4 of its value);
#: in norm measured 1e-7-1e-6.
SUN_CHANNEL_RTOL = 1e-5

BANDS = 3
SKY = dict(zenith_rgb=(0.3, 0.5, 1.0), horizon_rgb=(1.0, 0.9, 0.8),
           ground_rgb=(0.2, 0.15, 0.1), sun_dir=(0.3, 0.2, 0.9))


def _sky(height=16, width=32, dtype=jnp.float32):
    return L.sky(**SKY, height=height, width=width, dtype=dtype)


def _ring(n, width, *, radius=3.5, elevations=(1.5, -0.8), fov=60.0):
    """``n`` cameras around the origin, alternating elevations."""
    az = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return [Camera((radius * np.cos(a), radius * np.sin(a), elevations[i % len(elevations)]),
                   fov=fov, width=width, height=width) for i, a in enumerate(az)]


@pytest.fixture(scope="module")
def light_problem():
    vol = scenes.gaussian_blob(12, width=0.3, peak=1.0, sigma_scale=4.0).volume
    cam = Camera((0.0, -3.5, 0.8), fov=40.0, width=20, height=20)
    field = transfer_grid(vol, 12, BANDS, directions=64)
    ti = transfer_images(vol, field, cam)
    l_true = L.project_sh(_sky(), BANDS)
    return vol, cam, field, ti, l_true


def _rel(a, b):
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))


def test_light_noise_free(light_problem):
    vol, cam, field, ti, l_true = light_problem
    img = relight(ti, l_true)
    fit = fit_light(img, vol, ti, cam, bands=BANDS)
    assert fit.light_sh.shape == (BANDS * BANDS, 3)
    assert 1.0 < fit.cond < 1e5  # well posed, and not trivially (guard)
    assert _rel(fit.light_sh, l_true) <= LIGHT_ROUNDOFF_ULPS * EPS32 * fit.cond
    assert fit.residual < LIGHT_ROUNDOFF_ULPS * EPS32 * math.sqrt(fit.cond)
    # From the field (transfer images rendered inside): the same answer.
    fit2 = fit_light(img, vol, field, cam)
    np.testing.assert_allclose(fit2.light_sh, fit.light_sh, rtol=0,
                               atol=LIGHT_ROUNDOFF_ULPS * EPS32 * fit.cond
                               * float(jnp.max(jnp.abs(l_true))))


def test_light_rgb_albedo_one_factor_per_channel(light_problem):
    vol, cam, field, _, l_true = light_problem
    vol_rgb = vol.replace(albedo=jnp.asarray([0.9, 0.7, 0.5], vol.density.dtype))
    ti = transfer_images(vol_rgb, field, cam)
    fit = fit_light(relight(ti, l_true), vol_rgb, ti, cam)
    assert fit.column_norms.shape == (3, BANDS * BANDS)
    assert _rel(fit.light_sh, l_true) <= LIGHT_ROUNDOFF_ULPS * EPS32 * fit.cond


def test_light_with_direct_sun(light_problem):
    """A direct sun's strength is one more linear unknown (its channel of the transfer
    images): recovered with the SH light to the same round-off."""
    vol, cam, field, _, l_true = light_problem
    sun = Sun((0.4, 0.3, 0.85), (5.0, 4.5, 4.0))
    ti = transfer_images(vol, field, cam, sun=sun)
    assert ti.has_sun
    fit = fit_light(relight(ti, l_true, sun=sun), vol, ti, cam)
    tol = LIGHT_ROUNDOFF_ULPS * EPS32 * fit.cond
    assert _rel(fit.light_sh, l_true) <= tol
    assert _rel(fit.sun_strength, jnp.asarray(sun.irradiance, jnp.float32)) <= tol


def _angle(a, b) -> float:
    """Angle between two directions in radians (float64, atan2: exact near 0)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b))


def _rotated(s, deg):
    """``s`` turned by ``deg`` degrees about an axis orthogonal to it."""
    s = np.asarray(s, np.float64) / np.linalg.norm(s)
    e = np.cross(s, (0.0, 0.0, 1.0))
    e /= np.linalg.norm(e)
    a = math.radians(deg)
    return math.cos(a) * s + math.sin(a) * e


@pytest.fixture(scope="module")
def sun_problem():
    """An 8^3 blob seen by a 10x10 view under an SH sky and a direct sun, its transfer
    images the exact ones (`Exact`; the sun's channel the exact shadow march): the
    model `fit_light` fits, so the truth is its exact solution. The shapes are those of
    ``test_cli_invert_sun_direction`` (one compilation of the sun's solve serves both)."""
    vol = scenes.gaussian_blob(8, sigma_scale=4.0, albedo=0.9).volume  # the config's
    cam = Camera((0.0, -3.5, 0.8), fov=60.0, width=10, height=10)
    sun = Sun(SUN_TRUE, SUN_E)
    ti = transfer_images(vol, Exact(vol, 2, 16), cam, sun=sun)
    l_true = L.project_sh(_sky(8, 16), 2)
    return vol, cam, ti, sun, l_true


@pytest.mark.slow
def test_light_sun_direction_recovered(sun_problem):
    """The sun's direction from a guess `SUN_INIT_OFFSET_DEG` away, to float32 round-off
    over the residual's sensitivity; the light and the sun's strength then to the light
    fit's own round-off."""
    vol, cam, ti, sun, l_true = sun_problem
    img = relight(ti, l_true, sun=sun)
    guess = _rotated(sun.direction, SUN_INIT_OFFSET_DEG)
    assert abs(math.degrees(_angle(guess, sun.direction)) - SUN_INIT_OFFSET_DEG) < 1e-6
    fit = fit_light(img, vol, ti, cam, fit_sun_dir=True, sun_dir=guess)
    sf = fit.sun_fit
    assert sf.init_rule == "given" and sf.result == "successful"
    assert 0.0 < sf.sigma_min and sf.residual < 1e-3 * sf.residual_init  # it moved, far
    assert _angle(fit.sun_dir, sun.direction) <= sf.direction_sensitivity(SUN_DIR_ULPS * EPS32)
    assert abs(sf.moved_deg - SUN_INIT_OFFSET_DEG) < 0.01
    tol = LIGHT_ROUNDOFF_ULPS * EPS32 * fit.cond
    assert _rel(fit.sun_strength, jnp.asarray(sun.irradiance, jnp.float32)) <= tol
    assert _rel(fit.light_sh, l_true) <= tol
    # The recovered sun relights the view: its channel is the images' own.
    u = sun_channel_image(vol, cam, sun.direction)
    assert _rel(u, ti.transfer[..., -1]) <= SUN_CHANNEL_RTOL
    relit = relight(with_sun_channel(ti, sun_channel_image(vol, cam, fit.sun_dir)),
                    fit.light_sh, sun=Sun(fit.sun_dir, fit.sun_strength))
    assert _rel(relit, img) <= tol


def test_light_sun_direction_bad_input(light_problem):
    vol, cam, _, ti, l_true = light_problem
    img = np.asarray(relight(ti, l_true))
    with pytest.raises(ValueError, match="fit_sun_dir=True: volume=None"):
        fit_light(img, None, ti, cam, fit_sun_dir=True)
    with pytest.raises(ValueError, match="fit_sun_dir='yes'"):
        fit_light(img, vol, ti, cam, fit_sun_dir="yes")
    with pytest.raises(ValueError, match="sun_step=...: only used with fit_sun_dir"):
        fit_light(img, vol, ti, cam, sun_step=0.1)
    with pytest.raises(ValueError, match="sun_dir="):
        fit_light(img, vol, ti, cam, fit_sun_dir=True, sun_dir=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="sun_step: step="):
        fit_light(img, vol, ti, cam, fit_sun_dir=True, sun_step=-1.0)
    assert SUN_SCAN_DIRECTIONS >= 8  # the scan is a scan


def test_light_noise_within_condition_bound(light_problem):
    vol, cam, _, ti, l_true = light_problem
    img = np.asarray(relight(ti, l_true), np.float64)
    rng = np.random.default_rng(15)
    noise = rng.standard_normal(img.shape)
    noise *= NOISE * np.linalg.norm(img) / np.linalg.norm(noise)  # ||db|| / ||b|| = 1%
    fit = fit_light((img + noise).astype(np.float32), vol, ti, cam)
    assert fit.sun_strength is None
    z = fit.column_norms[:, None] * (fit.light_sh - l_true)
    z_true = fit.column_norms[:, None] * l_true
    err = float(jnp.linalg.norm(z) / jnp.linalg.norm(z_true))
    bound = fit.error_bound(NOISE) + LIGHT_ROUNDOFF_ULPS * EPS32 * fit.cond
    assert 0.0 < err <= bound
    assert bound < 1.0  # the bound says something


def test_light_bad_input(light_problem):
    vol, cam, _, ti, l_true = light_problem
    img = np.asarray(relight(ti, l_true))
    with pytest.raises(ValueError, match="image: shape"):
        fit_light(img[:-1], vol, ti, cam)
    with pytest.raises(ValueError, match="bands=2"):
        fit_light(img, vol, ti, cam, bands=2)
    with pytest.raises(ValueError, match="NaN"):
        fit_light(np.full_like(img, np.nan), vol, ti, cam)
    with pytest.raises(ValueError, match="ridge"):
        fit_light(img, vol, ti, cam, ridge=-1.0)


def _blob_targets(res, cams, bands, directions, dtype=jnp.float32):
    vol = scenes.gaussian_blob(res, width=0.3, peak=1.0, sigma_scale=SIGMA_SCALE).volume
    vol = Volume(vol.density.astype(dtype), vol.bbox_min, vol.bbox_max, vol.sigma_scale,
                 vol.albedo)
    light = L.project_sh(_sky(dtype=dtype), bands)
    field = transfer_grid(vol, res, bands, directions=directions)
    occ = full_occupancy(vol)
    targets = [(c, render_image(vol, field, light, c, occupancy=occ, differentiable=True))
               for c in cams]
    return vol, light, targets


def test_density_recovery_blob():
    bands, dirs, its = 2, 16, DENSITY_ITERATIONS
    vol, light, targets = _blob_targets(8, _ring(4, 16), bands, dirs)
    fit = fit_density(targets, light, bbox=(vol.bbox_min, vol.bbox_max), resolution=8,
                      iterations=its, learning_rate=DENSITY_LR, sigma_scale=SIGMA_SCALE,
                      bands=bands, init_density=0.01, transfer_directions=dirs)
    assert fit.volume.shape == (8, 8, 8)
    assert fit.loss.shape == (its,) and fit.seconds.shape == (its,)
    first = fit.loss[:MONOTONE_ITERATIONS]
    assert np.all(np.diff(first) < 0), first
    assert fit.final_loss < 0.05 * fit.loss[0]
    m_true, m0 = volume_mass(vol), 0.01 * 8.0  # init: 0.01 over the 2^3 box
    assert abs(m0 / m_true - 1) > 0.5  # guard: the start is far off
    assert abs(volume_mass(fit.volume) / m_true - 1) < MASS_TOL


def test_density_gradient_matches_finite_differences(x64):
    """One view: `image_loss` sums the views' losses, so one view already takes the
    gradient through the renderer and the transfer; each more view is one more copy of
    both in the compiled gradient (its compile time, not what it checks)."""
    bands, dirs = 2, 16
    cams = _ring(1, 8)
    truth, light, targets = _blob_targets(6, cams, bands, dirs, jnp.float64)
    rest = (truth.bbox_min, truth.bbox_max, truth.sigma_scale, truth.albedo)
    d0 = 0.7 * truth.density + 0.05  # away from the optimum: a gradient to check

    def loss(d):
        vol = Volume(d, *rest)
        return image_loss(vol, transfer_grid(vol, 4, bands, directions=dirs), light,
                          targets)

    vg = jax.jit(jax.value_and_grad(loss))  # one compile serves the differences too
    _, g = vg(d0)
    for idx in [(3, 3, 3), (1, 4, 2), (5, 0, 3)]:
        e = jnp.zeros_like(d0).at[idx].set(FD_STEP)
        fd = (vg(d0 + e)[0] - vg(d0 - e)[0]) / (2 * FD_STEP)
        assert float(g[idx]) != 0.0
        np.testing.assert_allclose(float(g[idx]), float(fd), rtol=FD_RTOL)


def test_density_bad_input():
    cam = Camera((3.0, 0.0, 0.5), width=4, height=4)
    light = jnp.zeros((4, 3))
    box = ((-1.0,) * 3, (1.0,) * 3)
    with pytest.raises(ValueError, match="targets"):
        fit_density([], light, bbox=box)
    with pytest.raises(ValueError, match=r"targets\[0\] image: shape"):
        fit_density([(cam, np.zeros((5, 4, 3)))], light, bbox=box)
    with pytest.raises(ValueError, match="transfer="):
        fit_density([(cam, np.zeros((4, 4, 3)))], light, bbox=box, transfer="bogus")
    with pytest.raises(ValueError, match="bbox"):
        fit_density([(cam, np.zeros((4, 4, 3)))], light, bbox=((0, 0, 0), (0, 1, 1)))


# --------------------------------------------------------------------------------------
# shfit invert (the command)

INVERT_TINY = """
[scene]
kind = "gaussian_blob"
resolution = 8
sigma_scale = 1.5
albedo = 0.9

[light]
kind = "constant"
color = [0.5, 0.5, 0.5]
map_height = 8

[camera]
width = 10
height = 10
fov = 60.0
origin = [0.0, -3.5, 0.8]

[sh]
bands = 2

[visibility]
directions = 16

[inverse]
target = "target.exr"
what = "light"
"""


def _cli(args, capsys):
    from shfit.app.cli import main

    code = main([str(a) for a in args])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.fixture
def invert_light_cfg(tmp_path):
    """A tiny light-inversion config whose target is the blob under a sky (the config's
    own ``[light]``, a grey constant, is only the "before" guess)."""
    from shfit.io.images import write_exr

    vol = scenes.gaussian_blob(8, width=0.3, peak=1.0, sigma_scale=1.5, albedo=0.9).volume
    cam = Camera((0.0, -3.5, 0.8), fov=60.0, width=10, height=10)
    ti = transfer_images(vol, transfer_grid(vol, 8, 2, directions=16), cam)
    l_true = L.project_sh(_sky(8, 16), 2)
    write_exr(tmp_path / "target.exr", np.asarray(relight(ti, l_true)))
    p = tmp_path / "invert.toml"
    p.write_text(INVERT_TINY)
    return p, l_true


def test_cli_invert_light(invert_light_cfg, tmp_path, capsys):
    import json

    from shfit.io.images import read_exr

    cfg, l_true = invert_light_cfg
    out = tmp_path / "out"
    code, stdout, err = _cli(["invert", cfg, "--out", out], capsys)
    assert code == 0, err
    doc = json.loads((out / "light_sh.json").read_text())
    assert doc["bands"] == 2 and np.asarray(doc["sh"]).shape == (4, 3)
    # The target came from an exact transfer grid, the CLI shades with Exact transfer
    # at the camera samples: the same light up to the transfer's quadrature (16
    # directions) and interpolation, a few percent.
    assert _rel(jnp.asarray(doc["sh"]), l_true) < 0.1
    assert read_exr(out / "light.exr").shape == (8, 16, 3)
    rec = json.loads((out / "invert.json").read_text())
    assert rec["after"]["flip"] < rec["before"]["flip"]
    for name in ("target", "before", "after"):
        assert (out / "images" / f"{name}.png").is_file()
    assert "cond" in stdout


def test_cli_invert_light_with_the_configs_physics(tmp_path, capsys):
    """``[scene] phase_g = 0.6`` and ``[render] bounces = 3``: the CLI fits with that
    physics (exact-SH transfer images folded with the phase, plus the bounce light of
    the reference's grid), so a target rendered with it (built here from the library's
    parts) gives its light back to the normal equations' round-off, and ``invert.json``
    states the model."""
    import json

    from shfit.app.config import load_config
    from shfit.app.run import RunSetup
    from shfit.fields.multiscatter import bounces_transfer
    from shfit.inverse import bounce_images, forward_image
    from shfit.io.images import write_exr

    text = INVERT_TINY.replace("albedo = 0.9", "albedo = 0.9\nphase_g = 0.6")
    text += "\n[render]\nbounces = 3\n"
    p = tmp_path / "physics.toml"
    p.write_text(text)
    setup = RunSetup.from_config(load_config(p), probes=False)
    vol, cam = setup.volume, setup.camera
    ti = transfer_images(vol, Exact(vol, 2, 16), cam)
    b = bounces_transfer(vol, vol.shape, 2, 3, phase_g=0.6, **setup.transfer_kw)
    extra = bounce_images(vol, b, cam, phase_g=0.6)
    l_true = L.project_sh(_sky(8, 16), 2)
    write_exr(tmp_path / "target.exr", np.asarray(
        forward_image(ti, l_true, phase_g=0.6, extra_images=extra)))
    out = tmp_path / "out"
    code, stdout, err = _cli(["invert", p, "--out", out], capsys)
    assert code == 0, err
    doc = json.loads((out / "light_sh.json").read_text())
    rec = json.loads((out / "invert.json").read_text())
    assert rec["model"]["phase_g"] == 0.6 and rec["model"]["bounces"] == 3
    assert rec["model"]["ms"]["grid"] == list(vol.shape)
    # the target passed through a float32 EXR: its round-off beside the solve's
    assert _rel(jnp.asarray(doc["sh"], jnp.float32), l_true) \
        <= LIGHT_ROUNDOFF_ULPS * EPS32 * doc["cond"]
    assert "phase g = 0.6, bounces 3" in stdout


def test_cli_invert_sun_dir_with_bounces_refused(invert_light_cfg, tmp_path, capsys):
    """The bounces' sun channel is of one direction: ``fit_sun_dir`` with bounces > 1
    is refused before any work, naming both keys."""
    cfg, _ = invert_light_cfg
    text = cfg.read_text().replace(
        'what = "light"', 'what = "light"\nfit_sun_dir = true\n[render]\nbounces = 2')
    cfg.write_text(text.replace("map_height = 8", 'map_height = 8\nsun_mode = "direct"\n'
                                "sun_strength = 1.0"))
    code, _, err = _cli(["invert", cfg, "--out", tmp_path / "bad"], capsys)
    assert code == 2
    needle = "[inverse] fit_sun_dir: not with [render] bounces = 2"
    assert len(err.strip().splitlines()) == 1 and needle in err, err


def _sun_config(tmp_path, sun_problem):
    """`INVERT_TINY` with ``sun_problem``'s blob and a direct sun (the truth as the
    config's [light] sun), the target that problem's image, ``fit_sun_dir = true``
    with the scan's guess."""
    from shfit.io.images import write_exr

    _, _, ti, sun, l_true = sun_problem
    write_exr(tmp_path / "target.exr", np.asarray(relight(ti, l_true, sun=sun)))
    text = INVERT_TINY.replace("sigma_scale = 1.5", "sigma_scale = 4.0")
    text = text.replace("map_height = 8", "map_height = 8\nsun_mode = \"direct\"\n"
                        f"sun_dir = {list(SUN_TRUE)}\nsun_strength = 1.0")
    text = text.replace('what = "light"', 'what = "light"\nfit_sun_dir = true\n'
                        'sun_init = "scan"')
    p = tmp_path / "sun.toml"
    p.write_text(text)
    return p


@pytest.mark.slow
def test_cli_invert_sun_direction(sun_problem, tmp_path, capsys):
    """``fit_sun_dir = true``: the scan's guess, the solve, the recovered sun in
    ``light_sh.json`` (``"sun": {"dir", "strength"}``, the other keys unchanged) and
    ``invert.json``; the target is the CLI's own model (exact transfer, 16 directions),
    so the direction comes back to round-off."""
    import json

    cfg = _sun_config(tmp_path, sun_problem)
    out = tmp_path / "out"
    code, stdout, err = _cli(["invert", cfg, "--out", out], capsys)
    assert code == 0, err
    doc = json.loads((out / "light_sh.json").read_text())
    assert {"bands", "sh", "cond", "ridge", "residual", "sun_strength"} <= set(doc)
    assert doc["bands"] == 2 and np.asarray(doc["sh"]).shape == (4, 3)
    assert doc["sun"]["strength"] == doc["sun_strength"]
    rec = json.loads((out / "invert.json").read_text())
    sf = rec["sun_fit"]
    assert sf["init_rule"] == "scan" and sf["dir"] == doc["sun"]["dir"]
    assert sf["moved_deg"] > 0.0
    tol = math.degrees(SUN_DIR_ULPS * EPS32 / sf["sigma_min"])
    assert sf["angle_to_config_deg"] <= tol
    assert math.degrees(_angle(doc["sun"]["dir"], SUN_TRUE)) <= tol
    assert _rel(jnp.asarray(doc["sun"]["strength"]), jnp.asarray(SUN_E)) < 1e-2
    assert rec["after"]["flip"] < rec["before"]["flip"]
    assert "sun: direction" in stdout


@pytest.mark.parametrize("edit, needle", [
    (('what = "light"', 'what = "light"\nfit_sun_dir = true'),
     "[inverse] fit_sun_dir: needs [light] sun_mode = 'direct'"),
    (('what = "light"', 'what = "density"\nfit_sun_dir = true'),
     "[inverse] fit_sun_dir: only with what = 'light'"),
    (('what = "light"', 'what = "light"\nfit_sun_dir = "yes"'), "[inverse] fit_sun_dir"),
    (('what = "light"', 'what = "light"\nsun_init = "guess"'), "[inverse] sun_init"),
])
def test_cli_invert_sun_bad_input(invert_light_cfg, tmp_path, capsys, edit, needle):
    cfg, _ = invert_light_cfg
    cfg.write_text(cfg.read_text().replace(*edit))
    code, _, err = _cli(["invert", cfg, "--out", tmp_path / "bad"], capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and needle in err, err


@pytest.mark.parametrize("edit, needle", [
    (("target.exr", "missing.exr"), "missing.exr: no such file"),
    (('what = "light"', 'what = "shape"'), "[inverse] what"),
    (("width = 10", "width = 11"), "[camera] width x height is 11x10"),
    (('target = "target.exr"', "target = []"), "[inverse] target: required"),
])
def test_cli_invert_bad_input(invert_light_cfg, tmp_path, capsys, edit, needle):
    cfg, _ = invert_light_cfg
    cfg.write_text(cfg.read_text().replace(*edit))
    code, _, err = _cli(["invert", cfg, "--out", tmp_path / "bad"], capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and needle in err, err


def test_cli_invert_nan_target(invert_light_cfg, tmp_path, capsys):
    from shfit.io.images import write_exr

    cfg, _ = invert_light_cfg
    write_exr(cfg.parent / "target.exr", np.full((10, 10, 3), np.nan, np.float32))
    code, _, err = _cli(["invert", cfg, "--out", tmp_path / "bad"], capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "NaN" in err and "target.exr" in err


@pytest.mark.slow
def test_cli_invert_density_resumes_after_kill(tmp_path, capsys, monkeypatch):
    """A run killed after two iterations resumes from its checkpoint: the rerun does
    only the rest, and its first losses are the killed run's."""
    import json

    import shfit.app.invert as inv
    from shfit.io.images import write_exr

    bands, dirs = 2, 8
    cams = _ring(2, 8)
    vol = scenes.gaussian_blob(8, width=0.3, peak=1.0, sigma_scale=1.5, albedo=0.9).volume
    env = L.constant(0.5)  # the config's [light]
    occ = full_occupancy(vol)
    field = transfer_grid(vol, 8, bands, directions=dirs)
    origins = []
    for i, c in enumerate(cams):
        write_exr(tmp_path / f"t{i}.exr",
                  np.asarray(render_image(vol, field, env, c, occupancy=occ)))
        origins.append([float(x) for x in c.origin])
    text = INVERT_TINY.replace('target = "target.exr"', 'target = ["t0.exr", "t1.exr"]')
    text = text.replace('what = "light"', f'what = "density"\nresolution = 8\n'
                        f'iterations = 4\nlearning_rate = 0.1\norigins = {origins}')
    text = text.replace("width = 10\nheight = 10", "width = 8\nheight = 8")
    text = text.replace("directions = 16", f"directions = {dirs}")
    cfg = tmp_path / "density.toml"
    cfg.write_text(text)
    out = tmp_path / "out"
    real = inv.fit_density

    def killed_after_two(*a, on_iteration, **kw):
        def cb(st):
            on_iteration(st)
            if len(st.loss) == 2:
                raise KeyboardInterrupt

        return real(*a, on_iteration=cb, **kw)

    monkeypatch.setattr(inv, "fit_density", killed_after_two)
    code, _, _ = _cli(["invert", cfg, "--out", out], capsys)
    assert code == 130 and (out / inv.CHECKPOINT).is_file()
    first = list(np.load(out / inv.CHECKPOINT)["loss"])
    assert len(first) == 2 and not (out / "invert.json").exists()
    monkeypatch.setattr(inv, "fit_density", real)
    code, stdout, err = _cli(["invert", cfg, "--out", out], capsys)
    assert code == 0, err
    assert "resuming" in stdout
    rec = json.loads((out / "invert.json").read_text())
    assert len(rec["loss"]) == 4 and rec["loss"][:2] == first
    assert (out / "density.npz").is_file() and (out / "density.vol").is_file()
    assert (out / "loss.png").is_file()


# --------------------------------------------------------------------------------------
# The light with the forward physics: HG phase, direct sun, bounces (issue 27)

#: The phase of the forward-physics tests (the default config's).
PHASE_G = 0.6


def _physics_problem(dtype=jnp.float32):
    """The light problem's blob and view with a direct sun, its exact-SH transfer images
    and its bounce light (3 bounces at g = 0.6 on a 6^3 grid: the diffuse and the
    forward part), in ``dtype``."""
    from shfit.fields.multiscatter import bounces_transfer
    from shfit.inverse import bounce_images

    vol = scenes.gaussian_blob(12, width=0.3, peak=1.0, sigma_scale=4.0).volume
    vol = Volume(vol.density.astype(dtype), vol.bbox_min, vol.bbox_max, vol.sigma_scale,
                 vol.albedo)
    cam = Camera((0.0, -3.5, 0.8), fov=40.0, width=20, height=20)
    field = transfer_grid(vol, 12, BANDS, directions=64)
    l_true = L.project_sh(_sky(dtype=dtype), BANDS)
    sun = Sun((0.4, 0.3, 0.85), (5.0, 4.5, 4.0))
    ti = transfer_images(vol, field, cam, sun=sun)
    b = bounces_transfer(vol, 6, BANDS, 3, phase_g=PHASE_G, sun_dir=sun.direction,
                         directions=32)
    extra = bounce_images(vol, b, cam, phase_g=PHASE_G, sun=sun)
    return vol, cam, ti, extra, sun, l_true


@pytest.fixture(scope="module")
def physics_problem():
    """`_physics_problem` in float32."""
    return _physics_problem()


def test_phase_columns_are_the_renderers_phase(physics_problem):
    """``phase_columns(P) @ l`` is the in-scattering `relight` shades under HG (before
    its clamp, which a positive sky never reaches), and ``P`` itself at g = 0."""
    from shfit.inverse import phase_columns

    _, cam, ti, _, _, l_true = physics_problem
    K = BANDS * BANDS
    P = ti.transfer.reshape(-1, K + 1)[:, :K]
    d = ti.dirs.reshape(-1, 3)
    assert phase_columns(P, d, 0.0, BANDS) is P
    ours = (phase_columns(P, d, PHASE_G, BANDS) @ l_true).reshape(cam.height, cam.width, 3)
    nosun = TransferImages(ti.transfer[..., :K], ti.t_far, ti.dirs, ti.albedo, ti.samples)
    want = relight(nosun, l_true, background=None, phase_g=PHASE_G) / ti.albedo
    # float32 einsums of O(1) terms over K = 9 products each (two orders of summation)
    np.testing.assert_allclose(ours, want, rtol=1e-5, atol=1e-5 * float(jnp.max(want)))


def test_light_with_phase_sun_and_bounces(x64):
    """An image rendered with g = 0.6, a direct sun and 3 bounces gives its light and
    sun back to the normal equations' round-off when the fit has the same physics; the
    isotropic single-scattering fit of the same image (the old model) is far off.

    In float64: the sun's forward lobe at g = 0.6 is nearly a combination of the SH
    columns in this 40-degree view (cond of the equilibrated Gram 1.7e5, measured), past
    float32's `COND_LIMIT_F32` = 1e5, where the automatic ridge biases the light by
    design (`test_light_phase_sun_float32_is_ridged` states what float32 gives)."""
    from shfit.inverse import forward_image

    vol, cam, ti, extra, sun, l_true = _physics_problem(jnp.float64)
    img = forward_image(ti, l_true, phase_g=PHASE_G, sun=sun, extra_images=extra)
    fit = fit_light(img, vol, ti, cam, phase_g=PHASE_G, sun_dir=sun.direction,
                    extra_images=extra)
    assert float(fit.ridge) < 1e-12  # below COND_LIMIT_F64: no automatic ridge
    tol = LIGHT_ROUNDOFF_ULPS * EPS64 * float(fit.cond)
    assert _rel(fit.light_sh, l_true) <= tol
    assert _rel(fit.sun_strength, jnp.asarray(sun.irradiance, jnp.float64)) <= tol
    again = forward_image(ti, fit.light_sh, phase_g=PHASE_G, sun=Sun(sun.direction,
                          np.asarray(fit.sun_strength)), extra_images=extra)
    assert _rel(again, img) <= tol
    wrong = fit_light(img, vol, ti, cam, sun_dir=sun.direction)  # g = 0, no bounces
    assert _rel(wrong.light_sh, l_true) > 1e6 * tol  # guard: the physics matters here


def test_light_phase_sun_float32_is_ridged(physics_problem):
    """The same fit in float32: the Gram's condition passes `COND_LIMIT_F32`, the
    automatic ridge ``lambda_max / limit`` is applied and reported, and the fitted image
    still matches the target to the ridge's size (the light's bias is what the ridge
    trades for stability: 43% on bands 0-2 here, measured; fewer bands, a wider view or
    float64 remove it)."""
    from shfit.fields.poly.gram import COND_LIMIT_F32
    from shfit.inverse import forward_image

    vol, cam, ti, extra, sun, l_true = physics_problem
    img = forward_image(ti, l_true, phase_g=PHASE_G, sun=sun, extra_images=extra)
    fit = fit_light(img, vol, ti, cam, phase_g=PHASE_G, sun_dir=sun.direction,
                    extra_images=extra)
    assert float(fit.cond) > COND_LIMIT_F32
    # the ridge is lambda_max / limit, and the equilibrated Gram's trace / m = 1 puts
    # lambda_max in [1, m] (m = 9 SH columns + the sun's)
    m = BANDS * BANDS + 1
    assert 1.0 / COND_LIMIT_F32 <= float(fit.ridge) <= m / COND_LIMIT_F32
    # a ridge of 1e-5 relative on unit-diagonal normal equations moves the residual by
    # about sqrt(ridge) of the data's norm (3e-3): 1e-2 is that with headroom
    assert float(fit.residual) <= 1e-2


def test_light_physics_bad_input(physics_problem):
    vol, cam, ti, extra, sun, _ = physics_problem
    img = np.ones((cam.height, cam.width, 3), np.float32)
    with pytest.raises(ValueError, match="extra_images\\[0\\]"):
        fit_light(img, vol, ti, cam, sun_dir=sun.direction, extra_images=[ti])
    nosun = TransferImages(ti.transfer[..., :-1], ti.t_far, ti.dirs, ti.albedo, ti.samples)
    with pytest.raises(ValueError, match="sun channel"):
        fit_light(img, vol, ti, cam, sun_dir=sun.direction, extra_images=[(nosun, 0.0)])
    with pytest.raises(ValueError, match="fit_sun_dir"):
        fit_light(img, vol, ti, cam, fit_sun_dir=True, extra_images=extra)
    with pytest.raises(ValueError, match="phase_g"):
        fit_light(img, vol, ti, cam, sun_dir=sun.direction, phase_g=1.5)
