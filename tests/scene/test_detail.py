"""Detail that grows with the resolution: `noise_cloud` and `upsample_detail` (the scale
series' clouds, experiments/bench_scale.py)."""

from __future__ import annotations

import helpers as H
import numpy as np
import pytest

from shfit.io.volumes import load_volume
from shfit.scene.scenes import (
    SCENE_KINDS,
    block_mean,
    make_scene,
    noise_cloud,
    noise_octaves,
    upsample_detail,
)

#: `upsample_detail` rescales each block to its original voxel's mean: the block mean
#: equals it to float32 round-off, a few ulps of the largest density (measured: 3.6e-7
#: on the Disney cloud at x4, density <= 1; 2.4e-7 at x2).
ROUNDOFF_ULPS = 8


def _fine_band(d) -> float:
    """The energy of the finest band (wavelengths the half-resolution grid lacks: the
    residual of the 2^3 block mean) over the density's energy."""
    c = block_mean(d, 2)
    up = np.repeat(np.repeat(np.repeat(c, 2, 0), 2, 1), 2, 2)
    return float(np.mean((d - up) ** 2) / np.mean(np.asarray(d, np.float64) ** 2))


def test_noise_cloud_is_a_scene_kind_and_deterministic():
    assert SCENE_KINDS["noise_cloud"] is noise_cloud
    a = make_scene("noise_cloud", (20, 16, 24), seed=3).volume.density
    b = noise_cloud((20, 16, 24), seed=3).volume.density
    assert a.dtype == np.float32
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    c = noise_cloud((20, 16, 24), seed=4).volume.density
    assert np.abs(np.asarray(a) - np.asarray(c)).max() > 0.1


def test_octaves_grow_with_log2_resolution():
    # octave o has 4 * 2^o cells on the long axis, the finest spaced >= 2 voxels
    assert [noise_octaves(n) for n in (16, 32, 64, 128, 256, 512)] == [2, 3, 4, 5, 6, 7]
    assert noise_octaves(96) == noise_octaves(64) == 4
    assert noise_cloud(64).params["octaves"] == 4


def test_same_cloud_at_two_resolutions_the_finer_with_more_detail():
    fine, coarse = (np.asarray(noise_cloud(n, seed=2).volume.density) for n in (64, 32))
    # the coarse octaves are the same functions of position at every resolution: the
    # 64^3 cloud's 2^3 block mean is the 32^3 cloud (up to the octave it adds and the
    # sampling; measured correlation 0.993)
    assert np.corrcoef(block_mean(fine, 2).ravel(), coarse.ravel())[0, 1] > 0.98
    # the finest band: the octave the 64^3 cloud adds over the 32^3 one's octaves raises
    # its energy (measured 1.24x; the rest of the band is the cloud's surface)
    capped = np.asarray(noise_cloud(64, seed=2, octaves=noise_octaves(32)).volume.density)
    assert _fine_band(fine) > 1.15 * _fine_band(capped)


def test_noise_cloud_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="gain"):
        noise_cloud(16, gain=1.0)
    with pytest.raises(ValueError, match="octaves"):
        noise_cloud(16, octaves=-1)


def _check_upsampled(vol, f):
    up = upsample_detail(vol, f, seed=1)
    d, d0 = np.asarray(up.density), np.asarray(vol.density)
    assert d.dtype == np.float32 and d.shape == tuple(n * f for n in d0.shape)
    assert d.min() >= 0
    tol = ROUNDOFF_ULPS * np.finfo(np.float32).eps * float(d0.max())
    np.testing.assert_allclose(block_mean(d, f), d0, rtol=0, atol=tol)
    np.testing.assert_array_equal(np.asarray(up.bbox_min), np.asarray(vol.bbox_min))
    return up


@pytest.mark.parametrize("f", [2, 4])
def test_upsample_detail_keeps_the_block_means_and_adds_detail(f):
    vol = noise_cloud(16, seed=5).volume
    up = _check_upsampled(vol, f)
    d = np.asarray(up.density)
    np.testing.assert_array_equal(d, np.asarray(upsample_detail(vol, f, seed=1).density))
    # zero stays zero: an empty original voxel's block is empty
    empty = np.repeat(np.repeat(np.repeat(np.asarray(vol.density) == 0, f, 0), f, 1), f, 2)
    assert np.all(d[empty] == 0)
    # detail at the new voxels: more energy in the finest band than the plain trilinear
    # upsample (amplitude 0; measured 2.5x at x2, 1.6x at x4)
    plain = np.asarray(upsample_detail(vol, f, amplitude=0.0).density)
    assert _fine_band(d) > 1.3 * _fine_band(plain)


def test_upsample_detail_disney_cloud():
    vol = load_volume(H.shared_file("wdas_cloud_sixteenth.vdb"))
    _check_upsampled(vol, 2)


def test_upsample_detail_bad_input_names_the_argument():
    vol = noise_cloud(8).volume
    with pytest.raises(ValueError, match="factor"):
        upsample_detail(vol, 0)
    with pytest.raises(ValueError, match="factor"):
        upsample_detail(vol, 1.5)
    with pytest.raises(ValueError, match="amplitude"):
        upsample_detail(vol, 2, amplitude=1.0)
    with pytest.raises(ValueError, match="factor"):
        block_mean(np.zeros((4, 4, 6)), 4)
