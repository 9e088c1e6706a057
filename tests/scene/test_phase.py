"""Henyey-Greenstein phase, its SH, the real Gaunt tensor and the effective light
(shfit.scene.phase).

Invariants: HG integrates to one with mean cosine g (Gauss-Legendre in μ); its zonal
coefficients are the numerical projection of the function; the rotated form equals
`shfit.core.sh.rotate_zonal` and sums back to the function (addition theorem); the Gaunt
tensor expands the product of two harmonics exactly and obeys the selection rules;
the per-ray effective light equals brute-force quadrature of ``L(ω) p(ω·d) Y_k(ω)``
for random band-limited lights (exact, no phase truncation), is ``l / (4π)`` at
``g = 0`` (today's isotropic light), converges for a sharp (non band-limited) light as
the light's bands grow, and composes with jit and grad in ``g``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shfit.core.sh import gauss_product_rule, project, rotate_zonal, sh_basis
from shfit.scene import phase as phase

#: float64 quadrature of a smooth integrand with a Gauss rule far beyond its effective
#: degree: round-off of ~1e3 summed terms.
TOL_QUAD_F64 = 1e-12
#: float32 round-off on contractions of ~1e2-1e3 terms of order one.
TOL_F32 = 2e-6
#: Relative float64 round-off for the exact (band-limited) identities.
TOL_EXACT_F64 = 1e-12

G_VALUES = [-0.9, -0.3, 0.0, 0.6, 0.9]


def _random_dirs(n, seed=0):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize("g", G_VALUES)
def test_hg_normalised_with_mean_cosine_g(x64, g):
    # ∫ p dω = 2π ∫ p(μ) dμ by 200 Gauss-Legendre nodes: converged for the g = ±0.9 peak
    # (width ~ 1-|g|; 7.5e-9 at 100 nodes, 5e-13 at 200, where numpy's nodes' own
    # round-off takes over: TOL_QUAD_F64).
    mu, w = np.polynomial.legendre.leggauss(200)
    p = np.asarray(phase.hg(jnp.asarray(mu), g))
    assert abs(2 * math.pi * np.sum(w * p) - 1.0) <= TOL_QUAD_F64
    assert abs(2 * math.pi * np.sum(w * p * mu) - g) <= TOL_QUAD_F64


def test_hg_closed_forms(x64):
    mu = jnp.linspace(-1.0, 1.0, 11)
    assert np.allclose(phase.hg(mu, 0.0), 1 / (4 * math.pi), rtol=0, atol=1e-16)
    g = 0.6
    # forward peak (1+g)/(4π(1-g)^2), backward (1-g)/(4π(1+g)^2), and p(μ, g) = p(-μ, -g)
    assert math.isclose(float(phase.hg(1.0, g)), (1 + g) / (4 * math.pi * (1 - g) ** 2),
                        rel_tol=1e-14)
    assert math.isclose(float(phase.hg(-1.0, g)), (1 - g) / (4 * math.pi * (1 + g) ** 2),
                        rel_tol=1e-14)
    assert np.allclose(phase.hg(mu, g), phase.hg(-mu, -g), rtol=1e-14, atol=0)


def test_hg_dtype():
    assert phase.hg(jnp.zeros(3, jnp.float32), 0.5).dtype == jnp.float32
    assert phase.hg(np.zeros(3, np.int32), 0.5).dtype == jnp.float32


@pytest.mark.parametrize("bad", [1.0, -1.0, 1.5, float("nan"), "x", None])
def test_bad_g_is_named(bad):
    with pytest.raises(ValueError, match=r"\(-1, 1\)"):
        phase.hg(0.0, bad)
    with pytest.raises(ValueError, match="hg_zonal"):
        phase.hg_zonal(bad, 4)


@pytest.mark.parametrize("g", [-0.3, 0.6])
def test_zonal_coefficients_are_the_projection(x64, g):
    bands = 10
    d, w = gauss_product_rule(64, dtype=jnp.float64)
    c = np.asarray(project(phase.hg(d[:, 2], g), d, w, bands))
    expect = np.zeros(bands * bands)
    z = phase.hg_zonal(g, bands)
    for l in range(bands):
        expect[l * l + l] = z[l]
    assert np.abs(c - expect).max() <= TOL_QUAD_F64
    assert np.allclose(z, g ** np.arange(bands) * np.sqrt((2 * np.arange(bands) + 1)
                                                          / (4 * math.pi)), rtol=1e-15)


@pytest.mark.parametrize("g", [-0.3, 0.6])
def test_rotated_hg_matches_rotate_zonal_and_sums_back(x64, g):
    axes = _random_dirs(4, seed=1)
    bands = 12
    c = np.asarray(phase.hg_sh(g, jnp.asarray(axes), bands))
    for a, ca in zip(axes, c, strict=True):
        r = np.asarray(rotate_zonal(jnp.asarray(phase.hg_zonal(g, bands)), jnp.asarray(a)))
        assert np.abs(ca - r).max() <= TOL_EXACT_F64
    om = _random_dirs(6, seed=2)
    back = np.asarray(sh_basis(jnp.asarray(om), bands)) @ c.T  # (6, 4)
    truth = np.asarray(phase.hg(jnp.asarray(om @ axes.T), g))
    # the series' tail: |Σ_{l >= bands} (2l+1)/(4π) g^l P_l| <= Σ (2l+1)/(4π) |g|^l
    l = np.arange(bands, 400)
    tail = np.sum((2 * l + 1) / (4 * math.pi) * abs(g) ** l)
    assert np.abs(back - truth).max() <= tail + TOL_EXACT_F64


def test_triple_product_expands_products_exactly(x64):
    La, Lb = 3, 4
    L = La + Lb - 1  # Y_i Y_j is band-limited to La + Lb - 1 bands
    G = phase.triple_product(L, La, Lb)
    assert G.shape == (L * L, La * La, Lb * Lb) and not G.flags.writeable
    om = jnp.asarray(_random_dirs(20, seed=3))
    Y = np.asarray(sh_basis(om, L))
    prod = np.einsum("nk,kij->nij", Y, G)
    direct = Y[:, : La * La, None] * Y[:, None, : Lb * Lb]
    assert np.abs(prod - direct).max() <= TOL_EXACT_F64
    # G_{k i 0} = δ_ki / sqrt(4π); symmetric; the triangle rule l_j <= l_k + l_i
    G4 = phase.triple_product(4)
    assert np.allclose(G4[:, :, 0], np.eye(16) / math.sqrt(4 * math.pi), rtol=0, atol=1e-15)
    assert np.allclose(G4, G4.transpose(1, 0, 2), atol=1e-15)
    assert np.allclose(G4, G4.transpose(2, 1, 0), atol=1e-15)
    bk = phase.band_of(L * L)
    ba, bb = phase.band_of(La * La), phase.band_of(Lb * Lb)
    forbidden = bb[None, None, :] > bk[:, None, None] + ba[None, :, None]
    assert np.all(G[forbidden] == 0.0)


def _brute_force(light_sh, g, dirs, bands, n_theta=64):
    """``∫ L(ω) p(ω·d) Y_k(ω) dω`` by a Gauss product rule, for L = Σ l_i Y_i."""
    La = int(round(math.sqrt(light_sh.shape[0])))
    dq, wq = gauss_product_rule(n_theta, dtype=jnp.float64)
    L = np.asarray(sh_basis(dq, La)) @ light_sh  # (N, C)
    P = np.asarray(phase.hg(dq @ jnp.asarray(dirs).T, g))  # (N, R)
    Y = np.asarray(sh_basis(dq, bands))
    return np.einsum("n,nc,nr,nk->rkc", np.asarray(wq), L, P, Y)


@pytest.mark.parametrize("g", [0.6, -0.3])
@pytest.mark.parametrize("light_bands", [4, 6])
def test_effective_light_equals_brute_force(x64, g, light_bands):
    rng = np.random.default_rng(4)
    light = rng.normal(size=(light_bands**2, 3))
    dirs = _random_dirs(7, seed=5)
    M = phase.phase_light(jnp.asarray(light), g, 4)
    assert M.shape == (16, (4 + light_bands - 1) ** 2, 3)
    got = np.asarray(phase.effective_light(M, jnp.asarray(dirs)))
    ref = _brute_force(light, g, dirs, 4)
    assert np.abs(got - ref).max() <= TOL_QUAD_F64 * np.abs(ref).max() * 10


def test_effective_light_isotropic_is_light_over_4pi(x64):
    light = np.random.default_rng(6).normal(size=(16, 3))
    dirs = jnp.asarray(_random_dirs(5, seed=7))
    got = np.asarray(phase.effective_light(phase.phase_light(jnp.asarray(light), 0.0, 4), dirs))
    assert np.abs(got - light[None] / (4 * math.pi)).max() <= TOL_EXACT_F64
    # float32, as the renderer runs it
    l32 = jnp.asarray(light, jnp.float32)
    got32 = phase.effective_light(phase.phase_light(l32, 0.0, 4), dirs.astype(jnp.float32))
    assert got32.dtype == jnp.float32
    assert np.abs(np.asarray(got32) - light[None] / (4 * math.pi)).max() <= TOL_F32


def test_sharp_light_converges_with_light_bands(x64):
    # A vMF lobe (not band-limited): the effective light from La light bands approaches
    # the brute-force projection of L p as La grows (the light's truncation is all
    # that remains; module docstring).
    s = np.array([0.3, -0.2, 0.93])
    s /= np.linalg.norm(s)
    kappa = 8.0
    dq, wq = gauss_product_rule(40, dtype=jnp.float64)
    Lq = kappa / (2 * np.pi * -np.expm1(-2 * kappa)) * np.exp(kappa * (np.asarray(dq) @ s - 1))
    g = 0.6
    d = s[None] * 0.9 + np.array([[0.1, 0.4, 0.0]])
    d /= np.linalg.norm(d)
    P = np.asarray(phase.hg(dq @ jnp.asarray(d[0]), g))
    ref = np.asarray(sh_basis(dq, 4)).T @ (np.asarray(wq) * Lq * P)  # (16,)
    errs = []
    for La in (3, 5, 7):
        l = np.asarray(project(jnp.asarray(Lq)[:, None], dq, wq, La))
        got = np.asarray(phase.effective_light(phase.phase_light(jnp.asarray(l), g, 4),
                                               jnp.asarray(d)))[0, :, 0]
        errs.append(np.abs(got - ref).max() / np.abs(ref).max())
    # measured (kappa = 8, g = 0.6): 3 light bands 3e-1, 5 bands 5.7e-2, 7 bands 4.8e-3
    assert errs[1] < errs[0] / 4 and errs[2] < errs[1] / 4 and errs[2] < 1e-2


def test_jit_and_grad_in_g(x64):
    light = jnp.asarray(np.random.default_rng(8).normal(size=(16, 3)))
    dirs = jnp.asarray(_random_dirs(3, seed=9))

    def f(g):
        return jnp.sum(phase.effective_light(phase.phase_light(light, g, 4), dirs) ** 2)

    g0, eps = 0.4, 1e-6
    fd = (f(g0 + eps) - f(g0 - eps)) / (2 * eps)
    assert math.isclose(float(jax.jit(jax.grad(f))(g0)), float(fd), rel_tol=1e-7)
    assert math.isclose(float(jax.jit(f)(g0)), float(f(g0)), rel_tol=1e-13)
    # hg_sh traces in g too, and negative g is fine (powers by products, not pow)
    assert np.all(np.isfinite(np.asarray(jax.jit(phase.hg_sh, static_argnums=2)(-0.5, dirs, 4))))


def test_phase_light_bad_input():
    with pytest.raises(ValueError, match="L\\*L"):
        phase.phase_light(jnp.zeros((5, 3)), 0.2, 4)
    with pytest.raises(ValueError, match="bands"):
        phase.phase_light(jnp.zeros((16, 3)), 0.2, 0)
    with pytest.raises(ValueError, match=r"phase_light\(g\)"):
        phase.phase_light(jnp.zeros((16, 3)), 1.0, 4)


# --------------------------------------------------------------------------------------
# The renderer with a Henyey-Greenstein phase (shfit.render.image, shfit.render.reference)


def _tail(g, bands):
    """``max_μ |p(μ) - p_K(μ)| <= Σ_{l >= bands} (2l+1)/(4π) |g|^l`` (``|P_l| <= 1``)."""
    l = np.arange(bands, 2000)
    return float(np.sum((2 * l + 1) / (4 * math.pi) * abs(g) ** l))


@pytest.mark.parametrize("g", [-0.3, 0.3])
def test_exact_sh_with_phase_matches_reference_under_constant_light(g):
    """Under a constant light ``c`` the effective light is ``c g^l Y(d)`` exactly, so
    exact SH transfer and the reference, on the same directions and shadow steps,
    differ only by the phase's series beyond the transfer's bands:
    ``|Δ| <= albedo c (1 - T_far) 4π max|p - p_K|`` per pixel (`_tail`)."""
    from helpers import camera

    from shfit.render.image import render_exact_sh
    from shfit.render.reference import render_reference
    from shfit.scene import lighting as L
    from shfit.scene import scenes as scenes

    vol = scenes.sphere_cloud(16, sigma_scale=6.0, albedo=0.8).volume
    bands, c, D = 6, 1.5, 128
    light = np.zeros((bands * bands, 3), np.float32)
    light[0] = math.sqrt(4 * math.pi) * c
    cam = camera()
    ex = np.asarray(render_exact_sh(vol, jnp.asarray(light), cam, bands, directions=D,
                                    background=None, phase_g=g))
    ref = np.asarray(render_reference(vol, L.constant(c, height=16, width=32), cam,
                                      directions=D, background=None, light="point",
                                      phase_g=g))
    iso = np.asarray(render_reference(vol, L.constant(c, height=16, width=32), cam,
                                      directions=D, background=None, light="point"))
    bound = 0.8 * c * 4 * math.pi * _tail(g, bands) + TOL_F32 * 10 * np.abs(ref).max()
    assert np.abs(ex - ref).max() <= bound, (np.abs(ex - ref).max(), bound)
    # the phase matters here (the comparison has teeth): far more than the bound
    assert np.abs(ref - iso).max() > 5 * bound


@pytest.mark.parametrize("name", ["dense", "global", "local"])
def test_phase_paths_agree(name):
    """Fused (per-ray effective light inside the march; a global polynomial folds it
    into its per-ray Chebyshev coefficients), two-pass (`relight` per pixel) and the
    differentiable path (per sample) agree to round-off with a phase."""
    from helpers import camera, fitted_field, sky

    from shfit.render.image import relight, render_image, transfer_images
    from shfit.scene import lighting as L
    from shfit.scene import scenes as scenes

    vol = scenes.sphere_cloud(16, sigma_scale=8.0, albedo=(0.9, 0.8, 0.7)).volume
    field = fitted_field(name, vol)
    env, cam, g = sky(32), camera(), 0.6
    one = np.asarray(render_image(vol, field, env, cam, fused=True, phase_g=g))
    two = np.asarray(render_image(vol, field, env, cam, fused=False, phase_g=g))
    dif = np.asarray(render_image(vol, field, env, cam, differentiable=True, phase_g=g))
    iso = np.asarray(render_image(vol, field, env, cam, fused=False))
    scale = np.abs(two).max()
    assert np.abs(two - iso).max() > 0.02 * scale  # the phase changes the image
    # TOL_LINE_F32 of test_render (Chebyshev restriction of the global polynomial)
    np.testing.assert_allclose(one, two, atol=2e-5 * scale)
    np.testing.assert_allclose(dif, two, atol=2e-5 * scale)
    ti = transfer_images(vol, field, cam)
    relit = np.asarray(relight(ti, L.project_sh(env, 2), background=env, phase_g=g))
    np.testing.assert_allclose(relit, two, atol=2e-5 * scale)
