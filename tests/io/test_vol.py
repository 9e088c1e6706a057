"""Tests for `shfit.io.vol`: Mitsuba 3 ``.vol`` grids (layout, round trips, errors,
atomic writes, and that Mitsuba itself reads what `write_vol` writes)."""

from __future__ import annotations

import struct
from pathlib import Path

import helpers as H
import numpy as np
import pytest

from shfit.io.vol import read_vol, write_vol
from shfit.io.volumes import ShfitIOError, load_volume, save_volume


def test_vol_roundtrip_and_layout(tmp_path):
    v = H.random_volume(np.random.default_rng(2))
    save_volume(tmp_path / "v.vol", v)
    raw = (tmp_path / "v.vol").read_bytes()
    assert raw[:4] == b"VOL\x03" and len(raw) == 48 + 4 * 4 * 5 * 6
    assert struct.unpack_from("<5i", raw, 4) == (1, 4, 5, 6, 1)
    np.testing.assert_allclose(struct.unpack_from("<6f", raw, 24), [-1, -2, 0.5, 1, 3, 2.5])
    # x fastest: data[((z * yres) + y) * xres + x]
    flat = np.frombuffer(raw, "<f4", offset=48)
    d = np.asarray(v.density)
    x, y, z = 3, 1, 4
    assert flat[(z * 5 + y) * 4 + x] == d[x, y, z]
    w = load_volume(tmp_path / "v.vol")
    np.testing.assert_array_equal(np.asarray(w.density), d)
    np.testing.assert_allclose(np.asarray(w.bbox_min), np.asarray(v.bbox_min))
    np.testing.assert_allclose(np.asarray(w.bbox_max), np.asarray(v.bbox_max))
    # multi-channel data round-trips through read_vol/write_vol (not load_volume)
    rgb = np.random.default_rng(3).random((2, 3, 4, 3)).astype(np.float32)
    write_vol(tmp_path / "c.vol", rgb[:, ::-1], (0, 0, 0), (1, 1, 1))  # non-contiguous
    back, lo, hi = read_vol(tmp_path / "c.vol")
    np.testing.assert_array_equal(back, rgb[:, ::-1])
    with pytest.raises(ShfitIOError, match="3 channels"):
        load_volume(tmp_path / "c.vol")


def test_vol_loads_in_mitsuba(tmp_path):
    mi = pytest.importorskip("mitsuba")
    try:
        mi.set_variant("scalar_rgb")
    except (AttributeError, ImportError, ValueError) as e:
        pytest.skip(f"mitsuba scalar_rgb variant unavailable: {e}")
    d = np.random.default_rng(5).random((3, 4, 5)).astype(np.float32)
    lo, hi = np.array([-1.0, -2.0, -3.0]), np.array([1.0, 2.0, 3.0])
    write_vol(tmp_path / "m.vol", d, lo, hi)
    grid = mi.VolumeGrid(str(tmp_path / "m.vol"))
    assert list(grid.size()) == [3, 4, 5] and grid.channel_count() == 1
    np.testing.assert_array_equal(np.array(grid).reshape(5, 4, 3), d.transpose(2, 1, 0))
    # Mitsuba's gridvolume agrees on the cell-centred convention: voxel ijk's centre
    # bbox_min + (ijk + 0.5) * voxel returns d[ijk] under nearest filtering.
    tex = mi.load_dict({"type": "gridvolume", "filename": str(tmp_path / "m.vol"),
                        "filter_type": "nearest", "use_grid_bbox": True})
    it = mi.Interaction3f()
    for ijk in [(0, 0, 0), (1, 2, 0), (2, 3, 4)]:
        it.p = mi.Point3f(*(lo + (np.array(ijk) + 0.5) * (hi - lo) / d.shape))
        assert tex.eval(it)[0] == pytest.approx(float(d[ijk]))


def _good_vol(tmp_path: Path) -> bytes:
    """The bytes of a valid 2^3 one-channel ``.vol``."""
    write_vol(tmp_path / "t.vol", np.ones((2, 2, 2)), (0, 0, 0), (1, 1, 1))
    return (tmp_path / "t.vol").read_bytes()


@pytest.mark.parametrize(
    "name, damage, match",
    [
        ("short.vol", lambda raw: raw[:-4], "truncated .vol"),
        ("magic.vol", lambda raw: b"LOV" + raw[3:], "not a Mitsuba .vol"),
        ("enc.vol", lambda raw: raw[:4] + struct.pack("<i", 2) + raw[8:], "encoding 2"),
    ],
)
def test_read_vol_errors(tmp_path, name, damage, match):
    (tmp_path / name).write_bytes(damage(_good_vol(tmp_path)))
    with pytest.raises(ShfitIOError, match=match) as e:
        read_vol(tmp_path / name)
    assert name in str(e.value)


def test_failed_write_keeps_old_file(tmp_path, monkeypatch):
    target = tmp_path / "v.vol"
    write_vol(target, np.ones((2, 2, 2)), (0, 0, 0), (1, 1, 1))
    before = target.read_bytes()

    def boom(self, data):
        raise OSError("disk full")

    monkeypatch.setattr(Path, "write_bytes", boom)
    with pytest.raises(OSError, match="disk full"):
        write_vol(target, np.zeros((3, 3, 3)), (0, 0, 0), (1, 1, 1))
    monkeypatch.undo()
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.vol"]
