"""Memory of OpenVDB decoding (issue 22, "Production scale").

`shfit.io.vdb.read_vdb` used to keep every leaf's decoded values and mask in lists and
then copy them into the dense array: the dense grid twice over (plus a stacked copy of
the masks) at its peak. It now takes the active bbox from the tree's topology (the
leaves' packed masks, a bit a voxel), allocates the dense values and mask once and
writes each leaf into them as its buffer is decoded. The invariant here: the decode's
peak numpy/Python allocation (`tracemalloc`; the reader is plain numpy) is the file's
bytes (read whole) plus its outputs plus a small fixed part, at two sizes.
"""

from __future__ import annotations

import struct
import tracemalloc

import numpy as np
import pytest

from shfit.io.vdb import read_vdb

#: What the decode may hold beyond the file's bytes and its outputs (dense float32
#: values + bool mask): the packed topology masks (64 bytes a leaf, 0.125 byte a
#: voxel), one bbox chunk of unpacked masks (`_BBOX_CHUNK_LEAVES` = 512 leaves x 512
#: bytes, 256 kB, and its reductions: the fixed part) and one leaf's temporaries.
EXTRA_BYTES_PER_VOXEL = 0.5
EXTRA_FIXED_BYTES = 1 << 20

#: What the old decode held on top of its outputs: every leaf's values (4 bytes a voxel)
#: and mask (1 byte) kept, and the masks stacked (1 byte).
OLD_EXTRA_BYTES_PER_VOXEL = 6


def _vstr(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def _mask(m: np.ndarray) -> bytes:
    return np.packbits(m.astype(np.uint8).reshape(-1), bitorder="little").tobytes()


def _write_dense_vdb(path, n: int, rng) -> np.ndarray:
    """An uncompressed Tree_float_5_4_3 file whose ``n^3`` voxels (``n`` a multiple of
    8, at most 128: one level-1 node) are all in active leaves; returns the values."""
    dens = rng.random((n, n, n), dtype=np.float32)
    leaves = [(i, j, k) for i in range(0, n, 8) for j in range(0, n, 8)
              for k in range(0, n, 8)]
    offs = sorted(((i // 8) * 256 + (j // 8) * 16 + k // 8, (i, j, k))
                  for i, j, k in leaves)
    full = np.ones(512, bool)

    def internal(log2, children):
        cm = np.zeros(1 << (3 * log2), bool)
        cm[children] = True
        vm = np.zeros_like(cm)
        return _mask(cm) + _mask(vm) + b"\x06" + np.zeros(cm.size, "<f4").tobytes()

    topo = struct.pack("<i", 1) + np.zeros(1, "<f4").tobytes()
    topo += struct.pack("<II", 0, 1) + struct.pack("<3i", 0, 0, 0)
    topo += internal(5, [0]) + internal(4, [o for o, _ in offs])
    topo += _mask(full) * len(offs)
    bufs = b"".join(_mask(full) + b"\x06"
                    + dens[i:i + 8, j:j + 8, k:k + 8].astype("<f4").tobytes()
                    for _, (i, j, k) in offs)
    xf = _vstr("UniformScaleMap") + np.concatenate(
        [np.ones(3), np.ones(3), np.ones(3), np.ones(3), 0.5 * np.ones(3)]).astype(
        "<f8").tobytes()
    grid = struct.pack("<I", 0) + struct.pack("<i", 0) + xf + topo + bufs
    head = struct.pack("<qIIIB", 0x56444220, 224, 10, 0, 1) + b"0" * 36
    head += struct.pack("<i", 0) + struct.pack("<i", 1)
    desc = _vstr("density") + _vstr("Tree_float_5_4_3") + _vstr("")
    gpos = len(head) + len(desc) + 24
    desc += struct.pack("<qqq", gpos, gpos, gpos + len(grid))
    path.write_bytes(head + desc + grid)
    return dens


def _peak_bytes(fn, *args):
    fn(*args)  # warm: imports and caches stay out of the measure
    tracemalloc.start()
    try:
        out = fn(*args)
        return tracemalloc.get_traced_memory()[1], out
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("n", [64, 128])
def test_read_vdb_writes_leaves_straight_into_the_dense_array(tmp_path, n):
    path = tmp_path / f"dense{n}.vdb"
    dens = _write_dense_vdb(path, n, np.random.default_rng(n))
    peak, g = _peak_bytes(read_vdb, path)
    np.testing.assert_array_equal(g.dense, dens)  # the decode is right, not only lean
    assert g.active_mask.all() and g.leaf_count == (n // 8) ** 3
    outputs = g.dense.nbytes + g.active_mask.nbytes
    extra = peak - path.stat().st_size - outputs
    bound = EXTRA_BYTES_PER_VOXEL * n**3 + EXTRA_FIXED_BYTES
    assert -EXTRA_FIXED_BYTES <= extra <= bound, (n, peak, extra, bound)
    assert extra < OLD_EXTRA_BYTES_PER_VOXEL * n**3 / 4, (n, extra)
