"""The renderer's public API (shfit.render.image): paths, relighting, gradients, arguments.

Invariants:

- an empty volume renders exactly the background;
- the fused one-pass render and the packed two-pass one agree to round-off (images,
  transfer images, T_far and sample counts) for dense, global and local fields;
- relighting (``P @ l``) agrees with a fresh render that shades every sample to
  round-off;
- gradients in the lighting and the density agree with central finite differences
  (float64).

The camera, the march and the reference have their own files (test_camera, test_march,
test_reference).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import fitted_field, random_grid, sky

from shfit.core.volume import Volume
from shfit.render.image import (
    Camera,
    bare_march,
    relight,
    render_image,
    transfer_images,
)
from shfit.render.reference import render_reference
from shfit.scene import lighting as L
from shfit.scene import scenes as scenes
from shfit.transport.march import build_occupancy

#: Fused (jitted) vs eager evaluation of the same lookup: XLA's fused arccos/atan2
#: approximations differ by a few float32 ulps of the angle; measured 2.9e-6 relative.
TOL_ULP_F32 = 1e-5
#: float32 round-off of sums of O(100) weights per pixel.
TOL_ROUND_F32 = 2e-5
#: Fused vs two-pass: the global polynomial restricted to each ray and interpolated at
#: D + 1 Chebyshev nodes amplifies round-off by the polynomial's largest value on the
#: ray's interval over its value at the sample (the interval reaches past the fit box);
#: measured 1.9e-6 of the largest transfer value at degree 4.
TOL_LINE_F32 = 2e-5
#: float64 central differences with eps 1e-6: truncation O(eps^2), round-off O(1e-16/eps).
TOL_FD_F64 = 1e-6


def test_empty_volume_renders_exactly_the_background():
    vol = scenes.empty_scene(16).volume
    env = sky(32)
    cam = Camera((0.3, -2.5, 0.4), (0.0, 0.0, 0.0), fov=50.0, width=16, height=12)
    img = render_image(vol, random_grid(vol), env, cam)
    _, d = cam.rays()
    bg = np.asarray(env.radiance(d))
    # exact up to XLA's fused-vs-eager transcendentals
    np.testing.assert_allclose(np.asarray(img), bg, rtol=TOL_ULP_F32, atol=0)
    np.testing.assert_array_equal(np.asarray(bare_march(vol, cam)), 1.0)
    ti = transfer_images(vol, random_grid(vol), cam)
    assert ti.samples == 0 and np.all(np.asarray(ti.transfer) == 0)
    ref = render_reference(vol, env, cam, directions=16)
    np.testing.assert_allclose(np.asarray(ref), bg, rtol=TOL_ULP_F32, atol=0)


@pytest.mark.parametrize("name", ["dense", "global", "local"])
def test_fused_matches_two_pass(name):
    """One pass (field evaluated inside the march, light applied per step) against two
    (packed samples, ``(Σ w t) @ l``): images, transfer images, T_far and sample counts."""
    vol = scenes.sphere_cloud(16, sigma_scale=8.0, albedo=(0.9, 0.8, 0.7)).volume
    field = fitted_field(name, vol)
    env = sky(32)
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


def test_path_choice():
    """Automatic choice: fused for a traceable field, two passes for one that is not (an
    eval that needs concrete values); forcing the fused path on the latter is an error."""
    vol = scenes.sphere_cloud(16, sigma_scale=8.0).volume
    grid = random_grid(vol)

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


def test_relight_matches_fresh_render():
    vol = scenes.sphere_cloud(16, sigma_scale=6.0, albedo=(0.9, 0.8, 0.7)).volume
    field = random_grid(vol, bands=3)
    cam = Camera((0.2, -3.0, 0.3), (0.0, 0.0, 0.0), fov=45.0, width=16, height=12)
    ti = transfer_images(vol, field, cam)
    assert ti.transfer.shape == (12, 16, 9) and ti.t_far.shape == (12, 16)
    for env in (sky(32), L.constant((1.0, 0.5, 0.25))):
        l = L.project_sh(env, 3)
        relit = np.asarray(relight(ti, l, background=env))
        fresh = np.asarray(render_image(vol, field, env, cam, differentiable=True))
        np.testing.assert_allclose(relit, fresh, atol=TOL_ROUND_F32 * np.abs(fresh).max())


def test_gradients_match_finite_differences(x64):
    sc = scenes.gaussian_blob(8, width=0.3, sigma_scale=3.0, albedo=0.7)
    dens0 = jnp.asarray(sc.volume.density, jnp.float64)
    vol0 = Volume(dens0, sc.volume.bbox_min, sc.volume.bbox_max, 3.0, 0.7)
    occ = build_occupancy(vol0)
    field = random_grid(vol0, res=4, bands=2, dtype=jnp.float64)
    env = L.Environment(jnp.asarray(sky(16).map, jnp.float64))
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
    field = random_grid(vol)
    cam = Camera((0.0, -3.0, 0.0))
    with pytest.raises(ValueError, match="step"):
        render_image(vol, field, L.constant(1.0), cam, step=-1.0)
    with pytest.raises(ValueError, match="chunk"):
        render_image(vol, field, L.constant(1.0), cam, chunk=0)
    with pytest.raises(ValueError, match=r"\(4, 3\) SH"):
        render_image(vol, field, jnp.ones((9, 3)), cam)
    with pytest.raises(ValueError, match="TransferField"):
        render_image(vol, object(), L.constant(1.0), cam)
    with pytest.raises(ValueError, match="background"):
        render_image(vol, field, L.constant(1.0), cam, background="sky")
