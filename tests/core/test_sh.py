"""Real spherical harmonics and quadrature.

Invariants: orthonormality under an exact rule, agreement with scipy's complex SH after
the documented conversion (no Condon-Shortley phase), the addition theorem, parity,
closed-form projections, dtype preservation, and composition with jit/vmap/grad.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special as sps

from shfit.core.sh import (
    clamped_cosine_zonal,
    fibonacci_rule,
    gauss_product_rule,
    project,
    rotate_zonal,
    sh_basis,
    sh_index,
)

#: float64 orthonormality under an exact rule: round-off of O(K) summed products.
TOL_ORTHO_F64 = 1e-12
#: float32: round-off ~ 1e-7 per term, growing with band count; measured max 3e-6 at
#: 10 bands, 1e-5 leaves room.
TOL_ORTHO_F32 = 1e-5
#: scipy's sph_harm_y and our recurrence differ only by round-off in float64.
TOL_SCIPY_F64 = 1e-11


def _random_dirs(n, seed=0):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _gram(bands, dtype):
    d, w = gauss_product_rule(bands, dtype=dtype)
    Y = sh_basis(d, bands)
    return np.asarray((Y * w[:, None]).T @ Y, np.float64)


@pytest.mark.parametrize("bands", [1, 2, 4, 7, 10])
def test_orthonormal_float64(x64, bands):
    G = _gram(bands, jnp.float64)
    assert np.abs(G - np.eye(bands * bands)).max() <= TOL_ORTHO_F64


def test_orthonormal_16_bands_float64(x64):
    G = _gram(16, jnp.float64)
    assert np.abs(G - np.eye(256)).max() <= 1e-11


@pytest.mark.parametrize("bands", [4, 10])
def test_orthonormal_float32(bands):
    G = _gram(bands, jnp.float32)
    assert np.abs(G - np.eye(bands * bands)).max() <= TOL_ORTHO_F32


def test_rule_is_not_exact_beyond_its_degree(x64):
    # Guard against a test that cannot fail: with n_theta = L - 1 the Gram matrix of L
    # bands is no longer exact (degree 2L-2 > 2(L-1)-1).
    bands = 6
    d, w = gauss_product_rule(bands - 1, dtype=jnp.float64)
    Y = sh_basis(d, bands)
    G = np.asarray((Y * w[:, None]).T @ Y)
    assert np.abs(G - np.eye(bands * bands)).max() > 1e-3


def test_against_scipy_12_bands(x64):
    v = _random_dirs(200)
    # include the poles and the equator
    v = np.concatenate([v, [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0]]])
    theta = np.arccos(np.clip(v[:, 2], -1, 1))
    phi = np.arctan2(v[:, 1], v[:, 0])
    Y = np.asarray(sh_basis(jnp.asarray(v), 12))
    for l in range(12):
        for m in range(-l, l + 1):
            c = sps.sph_harm_y(l, abs(m), theta, phi)
            if m == 0:
                ref = c.real
            elif m > 0:
                ref = (-1) ** m * math.sqrt(2) * c.real
            else:
                ref = (-1) ** m * math.sqrt(2) * c.imag
            np.testing.assert_allclose(Y[:, sh_index(l, m)], ref, atol=TOL_SCIPY_F64)


def test_graphics_convention_band1():
    v = jnp.asarray(_random_dirs(10), jnp.float32)
    Y = sh_basis(v, 2)
    c = math.sqrt(3 / (4 * math.pi))
    np.testing.assert_allclose(Y[:, 1], c * v[:, 1], atol=1e-6)  # Y_{1,-1} ~ +y
    np.testing.assert_allclose(Y[:, 2], c * v[:, 2], atol=1e-6)  # Y_{1,0} ~ +z
    np.testing.assert_allclose(Y[:, 3], c * v[:, 0], atol=1e-6)  # Y_{1,1} ~ +x
    np.testing.assert_allclose(Y[:, 0], 1 / math.sqrt(4 * math.pi), atol=1e-7)


@pytest.mark.parametrize("l", [0, 1, 3, 8, 15])
def test_addition_theorem(x64, l):
    a = jnp.asarray(_random_dirs(50, 1))
    b = jnp.asarray(_random_dirs(50, 2))
    Ya = np.asarray(sh_basis(a, l + 1))[:, l * l:(l + 1) ** 2]
    Yb = np.asarray(sh_basis(b, l + 1))[:, l * l:(l + 1) ** 2]
    lhs = np.sum(Ya * Yb, axis=1)
    cosg = np.sum(np.asarray(a) * np.asarray(b), axis=1)
    rhs = (2 * l + 1) / (4 * math.pi) * sps.eval_legendre(l, cosg)
    np.testing.assert_allclose(lhs, rhs, atol=1e-12)


def test_parity(x64):
    v = jnp.asarray(_random_dirs(30))
    Y, Yn = np.asarray(sh_basis(v, 9)), np.asarray(sh_basis(-v, 9))
    ls = np.repeat(np.arange(9), 2 * np.arange(9) + 1)
    np.testing.assert_allclose(Yn, Y * (-1.0) ** ls, atol=1e-13)


def _hemisphere_rule(n):
    """Gauss-Legendre on z in [0, 1] times uniform phi: exact for the clamped cosine
    times any SH up to degree ~2n-2 (the integrand is polynomial on the hemisphere)."""
    z, wz = np.polynomial.legendre.leggauss(n)
    z, wz = 0.5 * (z + 1), 0.5 * wz
    nphi = 2 * n + 2
    phi = (np.arange(nphi) + 0.5) * 2 * np.pi / nphi
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    st = np.sqrt(1 - zz**2)
    d = np.stack([st * np.cos(pp), st * np.sin(pp), zz], -1).reshape(-1, 3)
    w = np.repeat(wz * 2 * np.pi / nphi, nphi)
    return d, w


def test_clamped_cosine_closed_form(x64):
    bands = 9
    d, w = _hemisphere_rule(16)
    f = d[:, 2]  # max(cos θ, 0) on the upper hemisphere, zero below (not sampled)
    c = np.asarray(project(jnp.asarray(f), jnp.asarray(d), jnp.asarray(w), bands))
    zonal = clamped_cosine_zonal(bands)
    expect = np.zeros(bands * bands)
    for l in range(bands):
        expect[sh_index(l, 0)] = zonal[l]
    np.testing.assert_allclose(c, expect, atol=1e-12)
    # Known values (Ramamoorthi & Hanrahan): pi * A_l / sqrt(4pi/(2l+1)) ...
    assert zonal[0] == pytest.approx(math.sqrt(math.pi) / 2)
    assert zonal[2] == pytest.approx(math.sqrt(5 * math.pi) / 8)


def test_rotate_zonal_matches_projection(x64):
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    d, w = gauss_product_rule(40, dtype=jnp.float64)
    f = jnp.maximum(jnp.asarray(d) @ jnp.asarray(axis), 0.0)
    c = np.asarray(project(f, d, w, 5))
    r = np.asarray(rotate_zonal(jnp.asarray(clamped_cosine_zonal(5)), jnp.asarray(axis)))
    # The product rule is not exact for the kink of the rotated clamped cosine; 40 nodes
    # leave ~1e-4 (measured 3e-5).
    np.testing.assert_allclose(c, r, atol=2e-4)


def test_project_recovers_band_limited_function(x64):
    bands = 6
    coef = np.random.default_rng(3).normal(size=(bands * bands, 3))
    d, w = gauss_product_rule(bands, dtype=jnp.float64)
    f = sh_basis(d, bands) @ jnp.asarray(coef)
    np.testing.assert_allclose(np.asarray(project(f, d, w, bands)), coef, atol=1e-12)


def test_weights_and_fibonacci(x64):
    for d, w in (gauss_product_rule(7, dtype=jnp.float64), fibonacci_rule(1000, jnp.float64)):
        assert float(jnp.sum(w)) == pytest.approx(4 * math.pi, rel=1e-12)
        np.testing.assert_allclose(np.linalg.norm(np.asarray(d), axis=1), 1.0, atol=1e-12)
    # Fibonacci integrates a smooth function (the first bands' Gram) increasingly well.
    errs = []
    for n in (100, 400, 1600):
        d, w = fibonacci_rule(n, jnp.float64)
        Y = sh_basis(d, 4)
        errs.append(float(jnp.abs((Y * w[:, None]).T @ Y - jnp.eye(16)).max()))
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-3


def test_dtypes_float32():
    v32 = jnp.asarray(_random_dirs(5), jnp.float32)
    assert sh_basis(v32, 5).dtype == jnp.float32
    assert sh_basis(np.ones((2, 3), int), 2).dtype == jnp.float32


def test_dtypes_float64(x64):
    v64 = jnp.asarray(_random_dirs(5), jnp.float64)
    assert sh_basis(v64, 5).dtype == jnp.float64
    v32 = jnp.asarray(_random_dirs(5), jnp.float32)
    assert sh_basis(v32, 5).dtype == jnp.float32


def test_shapes_and_bad_input():
    assert sh_basis(jnp.ones((2, 7, 3)), 3).shape == (2, 7, 9)
    assert sh_basis(jnp.array([0.0, 0.0, 1.0]), 4).shape == (16,)
    with pytest.raises(ValueError, match="bands"):
        sh_basis(jnp.ones((2, 3)), 0)
    with pytest.raises(ValueError, match="last axis of 3"):
        sh_basis(jnp.ones((2, 2)), 2)
    with pytest.raises(ValueError, match="sh_index"):
        sh_index(2, 3)


def test_zero_vector_is_finite_and_grads_finite():
    Y = sh_basis(jnp.zeros((1, 3)), 6)
    assert bool(jnp.all(jnp.isfinite(Y)))
    g = jax.grad(lambda v: jnp.sum(sh_basis(v, 6)))(jnp.array([0.0, 0.0, 0.0]))
    assert bool(jnp.all(jnp.isfinite(g)))


def test_jit_vmap_grad_compose(x64):
    v = jnp.asarray(_random_dirs(8))
    f = jax.jit(lambda x: sh_basis(x, 5))
    np.testing.assert_allclose(f(v), sh_basis(v, 5), atol=1e-14)
    np.testing.assert_allclose(jax.vmap(lambda x: sh_basis(x, 5))(v), sh_basis(v, 5), atol=1e-14)
    # Gradient of Y_{2,1} = sqrt(15/4pi) x z (on the sphere) vs finite differences.
    k = sh_index(2, 1)

    def g(x):
        return sh_basis(x, 3)[k]

    x0 = v[0]
    grad = np.asarray(jax.grad(g)(x0))
    eps = 1e-6
    fd = np.array([(g(x0 + eps * e) - g(x0 - eps * e)) / (2 * eps) for e in np.eye(3)])
    np.testing.assert_allclose(grad, fd, atol=1e-8)
    # Directions are normalised: the gradient is tangent to the sphere.
    assert abs(float(grad @ np.asarray(x0))) < 1e-10
