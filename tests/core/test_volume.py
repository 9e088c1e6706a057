"""`Volume` construction checks, trilinear sampling and ray-box intersection.

Invariants: density is trilinear between voxel centres (so a linear field is
reproduced exactly inside the hull of the centres), zero outside the box; the slab
test returns the exact entry/exit parameters of an axis-aligned box.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shfit.core.volume import (
    DEFAULT_STEP_VOXELS,
    Volume,
    default_step,
    ray_box,
    sample_density,
    trilinear,
)

#: float32 round-off on values of order 1 after ~10 flops.
F32_TOL = 1e-5


def _linear_volume(shape=(5, 6, 7), lo=(-1.0, -0.5, 0.0), hi=(1.0, 1.0, 2.0)):
    lo, hi = np.asarray(lo), np.asarray(hi)
    vs = (hi - lo) / np.asarray(shape)
    axes = [lo[a] + (np.arange(shape[a]) + 0.5) * vs[a] for a in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    coef = np.array([0.3, -0.2, 0.5])
    f = 2.0 + coef[0] * X + coef[1] * Y + coef[2] * Z  # positive on the box
    return Volume(f.astype(np.float32), lo, hi), coef, lo, hi, vs


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(density=np.ones((4, 4))), "shape"),
        (dict(density=np.full((2, 2, 2), np.nan)), "NaN"),
        (dict(density=-np.ones((2, 2, 2))), "negative"),
        (dict(density=np.ones((2, 2, 2)), bbox_min=(0, 0, 0), bbox_max=(1, -1, 1)), "bbox"),
        (dict(density=np.ones((2, 2, 2)), bbox_min=(0, 0)), "bbox_min"),
        (dict(density=np.ones((2, 2, 2)), albedo=1.5), "albedo"),
        (dict(density=np.ones((2, 2, 2)), albedo=(0.5, 0.5)), "albedo"),
        (dict(density=np.ones((2, 2, 2)), sigma_scale=-1.0), "sigma_scale"),
    ],
)
def test_construction_rejects_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Volume(**kwargs)


def test_construction_properties():
    v = Volume(np.ones((4, 5, 6), np.float32), (0, 0, 0), (4, 10, 3), albedo=(0.1, 0.2, 0.3))
    assert v.shape == (4, 5, 6)
    np.testing.assert_allclose(v.voxel_size, [1.0, 2.0, 0.5])
    np.testing.assert_allclose(v.albedo_rgb, [0.1, 0.2, 0.3], rtol=1e-6)
    assert v.density.dtype == jnp.float32
    assert Volume(np.ones((2, 2, 2), int)).density.dtype == jnp.float32


def test_trilinear_exact_on_linear_field():
    vol, coef, lo, hi, vs = _linear_volume()
    rng = np.random.default_rng(0)
    # Inside the hull of the voxel centres trilinear reproduces a linear field.
    p = rng.uniform(lo + 0.5 * vs, hi - 0.5 * vs, size=(500, 3))
    want = 2.0 + p @ coef
    got = np.asarray(sample_density(vol, jnp.asarray(p, jnp.float32)))
    np.testing.assert_allclose(got, want, rtol=F32_TOL, atol=F32_TOL)
    # At the voxel centres it returns the stored values.
    idx = (1, 2, 3)
    c = lo + (np.asarray(idx) + 0.5) * vs
    np.testing.assert_allclose(sample_density(vol, jnp.asarray(c[None], jnp.float32)),
                               [vol.density[idx]], rtol=F32_TOL)


def test_trilinear_clamped_between_centre_and_face_and_zero_outside():
    vol, _, lo, hi, vs = _linear_volume()
    centre_j = lo[1] + 2.5 * vs[1]
    centre_k = lo[2] + 3.5 * vs[2]
    # Between the face x = lo and the first centre: the edge value.
    p_in = np.array([[lo[0] + 0.2 * vs[0], centre_j, centre_k]], np.float32)
    np.testing.assert_allclose(sample_density(vol, p_in), [vol.density[0, 2, 3]], rtol=F32_TOL)
    # Outside the box: exactly zero (the clamped value would be about 2).
    p_out = np.array([[lo[0] - 0.01, centre_j, centre_k], [0.0, 0.0, hi[2] + 1.0]], np.float32)
    np.testing.assert_array_equal(np.asarray(sample_density(vol, p_out)), [0.0, 0.0])
    g = np.ones((3, 3, 3, 2), np.float32)
    assert np.all(np.asarray(trilinear(g, lo, hi, jnp.asarray(p_out))) == 0)


def test_ray_box_hits_and_misses():
    lo, hi = jnp.array([-1.0, -1.0, -1.0]), jnp.array([1.0, 2.0, 3.0])
    o = jnp.array([[-3.0, 0.0, 0.0],    # hits along +x: enters at 2, exits at 4
                   [0.0, 0.0, 0.0],     # inside: t_near clamped to 0, exits at z = 3
                   [-3.0, 5.0, 0.0],    # parallel to x above the box: misses
                   [0.0, 0.0, 5.0]])    # moving away: misses
    d = jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    tn, tf = ray_box(o, d, lo, hi)
    np.testing.assert_allclose(tn[:2], [2.0, 0.0])
    np.testing.assert_allclose(tf[:2], [4.0, 3.0])
    assert bool(tf[2] <= tn[2]) and bool(tf[3] <= tn[3])
    # A diagonal ray through the corner region: exit where the first slab ends.
    dd = jnp.array([[1.0, 1.0, 1.0]]) / jnp.sqrt(3.0)
    tn, tf = ray_box(jnp.zeros((1, 3)), dd, lo, hi)
    np.testing.assert_allclose(tf, [np.sqrt(3.0)], rtol=F32_TOL)


def test_trilinear_matches_an_independent_reference():
    """The flat-gather lookup against a float64 numpy trilinear (corner weights summed):
    inside, on the faces and corners, outside; scalar and channelled grids; any leading
    shape of points."""
    from helpers import np_trilinear

    rng = np.random.default_rng(0)
    lo, hi = np.asarray([-1.0, -0.5, -1.0]), np.asarray([1.0, 0.5, 0.25])
    pts = rng.uniform(-1.2, 1.2, (500, 3)).astype(np.float32)
    pts[:3] = [lo, hi, (1.0, 0.0, 0.0)]
    for shape in [(5, 4, 3), (5, 1, 3, 2), (1, 1, 1)]:
        grid = rng.normal(size=shape).astype(np.float32)
        want = np_trilinear(grid, lo, hi, pts)
        got = np.asarray(jax.jit(trilinear)(grid, lo, hi, pts))
        np.testing.assert_allclose(got, want, atol=F32_TOL * np.abs(grid).max())
        clamped = np.asarray(trilinear(grid, lo, hi, pts, outside_zero=False))
        np.testing.assert_allclose(clamped, np_trilinear(grid, lo, hi, pts, outside_zero=False),
                                   atol=F32_TOL * np.abs(grid).max())
        lead = np.asarray(trilinear(grid, lo, hi, pts.reshape(20, 25, 3)))
        assert lead.shape == (20, 25) + shape[3:]
        np.testing.assert_array_equal(lead.reshape(got.shape),
                                      np.asarray(trilinear(grid, lo, hi, pts)))


def test_default_step_is_half_the_smallest_voxel():
    v = Volume(np.ones((4, 5, 6), np.float32), (0, 0, 0), (4, 10, 3))
    assert default_step(v) == DEFAULT_STEP_VOXELS * 0.5 == 0.25
    assert default_step(v, 0.1) == 0.1
    for bad in (-1.0, 0.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="step"):
            default_step(v, bad)
    with pytest.raises(ValueError, match="step"):
        default_step(v, "big")
