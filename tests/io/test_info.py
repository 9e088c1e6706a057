"""`shfit.io.info`: what ``shfit info FILE`` reports, against files with known contents."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import shared_file

from shfit.io.files import ShfitIOError
from shfit.io.info import format_info, volume_info
from shfit.io.vol import write_vol


def _density():
    d = np.zeros((4, 5, 6), np.float32)
    d[1:3, 1:4, 2:5] = np.arange(18, dtype=np.float32).reshape(2, 3, 3) / 4  # one zero
    return d


def test_npz_info(tmp_path):
    d = _density()
    p = tmp_path / "v.npz"
    np.savez(p, density=d, bbox_min=[-1.0, -2.0, -3.0], bbox_max=[1.0, 3.0, 3.0],
             sigma_scale=2.5, extra=np.ones(2))
    (g,) = volume_info(p)["grids"]
    assert g["shape"] == [4, 5, 6] and g["bbox_min"] == [-1, -2, -3]
    assert g["voxel_size"] == [0.5, 1.0, 1.0]
    assert (g["min"], g["max"]) == (0.0, 17 / 4)
    assert g["nonzero_fraction"] == pytest.approx(17 / d.size)
    assert g["sigma_scale"] == 2.5 and g["other_keys"] == ["extra"]
    text = format_info(volume_info(p))
    assert "shape 4 x 5 x 6" in text and "non-zero 14.2%" in text


def test_npy_and_vol_info(tmp_path):
    d = _density()
    np.save(tmp_path / "v.npy", d)
    (g,) = volume_info(tmp_path / "v.npy")["grids"]
    assert g["bbox_max"] == [4, 5, 6] and g["max"] == 17 / 4  # load_volume's unit voxels
    write_vol(tmp_path / "v.vol", d, [0.0, 0.0, 0.0], [2.0, 2.5, 3.0])
    (g,) = volume_info(tmp_path / "v.vol")["grids"]
    assert g["shape"] == [4, 5, 6] and g["voxel_size"] == [0.5, 0.5, 0.5]
    assert g["nonzero_fraction"] == pytest.approx(17 / d.size)


def test_vdb_info_matches_data_readme():
    """The numbers `../shared/data/README.md` states for the sample smoke."""
    info = volume_info(shared_file("smoke1.vdb"))
    (g,) = info["grids"]
    assert g["name"] == "density" and g["type"] == "Tree_float_5_4_3_HalfFloat"
    assert g["active_voxels"] == 1_049_275
    assert g["index_min"] == [1, 2, 1] and g["index_max"] == [111, 223, 112]
    assert g["shape"] == [111, 222, 112] and g["min"] == 0.0
    assert g["max"] == pytest.approx(5.71, abs=0.01)
    assert "1,049,275 active voxels" in format_info(info)


@pytest.mark.parametrize("name, content, words", [
    ("v.xyz", b"", "unknown volume format"),
    ("missing.vdb", None, "no such file"),
    ("bad.npz", b"not a zip", "not a readable .npz"),
    ("bad.vol", b"VOL", "truncated .vol"),
    ("bad.vdb", b"\x00" * 64, "vdb"),
])
def test_bad_files(tmp_path, name, content, words):
    p = tmp_path / name
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(ShfitIOError, match=f"{name}.*{words}" if words != "vdb" else name):
        volume_info(p)


def test_info_and_load_volume_read_npz_alike(tmp_path):
    """`volume_info` and `load_volume` read ``.npz`` through one reader: the same error
    for a truncated archive, the same arrays for a good one."""
    from shfit.io.volumes import load_volume

    good = tmp_path / "v.npz"
    np.savez(good, density=_density(), bbox_max=[2.0, 2.5, 3.0])
    (g,) = volume_info(good)["grids"]
    assert g["bbox_max"] == np.asarray(load_volume(good).bbox_max).tolist()
    bad = tmp_path / "cut.npz"
    bad.write_bytes(good.read_bytes()[:-40])
    errors = []
    for read in (volume_info, load_volume):
        with pytest.raises(ShfitIOError, match="cut.npz: not a readable .npz") as e:
            read(bad)
        errors.append(str(e.value))
    assert errors[0] == errors[1]
