"""The direct sun (shfit.transport.sun).

Invariants: `Sun` checks its direction and irradiance; the exact transmittance of a
homogeneous box is ``exp(-σ ℓ)`` with ``ℓ`` the distance to the box exit along the
sun; the swept grid (one sweep of the dense grid's kernel) is exact for an axis-aligned
sun in a homogeneous box and converges to the exact transmittance of a Gaussian blob
as the grid is refined (first order: the sweep's numerical diffusion); the per-sample
in-scatter ``σ_s E p(s·d) T`` integrated along a camera ray through a homogeneous box
equals the closed-form integral (attenuated on both legs), and in an optically thin
box ``∫ σ_s p E dt = σ_s p E · chord``.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from shfit.core.volume import Volume, ray_box
from shfit.scene.phase import hg
from shfit.scene.scenes import gaussian_blob
from shfit.transport import sun as sunmod

#: float32 round-off of an exponential of an optical depth of order one, summed over a
#: march of ~1e2 steps.
TOL_T_F32 = 2e-6


def _box(sigma, albedo=0.8, n=8):
    return Volume(np.ones((n, n, n), np.float32), (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0),
                  sigma, albedo)


def _exit_distance(x, s):
    """Distance from points ``x (n, 3)`` inside [-1, 1]^3 to the box exit along ``s``."""
    with np.errstate(divide="ignore"):
        t = np.where(s > 0, (1 - x) / s, np.where(s < 0, (-1 - x) / s, np.inf))
    return t.min(axis=-1)


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("bad", [(0, 0, 0), (1, 2), (np.nan, 0, 1)])
def test_sun_rejects_bad_direction(bad):
    with pytest.raises(ValueError, match="Sun\\(direction\\)"):
        sunmod.Sun(bad, 1.0)


def test_sun_rejects_bad_irradiance():
    with pytest.raises(ValueError, match="Sun\\(irradiance"):
        sunmod.Sun((0, 0, 1), (1.0, -1.0, 1.0))
    s = sunmod.Sun((0, 0, 2), 3.0)
    assert np.allclose(s.direction, [0, 0, 1]) and np.allclose(s.irradiance, [3, 3, 3])


def test_exact_transmittance_of_a_homogeneous_box():
    sigma = 1.3
    vol = _box(sigma)
    s = _unit([0.4, -0.3, 0.8])
    x = np.random.default_rng(0).uniform(-0.95, 0.95, size=(50, 3))
    T = np.asarray(sunmod.SunExact(vol, jnp.asarray(s)).eval(jnp.asarray(x, jnp.float32)))
    expect = np.exp(-sigma * _exit_distance(x, s))
    assert np.abs(T - expect).max() <= TOL_T_F32


def test_grid_exact_for_an_axis_aligned_sun():
    sigma = 1.3
    vol = _box(sigma)
    g = sunmod.sun_grid(vol, 8, (0.0, 0.0, 1.0))
    z = -1 + (np.arange(8) + 0.5) * 0.25
    expect = np.broadcast_to(np.exp(-sigma * (1 - z)), (8, 8, 8))
    assert g.values.shape == (8, 8, 8)
    assert np.abs(np.asarray(g.values) - expect).max() <= TOL_T_F32
    assert g.storage_bytes == 8**3 * 4


def test_grid_converges_to_exact_on_a_blob():
    vol = gaussian_blob(32, width=0.25, sigma_scale=6.0).volume
    s = _unit([0.5, 0.3, 0.81])
    x = np.random.default_rng(1).uniform(-0.6, 0.6, size=(400, 3)).astype(np.float32)
    exact = np.asarray(sunmod.SunExact(vol, jnp.asarray(s)).eval(jnp.asarray(x)))
    errs = []
    for res in (16, 32, 64):
        T = np.asarray(sunmod.sun_grid(vol, res, s).eval(jnp.asarray(x)))
        errs.append(np.abs(T - exact).max())
    # first order in the grid spacing (sweep diffusion + trilinear lookups of exp(-τ));
    # measured max |ΔT| (T in [0.03, 1]): 16: 5.3e-2, 32: 2.7e-2, 64: 1.4e-2 (128: 7.5e-3)
    assert errs[1] < 0.6 * errs[0] and errs[2] < 0.6 * errs[1]
    assert errs[2] < 2e-2


def _camera_integral(vol, o, d, s, g, E, n=4000):
    """``∫ T_cam(t) σ_s E p(s·d) T_sun(x(t)) dt`` along ``o + t d`` by a midpoint rule
    over the box chord, with shfit's exact sun transmittance and `sun_inscatter`."""
    t0, t1 = (float(v) for v in ray_box(jnp.asarray(o), jnp.asarray(d), vol.bbox_min,
                                        vol.bbox_max))
    h = (t1 - t0) / n
    t = t0 + (np.arange(n) + 0.5) * h
    x = (o[None] + t[:, None] * d[None]).astype(np.float32)
    sun = sunmod.Sun(s, E)
    T = sunmod.SunExact(vol, jnp.asarray(s)).eval(jnp.asarray(x))
    Ls = np.asarray(sunmod.sun_inscatter(vol, jnp.asarray(x),
                                         jnp.broadcast_to(jnp.asarray(d, jnp.float32), x.shape),
                                         sun, g, T), np.float64)
    Tcam = np.exp(-float(vol.sigma_scale) * (t - t0))
    return h * np.sum(Tcam[:, None] * Ls, axis=0), t0, t1


@pytest.mark.parametrize("g", [0.0, 0.6, -0.3])
def test_inscatter_integral_of_a_homogeneous_box(g):
    sigma, albedo = 0.9, 0.7
    vol = _box(sigma, albedo)
    o = np.array([-3.0, -0.4, 0.2])
    d = _unit([1.0, 0.15, -0.05])
    s = _unit([0.3, 0.5, 0.81])
    E = np.array([2.0, 1.0, 0.5])
    got, t0, t1 = _camera_integral(vol, o, d, s, g, E)
    # closed form: the sun leg ℓ(t) is piecewise linear in t; integrate the analytic
    # integrand σ_s E p e^{-σ(t - t0)} e^{-σ ℓ(t)} with 2e5 midpoints (converged to 1e-10)
    tt = t0 + (np.arange(200_000) + 0.5) * (t1 - t0) / 200_000
    xx = o[None] + tt[:, None] * d[None]
    f = np.exp(-sigma * (tt - t0)) * np.exp(-sigma * _exit_distance(xx, s))
    p = (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * float(s @ d)) ** 1.5)
    expect = albedo * sigma * p * E * np.sum(f) * (t1 - t0) / 200_000
    # the shfit side: midpoint rule of 4000 steps (O(h^2) ~ 1e-7 relative; the kinks of
    # ℓ(t) cost O(h) locally) and float32 round-off
    assert np.allclose(got, expect, rtol=1e-5, atol=0)
    assert math.isclose(float(hg(float(s @ d), g)), p, rel_tol=1e-6)


def test_optically_thin_box_is_sigma_s_p_E_chord():
    sigma, albedo, g = 1e-3, 1.0, 0.6
    vol = _box(sigma, albedo)
    o = np.array([0.1, -3.0, 0.3])
    d = _unit([0.05, 1.0, 0.1])
    s = _unit([-0.2, 0.9, 0.4])  # looking roughly towards the sun: forward scattering
    E = np.array([1.0, 1.0, 1.0])
    got, t0, t1 = _camera_integral(vol, o, d, s, g, E, n=500)
    p = (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * float(s @ d)) ** 1.5)
    thin = albedo * sigma * p * E * (t1 - t0)
    # neglected attenuation: optical depth of both legs <= σ (chord + sun leg) <= 7σ
    assert np.allclose(got, thin, rtol=7 * sigma, atol=0)
    assert not np.allclose(got, thin, rtol=1e-7, atol=0)  # attenuation is there


# --------------------------------------------------------------------------------------
# The sun in the renderers (shfit.render.image, shfit.render.reference)


def _box_view():
    from shfit.core.camera import Camera

    return Camera((0.3, -3.2, 0.5), (0.0, 0.0, 0.0), fov=40.0, width=8, height=6)


def _analytic_image(vol, cam, s, g, E, n=100_000):
    """Per pixel ``∫ T_cam σ_s E p(s·d) T_sun dt`` through the homogeneous box (numpy
    float64, the exact sun leg ``ℓ(t)``): ``(H, W, 3)``."""
    o, d = (np.asarray(a, np.float64).reshape(-1, 3) for a in cam.rays())
    sigma, albedo = float(vol.sigma_scale), float(np.asarray(vol.albedo))
    out = np.zeros((o.shape[0], 3))
    for i in range(o.shape[0]):
        t0, t1 = (float(v) for v in ray_box(jnp.asarray(o[i]), jnp.asarray(d[i]),
                                            vol.bbox_min, vol.bbox_max))
        if t1 <= t0:
            continue
        tt = t0 + (np.arange(n) + 0.5) * (t1 - t0) / n
        xx = o[i][None] + tt[:, None] * d[i][None]
        f = np.exp(-sigma * (tt - t0) - sigma * _exit_distance(xx, s))
        p = (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * float(s @ d[i])) ** 1.5)
        out[i] = albedo * sigma * p * E * np.sum(f) * (t1 - t0) / n
    return out.reshape(cam.height, cam.width, 3)


#: The camera march's midpoint rule for ``T_sun`` over half-voxel segments: relative
#: error ~ (h σ)^2 / 24 (5e-4 at h = 0.125, σ = 0.9), measured 3e-4; float32 round-off.
TOL_SUN_IMAGE = 2e-3


@pytest.mark.parametrize("g", [0.0, 0.6])
def test_sun_image_of_a_homogeneous_box(g):
    from shfit.render.image import render_exact_sh
    from shfit.render.reference import render_reference
    from shfit.scene import lighting as L

    vol = _box(0.9, 0.7)
    cam = _box_view()
    s = _unit([-0.3, 0.8, 0.5])  # behind the box: forward scattering towards the camera
    E = np.array([2.0, 1.0, 0.5])
    sun = sunmod.Sun(s, E)
    truth = _analytic_image(vol, cam, s, g, E)
    assert truth.max() > 0.05
    zero = jnp.zeros((1, 3), jnp.float32)
    ex = np.asarray(render_exact_sh(vol, zero, cam, 1, directions=8, background=None,
                                    sun=sun, phase_g=g))
    ref = np.asarray(render_reference(vol, L.constant(0.0), cam, directions=8,
                                      background=None, sun=sun, phase_g=g))
    for img in (ex, ref):
        assert np.abs(img - truth).max() <= TOL_SUN_IMAGE * truth.max()


def test_sun_image_optically_thin():
    """T ≈ 1 on both legs: the image is ``albedo σ p E · chord`` (relative error at most
    the optical depth of both legs, ``σ (chord + sun leg) <= 7σ``)."""
    from shfit.render.image import render_exact_sh

    sigma, g = 1e-3, 0.6
    vol = _box(sigma, 1.0)
    cam = _box_view()
    s = _unit([-0.3, 0.8, 0.5])
    sun = sunmod.Sun(s, 1.0)
    img = np.asarray(render_exact_sh(vol, jnp.zeros((1, 3), jnp.float32), cam, 1,
                                     directions=8, background=None, sun=sun, phase_g=g))
    o, d = (np.asarray(a, np.float64) for a in cam.rays())
    t0, t1 = (np.asarray(v) for v in ray_box(jnp.asarray(o), jnp.asarray(d),
                                             vol.bbox_min, vol.bbox_max))
    chord = np.clip(t1 - t0, 0, None)
    p = (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * (d @ s)) ** 1.5)
    thin = (sigma * p * chord)[..., None] * np.ones(3)
    assert thin.max() > 0
    np.testing.assert_allclose(img, thin, rtol=7 * sigma, atol=1e-9)


@pytest.mark.parametrize("name", ["dense", "global"])
def test_sun_paths_agree(name):
    """Fused, two-pass and differentiable renders with a sun (and a phase) agree to
    round-off; transfer images carry the sun's channel and relight to the same image."""
    from helpers import camera, fitted_field, sky

    from shfit.render.image import relight, render_image, transfer_images
    from shfit.scene import lighting as L
    from shfit.scene import scenes as scenes

    vol = scenes.sphere_cloud(16, sigma_scale=8.0, albedo=(0.9, 0.8, 0.7)).volume
    field = fitted_field(name, vol)
    env, cam, g = sky(32), camera(), 0.6
    sun = sunmod.Sun((-0.2, 0.9, 0.4), (3.0, 2.5, 2.0))
    T = sunmod.sun_grid(vol, 16, sun.direction)
    kw = dict(phase_g=g, sun=sun, sun_field=T)
    one = np.asarray(render_image(vol, field, env, cam, fused=True, **kw))
    two = np.asarray(render_image(vol, field, env, cam, fused=False, **kw))
    dif = np.asarray(render_image(vol, field, env, cam, differentiable=True, **kw))
    nosun = np.asarray(render_image(vol, field, env, cam, fused=False, phase_g=g))
    scale = np.abs(two).max()
    assert np.abs(two - nosun).max() > 0.05 * scale  # the sun is seen
    # TOL_LINE_F32 of test_render (Chebyshev restriction of the global polynomial)
    np.testing.assert_allclose(one, two, atol=2e-5 * scale)
    np.testing.assert_allclose(dif, two, atol=2e-5 * scale)
    for fused in (True, False):
        ti = transfer_images(vol, field, cam, fused=fused, sun=sun, sun_field=T)
        assert ti.has_sun and ti.transfer.shape == (12, 16, 5)
        relit = np.asarray(relight(ti, L.project_sh(env, 2), background=env, phase_g=g,
                                   sun=sun))
        np.testing.assert_allclose(relit, two, atol=2e-5 * scale)
    assert sunmod.SunGrid(T.values, T.bbox_min, T.bbox_max).storage_bytes == 16**3 * 4


@pytest.mark.parametrize("setting, key", [("scene.phase_g=1.0", "[scene] phase_g"),
                                          ("light.sun_mode=\"direct\"", "[light] sun_strength"),
                                          ("render.bounces=0", "[render] bounces"),
                                          ("render.bounces=some", "[render] bounces"),
                                          ("render.ms_tol=0.2", "[render] ms_tol"),
                                          ("scene.albedo=1.2", "[scene] albedo")])
def test_cli_rejects_bad_lighting_with_one_line(setting, key, tmp_path, capsys):
    from shfit.app.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text("[scene]\nkind = \"gaussian_blob\"\nresolution = 8\n")
    try:
        code = main(["run", str(cfg), "--out", str(tmp_path / "out"), "--quiet",
                     "--set", setting])
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and key in err, err
