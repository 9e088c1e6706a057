"""Least-squares fields: bases, the shared-LU normal-equation solve, hard cases.

Invariants checked here:
- the Legendre basis is the numpy Legendre Vandermonde (up to the documented scaling)
  and orthonormal under Gauss-Legendre quadrature;
- the fitted values at the samples equal numpy.linalg.lstsq's (SVD, float64) on the
  hard-case zoo of tests/helpers.py, or the fit warns that it regularised (with
  the condition number), or it raises a ValueError naming the cause;
- every model reproduces polynomials of its own degree exactly (least squares of an
  exact polynomial; partition of unity of exact local fits; MLS consistency);
- MLS matches an independent scipy KD-tree + numpy weighted lstsq implementation;
- results do not depend on the chunk size; dtypes are preserved; eval composes with jit.
"""

from __future__ import annotations

import warnings

import helpers as H
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.polynomial import legendre

from shfit.fields.base import FP16_UNIT_ROUNDOFF, TransferField, float16_rounding
from shfit.fields.poly import (
    COND_LIMIT_F32,
    COND_LIMIT_F64,
    MLS,
    GlobalPoly,
    GramFactor,
    IllConditionedFitWarning,
    LocalPoly,
    basis_amplification,
    factor_batched,
    fit_local,
    fit_mls,
    fit_polynomial,
    fit_polynomial_in_box,
    gram_solve,
    num_terms,
    poly_basis,
    poly_exponents,
    solve_batched,
    unit_box,
)

#: float64 agreement with lstsq on well-conditioned systems: round-off ~ eps * cond of
#: the equilibrated Gram (cond <= 1e2 here) accumulated over m terms; measured <= 1e-14.
TOL_LSTSQ_F64 = 1e-11
#: float64 well posed but cond ~ 3e7 (clustered): eps * cond ~ 7e-9; measured 9e-13.
TOL_LSTSQ_F64_ILL = 1e-8
#: float64 rank deficient, auto ridge lambda_max / COND_LIMIT_F64: the fitted values
#: are biased by about ridge / (smallest nonzero eigenvalue); measured <= 5e-10.
TOL_RIDGE_F64 = 1e-7
#: float32 well conditioned (cond <= 1e2): eps32 * sqrt(n)-ish; measured <= 5e-7.
TOL_LSTSQ_F32 = 1e-5
#: float32 rank deficient with the float32 auto ridge (1e-5 relative); measured 5e-5.
TOL_RIDGE_F32 = 5e-4
#: float32 clustered (cond ~ 2e8 > limit, regularised): measured 4e-3.
TOL_CLUSTER_F32 = 2e-2
#: Exact reproduction of polynomial data by fits of that degree, float64.
TOL_REPRO_F64 = 1e-9
#: ... in float32 (the local fits' small systems, cond <= ~1e3).
TOL_REPRO_F32 = 2e-4
#: float64 round-off of two evaluations of the same sums, relative to max|value|.
ROUND_TRIP_SLACK_F64 = 1e-12


def _fit(case, dtype=np.float64, **kw):
    return fit_polynomial(case.points.astype(dtype), case.values.astype(dtype), case.degree,
                          **kw)


# ----------------------------------------------------------------------- bases


@pytest.mark.parametrize("degree", [0, 1, 3, 8])
def test_exponent_table(degree):
    ex = poly_exponents(degree)
    assert ex.shape == (num_terms(degree), 3)
    assert len({tuple(r) for r in ex}) == len(ex)
    assert ex.sum(1).max() == degree
    assert np.all(np.diff(ex.sum(1)) >= 0)  # graded order
    assert tuple(ex[0]) == (0, 0, 0)


def test_legendre_matches_numpy(x64):
    degree = 5
    u = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    got = np.asarray(poly_basis(jnp.asarray(u), degree, "legendre"))
    V = legendre.legvander3d(u[:, 0], u[:, 1], u[:, 2], [degree] * 3)
    d1 = degree + 1
    ex = poly_exponents(degree)
    cols = ex[:, 0] * d1 * d1 + ex[:, 1] * d1 + ex[:, 2]
    scale = np.sqrt(np.prod(2 * ex + 1.0, axis=1))
    np.testing.assert_allclose(got, V[:, cols] * scale, rtol=1e-12, atol=1e-12)
    mono = np.asarray(poly_basis(jnp.asarray(u), degree, "monomial"))
    np.testing.assert_allclose(mono, np.prod(u[:, None, :] ** ex[None], -1), rtol=1e-12)


def test_legendre_orthonormal_under_gauss_quadrature(x64):
    degree = 4
    x, w = legendre.leggauss(degree + 1)  # exact for products of degree <= 2*degree
    g = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1).reshape(-1, 3)
    wg = (w[:, None, None] * w[None, :, None] * w[None, None, :]).ravel() / 8
    P = np.asarray(poly_basis(jnp.asarray(g), degree))
    np.testing.assert_allclose(P.T @ (P * wg[:, None]), np.eye(num_terms(degree)), atol=1e-12)


# ------------------------------------------------- the solve against numpy lstsq


@pytest.mark.parametrize("case", [H.uniform_case(), H.offset_case(), H.high_degree_case(6),
                                  H.high_degree_case(8)],
                         ids=lambda c: c.name)
def test_well_posed_matches_lstsq_f64(case, x64):
    ref, rank, _ = H.lstsq_fitted(case.points, case.values, case.degree)
    assert rank == num_terms(case.degree)
    with warnings.catch_warnings():
        warnings.simplefilter("error", IllConditionedFitWarning)
        f = _fit(case)
    assert f.coeffs.dtype == jnp.float64
    assert f.cond < 1e3
    assert H.rel_err(f.eval(case.points), ref) < TOL_LSTSQ_F64
    # the reported residual is the lstsq residual
    r_ref = np.linalg.norm(ref - case.values) / np.linalg.norm(case.values)
    np.testing.assert_allclose(float(f.residual), r_ref, rtol=1e-6)


@pytest.mark.parametrize("case", [H.uniform_case(), H.high_degree_case(8)], ids=lambda c: c.name)
def test_well_posed_matches_lstsq_f32(case):
    ref, *_ = H.lstsq_fitted(case.points, case.values, case.degree)
    with warnings.catch_warnings():
        warnings.simplefilter("error", IllConditionedFitWarning)
        f = _fit(case, np.float32)
    out = f.eval(case.points.astype(np.float32))
    assert out.dtype == jnp.float32
    assert H.rel_err(out, ref) < TOL_LSTSQ_F32


def test_clustered(x64):
    case = H.clustered_case()
    ref, rank, sv = H.lstsq_fitted(case.points, case.values, case.degree)
    assert rank == num_terms(case.degree) and sv[0] / sv[-1] > 1e3  # guard: really hard
    with warnings.catch_warnings():
        warnings.simplefilter("error", IllConditionedFitWarning)
        f64 = _fit(case)
    assert H.rel_err(f64.eval(case.points), ref) < TOL_LSTSQ_F64_ILL


def test_clustered_f32_regularises_and_says_so():
    case = H.clustered_case()
    ref, *_ = H.lstsq_fitted(case.points, case.values, case.degree)
    with pytest.warns(IllConditionedFitWarning, match="condition number") as rec:
        f = _fit(case, np.float32)
    assert rec[0].message.cond > COND_LIMIT_F32
    assert float(f.ridge_used) > 0
    assert H.rel_err(f.eval(case.points.astype(np.float32)), ref) < TOL_CLUSTER_F32


@pytest.mark.parametrize("case", [H.sphere_case(), H.coplanar_case(), H.duplicated_case()],
                         ids=lambda c: c.name)
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_rank_deficient_regularises_and_matches_min_norm(case, dtype, request):
    if dtype == "float64":
        request.getfixturevalue("x64")
    dt = np.dtype(dtype)
    ref, rank, _ = H.lstsq_fitted(case.points, case.values, case.degree)
    assert rank < num_terms(case.degree)  # guard: the case is really rank deficient
    if case.name == "sphere":
        assert rank == 16  # the quadric kills 4 of the 20 cubic directions
    with pytest.warns(IllConditionedFitWarning) as rec:
        f = _fit(case, dt)
    limit = COND_LIMIT_F64 if dt == np.float64 else COND_LIMIT_F32
    assert rec[0].message.cond > limit
    assert f"{limit:.0e}" in str(rec[0].message)
    tol = TOL_RIDGE_F64 if dt == np.float64 else TOL_RIDGE_F32
    got = f.eval(case.points.astype(dt))
    assert np.all(np.isfinite(got))
    assert H.rel_err(got, ref) < tol


def test_raw_monomials_fail_where_normalised_legendre_succeeds(x64):
    """A box of span 1e-4 at 1e5: monomials on raw coordinates have columns equal to
    1 part in 1e9, so the Gram is singular in float64; the normalised path is exact."""
    case = H.offset_case()
    ref, *_ = H.lstsq_fitted(case.points, case.values, case.degree)
    with pytest.warns(IllConditionedFitWarning):
        raw = _fit(case, basis="monomial", normalise=False)
    assert H.rel_err(raw.eval(case.points), ref) > 0.1
    with warnings.catch_warnings():
        warnings.simplefilter("error", IllConditionedFitWarning)
        good = _fit(case)
    assert good.cond < 10
    assert H.rel_err(good.eval(case.points), ref) < TOL_LSTSQ_F64


def test_monomials_worse_conditioned_than_legendre(x64):
    case = H.high_degree_case(6)
    assert _fit(case, basis="monomial").cond > 100 * _fit(case).cond


def test_float32_collapsed_box_raises():
    """In float32, 1e5 + 1e-4 * u rounds to one value: a clear error, not a fit."""
    case = H.offset_case()
    with pytest.raises(ValueError, match="coincide.*float64"):
        _fit(case, np.float32)


def test_float32_agrees_with_float64(x64):
    case = H.uniform_case(degree=4)
    f64 = _fit(case)
    f32 = _fit(case, np.float32)
    assert f32.coeffs.dtype == jnp.float32
    assert H.rel_err(f32.eval(case.points.astype(np.float32)), f64.eval(case.points)) < 1e-5


def test_fewer_samples_than_terms():
    p = np.random.default_rng(0).uniform(-1, 1, (10, 3))
    v = H.target(p)
    with pytest.raises(ValueError, match=r"10 samples.*20 basis terms"):
        fit_polynomial(p, v, 3)
    with pytest.warns(IllConditionedFitWarning):
        f = fit_polynomial(p, v, 3, ridge=1e-6)
    # underdetermined + tiny ridge: (nearly) interpolates
    assert H.rel_err(f.eval(p), v) < 1e-2


@pytest.mark.parametrize("arg", ["points", "values", "weights"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_input_names_the_argument(arg, bad):
    p = np.random.default_rng(0).uniform(-1, 1, (40, 3))
    kw = dict(points=p.copy(), values=H.target(p), weights=np.ones(40))
    kw[arg][3] = bad
    for fit in (lambda **a: fit_polynomial(a["points"], a["values"], 1, weights=a["weights"]),
                lambda **a: fit_local(a["points"], a["values"], cells=2, degree=1,
                                      weights=a["weights"])):
        with pytest.raises(ValueError, match=arg):
            fit(**kw)
    if arg != "weights":
        with pytest.raises(ValueError, match=arg):
            fit_mls(kw["points"], kw["values"], neighbors=8)


_BAD_P = np.random.default_rng(0).uniform(-1, 1, (40, 3))
_BAD_V = H.target(_BAD_P)


@pytest.mark.parametrize("call, match", [
    (lambda p, v: fit_polynomial(p, v, 9), "degree"),
    (lambda p, v: fit_polynomial(p, v, 2, basis="chebyshev"), "basis"),
    (lambda p, v: fit_polynomial(p[:, :2], v, 2), "points"),
    (lambda p, v: fit_polynomial(p, v[:5], 2), "values"),
    (lambda p, v: fit_polynomial(p, v, 2, weights=-np.ones(40)), "weights"),
    (lambda p, v: fit_mls(p, v, neighbors=2), "neighbors"),
    (lambda p, v: fit_local(p, v, overlap=2.0), "overlap"),
], ids=["degree", "basis", "points", "values", "weights", "neighbors", "overlap"])
def test_bad_arguments(call, match):
    with pytest.raises(ValueError, match=match):
        call(_BAD_P, _BAD_V)


def test_weights_match_weighted_lstsq(x64):
    case = H.uniform_case(degree=2)
    w = np.random.default_rng(9).uniform(0.1, 3.0, len(case.points))
    ref, *_ = H.lstsq_fitted(case.points, case.values, case.degree, weights=w)
    f = fit_polynomial(case.points, case.values, case.degree, weights=w)
    assert H.rel_err(f.eval(case.points), ref) < TOL_LSTSQ_F64


def test_chunk_independent_and_rgb_channels(x64):
    case = H.uniform_case(n=333, degree=3, K=4)
    a = _fit(case)
    b = _fit(case, chunk=7)
    np.testing.assert_allclose(a.eval(case.points), b.eval(case.points), rtol=1e-12, atol=1e-12)
    rgb = np.stack([case.values, 2 * case.values, case.values**2], -1)  # (n, K, 3)
    f = fit_polynomial(case.points, rgb, case.degree)
    out = f.eval(case.points)
    assert out.shape == (333, 4, 3) and f.bands == 2
    for c in range(3):
        single = fit_polynomial(case.points, rgb[..., c], case.degree).eval(case.points)
        np.testing.assert_allclose(out[..., c], single, rtol=1e-10, atol=1e-12)


def test_gram_solve_one_factor_batched(x64):
    """vmapped gram_solve: one LU per system, all right-hand sides."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(5, 30, 6))
    Y = rng.normal(size=(5, 30, 4))
    A, B = np.einsum("bnm,bnk->bmk", X, X), np.einsum("bnm,bnk->bmk", X, Y)
    c, cond, ridge = jax.vmap(lambda a, b: gram_solve(a, b))(A, B)
    for i in range(5):
        np.testing.assert_allclose(c[i], np.linalg.lstsq(X[i], Y[i], rcond=None)[0], rtol=1e-9)
        Ds = 1 / np.sqrt(np.diag(A[i]))
        np.testing.assert_allclose(cond[i], np.linalg.cond(A[i] * Ds[:, None] * Ds), rtol=1e-8)
    assert np.all(np.asarray(ridge) == 0)
    assert COND_LIMIT_F64 > COND_LIMIT_F32


def test_gram_factor_once_solve_many(x64):
    """One `GramFactor` solves any right-hand sides like `gram_solve` does; batched
    factors equal the per-system ones; without the estimate, cond is NaN and the ridge
    is the given one."""
    rng = np.random.default_rng(1)
    X = rng.normal(size=(3, 40, 5))
    A = np.einsum("bnm,bnk->bmk", X, X)
    B1, B2 = rng.normal(size=(3, 5, 2)), rng.normal(size=(3, 5, 7))
    f = GramFactor.factor(A[0])
    for B in (B1[0], B2[0]):
        c, cond, ridge = gram_solve(A[0], B)
        np.testing.assert_array_equal(f.solve(B), c)
        assert float(f.cond) == float(cond) and float(f.ridge) == float(ridge)
    fb = factor_batched(A)
    cb = solve_batched(fb, B2)
    for i in range(3):
        np.testing.assert_allclose(cb[i], np.linalg.solve(A[i], B2[i]), rtol=1e-9)
        np.testing.assert_allclose(fb.cond[i], GramFactor.factor(A[i]).cond, rtol=1e-12)
    plain = GramFactor.factor(A[0], 1e-3, estimate_cond=False)
    assert np.isnan(float(plain.cond)) and float(plain.ridge) == 1e-3
    D = 1 / np.sqrt(np.diag(A[0]))  # relative ridge: ridge * diag(A) on the raw Gram
    np.testing.assert_allclose(plain.solve(B1[0]),
                               np.linalg.solve(A[0] + 1e-3 * np.diag(1 / D**2), B1[0]),
                               rtol=1e-9)


def test_unit_box_maps_the_points_onto_the_unit_cube():
    p = np.array([[0.0, 1.0, 5.0], [2.0, 3.0, 5.0], [1.0, 2.0, 5.0]], np.float32)
    centre, half = unit_box(p)
    np.testing.assert_array_equal(centre, [1.0, 2.0, 5.0])
    np.testing.assert_array_equal(half, [1.0, 1.0, 1.0])  # flat z: the longest half-span


def test_fit_polynomial_in_box_is_smooth_and_agrees(x64):
    """The traceable fixed-box fit agrees with `fit_polynomial` (same box, tiny ridge)
    and its gradient in the sample positions matches central differences."""
    case = H.uniform_case(n=200, degree=2)
    centre, half = unit_box(case.points)
    f = fit_polynomial_in_box(case.points, case.values, 2, centre, half, ridge=1e-12)
    g = fit_polynomial(case.points, case.values, 2)
    np.testing.assert_allclose(f.eval(case.points), g.eval(case.points), rtol=1e-8,
                               atol=1e-10)
    q = jnp.asarray(case.points[:7] * 0.5)

    def loss(pts):
        fit = fit_polynomial_in_box(pts, case.values, 2, centre, half, ridge=1e-6)
        return jnp.sum(fit.eval(q) ** 2)

    pts = jnp.asarray(case.points)
    grad = np.asarray(jax.jit(jax.grad(loss))(pts))
    h = 1e-6  # central differences in float64: truncation ~h^2, round-off ~1e-16 / h
    e = jnp.zeros_like(pts).at[3, 1].set(h)
    fd = (float(loss(pts + e)) - float(loss(pts - e))) / (2 * h)
    np.testing.assert_allclose(grad[3, 1], fd, rtol=1e-5)


# ------------------------------------------------------------ fields, reproduction


def _poly_data(n=800, degree=2, seed=0, dtype=np.float64):
    p = np.random.default_rng(seed).uniform(-1, 1, (n, 3))
    return p.astype(dtype), H.polynomial_values(p, degree).astype(dtype)


@pytest.mark.parametrize("degree", [1, 2])
def test_all_models_reproduce_polynomials(degree, x64):
    p, v = _poly_data(degree=degree)
    q = np.random.default_rng(1).uniform(-0.9, 0.9, (300, 3))
    vq = H.polynomial_values(q, degree)
    fields = [fit_polynomial(p, v, degree), fit_mls(p, v, degree=degree, neighbors=24, ridge=0.0),
              fit_local(p, v, cells=4, degree=degree, ridge=0.0)]
    for f in fields:
        assert H.rel_err(f.eval(q), vq) < TOL_REPRO_F64, f.name


def test_local_reproduces_in_float32_with_borrowing():
    """Sparse samples on a fine grid: many cells borrow, reproduction still holds."""
    p, v = _poly_data(n=300, degree=2, dtype=np.float32)
    f = fit_local(p, v, cells=5, degree=2)
    assert isinstance(f, LocalPoly) and 0 < int(f.borrowed.sum()) < f.n_cells
    assert np.all(np.asarray(f.scale)[np.asarray(f.borrowed)] > 1.0)
    out = f.eval(p)
    assert out.dtype == jnp.float32
    assert H.rel_err(out, v) < TOL_REPRO_F32


def test_local_per_band_degree(x64):
    """``degree=(d_01, d_2)``: bands 0-1 cubic, bands 2 linear, both reproduced; two
    coefficient blocks stored; the folded light is the eval's ``@ l``."""
    rng = np.random.default_rng(4)
    p = rng.uniform(-1, 1, (900, 3))
    v = np.concatenate([H.polynomial_values(p, 3, K=4, seed=1),
                        H.polynomial_values(p, 1, K=5, seed=2)], 1)  # K = 9: 3 bands
    f = fit_local(p, v, cells=3, degree=(3, 1), ridge=0.0)
    assert f.name == "local_poly3_1" and f.degree == 3 and f.degrees == (3, 1)
    assert f.coeffs.shape[1:] == (num_terms(3), 4)
    assert f.coeffs_hi.shape[1:] == (num_terms(1), 5)
    q = rng.uniform(-0.9, 0.9, (200, 3))
    ref = np.concatenate([H.polynomial_values(q, 3, K=4, seed=1),
                          H.polynomial_values(q, 1, K=5, seed=2)], 1)
    assert H.rel_err(f.eval(q), ref) < TOL_REPRO_F64
    one = fit_local(p, v, cells=3, degree=3, ridge=0.0)  # one degree: every column cubic
    assert f.storage_bytes == one.storage_bytes - 8 * f.n_cells * (num_terms(3) - 4) * 5
    l = jnp.asarray(rng.normal(size=(9, 3)))
    folded = f.fold_light(l)
    assert folded.coeffs_hi is None and folded.value_shape == (3,)
    np.testing.assert_allclose(folded.eval(q), f.eval(q) @ l, rtol=1e-12, atol=1e-12)
    # no band >= 2 (a scalar such as the sun's T): one group at the bands 0-1 degree
    s = fit_local(p, v[:, :1], cells=3, degree=(3, 1), ridge=0.0)
    assert s.coeffs_hi is None and s.degree == 3 and s.name == "local_poly3"
    for bad in ((3,), (1, 5), (1.0, 2), "2"):
        with pytest.raises(ValueError, match="degree="):
            fit_local(p, v, cells=3, degree=bad)


def test_local_borrows_until_well_conditioned(monkeypatch):
    """Samples clustered like a density (a Gaussian blob): cells at the blob's edge hold
    enough samples but one-sided ones, their Grams above `COND_LIMIT_F32`. Without the
    condition-driven rounds a cell is regularised (the warning); with them it borrows
    more samples, every Gram is below the limit and the fit reproduces better."""
    import shfit.fields.poly.local_fit as F  # fit_local reads BORROW_ROUNDS there

    p = np.clip(np.random.default_rng(0).normal(0, 0.35, (600, 3)), -1, 1).astype(np.float32)
    v = H.polynomial_values(p.astype(np.float64), 2).astype(np.float32)
    monkeypatch.setattr(F, "BORROW_ROUNDS", 0)
    with pytest.warns(IllConditionedFitWarning):
        before = fit_local(p, v, cells=6, degree=2)
    monkeypatch.setattr(F, "BORROW_ROUNDS", 4)
    with warnings.catch_warnings():
        warnings.simplefilter("error", IllConditionedFitWarning)
        after = fit_local(p, v, cells=6, degree=2)
    assert after.cond < COND_LIMIT_F32 < before.cond
    assert np.any(np.asarray(after.scale) > np.asarray(before.scale))  # a wider support
    assert H.rel_err(after.eval(p), v) < TOL_REPRO_F32


def test_mls_matches_independent_implementation(x64):
    from scipy.spatial import cKDTree

    p = np.random.default_rng(2).uniform(-1, 1, (500, 3))
    v = H.target(p, K=3)
    q = np.random.default_rng(3).uniform(-1, 1, (40, 3))
    k, margin = 20, 1.2
    f = fit_mls(p, v, degree=2, neighbors=k, margin=margin, ridge=0.0)
    c, h = 0.5 * (p.max(0) + p.min(0)), 0.5 * (p.max(0) - p.min(0))
    pn, qn = (p - c) / h, (q - c) / h
    dist, idx = cKDTree(pn).query(qn, k)
    ref = []
    for i in range(len(q)):
        r = margin * dist[i, -1]
        loc = (pn[idx[i]] - qn[i]) / r
        s = np.linalg.norm(loc, axis=1)
        w = np.sqrt((1 - s) ** 4 * (4 * s + 1))
        X = np.prod(loc[:, None, :] ** poly_exponents(2)[None], -1)
        coef = np.linalg.lstsq(X * w[:, None], v[idx[i]] * w[:, None], rcond=None)[0]
        ref.append(coef[0])
    np.testing.assert_allclose(f.eval(q), np.asarray(ref), rtol=1e-8, atol=1e-10)


def test_eval_chunk_independent_and_jittable():
    p, v = _poly_data(n=400, degree=1, dtype=np.float32)
    v = np.sin(3 * v).astype(np.float32)
    q = np.random.default_rng(5).uniform(-1, 1, (257, 3)).astype(np.float32)
    for f in (fit_polynomial(p, v, 3), fit_mls(p, v, neighbors=16), fit_local(p, v, cells=3)):
        assert isinstance(f, TransferField)
        ref = f.eval(q)
        small = type(f).__new__(type(f))
        for name in f.__dataclass_fields__:
            object.__setattr__(small, name, getattr(f, name))
        object.__setattr__(small, "chunk", 10)
        np.testing.assert_allclose(small.eval(q), ref, rtol=1e-5, atol=1e-6)
        jitted = jax.jit(lambda field, x: field.eval(x))(f, q)
        np.testing.assert_allclose(jitted, ref, rtol=1e-5, atol=1e-6)
        assert ref.shape == (257, 3) and np.all(np.isfinite(ref))


def test_fit_polynomial_inside_jit():
    p, v = _poly_data(n=200, degree=2, dtype=np.float32)
    out = jax.jit(lambda a, b: fit_polynomial(a, b, 2).eval(a))(p, v)
    np.testing.assert_allclose(out, fit_polynomial(p, v, 2).eval(p), rtol=1e-4, atol=1e-4)


def test_storage_names_and_cond():
    p, v = _poly_data(n=300, degree=1, dtype=np.float32)  # K = 3
    g = fit_polynomial(p, v, 3)
    assert isinstance(g, GlobalPoly) and g.name == "global_poly3"
    assert g.storage_bytes == 4 * (20 * 3 + 6)
    assert 1 <= g.cond < 1e3 and isinstance(g.cond, float)
    m = fit_mls(p, v, neighbors=16)
    assert isinstance(m, MLS) and m.name == "mls1"
    assert m.storage_bytes == 4 * (300 * 6 + 6)
    assert 1 <= m.cond < COND_LIMIT_F32
    loc = fit_local(p, v, cells=3, degree=1)
    assert loc.name == "local_poly1"
    expected = (4 * (loc.n_cells * 4 * 3 + loc.n_cells + 6) + 4 * loc.index.size
                + loc.background.storage_bytes)
    assert loc.storage_bytes == expected
    assert 1 <= loc.cond < COND_LIMIT_F32


def test_local_occupancy_creates_cells_only_where_density_is():
    from shfit.core.volume import Volume

    dens = np.zeros((16, 16, 16), np.float32)
    dens[2:6, 2:6, 2:6] = 1.0  # one corner blob
    vol = Volume(dens, (-1, -1, -1), (1, 1, 1))
    p, v = _poly_data(n=600, degree=1, dtype=np.float32)
    f = fit_local(p, v, cells=8, degree=1, occupancy=vol)
    # the blob spans [-0.75, -0.25]^3; cells (0.25 wide, weight support 0.5) whose
    # support meets it: 4 per axis, not all 512
    assert f.n_cells == 64
    inside = np.random.default_rng(0).uniform(-0.7, -0.3, (100, 3)).astype(np.float32)
    assert H.rel_err(f.eval(inside), H.polynomial_values(inside.astype(np.float64), 1)) < 1e-3
    far = np.full((2, 3), 0.9, np.float32)  # no active cell: the global background
    np.testing.assert_allclose(f.eval(far), f.background.eval(far), rtol=1e-6)


# --------------------------------------------------------------------- float16 storage


def test_mls_float16_round_trip_within_lebesgue_bound(x64):
    """MLS stores its normalised samples and their values. For data the local degree
    reproduces (linear ``y = a + B x``), the fit read back from float16 is exactly the
    fit of ``y~_i = L(u~_i) + ∇_u L · (u_i - u~_i) + ρ_i`` at the rounded positions
    ``u~``, which reproduces ``L``, so ``|Δ(q)| <= Λ(q) (|∇_u L|_1 max δ(u) + max δ(y))``
    with ``Λ`` the Lebesgue constant of the rounded fit (`MLS.lebesgue`)."""
    rng = np.random.default_rng(11)
    p = rng.uniform(-1, 1, (150, 3)) * (2.0, 1.0, 0.5) + (0.3, -0.2, 0.1)
    a, B = rng.normal(size=4), rng.normal(size=(3, 4))
    lin = lambda x: a + x @ B  # noqa: E731
    f = fit_mls(p, lin(p), degree=1, neighbors=16, ridge=0.0)
    h = f.astype("float16")
    assert h.storage_dtype == "float16" and h.samples.dtype == jnp.float16
    f32 = f.astype("float32")  # storage halves against float32 (geometry kept)
    assert f32.storage_bytes - h.storage_bytes == (f32.samples.nbytes + f32.values.nbytes) // 2
    q = rng.uniform(-0.9, 0.9, (100, 3)) * (2.0, 1.0, 0.5) + (0.3, -0.2, 0.1)
    assert h.eval(q).dtype == jnp.float32
    back = h.astype("float64")
    d = np.abs(np.asarray(back.eval(q)) - lin(q)).max(-1)
    grad_u = np.abs(B * np.asarray(f.half)[:, None]).sum(0).max()  # |∇_u L|_1, worst channel
    du = float16_rounding(f.samples).max()
    dy = float16_rounding(f.values).max()
    lam = np.asarray(back.lebesgue(q))
    assert np.all(lam >= 1 - 1e-9)  # reproduces constants: Σ a_i = 1
    bound = lam * (grad_u * du + dy)
    assert np.all(d <= bound + ROUND_TRIP_SLACK_F64 * np.abs(lin(q)).max())
    assert d.max() > 0.05 * bound.max()  # and a bound near the error, not vacuous


def test_legendre_keeps_coefficients_o1_monomials_lose_more(x64):
    """A smooth field fitted at degree 6 on its unit box: Legendre coefficients stay
    below the field's size (measured max|c| / max|f| 0.53), monomial ones do not (1.96);
    float16 storage moves the field by 3.1e-4 (Legendre) vs 1.4e-3 (monomial) of its
    max, both within their stated bounds (`basis_amplification`: 462 / 84 for the
    bases' functions summed at the box corner)."""
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (3000, 3))
    v = np.stack([np.exp(-2 * np.sum((p - 0.3) ** 2, 1)),
                  np.sin(2 * p[:, 0] + p[:, 1]) * np.cos(p[:, 2])], 1)
    q = rng.uniform(-1, 1, (2000, 3))
    err, cmax = {}, {}
    for basis in ("legendre", "monomial"):
        f = fit_polynomial(p, v, 6, basis=basis)
        fq = np.asarray(f.eval(q))
        d = np.abs(np.asarray(f.astype("float16").astype("float64").eval(q)) - fq).max()
        bound = f.float16_error_bound()
        assert d <= bound + ROUND_TRIP_SLACK_F64 * np.abs(fq).max()
        assert bound <= basis_amplification(6, basis) * FP16_UNIT_ROUNDOFF \
            * float(np.abs(f.coeffs).max()) * (1 + 1e-6)
        err[basis], cmax[basis] = d / np.abs(fq).max(), float(np.abs(f.coeffs).max())
    assert cmax["legendre"] <= np.abs(v).max() < cmax["monomial"]
    assert err["legendre"] < err["monomial"]


def test_storage_dtype_argument_of_every_fitter():
    p, v = _poly_data(n=300, degree=1, dtype=np.float32)
    for fit in (lambda **kw: fit_polynomial(p, v, 2, **kw), lambda **kw: fit_mls(p, v, **kw),
                lambda **kw: fit_local(p, v, cells=2, degree=1, **kw)):
        f = fit(storage_dtype="float16")
        assert f.storage_dtype == "float16" and f.eval(p[:5]).dtype == jnp.float32
        with pytest.raises(ValueError, match="storage_dtype"):
            fit(storage_dtype="float8")


def test_fit_model_storage_dtype_and_bad_config_exits_2(tmp_path, capsys):
    from shfit.app.cli import main
    from shfit.app.config import config_from_dict
    from shfit.app.run import fit_model
    from shfit.core.volume import Volume

    p, v = _poly_data(n=300, degree=1, dtype=np.float32)
    vol = Volume(np.ones((4, 4, 4), np.float32), (-1, -1, -1), (1, 1, 1))
    cfg = config_from_dict({"fit": {"storage_dtype": "float16", "cells": 2,
                                    "local_degree": 1}})
    for model in ("global", "mls", "local"):
        f = fit_model(model, cfg, p, v, vol)
        assert f.storage_dtype == "float16", model
    assert fit_model("global", cfg, p, v, vol, storage_dtype="float32").storage_dtype \
        == "float32"
    path = tmp_path / "c.toml"
    path.write_text('[fit]\nstorage_dtype = "half"\n')
    code = main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "[fit] storage_dtype" in err
