"""Environment maps: lookup, procedural skies, SH projection.

Invariants: the lookup reproduces the map at pixel centres and wraps in azimuth; pixel
solid angles sum to 4π; a constant map projects to ``sqrt(4π) c`` in ``k = 0`` and to
zero elsewhere up to the midpoint rule's ``O(1/H^2)``; a map rasterised from known SH
coefficients reprojects to them; the sun lobe carries exactly its stated power;
`cell_radiance` conserves the map's power.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shfit.core.sh import fibonacci_rule, sh_basis
from shfit.scene import lighting as L

#: float32 round-off of sums over ~1e5 pixels.
TOL_F32_SUM = 2e-6
#: Midpoint rule in θ with exact pixel areas: the error of a band-l harmonic is about
#: (π/H)^2 l(l+1)/24 of its size. Measured: constant map, 6 bands, H=128: 8.0e-4 of
#: sqrt(4π)|c|; known 4-band combination, H=128: 6.2e-5 of max|c|.
TOL_CONST_LEAK_H128 = 1.5e-3
TOL_REPROJECT_H128 = 2e-4


def _dir(theta, phi):
    return np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                     math.cos(theta)])


def test_pixel_solid_angles_sum_to_4pi():
    om = L.pixel_solid_angles(37, 50)
    assert om.sum() * 50 == pytest.approx(4 * math.pi, rel=1e-12)
    # row 0 is the +z pole, rows symmetric about the equator
    np.testing.assert_allclose(om, om[::-1], rtol=1e-12)
    assert L.pixel_directions(37, 50)[0, 0, 2] > 0.99


def test_radiance_reproduces_pixel_centres_and_wraps():
    rng = np.random.default_rng(0)
    m = rng.uniform(0, 1, (6, 8, 3)).astype(np.float32)
    env = L.Environment(m)
    d = L.pixel_directions(6, 8)
    np.testing.assert_allclose(env.radiance(jnp.asarray(d, jnp.float32)), m, atol=2e-6)
    # φ = 0 lies halfway between the last and the first column (wrap in φ)
    row = 2
    theta = math.pi * (row + 0.5) / 6
    got = np.asarray(env.radiance(jnp.asarray(_dir(theta, 0.0), jnp.float32)))
    np.testing.assert_allclose(got, 0.5 * (m[row, 0] + m[row, -1]), atol=2e-6)
    # straight up reads the first row (clamped), averaged over the wrap at φ = 0
    up = np.asarray(env.radiance(jnp.asarray([0.0, 0.0, 2.0])))
    np.testing.assert_allclose(up, 0.5 * (m[0, 0] + m[0, -1]), atol=2e-6)
    # unnormalised directions are normalised
    np.testing.assert_allclose(env.radiance(jnp.asarray(3 * d[1, 3], jnp.float32)), m[1, 3],
                               atol=2e-6)


def test_radiance_is_differentiable_in_the_map():
    m = jnp.ones((4, 8, 3))
    g = jax.grad(lambda mm: L.Environment(mm).radiance(jnp.asarray([1.0, 0.2, 0.1])).sum())(m)
    assert float(g.sum()) == pytest.approx(3.0, rel=1e-6)  # bilinear weights sum to one


def test_constant_map_projects_to_y00_only():
    c = np.array([1.0, 2.0, 3.0])
    leaks = []
    for H in (64, 128):
        env = L.constant(c, height=H, width=2 * H)
        l = np.asarray(L.project_sh(env, 6))
        np.testing.assert_allclose(l[0], math.sqrt(4 * math.pi) * c, rtol=TOL_F32_SUM)
        leaks.append(np.abs(l[1:]).max() / (math.sqrt(4 * math.pi) * c.max()))
    assert leaks[1] < TOL_CONST_LEAK_H128
    assert 3.0 < leaks[0] / leaks[1] < 5.0  # second order in 1/H
    # m != 0 vanishes exactly by the azimuthal sum (to round-off)
    l = np.asarray(L.project_sh(L.constant(c, height=64, width=128), 4))
    m_nonzero = [k for k in range(16) if k != math.isqrt(k) ** 2 + math.isqrt(k)]
    assert np.abs(l[m_nonzero]).max() < 1e-5


def test_known_sh_combination_reprojects(x64):
    rng = np.random.default_rng(1)
    c = rng.normal(size=(16, 3))
    H = 128
    d = L.pixel_directions(H, 2 * H)
    m = np.asarray(sh_basis(jnp.asarray(d), 4)) @ c
    shift = -m.min()  # keep the map non-negative: adds shift*sqrt(4π) to l_0
    c_ref = c.copy()
    c_ref[0] += shift * math.sqrt(4 * math.pi)
    l = np.asarray(L.project_sh(L.Environment(jnp.asarray(m + shift)), 4))
    assert np.abs(l - c_ref).max() / np.abs(c_ref).max() < TOL_REPROJECT_H128
    # and the band-limited radiance of the coefficients is the map again
    np.testing.assert_allclose(L.sh_radiance(jnp.asarray(c_ref), jnp.asarray(d)), m + shift,
                               atol=1e-10)


def test_sky_sun_power_and_peak():
    sun = np.array([1.0, 0.5, 1.2])
    sun = sun / np.linalg.norm(sun)
    base = L.sky((0.2, 0.4, 1.0), (0.9, 0.9, 1.0), (0.3, 0.25, 0.2), height=128, width=256)
    withsun = L.sky((0.2, 0.4, 1.0), (0.9, 0.9, 1.0), (0.3, 0.25, 0.2), sun_dir=sun * 3,
                    sun_size_deg=4.0, sun_strength=7.0, sun_rgb=(1.0, 0.9, 0.8),
                    height=128, width=256)
    om = L.pixel_solid_angles(128, 256)[:, None, None]
    power = np.sum((np.asarray(withsun.map, np.float64) - np.asarray(base.map)) * om,
                   axis=(0, 1))
    np.testing.assert_allclose(power, 7.0 * np.array([1.0, 0.9, 0.8]), rtol=1e-5)
    l_diff = np.asarray(L.project_sh(withsun, 1)) - np.asarray(L.project_sh(base, 1))
    np.testing.assert_allclose(l_diff[0], power / math.sqrt(4 * math.pi), rtol=1e-4)
    # the brightest pixel looks at the sun (within a pixel)
    flat = np.asarray(withsun.map).sum(-1)
    r, c = np.unravel_index(np.argmax(flat), flat.shape)
    assert L.pixel_directions(128, 256)[r, c] @ sun > math.cos(math.radians(2.0))
    # ground below, zenith colour overhead
    np.testing.assert_allclose(base.map[-1, 0], [0.3, 0.25, 0.2], rtol=1e-6)
    np.testing.assert_allclose(base.map[0, 0], [0.2, 0.4, 1.0], rtol=0.1)


def test_cell_radiance_conserves_power():
    env = L.sky((0.2, 0.4, 1.0), (0.9, 0.9, 1.0), (0.3, 0.25, 0.2), sun_dir=(0, 1, 1),
                sun_size_deg=1.0, sun_strength=20.0, height=64, width=128)
    dirs, w = fibonacci_rule(64)
    Ld = np.asarray(L.cell_radiance(env, dirs, w), np.float64)
    om = L.pixel_solid_angles(64, 128)[:, None, None]
    total = np.sum(np.asarray(env.map, np.float64) * om, axis=(0, 1))
    np.testing.assert_allclose((np.asarray(w)[:, None] * Ld).sum(0), total, rtol=1e-5)
    # a point lookup at 64 directions misses most of a 1-degree sun
    Lp = np.asarray(env.radiance(dirs), np.float64)
    assert abs((np.asarray(w)[:, None] * Lp).sum(0)[0] - total[0]) > 0.2 * 20.0


def test_from_exr_round_trip(tmp_path):
    io = pytest.importorskip("shfit.io.images")
    m = np.random.default_rng(2).uniform(0, 5, (8, 16, 3)).astype(np.float32)
    io.write_exr(tmp_path / "env.exr", m)
    env = L.from_exr(tmp_path / "env.exr")
    np.testing.assert_array_equal(np.asarray(env.map), m)


@pytest.mark.parametrize("bad, match", [
    (np.ones((4, 8)), "must be"),
    (np.ones((1, 8, 3)), "must be"),
    (-np.ones((4, 8, 3)), "negative"),
    (np.full((4, 8, 3), np.nan), "NaN"),
])
def test_environment_rejects_bad_maps(bad, match):
    with pytest.raises(ValueError, match=match):
        L.Environment(bad)


@pytest.mark.parametrize("call, match", [
    (lambda: L.project_sh(L.constant(1.0), 0), "bands"),
    (lambda: L.sky(1, 1, 1, sun_dir=(0, 0, 0), sun_strength=1.0), "sun_dir"),
    (lambda: L.sky(-1, 1, 1), "zenith_rgb"),
    (lambda: L.sh_radiance(jnp.ones((5, 3)), jnp.ones((2, 3))), "light_sh"),
], ids=["bands", "sun_dir", "zenith_rgb", "light_sh"])
def test_bad_arguments(call, match):
    with pytest.raises(ValueError, match=match):
        call()
