"""Camera and single-scatter renderer.

Invariants:

- camera conventions (DESIGN.md): row 0 is the top, camera right is ``forward x up``;
- an empty volume renders exactly the background;
- albedo 0 leaves ``exp(-tau) L_env(d)``, with ``tau`` in closed form for the Gaussian
  blob; the trilinear density differs from the analytic one by ``O(h^2)``;
- the march converges at second order in the step;
- empty-space skipping changes nothing (the occupancy is conservative and the kept
  samples are those of a march over the whole box), chunk sizes change nothing;
- a constant environment is band-limited (one coefficient), so `exact_sh` and the
  reference agree to quadrature accuracy;
- relighting (``P @ l``) agrees with a fresh render that shades every sample to
  round-off;
- gradients in the lighting and the density agree with central finite differences
  (float64).
"""

from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shfit import lighting as L
from shfit import scenes
from shfit.fields import DenseGrid
from shfit.render import (
    Camera,
    bare_march,
    build_occupancy,
    full_occupancy,
    relight,
    render_exact_sh,
    render_image,
    render_reference,
    render_reference_images,
    transfer_images,
)
from shfit.volume import Volume, ray_box

#: Trilinear vs analytic Gaussian density: O(h^2); measured max |T - exp(-tau)| = 1.4e-3
#: at 48^3 (voxel 2/48, blob width 0.25, peak optical depth 2.5), 5.9e-3 at 24^3.
TOL_BLOB_T_48 = 3e-3
#: Fused (jitted) vs eager evaluation of the same lookup: XLA's fused arccos/atan2
#: approximations differ by a few float32 ulps of the angle; measured 2.9e-6 relative.
TOL_ULP_F32 = 1e-5
#: float32 round-off of sums of O(100) weights per pixel.
TOL_ROUND_F32 = 2e-5
#: The fused path with another chunk size: XLA:CPU vectorises each loop shape its own
#: way (FMA contraction in remainder lanes); measured 1.8e-7 relative.
TOL_CHUNK_F32 = 2e-6
#: Fused vs two-pass: the global polynomial restricted to each ray and interpolated at
#: D + 1 Chebyshev nodes amplifies round-off by the polynomial's largest value on the
#: ray's interval over its value at the sample (the interval reaches past the fit box);
#: measured 1.9e-6 of the largest transfer value at degree 4.
TOL_LINE_F32 = 2e-5
#: float64 central differences with eps 1e-6: truncation O(eps^2), round-off O(1e-16/eps).
TOL_FD_F64 = 1e-6
#: exact_sh vs reference under a constant sky, both with the same quadrature directions:
#: they differ by round-off and by the O(1/H^2) leak of the constant map's projection
#: into m=0 bands (test_lighting: < 1.5e-3 at H=128; here H=64, 2 bands).
TOL_CONST_SAME_RULE = 2e-3
#: ... with different rules (128 vs 512 Fibonacci directions): the 128-point rule's
#: quadrature error of sharp-edged visibility, measured 1e-3 to 4e-3 relative RMS.
TOL_CONST_OTHER_RULE = 1.5e-2


def _blob_params(sc):
    return {k: sc.params[k] for k in ("width", "peak", "centre", "sigma_scale")}


def _analytic_T(sc, cam):
    o, d = (np.asarray(a, np.float64).reshape(-1, 3) for a in cam.rays(jnp.float32))
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    v = sc.volume
    tn, tf = ray_box(jnp.asarray(o), jnp.asarray(d), v.bbox_min, v.bbox_max)
    tn = np.asarray(tn, np.float64)
    tf = np.maximum(np.asarray(tf, np.float64), tn)
    tau = scenes.gaussian_optical_depth(o + tn[:, None] * d, d, tf - tn, **_blob_params(sc))
    return np.exp(-tau).reshape(cam.height, cam.width)


def _zero_field(volume, bands=1):
    return DenseGrid(jnp.zeros((2, 2, 2, bands * bands), volume.density.dtype),
                     volume.bbox_min, volume.bbox_max)


def _sky(height=64):
    return L.sky((0.2, 0.4, 1.0), (0.9, 0.9, 1.0), (0.3, 0.25, 0.2), sun_dir=(1, -1, 1.5),
                 sun_size_deg=6.0, sun_strength=8.0, height=height, width=2 * height)


def _random_grid(volume, res=6, bands=2, seed=0, dtype=jnp.float32):
    rng = np.random.default_rng(seed)
    vals = rng.uniform(0, 1, (res, res, res, bands * bands))
    vals[..., 0] += 1.0
    return DenseGrid(jnp.asarray(vals, dtype), volume.bbox_min, volume.bbox_max)


# --------------------------------------------------------------------------------------


def test_camera_rays_conventions():
    cam = Camera((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), fov=60.0, width=5, height=3)
    f, r, u = cam.basis()
    np.testing.assert_allclose(f, [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(r, [1, 0, 0], atol=1e-15)  # looking along +y, +x is right
    np.testing.assert_allclose(u, [0, 0, 1], atol=1e-15)
    o, d = (np.asarray(a) for a in cam.rays())
    assert o.shape == d.shape == (3, 5, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1, rtol=1e-6)
    np.testing.assert_allclose(d[1, 2], [0, 1, 0], atol=1e-7)  # centre pixel looks ahead
    assert d[0, 2, 2] > 0 and d[-1, 2, 2] < 0  # row 0 at the top
    assert d[1, 0, 0] < 0 < d[1, -1, 0]  # column 0 at the left
    # horizontal field of view: pixel centres at ±(1 - 1/W) of tan(fov/2)
    tx = math.tan(math.radians(30.0)) * (1 - 1 / 5)
    assert d[1, -1, 0] / d[1, -1, 1] == pytest.approx(tx, rel=1e-6)


def test_blob_to_the_right_and_above_appears_right_and_top():
    cam = Camera((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), fov=40.0, width=32, height=32)
    right = scenes.gaussian_blob(24, width=0.12, centre=(0.5, 0.0, 0.0)).volume
    up = scenes.gaussian_blob(24, width=0.12, centre=(0.0, 0.0, 0.5)).volume
    opacity_r = 1 - np.asarray(bare_march(right, cam))
    opacity_u = 1 - np.asarray(bare_march(up, cam))
    assert opacity_r.max() > 0.3  # the blob is seen at all
    assert opacity_r[:, 16:].sum() > 50 * opacity_r[:, :16].sum()
    assert opacity_u[:16].sum() > 50 * opacity_u[16:].sum()
    # and a camera looking the other way (along -y) sees +x on its left
    back = Camera((0.0, 3.0, 0.0), (0.0, 0.0, 0.0), fov=40.0, width=32, height=32)
    opacity_b = 1 - np.asarray(bare_march(right, back))
    assert opacity_b[:, :16].sum() > 50 * opacity_b[:, 16:].sum()


def test_empty_volume_renders_exactly_the_background():
    vol = scenes.empty_scene(16).volume
    env = _sky(32)
    cam = Camera((0.3, -2.5, 0.4), (0.0, 0.0, 0.0), fov=50.0, width=16, height=12)
    img = render_image(vol, _random_grid(vol), env, cam)
    _, d = cam.rays()
    bg = np.asarray(env.radiance(d))
    # exact up to XLA's fused-vs-eager transcendentals
    np.testing.assert_allclose(np.asarray(img), bg, rtol=TOL_ULP_F32, atol=0)
    np.testing.assert_array_equal(np.asarray(bare_march(vol, cam)), 1.0)
    ti = transfer_images(vol, _random_grid(vol), cam)
    assert ti.samples == 0 and np.all(np.asarray(ti.transfer) == 0)
    ref = render_reference(vol, env, cam, directions=16)
    np.testing.assert_allclose(np.asarray(ref), bg, rtol=TOL_ULP_F32, atol=0)


def test_albedo_zero_gives_closed_form_attenuation():
    sc = scenes.gaussian_blob(48, width=0.25, sigma_scale=4.0, albedo=0.0)
    cam = Camera((0.1, -3.0, 0.15), (0.0, 0.0, 0.0), fov=30.0, width=20, height=20)
    T = _analytic_T(sc, cam)
    assert T.min() < 0.15  # optically thick in the middle: the test has teeth
    img = np.asarray(render_image(sc.volume, _random_grid(sc.volume), L.constant(2.0), cam))
    np.testing.assert_allclose(img, 2.0 * np.repeat(T[..., None], 3, -1), atol=2 * TOL_BLOB_T_48)
    np.testing.assert_allclose(np.asarray(bare_march(sc.volume, cam)), T, atol=TOL_BLOB_T_48)
    # O(h^2) in the voxel size: halving the voxel cuts the error about 4x
    coarse = scenes.gaussian_blob(24, width=0.25, sigma_scale=4.0).volume
    e24 = np.abs(np.asarray(bare_march(coarse, cam)) - T).max()
    e48 = np.abs(np.asarray(bare_march(sc.volume, cam)) - T).max()
    assert 3.0 < e24 / e48 < 5.0


def test_step_convergence_second_order():
    vol = scenes.sphere_cloud(24, sigma_scale=6.0).volume
    field = _random_grid(vol)
    env = _sky(32)
    cam = Camera((0.2, -3.0, 0.3), (0.0, 0.0, 0.0), fov=45.0, width=16, height=16)
    h0 = 2.0 / 24  # one voxel
    imgs = [np.asarray(render_image(vol, field, env, cam, step=h0 / 2**i), np.float64)
            for i in range(4)]
    errs = [np.sqrt(np.mean((a - imgs[-1]) ** 2)) for a in imgs[:2]]
    assert errs[0] > 0
    assert errs[0] / errs[1] > 2.5  # ~4 for a second-order rule (3 against a finite ref)


@pytest.mark.parametrize("fused", [True, False], ids=["fused", "two_pass"])
def test_empty_space_skipping_and_chunks_change_nothing(fused):
    vol = scenes.sphere_cloud(32, sigma_scale=10.0).volume
    occ = build_occupancy(vol, brick=2)
    assert occ.occupied_fraction < 0.7  # the skipping has something to skip
    field = _random_grid(vol)
    env = _sky(32)
    cam = Camera((0.4, -3.0, 0.5), (0.0, 0.0, -0.1), fov=45.0, width=16, height=16)
    kw = dict(fused=fused)
    a = np.asarray(render_image(vol, field, env, cam, occupancy=occ, **kw))
    b = np.asarray(render_image(vol, field, env, cam, occupancy=full_occupancy(vol), **kw))
    c = np.asarray(render_image(vol, field, env, cam, occupancy=occ, chunk=37, field_chunk=101,
                                **kw))
    d = np.asarray(render_image(vol, field, env, cam, **kw))  # default 8^3 bricks
    scale = np.abs(b).max()
    np.testing.assert_allclose(a, b, atol=TOL_ROUND_F32 * scale)
    np.testing.assert_allclose(d, b, atol=TOL_ROUND_F32 * scale)
    if fused:  # each chunk shape is vectorised its own way: equal to a few ulps
        np.testing.assert_allclose(a, c, rtol=TOL_CHUNK_F32, atol=TOL_CHUNK_F32 * scale)
    else:  # packed samples: the same arithmetic whatever the chunks
        np.testing.assert_array_equal(a, c)
    ta = transfer_images(vol, field, cam, occupancy=occ, **kw)
    tb = transfer_images(vol, field, cam, occupancy=full_occupancy(vol), **kw)
    assert 0 < ta.samples == tb.samples  # zero-density samples are never shaded


def _field(name, vol, bands=2):
    """A dense grid, the paper's global polynomial or a local partition of unity, fitted
    to a smooth made-up transfer (these tests compare render paths, not fit quality)."""
    from shfit.fit import fit_local, fit_polynomial

    if name == "dense":
        return _random_grid(vol, bands=bands)
    rng = np.random.default_rng(3)
    lo, hi = np.asarray(vol.bbox_min), np.asarray(vol.bbox_max)
    pts = rng.uniform(lo + 0.1, hi - 0.1, (600, 3))
    K = bands * bands
    phase = rng.uniform(0, 2 * np.pi, K)
    vals = 1.0 + 0.5 * np.sin(2.0 * pts @ rng.normal(size=(3, K)) + phase)
    vals[:, 1:] *= 0.3
    pts, vals = jnp.asarray(pts, jnp.float32), jnp.asarray(vals, jnp.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ill-conditioned cells are regularised: fine here
        if name == "global":
            return fit_polynomial(pts, vals, 4)
        return fit_local(pts, vals, cells=3, degree=1)


@pytest.mark.parametrize("name", ["dense", "global", "local"])
def test_fused_matches_two_pass(name):
    """One pass (field evaluated inside the march, light applied per step) against two
    (packed samples, ``(Σ w t) @ l``): images, transfer images, T_far and sample counts."""
    vol = scenes.sphere_cloud(16, sigma_scale=8.0, albedo=(0.9, 0.8, 0.7)).volume
    field = _field(name, vol)
    env = _sky(32)
    cam = Camera((0.2, -3.0, 0.3), (0.0, 0.0, 0.0), fov=45.0, width=16, height=12)
    one = np.asarray(render_image(vol, field, env, cam, fused=True))
    two = np.asarray(render_image(vol, field, env, cam, fused=False))
    scale = np.abs(two).max()
    assert np.abs(two - np.asarray(render_image(vol, field, env, cam, background=None))
                  ).max() > 0.05 * scale  # the volume is seen: the comparison has teeth
    np.testing.assert_allclose(one, two, atol=TOL_LINE_F32 * scale)
    t1 = transfer_images(vol, field, cam, fused=True)
    t2 = transfer_images(vol, field, cam, fused=False)
    np.testing.assert_allclose(np.asarray(t1.transfer), np.asarray(t2.transfer),
                               atol=TOL_LINE_F32 * float(jnp.abs(t2.transfer).max()))
    np.testing.assert_allclose(np.asarray(t1.t_far), np.asarray(t2.t_far), atol=TOL_ROUND_F32)
    assert t1.samples == t2.samples > 0
    # and the relit fused transfer images give the fused render
    np.testing.assert_allclose(np.asarray(relight(t1, L.project_sh(env, 2), background=env)),
                               one, atol=TOL_ROUND_F32 * scale)


def test_fused_lookup_and_polynomial_match_the_fields():
    """The fused path's own kernels: the flat-gather trilinear lookup against
    `shfit.volume.trilinear` (inside, on the faces, outside), and the nested polynomial
    evaluation against `poly_basis @ coeffs` (both bases; degrees 0, 1 and 6; points
    outside the fit box, where the polynomial grows)."""
    from shfit.fit import num_terms, poly_basis
    from shfit.render import _lookup, _poly_eval
    from shfit.volume import trilinear

    rng = np.random.default_rng(0)
    lo, hi = jnp.asarray([-1.0, -0.5, -1.0]), jnp.asarray([1.0, 0.5, 0.25])
    pts = jnp.asarray(rng.uniform(-1.2, 1.2, (500, 3)), jnp.float32)
    pts = pts.at[:3].set(jnp.stack([lo, hi, jnp.asarray([1.0, 0.0, 0.0])]))
    for shape in [(5, 4, 3), (5, 1, 3, 2)]:
        grid = jnp.asarray(rng.normal(size=shape), jnp.float32)
        np.testing.assert_array_equal(np.asarray(jax.jit(_lookup)(grid, lo, hi, pts)),
                                      np.asarray(jax.jit(trilinear)(grid, lo, hi, pts)))
    u = jnp.asarray(rng.uniform(-1.3, 1.3, (300, 3)), jnp.float32)
    for degree, basis in [(0, "legendre"), (1, "monomial"), (6, "legendre")]:
        c = jnp.asarray(rng.normal(size=(num_terms(degree), 3)), jnp.float32)
        a = np.asarray(jax.jit(lambda u, c, d=degree, b=basis: poly_basis(u, d, b) @ c)(u, c))
        b = np.asarray(jax.jit(lambda u, c, d=degree, b=basis: _poly_eval(u.T, c, d, b).T)(u, c))
        np.testing.assert_allclose(b, a, atol=TOL_ROUND_F32 * np.abs(a).max())


def test_path_choice():
    """Automatic choice: fused for a traceable field, two passes for one that is not (an
    eval that needs concrete values); forcing the fused path on the latter is an error."""
    vol = scenes.sphere_cloud(16, sigma_scale=8.0).volume
    grid = _random_grid(vol)

    class Eager(type(grid)):  # a DenseGrid whose eval leaves jax for numpy
        def eval(self, points):
            return jnp.asarray(np.asarray(super().eval(points)))

    eager = Eager(grid.values, grid.bbox_min, grid.bbox_max)
    cam = Camera((0.2, -3.0, 0.3), (0.0, 0.0, 0.0), fov=45.0, width=16, height=12)
    l = L.project_sh(L.constant(1.0), 2)
    auto = np.asarray(render_image(vol, eager, l, cam))  # runs: two passes
    ref = np.asarray(render_image(vol, grid, l, cam, fused=False))
    np.testing.assert_allclose(auto, ref, rtol=TOL_ULP_F32)
    with pytest.raises(ValueError, match="fused=True"):
        render_image(vol, eager, l, cam, fused=True)
    with pytest.raises(ValueError, match="fused="):
        render_image(vol, grid, l, cam, fused="yes")


def test_early_termination_bounds_the_error():
    vol = scenes.homogeneous_ball(16, radius=0.7, sigma_scale=40.0).volume
    cam = Camera((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), fov=30.0, width=8, height=8)
    T = np.asarray(bare_march(vol, cam))
    # exp(-40 * 1.4) would be 5e-25: the march stops at T < 1e-4 instead
    assert T[4, 4] <= 1e-4 and T[4, 4] > 1e-6


def test_constant_sky_exact_sh_matches_reference():
    vol = scenes.sphere_cloud(16, sigma_scale=6.0, albedo=0.8).volume
    env = L.constant((0.5, 1.0, 1.5), height=64, width=128)
    cam = Camera((0.2, -3.0, 0.3), (0.0, 0.0, 0.0), fov=45.0, width=16, height=12)
    ex = np.asarray(render_exact_sh(vol, env, cam, 2, directions=128, background=None))
    ref = np.asarray(render_reference(vol, env, cam, directions=128, background=None,
                                      light="point"))
    assert ref.max() > 0.1
    rel = np.sqrt(np.mean((ex - ref) ** 2) / np.mean(ref**2))
    assert rel < TOL_CONST_SAME_RULE
    ref512 = np.asarray(render_reference(vol, env, cam, directions=512, background=None))
    rel = np.sqrt(np.mean((ex - ref512) ** 2) / np.mean(ref512**2))
    assert rel < TOL_CONST_OTHER_RULE


def test_relight_matches_fresh_render():
    vol = scenes.sphere_cloud(16, sigma_scale=6.0, albedo=(0.9, 0.8, 0.7)).volume
    field = _random_grid(vol, bands=3)
    cam = Camera((0.2, -3.0, 0.3), (0.0, 0.0, 0.0), fov=45.0, width=16, height=12)
    ti = transfer_images(vol, field, cam)
    assert ti.transfer.shape == (12, 16, 9) and ti.t_far.shape == (12, 16)
    for env in (_sky(32), L.constant((1.0, 0.5, 0.25))):
        l = L.project_sh(env, 3)
        relit = np.asarray(relight(ti, l, background=env))
        fresh = np.asarray(render_image(vol, field, env, cam, differentiable=True))
        np.testing.assert_allclose(relit, fresh, atol=TOL_ROUND_F32 * np.abs(fresh).max())
    # the reference is relightable too (its channels are RGB radiance)
    rt = render_reference_images(vol, _sky(32), cam, directions=32)
    assert rt.transfer.shape == (12, 16, 3)


def test_gradients_match_finite_differences(x64):
    sc = scenes.gaussian_blob(8, width=0.3, sigma_scale=3.0, albedo=0.7)
    dens0 = jnp.asarray(sc.volume.density, jnp.float64)
    vol0 = Volume(dens0, sc.volume.bbox_min, sc.volume.bbox_max, 3.0, 0.7)
    occ = build_occupancy(vol0)
    field = _random_grid(vol0, res=4, bands=2, dtype=jnp.float64)
    env = L.Environment(jnp.asarray(_sky(16).map, jnp.float64))
    l0 = L.project_sh(env, 2)
    cam = Camera((0.3, -2.5, 0.2), (0.0, 0.0, 0.0), fov=40.0, width=5, height=4)
    wts = jnp.asarray(np.random.default_rng(0).uniform(size=(4, 5, 3)))

    def loss(dens, l, differentiable=True):
        vol = Volume(dens, vol0.bbox_min, vol0.bbox_max, 3.0, 0.7)
        img = render_image(vol, field, l, cam, background=env, occupancy=occ,
                           differentiable=differentiable)
        return jnp.sum(wts * img**2)

    gd, gl = jax.grad(loss, argnums=(0, 1))(dens0, l0)
    assert gd.dtype == jnp.float64 and float(jnp.abs(gd).max()) > 0
    rng = np.random.default_rng(1)
    eps = 1e-6
    # central differences through the fused (non-differentiable) path: an independent
    # implementation of the same image, tied to the scan path by the check below
    vd = jnp.asarray(rng.normal(size=dens0.shape))
    vl = jnp.asarray(rng.normal(size=l0.shape))
    fd = (loss(dens0 + eps * vd, l0 + eps * vl, False)
          - loss(dens0 - eps * vd, l0 - eps * vl, False)) / (2 * eps)
    an = jnp.sum(gd * vd) + jnp.sum(gl * vl)
    assert float(an) == pytest.approx(float(fd), rel=TOL_FD_F64, abs=1e-9)
    # the fused renderer agrees with the differentiable one
    img_p = render_image(vol0, field, l0, cam, background=env, occupancy=occ)
    img_d = render_image(vol0, field, l0, cam, background=env, occupancy=occ,
                         differentiable=True)
    np.testing.assert_allclose(np.asarray(img_p), np.asarray(img_d), rtol=1e-12, atol=1e-12)


def test_bad_arguments():
    vol = scenes.gaussian_blob(8).volume
    field = _random_grid(vol)
    cam = Camera((0.0, -3.0, 0.0))
    with pytest.raises(ValueError, match="step"):
        render_image(vol, field, L.constant(1.0), cam, step=-1.0)
    with pytest.raises(ValueError, match="chunk"):
        render_image(vol, field, L.constant(1.0), cam, chunk=0)
    with pytest.raises(ValueError, match=r"\(4, 3\) SH"):
        render_image(vol, field, jnp.ones((9, 3)), cam)
    with pytest.raises(ValueError, match="parallel"):
        Camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="fov"):
        Camera((0.0, -3.0, 0.0), fov=180.0)
    with pytest.raises(ValueError, match="TransferField"):
        render_image(vol, object(), L.constant(1.0), cam)
    with pytest.raises(ValueError, match="background"):
        render_image(vol, field, L.constant(1.0), cam, background="sky")
