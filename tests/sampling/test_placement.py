"""Sample placement (shfit.sampling.placement; every strategy through `place_samples`:
tests/sampling/test_sampling.py): the isosurface scheme puts its
surface points on the analytic level set of a Gaussian blob (a half-voxel slip in the
cell-centred convention would move the surface's centre), inside points at higher
density and outside points at lower density; the baselines follow their
distributions; bad input gets a ValueError naming the argument.
"""

from __future__ import annotations

import math

import helpers as H
import numpy as np
import pytest

import shfit
from shfit.core.volume import Volume, sample_density
from shfit.sampling import placement as P

#: Marching cubes interpolates linearly along grid edges while the Gaussian is not
#: linear between voxel centres: surface points sit within this many voxels of the
#: analytic level set (second-order error ~ h^2 |f''| / (8 |f'|) < 0.1 voxel here; 0.35
#: leaves room for the anti-aliasing of the coarse grid).
SURFACE_TOL_VOXELS = 0.35


@pytest.fixture(scope="module")
def cloud():
    return H.small_cloud()


# ------------------------------------------------------------ the paper's scheme


def test_isosurface_on_gaussian_level_set():
    """Level ``t`` of ``exp(-r^2 / (2 w^2))`` is the sphere ``r = w sqrt(2 ln(1/t))``."""
    w, t = 0.25, 0.3
    sc = shfit.make_scene("gaussian_blob", 32, width=w)
    v = sc.volume
    h = 2.0 / 32
    r_t = w * math.sqrt(2 * math.log(1 / t))
    p = np.asarray(P.isosurface_samples(v, 2000, threshold=t, coarse=None,
                                        inside_fraction=0.0, outside_fraction=0.0))
    r = np.linalg.norm(p, axis=-1)
    assert np.max(np.abs(r - r_t)) < SURFACE_TOL_VOXELS * h
    # area-uniform on a sphere: the mean is the centre (Monte Carlo, 2000 points:
    # std of the mean ~ r_t / sqrt(3 * 2000) ~ 0.005)
    assert np.all(np.abs(p.mean(0)) < 0.02)
    # inside points deeper than the surface, outside points ``offset`` voxels out
    q = np.asarray(P.isosurface_samples(v, 1000, threshold=t, coarse=None,
                                        inside_fraction=0.5, outside_fraction=0.5,
                                        offset=2.0, depth=3.0))
    r_in, r_out = np.linalg.norm(q[:500], axis=-1), np.linalg.norm(q[500:], axis=-1)
    assert np.all(r_in < r_t + SURFACE_TOL_VOXELS * h)
    assert np.all(r_in > r_t - 3.0 * h - SURFACE_TOL_VOXELS * h)
    assert np.mean(r_in) < r_t - 1.0 * h  # uniform depth in (0, 3] voxels: mean 1.5
    np.testing.assert_allclose(r_out, r_t + 2.0 * h, atol=SURFACE_TOL_VOXELS * h)


def test_isosurface_inside_denser_outside_thinner(cloud):
    v = cloud.volume
    p = P.isosurface_samples(v, 600, inside_fraction=0.5, outside_fraction=0.5, seed=2)
    d = np.asarray(sample_density(v, p))
    s = np.asarray(sample_density(v, P.isosurface_samples(v, 600, inside_fraction=0.0,
                                                          outside_fraction=0.0, seed=2)))
    assert d[:300].mean() > s.mean() > d[300:].mean()


def test_isosurface_split_counts(cloud):
    v = cloud.volume
    p = P.isosurface_samples(v, 10, inside_fraction=0.26, outside_fraction=0.74)
    assert p.shape == (10, 3)  # round(2.6) + round(7.4) = 10: no point lost or doubled
    with pytest.raises(ValueError, match="at most 1"):
        P.isosurface_samples(v, 10, inside_fraction=0.6, outside_fraction=0.6)
    with pytest.raises(ValueError, match="inside_fraction"):
        P.isosurface_samples(v, 10, inside_fraction=-0.1)


# ------------------------------------------------------------ primitives, baselines


def test_primitives_largest_and_extras(cloud):
    v, c, r = cloud.volume, np.asarray(cloud.centres), np.asarray(cloud.radii)
    k = 5
    p = np.asarray(P.primitive_samples(cloud, k))
    want = np.clip(c[np.argsort(-r, kind="stable")[:k]], np.asarray(v.bbox_min),
                   np.asarray(v.bbox_max))
    np.testing.assert_allclose(p, want, atol=1e-6)
    n = len(c)
    q = np.asarray(P.primitive_samples(cloud, n + 200, seed=1), np.float64)
    np.testing.assert_allclose(q[:n], np.clip(c, np.asarray(v.bbox_min),
                                              np.asarray(v.bbox_max)), atol=1e-6)
    # every extra lies in some ball (or was clipped onto the box)
    dist = np.linalg.norm(q[n:, None, :] - c[None], axis=-1) / r[None]
    assert np.all(dist.min(1) <= 1.0 + 1e-5)
    with pytest.raises(ValueError, match="radii"):
        P.primitive_samples(c, n + 1, volume=v)
    with pytest.raises(ValueError, match="no primitive"):
        P.primitive_samples(shfit.make_scene("empty", 8), 4)


def test_density_samples_follow_density():
    """Two slabs of density 1 and 3: a quarter / three quarters of the points."""
    d = np.zeros((8, 8, 8), np.float32)
    d[:2] = 1.0
    d[6:] = 3.0
    v = Volume(d)
    p = np.asarray(P.density_samples(v, 4000, seed=0))
    assert np.all(np.asarray(sample_density(v, p)) > 0)
    frac = np.mean(p[:, 0] > 0)
    # binomial std sqrt(0.75 * 0.25 / 4000) ~ 0.007; 5 sigma
    assert abs(frac - 0.75) < 0.035


def test_jittered_grid_one_per_cell():
    v = Volume(np.ones((4, 4, 4), np.float32))
    p = np.asarray(P.jittered_grid_samples(v, 27, seed=0))
    cells = np.floor((p + 1.0) / (2.0 / 3.0)).astype(int)
    assert len({tuple(c) for c in cells}) == 27


def test_uniform_mean():
    v = Volume(np.ones((4, 4, 4), np.float32), (0, 0, 0), (1, 2, 4))
    p = np.asarray(P.uniform_samples(v, 6000, seed=0))
    # std of the mean of U(0, L) over 6000: L / sqrt(12 * 6000) ~ 0.0037 L; 5 sigma
    np.testing.assert_allclose(p.mean(0), [0.5, 1.0, 2.0], atol=0.02 * 4)


# ----------------------------------------------------------------------- bad input


@pytest.mark.parametrize("fn", [P.isosurface_samples, P.density_samples])
def test_empty_volume_raises(fn):
    with pytest.raises(ValueError, match="empty"):
        fn(shfit.make_scene("empty", 8).volume, 10)


@pytest.mark.parametrize("threshold", [5.0, 0.0])
def test_threshold_without_isosurface_raises(threshold):
    blob = shfit.make_scene("gaussian_blob", 8).volume
    with pytest.raises(ValueError, match="no isosurface"):
        P.isosurface_samples(blob, 10, threshold=threshold)


@pytest.mark.parametrize("bad", [0, -3, 2.5, True])
def test_bad_count_raises(bad):
    blob = shfit.make_scene("gaussian_blob", 8).volume
    with pytest.raises(ValueError, match="count"):
        P.uniform_samples(blob, bad)
