"""Procedural scenes: determinism, shapes, and the closed forms the analytic tests use."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad

from shfit.scene.scenes import (
    PAPER_RESOLUTION,
    SCENE_KINDS,
    box_for_resolution,
    gaussian_blob,
    gaussian_optical_depth,
    homogeneous_ball,
    make_scene,
    sphere_cloud,
)


@pytest.mark.parametrize("kind", sorted(SCENE_KINDS))
def test_deterministic_and_valid(kind):
    a = make_scene(kind, (20, 16, 24), seed=3)
    b = make_scene(kind, (20, 16, 24), seed=3)
    da, db = np.asarray(a.volume.density), np.asarray(b.volume.density)
    assert da.shape == (20, 16, 24)
    np.testing.assert_array_equal(da, db)
    assert np.all(da >= 0) and np.all(np.isfinite(da))
    if kind != "empty":
        assert da.max() > 0


@pytest.mark.parametrize("kind", ["sphere_cloud", "cumulus"])
def test_seed_changes_cloud(kind):
    a = np.asarray(make_scene(kind, 24, seed=0).volume.density)
    b = np.asarray(make_scene(kind, 24, seed=1).volume.density)
    assert np.abs(a - b).max() > 0.1


def test_box_has_cubic_voxels():
    lo, hi = box_for_resolution((204, 173, 321))
    vs = (hi - lo) / np.array((204, 173, 321))
    np.testing.assert_allclose(vs, vs[0], rtol=1e-12)
    assert hi.max() == 1.0 and lo.min() == -1.0


def test_sphere_cloud_exposes_primitives():
    s = sphere_cloud(32, n_spheres=12, seed=5)
    assert s.centres.shape == (12, 3) and s.radii.shape == (12,)
    lo, hi = np.asarray(s.volume.bbox_min), np.asarray(s.volume.bbox_max)
    assert np.all(s.centres >= lo) and np.all(s.centres <= hi)
    assert np.all(s.radii > 0)
    # every primitive centre sits in dense material (the paper samples SH there)
    from shfit.core.volume import sample_density

    d = np.asarray(sample_density(s.volume, s.centres.astype(np.float32)))
    assert np.all(d > 0.5)


def test_paper_resolution_builds():
    s = make_scene("sphere_cloud", PAPER_RESOLUTION)
    assert s.volume.shape == PAPER_RESOLUTION
    assert 0.02 < s.volume.occupied_fraction() < 0.6


def test_gaussian_optical_depth_closed_form():
    p = dict(width=0.2, peak=1.5, centre=(0.1, -0.05, 0.0), sigma_scale=3.0)
    rng = np.random.default_rng(0)
    o = rng.uniform(-0.5, 0.5, (5, 3))
    d = rng.normal(size=(5, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tmax = np.array([0.3, 1.0, 2.0, np.inf, 5.0])
    got = gaussian_optical_depth(o, d, tmax, **p)
    c = np.asarray(p["centre"])
    for i in range(5):
        def f(t, i=i):
            return p["sigma_scale"] * p["peak"] * np.exp(
                -np.sum((o[i] + t * d[i] - c) ** 2) / (2 * p["width"] ** 2))

        ref = quad(f, 0, min(tmax[i], 10.0), epsabs=1e-13, limit=200)[0]
        assert got[i] == pytest.approx(ref, rel=1e-9, abs=1e-12)


def test_gaussian_blob_matches_formula():
    s = gaussian_blob(16, width=0.3, peak=2.0)
    d = np.asarray(s.volume.density)
    lo = np.asarray(s.volume.bbox_min)
    vs = np.asarray(s.volume.voxel_size)
    x = lo + (np.array([3, 7, 12]) + 0.5) * vs
    assert d[3, 7, 12] == pytest.approx(2.0 * np.exp(-np.sum(x**2) / (2 * 0.09)), rel=1e-6)


def test_homogeneous_ball_volume():
    s = homogeneous_ball(40, radius=0.6)
    d = np.asarray(s.volume.density)
    voxel = float(np.prod(np.asarray(s.volume.voxel_size)))
    # covered volume fraction by 4^3 supersampling: 1% of the exact 4/3 pi R^3
    assert d.sum() * voxel == pytest.approx(4 / 3 * np.pi * 0.6**3, rel=1e-2)


def test_bad_resolution():
    with pytest.raises(ValueError, match="resolution"):
        make_scene("sphere_cloud", (10, 10))
    with pytest.raises(ValueError, match="not one of"):
        make_scene("teapot", 10)
