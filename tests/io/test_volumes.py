"""Tests for `shfit.io.volumes`: the atomic writers, ``.npy``/``.npz`` volumes and the
`load_volume` / `save_volume` dispatch (format-specific tests: test_vol.py,
test_vdb.py, test_images.py)."""

from __future__ import annotations

from pathlib import Path

import helpers as H
import numpy as np
import pytest

from shfit.io.vol import write_vol
from shfit.io.volumes import ShfitIOError, atomic_path, atomic_write, load_volume, save_volume

# ---------------------------------------------------------------------------------------
# Atomic writes
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "data, want", [("héllo\n", "héllo\n".encode()), (b"\x00\xff", b"\x00\xff")]
)
def test_atomic_write_str_and_bytes(tmp_path, data, want):
    atomic_write(tmp_path / "a.txt", data)
    assert (tmp_path / "a.txt").read_bytes() == want
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]  # no temporary left


def test_atomic_write_parents(tmp_path):
    atomic_write(tmp_path / "x" / "y" / "a.json", "{}")  # parents made by default
    assert (tmp_path / "x" / "y" / "a.json").read_text() == "{}"
    with pytest.raises(ShfitIOError, match="does not exist") as e:
        atomic_write(tmp_path / "no" / "b.json", "{}", parents=False)
    assert "b.json" in str(e.value) and not (tmp_path / "no").exists()
    with pytest.raises(ShfitIOError, match="does not exist"):
        with atomic_path(tmp_path / "no" / "c.bin"):
            pass
    with atomic_path(tmp_path / "z" / "c.bin", parents=True) as tmp:
        assert tmp.parent == tmp_path / "z" and tmp.suffix == ".bin"
        tmp.write_bytes(b"1")
    assert (tmp_path / "z" / "c.bin").read_bytes() == b"1"


def test_atomic_write_refuses_other_types(tmp_path):
    with pytest.raises(TypeError, match=r"str \| bytes") as e:
        atomic_write(tmp_path / "a.txt", 3)
    assert "a.txt" in str(e.value) and not list(tmp_path.iterdir())


def test_atomic_path_failure_keeps_old_file(tmp_path):
    target = tmp_path / "a.txt"
    atomic_write(target, "old")
    with pytest.raises(RuntimeError, match="mid-write"):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("mid-write")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]


# ---------------------------------------------------------------------------------------
# .npy / .npz and the dispatch
# ---------------------------------------------------------------------------------------


def test_npz_roundtrip(tmp_path):
    v = H.random_volume(np.random.default_rng(0))
    save_volume(tmp_path / "v.npz", v)
    w = load_volume(tmp_path / "v.npz")
    for k in ("density", "bbox_min", "bbox_max", "sigma_scale", "albedo"):
        np.testing.assert_array_equal(np.asarray(getattr(w, k)), np.asarray(getattr(v, k)))
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


def test_npy_has_unit_voxels(tmp_path):
    d = np.random.default_rng(1).random((3, 4, 5)).astype(np.float32)
    np.save(tmp_path / "d.npy", d)
    v = load_volume(tmp_path / "d.npy")
    np.testing.assert_array_equal(np.asarray(v.density), d)
    np.testing.assert_array_equal(np.asarray(v.bbox_min), [0, 0, 0])
    np.testing.assert_array_equal(np.asarray(v.bbox_max), [3, 4, 5])
    np.testing.assert_allclose(np.asarray(v.voxel_size), 1.0)


def _write_bytes(data: bytes):
    return lambda path: path.write_bytes(data)


def _npy(array):
    return lambda path: np.save(path, array)


def _npz(**arrays):
    return lambda path: np.savez(path, **arrays)


def _short_vol(path: Path):
    write_vol(path, np.ones((2, 2, 2)), (0, 0, 0), (1, 1, 1))
    path.write_bytes(path.read_bytes()[:-4])


@pytest.mark.parametrize(
    "name, make, match",
    [
        ("missing.vdb", None, "no such file"),
        ("x.raw", None, "unknown volume format '.raw'"),
        ("bad.vol", _write_bytes(b"VOL\x03" + b"\x00" * 10), "truncated .vol"),
        ("short.vol", _short_vol, "truncated .vol"),
        ("neg.npy", _npy(-np.ones((2, 2, 2))), "not a valid density.*negative"),
        ("flat.npy", _npy(np.ones((2, 2))), "3-d"),
        ("nod.npz", _npz(rho=np.ones((2, 2, 2))), "no 'density'"),
        ("junk.npz", _write_bytes(b"not a zip"), "junk.npz"),
    ],
)
def test_load_volume_errors(tmp_path, name, make, match):
    if make is not None:
        make(tmp_path / name)
    with pytest.raises(ShfitIOError, match=match) as e:
        load_volume(tmp_path / name)
    assert name in str(e.value)


def test_save_volume_refuses_unknown_format(tmp_path):
    with pytest.raises(ShfitIOError, match="cannot save a volume as '.vdb'"):
        save_volume(tmp_path / "x.vdb", H.random_volume(np.random.default_rng(0)))


def _corrupt_npz(path: Path, how: str) -> None:
    """A density ``.npz`` broken in one of the ways a file gets broken on disk."""
    d = np.random.default_rng(0).random((6, 6, 6))
    if how == "npy_bytes":  # an .npy saved under an .npz name
        np.save(path.with_suffix(".npy"), d)
        path.write_bytes(path.with_suffix(".npy").read_bytes())
        return
    (np.savez_compressed if how == "bad_stream" else np.savez)(path, density=d)
    data = path.read_bytes()
    if how == "truncated":
        data = data[: len(data) // 2]
    elif how == "bad_crc":  # one byte of the stored array flipped
        data = data[:200] + bytes([data[200] ^ 0xFF]) + data[201:]
    elif how == "bad_stream":  # the compressed stream garbled
        data = data[:120] + bytes(b ^ 0x55 for b in data[120:180]) + data[180:]
    elif how == "empty":
        data = b""
    path.write_bytes(data)


@pytest.mark.parametrize("how", ["truncated", "bad_crc", "bad_stream", "empty", "npy_bytes"])
def test_load_volume_corrupt_npz_names_the_file(tmp_path, how):
    """Every corrupt ``.npz`` is a `ShfitIOError` naming the file (the CLI's exit 2), never
    another exception (an "internal error")."""
    path = tmp_path / f"{how}.npz"
    _corrupt_npz(path, how)
    with pytest.raises(ShfitIOError, match="not a readable .npz file") as e:
        load_volume(path)
    assert str(path) in str(e.value)
