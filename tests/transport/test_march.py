"""Camera-ray marching (shfit.transport.march): occupancy, ray set-up, the quadrature step.

Invariants:

- albedo 0 leaves ``exp(-tau) L_env(d)``, with ``tau`` in closed form for the Gaussian
  blob; the trilinear density differs from the analytic one by ``O(h^2)``;
- the march converges at second order in the step;
- empty-space skipping changes nothing (the occupancy is conservative and the kept
  samples are those of a march over the whole box), chunk sizes change nothing;
- early termination stops a ray once ``T < T_CUTOFF``;
- the step's weights and the final transmittance sum to one exactly (to round-off).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_grid, sky

from shfit.core.camera import Camera
from shfit.core.volume import default_step, ray_box
from shfit.render.image import bare_march, render_image, transfer_images
from shfit.scene import lighting as L
from shfit.scene import scenes as scenes
from shfit.transport.march import (
    T_CUTOFF,
    build_occupancy,
    full_occupancy,
    march_dense,
    setup_rays,
    step_weights,
)

#: Trilinear vs analytic Gaussian density: O(h^2); measured max |T - exp(-tau)| = 1.4e-3
#: at 48^3 (voxel 2/48, blob width 0.25, peak optical depth 2.5), 5.9e-3 at 24^3.
TOL_BLOB_T_48 = 3e-3
#: float32 round-off of sums of O(100) weights per pixel.
TOL_ROUND_F32 = 2e-5
#: The fused path with another chunk size: XLA:CPU vectorises each loop shape its own
#: way (FMA contraction in remainder lanes); measured 1.8e-7 relative.
TOL_CHUNK_F32 = 2e-6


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


def test_albedo_zero_gives_closed_form_attenuation():
    sc = scenes.gaussian_blob(48, width=0.25, sigma_scale=4.0, albedo=0.0)
    cam = Camera((0.1, -3.0, 0.15), (0.0, 0.0, 0.0), fov=30.0, width=20, height=20)
    T = _analytic_T(sc, cam)
    assert T.min() < 0.15  # optically thick in the middle: the test has teeth
    img = np.asarray(render_image(sc.volume, random_grid(sc.volume), L.constant(2.0), cam))
    np.testing.assert_allclose(img, 2.0 * np.repeat(T[..., None], 3, -1), atol=2 * TOL_BLOB_T_48)
    np.testing.assert_allclose(np.asarray(bare_march(sc.volume, cam)), T, atol=TOL_BLOB_T_48)
    # O(h^2) in the voxel size: halving the voxel cuts the error about 4x
    coarse = scenes.gaussian_blob(24, width=0.25, sigma_scale=4.0).volume
    e24 = np.abs(np.asarray(bare_march(coarse, cam)) - T).max()
    e48 = np.abs(np.asarray(bare_march(sc.volume, cam)) - T).max()
    assert 3.0 < e24 / e48 < 5.0


def test_step_convergence_second_order():
    vol = scenes.sphere_cloud(24, sigma_scale=6.0).volume
    field = random_grid(vol)
    env = sky(32)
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
    field = random_grid(vol)
    env = sky(32)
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


def test_early_termination_bounds_the_error():
    vol = scenes.homogeneous_ball(16, radius=0.7, sigma_scale=40.0).volume
    cam = Camera((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), fov=30.0, width=8, height=8)
    T = np.asarray(bare_march(vol, cam))
    # exp(-40 * 1.4) would be 5e-25: the march stops at T < 1e-4 instead
    assert T[4, 4] <= T_CUTOFF and T[4, 4] > 1e-6


def test_step_weights_and_transmittance_sum_to_one():
    """With albedo 1 and unit radiance the image is ``Σ w + T_far = 1`` exactly: every
    step's weight is the transmittance it removes (``exp(-tau) - exp(-tau - od)``)."""
    tau = jnp.asarray([0.0, 0.5, 3.0, 0.2], jnp.float32)
    w, nxt = step_weights(tau, jnp.asarray([2.0, 0.0, 1.0, 5.0]), jnp.asarray(0.1),
                          jnp.asarray([True, True, True, False]))
    np.testing.assert_allclose(np.asarray(w), np.exp(-np.asarray(tau)) - np.exp(-np.asarray(nxt)),
                               rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(nxt - tau), [0.2, 0.0, 0.1, 0.0], rtol=1e-6, atol=1e-7)
    # over whole rays (no early termination reached: a thin cloud)
    vol = scenes.sphere_cloud(16, sigma_scale=2.0).volume
    cam = Camera((0.2, -3.0, 0.3), (0.0, 0.0, 0.0), fov=45.0, width=16, height=12)
    h = default_step(vol)
    rays = setup_rays(vol, cam, h, None, 256)
    w, _, tau = march_dense(vol, rays.o, rays.d, rays.t_start, rays.t_end,
                            jnp.asarray(h, jnp.float32), rays.max_steps)
    total = np.asarray(jnp.sum(w, 0) + jnp.exp(-tau))[: rays.n_pix]
    assert float(jnp.max(tau)) > 0.5  # the cloud is seen
    np.testing.assert_allclose(total, 1.0, atol=TOL_ROUND_F32)
