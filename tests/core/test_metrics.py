"""Image and field error metrics.

Identities (an image against itself: zero error, infinite PSNR, a zero FLIP map), known
values (a uniform offset or scale gives a closed-form relative MSE, PSNR and field
error), monotonicity of FLIP in the size of an error, and clear errors on bad input.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from shfit.core import metrics as M

#: FLIP works in float32: its mean of a float32 map agrees with numpy's to round-off.
TOL_FLIP_MEAN = 1e-5


def _img(seed=0, shape=(32, 40, 3)):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.05, 2.0, shape)


def test_identities():
    a = _img()
    assert M.rel_mse(a, a) == 0.0
    assert M.psnr(a, a) == math.inf
    mean, emap = M.flip(a, a)
    assert mean == 0.0 and emap.shape == a.shape[:2] and np.all(emap == 0)
    t = np.random.default_rng(3).normal(size=(50, 16))
    assert M.field_rel_rms(t, t) == 0.0
    assert M.image_metrics(a, a) == {"rel_mse": 0.0, "psnr_db": math.inf, "flip": 0.0}


def test_known_values():
    b = _img(1)
    assert M.rel_mse(2 * b, b) == pytest.approx(1.0, rel=1e-12)
    assert M.rel_mse(0 * b, b) == pytest.approx(1.0, rel=1e-12)
    ref = np.zeros((4, 4, 3))
    ref[0, 0, 0] = 1.0  # peak 1
    assert M.psnr(ref + 0.1, ref) == pytest.approx(20.0, rel=1e-12)
    assert M.psnr(ref + 0.01, ref) == pytest.approx(40.0, rel=1e-12)
    t = np.random.default_rng(2).normal(size=(30, 9))
    assert M.field_rel_rms(1.1 * t, t) == pytest.approx(0.1, rel=1e-12)
    assert M.field_rel_rms(-t, t) == pytest.approx(2.0, rel=1e-12)


def test_flip_grows_with_the_error_and_returns_its_map():
    ref = _img(4)
    noise = np.random.default_rng(5).normal(size=ref.shape)
    means = []
    for s in (0.01, 0.05, 0.2):
        mean, emap = M.flip(np.clip(ref + s * noise, 0, None), ref)
        assert mean == pytest.approx(float(emap.astype(np.float64).mean()), abs=TOL_FLIP_MEAN)
        assert 0 < mean < 1
        means.append(mean)
    assert means[0] < means[1] < means[2]
    # float32 and float64 inputs give the same answer
    assert M.flip(ref.astype(np.float32), (1.1 * ref).astype(np.float32))[0] == pytest.approx(
        M.flip(ref, 1.1 * ref)[0], rel=1e-6)


def test_flip_clips_round_off_negatives_and_refuses_large_ones():
    ref = _img(6)
    test = ref.copy()
    test[0, 0, 0] = -1e-6
    assert np.isfinite(M.flip(test, ref)[0])
    test[0, 0, 0] = -1.0
    with pytest.raises(ValueError, match="negative"):
        M.flip(test, ref)


@pytest.mark.parametrize("fn", [M.rel_mse, M.psnr, M.flip])
def test_bad_images(fn):
    a = _img()
    with pytest.raises(ValueError, match="shapes differ"):
        fn(a, a[:-1])
    bad = a.copy()
    bad[1, 1, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fn(bad, a)


def test_bad_references():
    with pytest.raises(ValueError, match="all zero"):
        M.rel_mse(np.ones((2, 2, 3)), np.zeros((2, 2, 3)))
    with pytest.raises(ValueError, match="all zero"):
        M.field_rel_rms(np.ones((3, 4)), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="2-d"):
        M.field_rel_rms(np.ones(3), np.ones(3))


def test_image_error_clamps_for_flip_and_records_the_negative_part():
    ref = _img(7).astype(np.float32)
    img = ref.copy()
    img[:4, :, 0] = -0.5  # an overshoot far below FLIP's round-off tolerance
    err, emap = M.image_error(img, ref)
    assert set(err) == {"rel_mse", "psnr_db", "flip", "negative_fraction", "min_value"}
    # rel. MSE and PSNR see the raw image; FLIP sees it clamped at zero
    assert err["rel_mse"] == M.rel_mse(img, ref) and err["psnr_db"] == M.psnr(img, ref)
    clamped, cmap = M.flip(np.maximum(img, 0), ref)
    assert err["flip"] == clamped and np.array_equal(emap, cmap)
    assert err["negative_fraction"] == pytest.approx(4 * img.shape[1] / img.size, rel=1e-12)
    assert err["min_value"] == -0.5
    # image_metrics is its rel_mse/psnr_db/flip view
    assert M.image_metrics(img, ref) == {k: err[k] for k in ("rel_mse", "psnr_db", "flip")}
    assert M.image_metrics(img, ref, with_flip=False) == {"rel_mse": err["rel_mse"],
                                                          "psnr_db": err["psnr_db"]}
    ok, _ = M.image_error(ref, ref)
    assert ok["negative_fraction"] == 0.0 and ok["rel_mse"] == 0.0
