"""Sample placement, adaptive placement and refinement (shfit.sampling).

Invariants: every strategy returns exactly ``count`` points inside the bbox,
identically for the same seed; the isosurface scheme puts its surface points on the
analytic level set of a Gaussian blob (a half-voxel slip in the cell-centred
convention would move the surface's centre), inside points at higher density and
outside points at lower density; adaptive placement beats the paper's scheme on
held-out probes at the same count; refinement never returns a worse error; the
refinement's gradient matches central finite differences in float64.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import shfit
from shfit import sampling as S
from shfit.volume import Volume, sample_density

#: Marching cubes interpolates linearly along grid edges while the Gaussian is not
#: linear between voxel centres: surface points sit within this many voxels of the
#: analytic level set (second-order error ~ h^2 |f''| / (8 |f'|) < 0.1 voxel here; 0.35
#: leaves room for the anti-aliasing of the coarse grid).
SURFACE_TOL_VOXELS = 0.35
#: Round-off of float32 coordinates in a [-1, 1] box, for "inside the bbox" checks.
BOX_TOL = 1e-6
#: Central differences with h = 1e-5 in float64 on the smooth Gaussian: truncation
#: ~h^2 plus round-off ~1e-16/h; the march's kinks (voxel centres, step ends) are
#: avoided by the random points with probability ~1.
FD_RTOL = 1e-4


@pytest.fixture(scope="module")
def cloud():
    return shfit.make_scene("sphere_cloud", 24)


def _inside(points, volume):
    p = np.asarray(points)
    lo, hi = np.asarray(volume.bbox_min), np.asarray(volume.bbox_max)
    return bool(np.all(p >= lo - BOX_TOL) and np.all(p <= hi + BOX_TOL))


# ---------------------------------------------------------------- every strategy


@pytest.mark.parametrize("strategy", ["isosurface", "primitives", "uniform", "density",
                                      "jittered_grid"])
@pytest.mark.parametrize("count", [1, 37, 300])
def test_count_bbox_determinism(cloud, strategy, count):
    v = cloud.volume
    a = S.place_samples(strategy, v, count, seed=3, scene=cloud)
    b = S.place_samples(strategy, v, count, seed=3, scene=cloud)
    assert a.shape == (count, 3) and a.dtype == v.density.dtype
    assert _inside(a, v)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    if count > 1 and not (strategy == "primitives" and count <= len(cloud.centres)):
        c = S.place_samples(strategy, v, count, seed=4, scene=cloud)
        assert not np.array_equal(np.asarray(a), np.asarray(c))


def test_adaptive_dispatch_count(cloud):
    kw = dict(bands=2, fit_fn=_standin_fit(1), probes=128, initial=8, batch=5,
              transfer_kw=dict(directions=16))
    a = S.place_samples("adaptive", cloud.volume, 18, seed=1, **kw)
    b = S.place_samples("adaptive", cloud.volume, 18, seed=1, **kw)
    assert a.shape == (18, 3) and _inside(a, cloud.volume)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_strategies_tuple_and_unknown():
    assert set(S.STRATEGIES) == {"isosurface", "primitives", "uniform", "density",
                                 "jittered_grid", "adaptive"}
    v = shfit.make_scene("gaussian_blob", 8).volume
    with pytest.raises(ValueError, match="strategy='grid'"):
        S.place_samples("grid", v, 10)


# ------------------------------------------------------------ the paper's scheme


def test_isosurface_on_gaussian_level_set():
    """Level ``t`` of ``exp(-r^2 / (2 w^2))`` is the sphere ``r = w sqrt(2 ln(1/t))``."""
    w, t = 0.25, 0.3
    sc = shfit.make_scene("gaussian_blob", 32, width=w)
    v = sc.volume
    h = 2.0 / 32
    r_t = w * math.sqrt(2 * math.log(1 / t))
    p = np.asarray(S.isosurface_samples(v, 2000, threshold=t, coarse=None,
                                        inside_fraction=0.0, outside_fraction=0.0))
    r = np.linalg.norm(p, axis=-1)
    assert np.max(np.abs(r - r_t)) < SURFACE_TOL_VOXELS * h
    # area-uniform on a sphere: the mean is the centre (Monte Carlo, 2000 points:
    # std of the mean ~ r_t / sqrt(3 * 2000) ~ 0.005)
    assert np.all(np.abs(p.mean(0)) < 0.02)
    # inside points deeper than the surface, outside points ``offset`` voxels out
    q = np.asarray(S.isosurface_samples(v, 1000, threshold=t, coarse=None,
                                        inside_fraction=0.5, outside_fraction=0.5,
                                        offset=2.0, depth=3.0))
    r_in, r_out = np.linalg.norm(q[:500], axis=-1), np.linalg.norm(q[500:], axis=-1)
    assert np.all(r_in < r_t + SURFACE_TOL_VOXELS * h)
    assert np.all(r_in > r_t - 3.0 * h - SURFACE_TOL_VOXELS * h)
    assert np.mean(r_in) < r_t - 1.0 * h  # uniform depth in (0, 3] voxels: mean 1.5
    np.testing.assert_allclose(r_out, r_t + 2.0 * h, atol=SURFACE_TOL_VOXELS * h)


def test_isosurface_inside_denser_outside_thinner(cloud):
    v = cloud.volume
    p = S.isosurface_samples(v, 600, inside_fraction=0.5, outside_fraction=0.5, seed=2)
    d = np.asarray(sample_density(v, p))
    s = np.asarray(sample_density(v, S.isosurface_samples(v, 600, inside_fraction=0.0,
                                                          outside_fraction=0.0, seed=2)))
    assert d[:300].mean() > s.mean() > d[300:].mean()


def test_isosurface_split_counts(cloud):
    v = cloud.volume
    p = S.isosurface_samples(v, 10, inside_fraction=0.26, outside_fraction=0.74)
    assert p.shape == (10, 3)  # round(2.6) + round(7.4) = 10: no point lost or doubled
    with pytest.raises(ValueError, match="at most 1"):
        S.isosurface_samples(v, 10, inside_fraction=0.6, outside_fraction=0.6)
    with pytest.raises(ValueError, match="inside_fraction"):
        S.isosurface_samples(v, 10, inside_fraction=-0.1)


# ------------------------------------------------------------ primitives, baselines


def test_primitives_largest_and_extras(cloud):
    v, c, r = cloud.volume, np.asarray(cloud.centres), np.asarray(cloud.radii)
    k = 5
    p = np.asarray(S.primitive_samples(cloud, k))
    want = np.clip(c[np.argsort(-r, kind="stable")[:k]], np.asarray(v.bbox_min),
                   np.asarray(v.bbox_max))
    np.testing.assert_allclose(p, want, atol=1e-6)
    n = len(c)
    q = np.asarray(S.primitive_samples(cloud, n + 200, seed=1), np.float64)
    np.testing.assert_allclose(q[:n], np.clip(c, np.asarray(v.bbox_min),
                                              np.asarray(v.bbox_max)), atol=1e-6)
    # every extra lies in some ball (or was clipped onto the box)
    dist = np.linalg.norm(q[n:, None, :] - c[None], axis=-1) / r[None]
    assert np.all(dist.min(1) <= 1.0 + 1e-5)
    with pytest.raises(ValueError, match="radii"):
        S.primitive_samples(c, n + 1, volume=v)
    with pytest.raises(ValueError, match="no primitive"):
        S.primitive_samples(shfit.make_scene("empty", 8), 4)


def test_density_samples_follow_density():
    """Two slabs of density 1 and 3: a quarter / three quarters of the points."""
    d = np.zeros((8, 8, 8), np.float32)
    d[:2] = 1.0
    d[6:] = 3.0
    v = Volume(d)
    p = np.asarray(S.density_samples(v, 4000, seed=0))
    assert np.all(np.asarray(sample_density(v, p)) > 0)
    frac = np.mean(p[:, 0] > 0)
    # binomial std sqrt(0.75 * 0.25 / 4000) ~ 0.007; 5 sigma
    assert abs(frac - 0.75) < 0.035


def test_jittered_grid_one_per_cell():
    v = Volume(np.ones((4, 4, 4), np.float32))
    p = np.asarray(S.jittered_grid_samples(v, 27, seed=0))
    cells = np.floor((p + 1.0) / (2.0 / 3.0)).astype(int)
    assert len({tuple(c) for c in cells}) == 27


def test_uniform_mean():
    v = Volume(np.ones((4, 4, 4), np.float32), (0, 0, 0), (1, 2, 4))
    p = np.asarray(S.uniform_samples(v, 6000, seed=0))
    # std of the mean of U(0, L) over 6000: L / sqrt(12 * 6000) ~ 0.0037 L; 5 sigma
    np.testing.assert_allclose(p.mean(0), [0.5, 1.0, 2.0], atol=0.02 * 4)


# ----------------------------------------------------------------------- bad input


def test_bad_input():
    empty = shfit.make_scene("empty", 8).volume
    blob = shfit.make_scene("gaussian_blob", 8).volume
    for fn in (S.isosurface_samples, S.density_samples):
        with pytest.raises(ValueError, match="empty"):
            fn(empty, 10)
    with pytest.raises(ValueError, match="empty"):
        S.adaptive_samples(empty, 40, bands=2)
    with pytest.raises(ValueError, match="no isosurface"):
        S.isosurface_samples(blob, 10, threshold=5.0)
    with pytest.raises(ValueError, match="no isosurface"):
        S.isosurface_samples(blob, 10, threshold=0.0)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="count"):
            S.uniform_samples(blob, bad)
        with pytest.raises(ValueError, match="count"):
            S.place_samples("isosurface", blob, bad)
    with pytest.raises(ValueError, match="basis"):
        S.adaptive_samples(blob, 10, bands=2, degree=3)
    with pytest.raises(ValueError, match="coefficients"):
        S.refine_samples(blob, jnp.zeros((5, 3)), jnp.zeros((4, 3)), jnp.ones((4, 4)),
                         bands=2, degree=2)
    with pytest.raises(ValueError, match="method"):
        S.refine_samples(blob, jnp.zeros((30, 3)), jnp.zeros((4, 3)), jnp.ones((4, 4)),
                         bands=2, degree=2, method="adam")


# -------------------------------------------------------------------- adaptive


def _standin_fit(degree, ridge=1e-8):
    """The module's own ridge Legendre fit over a fixed box (fast in eager mode)."""
    def fit(points, values):
        return S._ridge_poly_fit(points, values, degree, ridge, points.min(0) - 1e-3,
                                 points.max(0) + 1e-3)
    return fit


def test_adaptive_trajectory_and_values(cloud):
    v = cloud.volume
    tkw = dict(directions=16)
    r = S.adaptive_samples(v, 21, bands=2, fit_fn=_standin_fit(1), probes=128, initial=8,
                           batch=5, transfer_kw=tkw, seed=0)
    assert r.points.shape == (21, 3) and r.values.shape == (21, 4)
    assert [n for n, _ in r.trajectory] == [8, 13, 18, 21]
    assert _inside(r.points, v) and not r.reached_target
    np.testing.assert_allclose(np.asarray(r.values[-5:]),
                               np.asarray(shfit.transfer_at(v, r.points[-5:], 2, **tkw)),
                               rtol=1e-5, atol=1e-6)
    # a loose target stops after the first fit
    r2 = S.adaptive_samples(v, 50, bands=2, fit_fn=_standin_fit(1), probes=r.probes,
                            probe_values=r.probe_values, initial=8, transfer_kw=tkw,
                            target_error=10.0)
    assert r2.reached_target and r2.points.shape == (8, 3) and len(r2.trajectory) == 1


def test_adaptive_beats_isosurface_on_held_out(cloud):
    """The done-when check, small: same count, same fit, held-out probes."""
    from shfit.fit import fit_polynomial

    v = cloud.volume
    tkw = dict(directions=32)
    B = 2
    fit = lambda p, x: fit_polynomial(p, x, 2)
    test = S.density_samples(v, 800, seed=99)
    tv = shfit.transfer_at(v, test, B, **tkw)
    n = 90
    iso = S.isosurface_samples(v, n, seed=0)
    e_iso = S.field_rel_rms(fit(iso, shfit.transfer_at(v, iso, B, **tkw)).eval(test), tv)
    r = S.adaptive_samples(v, n, bands=B, fit_fn=fit, probes=800, initial=30, batch=30,
                           test_probes=test, test_values=tv, transfer_kw=tkw, seed=0)
    e_ad = r.test_trajectory[-1][1]
    assert r.test_trajectory[-1][0] == n
    assert e_ad < e_iso, (e_ad, e_iso)


# ------------------------------------------------------------------ refinement


def _tiny_problem(dtype=jnp.float32):
    sc = shfit.make_scene("gaussian_blob", 8)
    v = sc.volume
    v = Volume(np.asarray(v.density).astype(dtype), v.bbox_min.astype(dtype),
               v.bbox_max.astype(dtype), v.sigma_scale.astype(dtype))
    tkw = dict(directions=8)
    pts = S.uniform_samples(v, 8, seed=0).astype(dtype)
    pr = S.density_samples(v, 16, seed=5).astype(dtype)
    pv = shfit.transfer_at(v, pr, 2, **tkw)
    return v, pts, pr, pv, tkw


@pytest.mark.parametrize("method", ["lm", "bfgs"])
def test_refine_never_worse_and_improves(method):
    v, pts, pr, pv, tkw = _tiny_problem()
    r = S.refine_samples(v, pts, pr, pv, bands=2, degree=1, method=method, max_steps=5,
                         transfer_kw=tkw)
    assert r.error_after <= r.error_before
    assert r.error_after < 0.99 * r.error_before  # it does something on this case
    assert not r.reverted and r.num_steps >= 1 and isinstance(r.result, str)
    assert r.points.shape == pts.shape and _inside(r.points, v)
    # the reported error is the error of the returned points
    problem = S._make_problem(v, pr, pv, bands=2, degree=1, ridge=S.REFINE_RIDGE,
                              transfer_kw=tkw, dtype=pts.dtype)
    res = S._eval_residuals(problem, r.points)  # the compiled `probe_residuals`
    assert abs(float(jnp.linalg.norm(res)) - r.error_after) < 1e-5


def test_refine_reverts_a_worse_end_point(monkeypatch):
    """The guard itself: a solver that ends worse gives back the initial points."""
    import optimistix as optx

    v, pts, pr, pv, tkw = _tiny_problem()

    class FakeSolution:
        def __init__(self, y0):
            self.value = y0 + 3.0  # far from the start, all points pushed to a corner
            self.result = optx.RESULTS.successful
            self.stats = {"num_steps": 1}

    monkeypatch.setattr(optx, "least_squares", lambda fn, solver, y0, **kw: FakeSolution(y0))
    r = S.refine_samples(v, pts, pr, pv, bands=2, degree=1, method="lm", transfer_kw=tkw)
    assert r.solver_error > r.error_before
    assert r.reverted and r.error_after == r.error_before and r.result == "successful"
    np.testing.assert_array_equal(np.asarray(r.points), np.asarray(pts))


def test_refine_gradient_matches_finite_differences(x64):
    v, pts, pr, pv, tkw = _tiny_problem(jnp.float64)
    assert pts.dtype == jnp.float64

    problem = S._make_problem(v, pr, pv, bands=2, degree=1, ridge=S.REFINE_RIDGE,
                              transfer_kw=tkw, dtype=jnp.float64)
    loss = jax.jit(lambda p: 0.5 * jnp.sum(problem.residuals(p) ** 2))
    g = np.asarray(jax.jit(jax.grad(loss))(pts))
    np.testing.assert_allclose(  # `probe_residuals` is the same function
        float(loss(pts)), 0.5 * float(jnp.sum(S.probe_residuals(
            pts, v, pr, pv, bands=2, degree=1, transfer_kw=tkw) ** 2)), rtol=1e-12)
    h = 1e-5
    rng = np.random.default_rng(0)
    for idx in rng.choice(pts.size, size=6, replace=False):
        i, a = divmod(int(idx), 3)
        e = jnp.zeros_like(pts).at[i, a].set(h)
        fd = (float(loss(pts + e)) - float(loss(pts - e))) / (2 * h)
        assert abs(g[i, a] - fd) <= FD_RTOL * max(abs(fd), 1e-3 * np.abs(g).max()), \
            (i, a, g[i, a], fd)
