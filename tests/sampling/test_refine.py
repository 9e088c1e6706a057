"""Refinement of sample positions (shfit.sampling.refine): it never returns a worse error (a
worse solver end point gives the initial points back); it improves a small case; the
reported error is that of the returned points; the gradient of the residuals matches
central finite differences in float64; the point-by-point Jacobian rule equals the dense
Jacobian; bad input gets a ValueError.
"""

from __future__ import annotations

import helpers as H
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import shfit
from shfit.core.volume import Volume, default_step
from shfit.sampling import placement as P
from shfit.sampling import refine as R

#: Central differences with h = 1e-5 in float64 on the smooth Gaussian: truncation
#: ~h^2 plus round-off ~1e-16/h; the march's kinks (voxel centres, step ends) are
#: avoided by the random points with probability ~1.
FD_RTOL = 1e-4


#: Sample points and probes of the tiny problems: one count for both (and for the
#: image problem's points), so every eager `transfer_at` of this file has one shape per
#: dtype and compiles once.
N_TINY = 8


def _tiny_problem(dtype=jnp.float32):
    sc = shfit.make_scene("gaussian_blob", 8)
    v = sc.volume
    v = Volume(np.asarray(v.density).astype(dtype), v.bbox_min.astype(dtype),
               v.bbox_max.astype(dtype), v.sigma_scale.astype(dtype))
    tkw = dict(directions=8)
    pts = P.uniform_samples(v, N_TINY, seed=0).astype(dtype)
    pr = P.density_samples(v, N_TINY, seed=5).astype(dtype)
    pv = shfit.transfer_at(v, pr, 2, **tkw)
    return v, pts, pr, pv, tkw


@pytest.mark.parametrize("method", ["lm", "bfgs"])
def test_refine_never_worse_and_improves(method):
    v, pts, pr, pv, tkw = _tiny_problem()
    r = R.refine_samples(v, pts, pr, pv, bands=2, degree=1, method=method, max_steps=5,
                         transfer_kw=tkw)
    assert r.error_after <= r.error_before
    assert r.error_after < 0.99 * r.error_before  # it does something on this case
    assert not r.reverted and r.num_steps >= 1 and isinstance(r.result, str)
    assert r.points.shape == pts.shape and H.inside_box(r.points, v)
    # the reported error is the error of the returned points
    res = R.probe_residuals(r.points, v, pr, pv, bands=2, degree=1, transfer_kw=tkw)
    assert abs(float(jnp.linalg.norm(res)) - r.error_after) < 1e-5


def test_refine_reverts_a_worse_end_point(monkeypatch):
    """The guard itself: a solver that ends worse gives back the initial points."""
    v, pts, pr, pv, tkw = _tiny_problem()

    class FakeSolution:
        def __init__(self, y0):
            self.value = y0 + 3.0  # far from the start, all points pushed to a corner
            self.result = optx.RESULTS.successful
            self.stats = {"num_steps": 1}

    monkeypatch.setattr(optx, "least_squares", lambda fn, solver, y0, **kw: FakeSolution(y0))
    r = R.refine_samples(v, pts, pr, pv, bands=2, degree=1, method="lm", transfer_kw=tkw)
    assert r.solver_error > r.error_before
    assert r.reverted and r.error_after == r.error_before and r.result == "successful"
    np.testing.assert_array_equal(np.asarray(r.points), np.asarray(pts))


def test_refine_gradient_matches_finite_differences(x64):
    v, pts, pr, pv, tkw = _tiny_problem(jnp.float64)
    assert pts.dtype == jnp.float64

    def loss(p):
        r = R.probe_residuals(p, v, pr, pv, bands=2, degree=1, ridge=R.REFINE_RIDGE,
                              transfer_kw=tkw)
        return 0.5 * jnp.sum(r**2)

    loss = jax.jit(loss)
    g = np.asarray(jax.jit(jax.grad(loss))(pts))
    np.testing.assert_allclose(  # compiled and eager `probe_residuals` agree
        float(loss(pts)), 0.5 * float(jnp.sum(R.probe_residuals(
            pts, v, pr, pv, bands=2, degree=1, transfer_kw=tkw) ** 2)), rtol=1e-12)
    h = 1e-5
    rng = np.random.default_rng(0)
    for idx in rng.choice(pts.size, size=6, replace=False):
        i, a = divmod(int(idx), 3)
        e = jnp.zeros_like(pts).at[i, a].set(h)
        fd = (float(loss(pts + e)) - float(loss(pts - e))) / (2 * h)
        assert abs(g[i, a] - fd) <= FD_RTOL * max(abs(fd), 1e-3 * np.abs(g).max()), \
            (i, a, g[i, a], fd)


def test_pointwise_jacobian_is_the_dense_one(x64):
    """`refine.pointwise`'s three-tangent rule gives `transfer_at`'s full Jacobian in the
    positions, forward and reverse (float64: equal to round-off, 1e-12 of its largest
    entry), and zero between different samples (it is block-diagonal)."""
    v, pts, _, _, tkw = _tiny_problem(jnp.float64)

    def f(p):
        return shfit.transfer_at(v, p, 2, **tkw)

    dense = np.asarray(jax.jacfwd(f)(pts))  # (n, K, n, 3)
    tol = 1e-12 * np.abs(dense).max()
    np.testing.assert_allclose(np.asarray(jax.jacfwd(R.pointwise(f))(pts)), dense, atol=tol)
    np.testing.assert_allclose(np.asarray(jax.jacrev(R.pointwise(f))(pts)), dense, atol=tol)
    off = dense.copy()
    for i in range(pts.shape[0]):
        off[i, :, i] = 0.0
    assert np.abs(off).max() == 0.0 and np.abs(dense).max() > 0

    # the tangents from the fast march's own forward mode (transfer_forward, as the
    # refinement takes them): the same Jacobian but where a ray was terminated
    # (V < exp(-cutoff), 1e-30 in float64 here: none on this blob), so to round-off
    def fast(p):
        return shfit.transport.visibility.transfer_forward(v, p, 2, **tkw)

    np.testing.assert_allclose(np.asarray(jax.jacfwd(R.pointwise(f, fast))(pts)), dense,
                               atol=1e-9 * np.abs(dense).max())
    np.testing.assert_allclose(np.asarray(jax.jacrev(R.pointwise(f, fast))(pts)), dense,
                               atol=1e-9 * np.abs(dense).max())

    # a value the function closes over keeps its own derivative (here the extinction
    # scale, traced under jit)
    def at_scale(s, wrap):
        vs = Volume(v.density, v.bbox_min, v.bbox_max, s)
        g = (lambda p: shfit.transfer_at(vs, p, 2, **tkw))
        return (R.pointwise(g) if wrap else g)(pts)

    s0 = jnp.asarray(float(v.sigma_scale), jnp.float64)
    d_plain = np.asarray(jax.jit(jax.jacfwd(lambda s: at_scale(s, False)))(s0))
    d_wrapped = np.asarray(jax.jit(jax.jacfwd(lambda s: at_scale(s, True)))(s0))
    np.testing.assert_allclose(d_wrapped, d_plain, atol=1e-12 * np.abs(d_plain).max())
    assert np.abs(d_plain).max() > 0


@pytest.mark.parametrize("n_points, kw, match", [
    (5, dict(), "coefficients"),
    (30, dict(method="adam"), "method"),
])
def test_bad_input(n_points, kw, match):
    blob = shfit.make_scene("gaussian_blob", 8).volume
    with pytest.raises(ValueError, match=match):
        R.refine_samples(blob, jnp.zeros((n_points, 3)), jnp.zeros((4, 3)), jnp.ones((4, 4)),
                         bands=2, degree=2, **kw)


#: The image objective's residual against `render_image` of the same fit, float32: the
#: two sum the same march samples in another order (``A_img @ C @ l`` against per-sample
#: ``basis @ C @ l``), ~1e2 float32 eps (1.2e-7) of the largest pixel; 1e-4 leaves margin.
IMAGE_RTOL = 1e-4


def _tiny_image_problem(degree=1, phase_g=0.0):
    from shfit.core.camera import Camera
    from shfit.scene import lighting as L

    v, pts, pr, pv, tkw = _tiny_problem()
    pts = P.uniform_samples(v, N_TINY, seed=1).astype(jnp.float32)
    cam = Camera((0.3, -2.5, 0.4), (0.0, 0.0, 0.0), fov=50.0, width=8, height=8)
    l = L.project_sh(L.constant((1.0, 0.5, 0.25)), 2)
    step = float(default_step(v))
    img = R.image_target(v, cam, l, bands=2, degree=degree, step=step, phase_g=phase_g,
                         transfer_kw=tkw)
    return v, pts, cam, l, step, img, tkw


@pytest.mark.parametrize("phase_g", [0.0, 0.6])
def test_image_residual_is_the_rendered_fit_minus_target(phase_g):
    from shfit.fields.poly import fit_polynomial_in_box
    from shfit.render.image import render_image

    v, pts, cam, l, step, img, tkw = _tiny_image_problem(degree=1, phase_g=phase_g)
    r = np.asarray(R.image_residuals(pts, v, img, bands=2, transfer_kw=tkw), np.float64)
    norm = float(np.linalg.norm(np.asarray(img.target, np.float64)))
    lo, hi = np.asarray(v.bbox_min), np.asarray(v.bbox_max)
    field = fit_polynomial_in_box(pts, shfit.transfer_at(v, pts, 2, **tkw), 1,
                                  0.5 * (lo + hi), 0.5 * (hi - lo), ridge=R.REFINE_RIDGE)
    rendered = np.asarray(render_image(v, field, l, cam, background=None, step=step,
                                       phase_g=phase_g), np.float64).reshape(-1, 3)
    linear = r.reshape(-1, 3) * norm + np.asarray(img.target, np.float64)
    # render_image clamps each pixel's in-scattered radiance at 0; the residual is linear
    scale = float(np.max(np.abs(rendered)))
    assert scale > 0 and np.any(linear > 0)
    np.testing.assert_allclose(np.maximum(linear, 0.0), rendered, atol=IMAGE_RTOL * scale)


def test_image_refinement_never_worse():
    v, pts, cam, l, step, img, tkw = _tiny_image_problem(degree=1)
    r = R.refine_samples(v, pts, None, None, bands=2, degree=1, method="lm", max_steps=3,
                         transfer_kw=tkw, objective="image", image=img)
    assert r.objective == "image" and r.error_after <= r.error_before
    res = R.image_residuals(r.points, v, img, bands=2, transfer_kw=tkw)
    assert abs(float(jnp.linalg.norm(res)) - r.error_after) < 1e-5
    with pytest.raises(ValueError, match="objective"):
        R.refine_samples(v, pts, None, None, bands=2, degree=1, objective="pixels")
    with pytest.raises(ValueError, match="image"):
        R.refine_samples(v, pts, None, None, bands=2, degree=1, objective="image")


@pytest.mark.parametrize("key, value, match", [
    ("refine", "adam", r"\[sampling\] refine: 'adam' is not one of"),
    ("refine_objective", "pixels", r"\[sampling\] refine_objective: 'pixels' is not one"),
    ("refine_steps", 0, r"\[sampling\] refine_steps: 0 is below the minimum 1"),
])
def test_config_keys_validated(key, value, match):
    from shfit.app.config import ConfigError, config_from_dict

    sc = config_from_dict({}).sampling
    assert (sc.refine, sc.refine_objective, sc.refine_steps) == ("none", "probes", 20)
    ok = config_from_dict({"sampling": {"refine": "lm", "refine_objective": "image"}})
    assert ok.sampling.refine_objective == "image"
    with pytest.raises(ConfigError, match=match):
        config_from_dict({"sampling": {key: value}})
