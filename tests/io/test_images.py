"""Tests for `shfit.io.images`: float32 OpenEXR round trips (any strides, RGBA and Y
files), EXR errors, the PNG tone map, and atomic writes."""

from __future__ import annotations

import numpy as np
import pytest

from shfit.io.images import read_exr, write_exr, write_png
from shfit.io.volumes import ShfitIOError


def test_exr_roundtrip_contiguous_and_not(tmp_path):
    rng = np.random.default_rng(0)
    img = (rng.random((7, 5, 3)) * 100).astype(np.float32)
    write_exr(tmp_path / "a.exr", img)
    np.testing.assert_array_equal(read_exr(tmp_path / "a.exr"), img)
    # transposed, sliced and float64: bindings that ignore strides would scramble these
    big = rng.random((9, 11, 4))
    views = [img.transpose(1, 0, 2), big[::2, 1::3, :3], big[:, :, [2, 0, 1]]]
    for i, view in enumerate(views):
        write_exr(tmp_path / f"v{i}.exr", view)
        back = read_exr(tmp_path / f"v{i}.exr")
        assert back.shape == view.shape and back.dtype == np.float32
        np.testing.assert_array_equal(back, view.astype(np.float32))


def test_exr_rgba_and_y(tmp_path):
    import OpenEXR

    rng = np.random.default_rng(1)
    rgba = rng.random((4, 6, 4)).astype(np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGBA": rgba}) as f:
        f.write(str(tmp_path / "rgba.exr"))
    np.testing.assert_array_equal(read_exr(tmp_path / "rgba.exr"), rgba[..., :3])
    y = rng.random((4, 6)).astype(np.float32)
    with OpenEXR.File(header, {"Y": y}) as f:
        f.write(str(tmp_path / "y.exr"))
    np.testing.assert_array_equal(read_exr(tmp_path / "y.exr"), np.repeat(y[..., None], 3, -1))


def _half_of_a_good_exr(path):
    write_exr(path.parent / "ok.exr", np.ones((8, 8, 3), np.float32))
    raw = (path.parent / "ok.exr").read_bytes()
    path.write_bytes(raw[: len(raw) // 2])


@pytest.mark.parametrize(
    "name, make, match",
    [
        ("nope.exr", None, "no such file"),
        ("junk.exr", lambda p: p.write_bytes(b"\x76\x2f\x31\x01" + b"\x00" * 40), "junk.exr"),
        ("cut.exr", _half_of_a_good_exr, "cut.exr"),
    ],
)
def test_read_exr_errors(tmp_path, name, make, match):
    if make is not None:
        make(tmp_path / name)
    with pytest.raises(ShfitIOError, match=match):
        read_exr(tmp_path / name)


def test_write_exr_needs_rgb(tmp_path):
    with pytest.raises(ShfitIOError, match=r"\(H, W, 3\)"):
        write_exr(tmp_path / "bad.exr", np.ones((4, 4)))


def test_png_tone_map(tmp_path):
    from PIL import Image

    img = np.array([[[0.0, 0.5, 1.0], [2.0, -1.0, 0.0021]]], np.float32)  # (1, 2, 3)
    write_png(tmp_path / "a.png", img)
    got = np.asarray(Image.open(tmp_path / "a.png"))
    assert got.shape == (1, 2, 3) and got.dtype == np.uint8
    # sRGB OETF: 0.5 -> 0.7354 -> 188, 0.0021 -> 12.92 * 0.0021 -> 7
    np.testing.assert_array_equal(got, [[[0, 188, 255], [255, 0, 7]]])
    write_png(tmp_path / "b.png", img, exposure=-1.0)  # halves the linear values
    got = np.asarray(Image.open(tmp_path / "b.png"))
    np.testing.assert_array_equal(got[0, 1], [255, 0, 3])
    # a non-contiguous view is written as the image it shows
    rng = np.random.default_rng(2)
    big = rng.random((6, 8, 3)).astype(np.float32)
    write_png(tmp_path / "t.png", big.transpose(1, 0, 2))
    write_png(tmp_path / "c.png", np.ascontiguousarray(big.transpose(1, 0, 2)))
    assert (tmp_path / "t.png").read_bytes() == (tmp_path / "c.png").read_bytes()
    with pytest.raises(ShfitIOError, match="NaN"):
        write_png(tmp_path / "n.png", np.full((2, 2, 3), np.nan))


def test_writers_need_existing_directory(tmp_path):
    with pytest.raises(ShfitIOError, match="does not exist"):
        write_exr(tmp_path / "no" / "a.exr", np.ones((2, 2, 3)))
