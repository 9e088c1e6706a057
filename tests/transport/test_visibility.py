"""SH transfer by ray marching (shfit.transport.visibility; the dense grids:
tests/fields/test_dense.py).

Invariants checked: the optical depth of a Gaussian blob matches its closed form (erf)
to the trilinear interpolation error of the voxelised blob; the transfer vector is
the quadrature of ``exp(-tau)`` against the SH; a homogeneous ball's centre sees
``exp(-sigma R)`` in every direction; the midpoint march converges at second order;
empty space gives ``V = 1`` exactly; opaque media give ``V = 0`` with finite
(zero) gradients; results do not depend on the chunking; early termination moves
``V`` by less than ``exp(-tau_cutoff)`` and cuts the work; empty-space skipping changes
nothing beyond round-off; the march runs and differentiates inside ``jax.jit``.

Compilation dominates the file's time, so tests share shapes: the cutoff and the
skip flag are traced (no recompilation), and tests reuse point / direction counts.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shfit.core.sh import project, sh_basis, sphere_rule
from shfit.core.volume import Volume, ray_box
from shfit.scene.scenes import (
    empty_scene,
    gaussian_blob,
    gaussian_optical_depth,
    homogeneous_ball,
    sphere_cloud,
)
from shfit.transport import visibility as vis

SQRT_4PI = math.sqrt(4 * math.pi)
#: float32 round-off on a sum of ~1e3 terms of order 1.
F32_SUM_TOL = 1e-4
#: float64 round-off, same sums.
F64_SUM_TOL = 1e-10


def _blob(res=32):
    sc = gaussian_blob(res, width=0.25, peak=1.0, centre=(0.1, -0.05, 0.0), sigma_scale=4.0)
    return sc.volume, sc.params


def _trilinear_tau_bound(vol, params):
    """Bound on the optical-depth error of the voxelised Gaussian along any ray:
    trilinear interpolation errs by at most ``(hx^2 + hy^2 + hz^2) / 8 * max|d2 rho|``
    with ``max|d2 rho| = peak / w^2``, over an effective path ``sqrt(2 pi) w`` (the
    blob's integral length); the midpoint rule's own ``O(h^2)`` error is smaller
    (half-voxel steps)."""
    h = np.asarray(vol.voxel_size, float)
    w, peak, s = params["width"], params["peak"], params["sigma_scale"]
    return s * float(np.sum(h**2)) / 8 * peak / w**2 * math.sqrt(2 * math.pi) * w


def _random_dirs(rng, n):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_gaussian_optical_depth_closed_form():
    vol, params = _blob(32)
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.6, 0.6, size=(40, 3))
    dirs = _random_dirs(rng, 50)
    V = np.asarray(vis.transmittance(vol, jnp.asarray(pts, jnp.float32),
                                     jnp.asarray(dirs, jnp.float32)), float)
    _, t_far = ray_box(jnp.asarray(pts[:, None]), jnp.asarray(dirs[None]), vol.bbox_min,
                       vol.bbox_max)
    tau_exact = gaussian_optical_depth(pts[:, None], dirs[None], np.asarray(t_far, float),
                                       **{k: params[k] for k in ("width", "peak", "centre",
                                                                 "sigma_scale")})
    err = np.abs(-np.log(V) - tau_exact)
    bound = _trilinear_tau_bound(vol, params)
    assert tau_exact.max() > 1.0  # the test sees real attenuation
    assert err.max() < bound
    # Guard: the error is the voxelisation's, so it falls ~4x when voxels halve.
    vol16, _ = _blob(16)
    V16 = np.asarray(vis.transmittance(vol16, jnp.asarray(pts, jnp.float32),
                                       jnp.asarray(dirs, jnp.float32)), float)
    err16 = np.abs(-np.log(V16) - tau_exact)
    assert np.sqrt(np.mean(err16**2)) > 2.5 * np.sqrt(np.mean(err**2))


def test_transfer_is_quadrature_of_closed_form_visibility():
    vol, params = _blob(32)
    bands, n_dirs = 4, 128
    pts = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.1], [-0.5, 0.4, 0.6], [0.9, 0.9, -0.9]])
    dirs, w = (np.asarray(a, float) for a in sphere_rule(n_dirs))
    _, t_far = ray_box(jnp.asarray(pts[:, None]), jnp.asarray(dirs[None]), vol.bbox_min,
                       vol.bbox_max)
    tau = gaussian_optical_depth(pts[:, None], dirs[None], np.asarray(t_far, float),
                                 **{k: params[k] for k in ("width", "peak", "centre",
                                                           "sigma_scale")})
    Y = np.asarray(sh_basis(jnp.asarray(dirs), bands), float)
    t_exact = np.exp(-tau) @ (Y * w[:, None])
    t = np.asarray(vis.transfer_at(vol, jnp.asarray(pts, jnp.float32), bands,
                                   directions=n_dirs), float)
    # |dV| <= |dtau| (exp is 1-Lipschitz on [0, inf)) and sum_j w_j |Y_k| <= sqrt(4 pi).
    tol = SQRT_4PI * _trilinear_tau_bound(vol, params)
    assert np.abs(t - t_exact).max() < tol
    assert np.abs(t_exact[:, 0] - SQRT_4PI).max() > 0.5  # real shadowing


def test_homogeneous_ball_centre():
    sc = homogeneous_ball(32, radius=0.6, sigma_scale=2.0)
    vol, R, s = sc.volume, sc.params["radius"], sc.params["sigma_scale"]
    # Same shapes as the test above (4 points, 128 directions, 4 bands): one compile.
    t = np.asarray(vis.transfer_at(vol, jnp.zeros((4, 3)), 4, directions=128), float)[0]
    expect = SQRT_4PI * math.exp(-s * R)
    # The voxelised surface is smeared over about one voxel (partial volumes, then
    # trilinear): the radius seen along a ray is R +- h, so V within exp(-s R) e^{+-s h}.
    h = float(vol.voxel_size[0])
    tol = expect * (math.exp(s * h) - 1)
    assert abs(t[0] - expect) < tol
    assert np.abs(t[1:]).max() < tol
    assert abs(t[0] - SQRT_4PI) > 10 * tol  # not trivially unshadowed


def test_step_convergence_second_order(x64):
    """Observed order of the midpoint march on a smooth density (same grid, the step
    shrinks; the reference is a 64x finer step)."""
    vol, _ = _blob(16)
    vol = vol.replace(density=jnp.asarray(vol.density, jnp.float64))
    rng = np.random.default_rng(3)
    pts = jnp.asarray(rng.uniform(-0.5, 0.5, (6, 3)))
    dirs = jnp.asarray(_random_dirs(rng, 12))
    h0 = 0.37 * float(vol.voxel_size[0])  # incommensurate with the voxels

    n_max = vis.num_steps(vol, h0 / 64)  # one static trip count: one compile

    def tau(h):
        return -np.log(np.asarray(vis.transmittance(vol, pts, dirs, step=h,
                                                    max_steps=n_max)))

    ref = tau(h0 / 64)
    errs = [np.sqrt(np.mean((tau(h0 / 2**i) - ref) ** 2)) for i in range(3)]
    orders = np.log2(np.asarray(errs[:-1]) / np.asarray(errs[1:]))
    assert np.all(orders > 1.6) and np.all(orders < 2.6), orders


def test_empty_volume_is_fully_visible():
    # Shapes of `_cloud_case` and of the 12^3 / 2-point tests: no new compilation.
    vol = empty_scene(24).volume
    rng = np.random.default_rng(0)
    pts = jnp.asarray(rng.uniform(-1.2, 1.2, (37, 3)), jnp.float32)
    dirs, _ = sphere_rule(48)
    for skip in (True, False):
        V = vis.transmittance(vol, pts, dirs, skip_empty=skip)
        np.testing.assert_array_equal(np.asarray(V), 1.0)
    d32, w32 = sphere_rule(32)
    t = vis.transfer_at(empty_scene(12).volume, pts[:2], 2, directions=32)
    ones = project(jnp.ones(32), d32, w32, 2)
    np.testing.assert_allclose(t, jnp.broadcast_to(ones, t.shape), atol=F32_SUM_TOL)
    np.testing.assert_allclose(t[:, 0], SQRT_4PI, rtol=F32_SUM_TOL)


def test_opaque_volume_zero_visibility_finite_gradients():
    dens = jnp.ones((12, 12, 12), jnp.float32)  # the shapes of `test_inside_jit...`
    vol = Volume(dens, sigma_scale=1e4)  # optical depth >= 1e4 from inside
    pts = jnp.asarray([[0.1, -0.2, 0.3], [0.0, 0.5, -0.5]], jnp.float32)
    t = vis.transfer_at(vol, pts, 2, directions=32)
    np.testing.assert_array_equal(np.asarray(t), 0.0)
    g_p, g_d = jax.grad(lambda p, d: vis.transfer_at(vol.replace(density=d), p, 2,
                                                     directions=32).sum(), (0, 1))(pts, dens)
    # Every ray stopped at the cutoff (V = 0): the derivative of the terminated primal
    # is exactly zero (the true one is below exp(-1e4 * 0.1)).
    np.testing.assert_array_equal(np.asarray(g_p), 0.0)
    np.testing.assert_array_equal(np.asarray(g_d), 0.0)


def test_gradients_match_finite_differences(x64):
    vol, _ = _blob(12)
    vol = vol.replace(density=jnp.asarray(vol.density, jnp.float64))
    pts = jnp.asarray([[0.2, -0.1, 0.15], [-0.3, 0.25, 0.05]])
    v = jnp.asarray([[0.3, -0.5, 0.8], [0.6, 0.1, -0.2]])

    def f(p):
        return vis.transfer_at(vol, p, 2, directions=32)

    c = jnp.asarray(np.random.default_rng(4).normal(size=(2, 4)))

    def loss(p):
        return jnp.vdot(f(p), c)

    # Reverse mode (the custom JVP, linearised and transposed) against a central
    # difference. The march is piecewise smooth in the point (a new partial step
    # starts whenever the path length crosses a multiple of the step), so the
    # difference is taken small enough to stay on one piece: truncation O(eps^2),
    # round-off ~1e-16 / eps.
    eps = 1e-7
    fd = (loss(pts + eps * v) - loss(pts - eps * v)) / (2 * eps)
    g = jax.grad(loss)(pts)
    np.testing.assert_allclose(jnp.vdot(g, v), fd, atol=1e-7, rtol=1e-6)
    assert abs(float(fd)) > 1e-3  # a real derivative


def _cloud_case():
    """sphere_cloud 24^3 with 37 points (30 inside the box, 7 near its corners, outside
    the occupied box) and 48 directions: the shapes shared by the march tests below."""
    vol = sphere_cloud(24).volume
    rng = np.random.default_rng(2)
    inside = rng.uniform(vol.bbox_min, vol.bbox_max, (30, 3))
    corners = 0.97 * np.sign(rng.normal(size=(7, 3))) * np.asarray(vol.bbox_max)
    pts = jnp.asarray(np.concatenate([inside, corners]), jnp.float32)
    dirs, _ = sphere_rule(48)
    return vol, pts, dirs


def _plain_V(vol, pts, dirs):
    h = vis.default_step(vol)
    return vis.plain_transmittance(vol, pts, dirs, step=h, max_steps=vis.num_steps(vol, h),
                                   chunk=16)


def test_chunk_size_independence_and_plain_march():
    vol, pts, dirs = _cloud_case()
    V = vis.transmittance(vol, pts, dirs)
    # Per-ray arithmetic is the same whatever the grouping: bitwise equal.
    np.testing.assert_array_equal(V, vis.transmittance(vol, pts, dirs, chunk=5, block=77))
    # The fast march (queued rays, lane pool, clipping, cutoff) is the plain
    # fixed-trip march over the whole box.
    np.testing.assert_allclose(V, _plain_V(vol, pts, dirs), atol=F32_SUM_TOL)


def test_empty_space_skipping_is_exact():
    vol, pts, dirs = _cloud_case()
    V = np.asarray(vis.transmittance(vol, pts, dirs))
    V_full = np.asarray(vis.transmittance(vol, pts, dirs, skip_empty=False))
    np.testing.assert_allclose(V, V_full, atol=F32_SUM_TOL)
    # Rays that miss the occupied box see nothing: V = 1 exactly.
    lo, hi, _ = vis.occupied_box(vol)
    t0, t1 = ray_box(pts[:, None], dirs[None], lo, hi)
    miss = np.asarray(t1 <= t0)
    assert miss.sum() > 20 and np.any(np.asarray(vol.bbox_max - hi) > 0)  # real skipping
    np.testing.assert_array_equal(V[miss], 1.0)
    # ... and the density really is zero outside the occupied box (brute force).
    d = np.asarray(vol.density) > 0
    u = (np.argwhere(d) + 0.5) * np.asarray(vol.voxel_size) + np.asarray(vol.bbox_min)
    assert np.all(u - np.asarray(vol.voxel_size) > np.asarray(lo))
    assert np.all(u + np.asarray(vol.voxel_size) < np.asarray(hi))
    assert (vis.march_lookups(vol, pts, dirs)
            < 0.9 * vis.march_lookups(vol, pts, dirs, skip_empty=False))


def test_early_termination_bound_and_work():
    vol, pts, dirs = _cloud_case()
    thick = vol.replace(sigma_scale=150.0)  # traced: the same compilation as above
    cut = vis.TAU_CUTOFF["float32"]
    V = np.asarray(vis.transmittance(thick, pts, dirs), np.float64)
    V_inf = np.asarray(vis.transmittance(thick, pts, dirs, tau_cutoff=math.inf), np.float64)
    tau = -np.log(np.maximum(V_inf, 1e-300))
    assert 0.1 < np.mean(V == 0) < 0.9  # the test sees termination, and lit rays
    # V = 0 exactly where the march reached the cutoff, unchanged elsewhere.
    np.testing.assert_array_equal(V[tau > cut + 0.1], 0.0)
    np.testing.assert_array_equal(V[V > 0], V_inf[V > 0])
    assert np.abs(V - V_inf).max() <= math.exp(-cut)
    # The transfer error bound: |dt_k| <= 4 pi exp(-cut) max|Y_k| (weights sum to 4 pi).
    d48, w48 = sphere_rule(48)
    Yw = np.asarray(sh_basis(d48, 3), np.float64) * np.asarray(w48, np.float64)[:, None]
    max_y = np.abs(np.asarray(sh_basis(d48, 3), np.float64)).max(axis=0)
    assert np.all(np.abs((V - V_inf) @ Yw) <= 4 * math.pi * math.exp(-cut) * max_y + 1e-12)
    # The work follows the rays' actual (terminated) lengths.
    assert (vis.march_lookups(thick, pts, dirs)
            < 0.8 * vis.march_lookups(thick, pts, dirs, tau_cutoff=math.inf))  # 0.68


def test_inside_jit_with_traced_volume():
    vol, _ = _blob(12)
    pts = jnp.asarray([[0.1, 0.2, 0.3], [-0.4, 0.1, 0.0]], jnp.float32)
    eager = vis.transfer_at(vol, pts, 2, directions=32)
    traced = jax.jit(lambda v, p: vis.transfer_at(v, p, 2, directions=32))(vol, pts)
    np.testing.assert_allclose(traced, eager, atol=F32_SUM_TOL)
    n = vis.num_steps(vol, vis.default_step(vol))

    def loss(p, d, **kw):  # as in the opaque test: the eager gradient is shared
        return vis.transfer_at(vol.replace(density=d), p, 2, directions=32, **kw).sum()

    g_eager = jax.grad(loss, 1)(pts, vol.density)
    g_jit = jax.jit(jax.grad(lambda d: loss(pts, d, max_steps=n)))(vol.density)
    np.testing.assert_allclose(g_jit, g_eager, atol=F32_SUM_TOL)
    assert float(jnp.abs(g_eager).max()) > 0.1
    with pytest.raises(ValueError, match="max_steps"):  # a traced box: no trip count
        jax.jit(jax.grad(lambda v: vis.transfer_at(v, pts, 2, directions=32).sum()))(vol)


def test_dtypes(x64):
    vol, _ = _blob(12)
    p32 = jnp.asarray([[0.1, 0.2, 0.3], [-0.4, 0.1, 0.0]], jnp.float32)
    t32 = vis.transfer_at(vol, p32, 2, directions=32)
    assert t32.dtype == jnp.float32
    vol64 = vol.replace(density=jnp.asarray(vol.density, jnp.float64))
    t64 = vis.transfer_at(vol64, p32.astype(jnp.float64), 2, directions=32)
    assert t64.dtype == jnp.float64
    np.testing.assert_allclose(t32, t64, atol=F32_SUM_TOL)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(points=np.array([[np.nan, 0.0, 0.0]])), "NaN"),
        (dict(points=np.zeros((3, 2))), "shape"),
        (dict(points=np.zeros((0, 3))), "empty"),
        (dict(step=0.0), "step"),
        (dict(step=-1.0), "step"),
        (dict(directions=0), "directions"),
        (dict(bands=0), "bands"),
        (dict(rule="grid"), "rule"),
        (dict(tau_cutoff=0.0), "tau_cutoff"),
        (dict(tau_cutoff=float("nan")), "tau_cutoff"),
        (dict(max_steps=2), "max_steps"),
    ],
)
def test_bad_input(kwargs, match):
    vol = empty_scene(4).volume
    args = dict(points=np.zeros((2, 3)), bands=2)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        vis.transfer_at(vol, args.pop("points"), args.pop("bands"), **args)


def test_transmittance_bad_dirs():
    vol = empty_scene(4).volume
    with pytest.raises(ValueError, match="dirs"):
        vis.transmittance(vol, np.zeros((2, 3)), np.ones((4, 3)))
