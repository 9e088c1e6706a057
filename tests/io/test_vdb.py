"""Tests for `shfit.io.vdb`, the OpenVDB reader (and `shfit.io.volumes.load_volume` on ``.vdb``).

OpenVDB is checked three ways:

1. the real files in ``../shared/data`` (skipped when absent) against the facts their
   own grid metadata records (``file_bbox_min/max``, ``file_voxel_count``) and the
   data README (value ranges, versions, compression);
2. files written by the OpenVDB library itself (Debian's ``pyopenvdb`` under the system
   ``/usr/bin/python3``; skipped when absent), compared voxel for voxel with OpenVDB's
   own ``copyToArray``: tiles at two tree levels, every inactive-value scheme,
   level sets (``-background``), half floats, a scale-translate map, and the error
   cases (rotation, vector and bool grids, an over-large dense box);
3. tiny files written here by `_write_vdb` for what neither of those covers: zip and
   no compression, raw (negative-size) chunks, double trees.
"""

from __future__ import annotations

import struct
import subprocess
import textwrap
import zlib
from pathlib import Path

import helpers as H
import numpy as np
import pytest

from shfit.core.volume import Volume
from shfit.io.vdb import VDBGrid, list_vdb_grids, read_vdb
from shfit.io.volumes import ShfitIOError, load_volume

SHARED_DATA = H.SHARED_DATA

# Facts from ../shared/data/README.md (and each grid's own metadata).
REAL_FILES = {
    "wdas_cloud_sixteenth.vdb": dict(
        version=223, half=False, compression="active values", map_type="UniformScaleMap",
        shape=(126, 86, 154), index_min=(-66, -21, -90), vmax=1.0, voxel=10 / 3,
    ),
    "wdas_cloud_sixteenth_blosc.vdb": dict(
        version=224, half=False, compression="blosc + active values",
        map_type="UniformScaleMap", shape=(126, 86, 154), index_min=(-66, -21, -90),
        vmax=1.0, voxel=10 / 3,
    ),
    "smoke1.vdb": dict(
        version=222, half=True, compression="active values",
        map_type="UniformScaleTranslateMap", shape=(111, 222, 112), index_min=(1, 2, 1),
        vmax=5.71, voxel=0.476, count=1_049_275,
    ),
}
# README: "values 0..5.71" is rounded to two decimals; the cloud's voxel size 3.333 to 3.
README_ROUNDING = 0.005


@pytest.fixture(scope="module")
def real_grids() -> dict[str, VDBGrid]:
    """Each real file read once for the module (about 0.1 s each)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"{SHARED_DATA} is absent")
    return {n: read_vdb(SHARED_DATA / n) for n in REAL_FILES if (SHARED_DATA / n).is_file()}


def _grid(real_grids, name) -> VDBGrid:
    if name not in real_grids:
        pytest.skip(f"{SHARED_DATA / name} is absent")
    return real_grids[name]


# ---------------------------------------------------------------------------------------
# 1. Real OpenVDB files
# ---------------------------------------------------------------------------------------


@pytest.mark.data
@pytest.mark.parametrize("name", list(REAL_FILES))
def test_real_vdb_matches_its_metadata(real_grids, name):
    g, facts = _grid(real_grids, name), REAL_FILES[name]
    md = g.metadata
    assert g.name == "density" and g.value_type == "float"
    assert g.file_version == facts["version"]
    assert g.saved_as_half == facts["half"]
    assert g.compression_str == facts["compression"]
    assert g.map_type == facts["map_type"]
    assert md["class"] == "fog volume" and g.background == 0.0
    # dense box = the grid's own active bbox, which the writer recorded
    assert tuple(g.index_min) == md["file_bbox_min"] == facts["index_min"]
    assert tuple(g.index_max) == md["file_bbox_max"]
    assert g.shape == facts["shape"] == tuple(g.index_max - g.index_min + 1)
    assert g.dense.dtype == np.float32 and g.active_mask.shape == g.shape
    # active voxels (zero-valued active voxels included) = the writer's count
    assert g.active_voxel_count == md["file_voxel_count"]
    assert g.active_voxel_count == facts.get("count", g.active_voxel_count)
    # the active bbox is tight: every face of the box holds an active voxel
    for ax in range(3):
        assert g.active_mask.take(0, axis=ax).any() and g.active_mask.take(-1, axis=ax).any()
    # fog volume: inactive voxels are background, values in the README's range
    assert np.all(g.dense[~g.active_mask] == 0.0)
    assert g.dense.min() == 0.0
    assert abs(g.dense.max() - facts["vmax"]) < README_ROUNDING
    np.testing.assert_allclose(g.voxel_size, facts["voxel"], rtol=2e-3)


@pytest.mark.data
def test_cloud_copies_decode_identically(real_grids):
    a = _grid(real_grids, "wdas_cloud_sixteenth.vdb")
    b = _grid(real_grids, "wdas_cloud_sixteenth_blosc.vdb")
    # The Houdini 16 file keeps 130 constant 8^3 tiles that Houdini 17 stored as leaves:
    # the tile path and the leaf path must agree voxel for voxel.
    assert a.tile_count > 0 and b.tile_count == 0
    np.testing.assert_array_equal(a.dense, b.dense)
    np.testing.assert_array_equal(a.active_mask, b.active_mask)
    assert np.array_equal(a.index_min, b.index_min) and np.array_equal(a.voxel_size, b.voxel_size)
    # README: "about 22% non-zero"
    assert 0.20 < np.count_nonzero(a.dense) / a.dense.size < 0.24


@pytest.mark.data
def test_load_volume_real_bbox():
    g = read_vdb(H.shared_file("smoke1.vdb"))
    v = load_volume(H.shared_file("smoke1.vdb"))
    assert isinstance(v, Volume) and v.shape == g.shape
    assert np.any(g.translation != 0)
    vs, t = g.voxel_size, g.translation
    lo = (g.index_min - 0.5) * vs + t
    hi = (g.index_max + 0.5) * vs + t
    np.testing.assert_allclose(np.asarray(v.bbox_min), lo, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(v.bbox_max), hi, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(v.voxel_size), vs, rtol=1e-5)
    # voxel ijk's centre (docs/design.md: bbox_min + (index + 0.5) * voxel) is ijk * vs + t
    ijk = np.array([10, 20, 30])
    centre = np.asarray(v.bbox_min) + (ijk + 0.5) * np.asarray(v.voxel_size)
    np.testing.assert_allclose(centre, (g.index_min + ijk) * vs + t, rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(v.density), g.dense)


# -- corrupt copies of a real file ------------------------------------------------------


def _patched(src: Path, dst: Path, edits=(), truncate=None) -> Path:
    raw = bytearray(src.read_bytes())
    for off, new in edits:
        raw[off:off + len(new)] = new
    if truncate is not None:
        raw = raw[:truncate]
    dst.write_bytes(bytes(raw))
    return dst


@pytest.mark.data
@pytest.mark.parametrize("name", ["wdas_cloud_sixteenth.vdb", "smoke1.vdb",
                                  "wdas_cloud_sixteenth_blosc.vdb"])
@pytest.mark.parametrize("frac", [0.0, 0.00001, 0.0002, 0.001, 0.01, 0.3, 0.7, 0.999])
def test_truncated_vdb_raises(tmp_path, name, frac):
    src = H.shared_file(name)
    bad = _patched(src, tmp_path / "cut.vdb", truncate=int(frac * src.stat().st_size))
    with pytest.raises(ShfitIOError, match="truncated") as e:
        read_vdb(bad)
    assert str(bad) in str(e.value)


@pytest.mark.data
def test_truncated_tree_raises(tmp_path):
    """Cut inside the tree but also shrink the grid's recorded end offset, so the reader
    runs into the end of the data itself rather than the descriptor check."""
    src = H.shared_file("wdas_cloud_sixteenth.vdb")
    raw = src.read_bytes()
    end_off = raw.index(b"Tree_float_5_4_3") + 16 + 4 + 16  # after parent name, 2 offsets
    for cut in (len(raw) // 3, len(raw) - 100):
        bad = _patched(src, tmp_path / "cut.vdb", edits=[(end_off, struct.pack("<q", cut))],
                       truncate=cut)
        with pytest.raises(ShfitIOError, match="truncated") as e:
            read_vdb(bad)
        assert str(bad) in str(e.value)


def _set_magic(raw: bytes):
    return [(0, b"XBDV")]


def _set_version(version: int):
    return lambda raw: [(8, struct.pack("<I", version))]


def _set_tree_type(raw: bytes):
    return [(raw.index(b"Tree_float_5_4_3"), b"Tree_int32_5_4_3")]


@pytest.mark.data
@pytest.mark.parametrize(
    "edit, match",
    [
        (_set_magic, "not an OpenVDB file"),
        (_set_version(221), "unsupported OpenVDB file version 221"),
        (_set_version(225), "unsupported OpenVDB file version 225"),
        (_set_version(0), "unsupported OpenVDB file version 0"),
        (_set_tree_type, "unsupported type 'Tree_int32_5_4_3'"),
    ],
    ids=["magic", "version221", "version225", "version0", "tree-type"],
)
def test_bad_magic_version_and_type(tmp_path, edit, match):
    src = H.shared_file("wdas_cloud_sixteenth.vdb")
    bad = _patched(src, tmp_path / "bad.vdb", edits=edit(src.read_bytes()))
    with pytest.raises(ShfitIOError, match=match) as e:
        read_vdb(bad)
    assert str(bad) in str(e.value)


@pytest.mark.data
def test_missing_grid_lists_the_grids():
    src = H.shared_file("wdas_cloud_sixteenth.vdb")
    with pytest.raises(ShfitIOError, match=r"no grid named 'temperature'.*'density'"):
        read_vdb(src, "temperature")
    with pytest.raises(ShfitIOError, match="no grid named"):
        load_volume(src, grid="temperature")


@pytest.mark.data
@pytest.mark.parametrize("name", ["wdas_cloud_sixteenth.vdb", "smoke1.vdb",
                                  "wdas_cloud_sixteenth_blosc.vdb"])
def test_garbled_tree_raises_cleanly(tmp_path, name):
    """Random bytes inside the tree never escape as anything but ShfitIOError."""
    src = H.shared_file(name)
    raw = src.read_bytes()
    rng = np.random.default_rng(1)
    start = raw.index(b"Map") + 200
    for trial in range(6):
        off = int(rng.integers(start, len(raw) - 64))
        junk = rng.integers(0, 256, size=int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
        bad = _patched(src, tmp_path / f"garbled{trial}.vdb", edits=[(off, junk)])
        try:
            g = read_vdb(bad)
        except ShfitIOError as e:
            assert str(bad) in str(e)
        else:  # junk landed in voxel values: still a grid of the right kind
            assert g.dense.ndim == 3


# ---------------------------------------------------------------------------------------
# 2. Files written by the OpenVDB library (pyopenvdb), if the system Python has it
# ---------------------------------------------------------------------------------------

SYSTEM_PYTHON = "/usr/bin/python3"

_GEN_SCRIPT = textwrap.dedent(
    """
    import sys, numpy as np, pyopenvdb as vdb
    out = sys.argv[1]
    rng = np.random.default_rng(0)

    def sparse(grid, n=300, lo=-20, hi=20, scale=1.0):
        acc = grid.getAccessor()
        for ijk in rng.integers(lo, hi, size=(n, 3)):
            acc.setValueOn(tuple(int(v) for v in ijk), float(rng.uniform(0.01, 1.0) * scale))
        return acc

    def inactive_leaves(g, x0):
        acc = g.getAccessor()
        # one leaf whose inactive voxels all hold 0.75 (code 2)
        g.fill((x0, 0, 0), (x0 + 7, 7, 7), 0.75, False); acc.setValueOn((x0 + 1, 1, 1), 1.0)
        # two non-background inactive values (code 5)
        g.fill((x0 + 8, 0, 0), (x0 + 15, 7, 7), 0.5, False)
        acc.setValueOff((x0 + 9, 2, 2), 0.25); acc.setValueOn((x0 + 9, 1, 1), 1.0)
        # background and one other inactive value (code 4)
        acc.setValueOff((x0 + 17, 1, 1), 0.5); acc.setValueOn((x0 + 18, 1, 1), 0.125)
        # three distinct inactive values (code 6)
        for i, v in enumerate((0.5, 0.25, 0.125)):
            acc.setValueOff((x0 + 25 + i, 1, 1), v)
        acc.setValueOn((x0 + 30, 1, 1), 0.625)

    grids = []
    g = vdb.FloatGrid(); g.name = "density"; sparse(g)
    g.fill((48, 0, 0), (63, 15, 7), 0.25, True)            # 8^3 tiles (level-1 nodes)
    g.fill((-128, -128, -128), (-1, -1, -1), 0.125, True)  # a 128^3 tile (level-2 node)
    g.transform = vdb.createLinearTransform(0.5)
    grids.append(g)

    g = vdb.FloatGrid(); g.name = "inactive"; sparse(g, n=100, lo=0, hi=32)
    inactive_leaves(g, 64); grids.append(g)

    g = vdb.createLevelSetSphere(radius=6.0, center=(1.0, 2.0, 3.0), voxelSize=0.5,
                                 halfWidth=3.0)
    g.name = "levelset"; grids.append(g)

    g = vdb.FloatGrid(); g.name = "half"; sparse(g, scale=5.0); inactive_leaves(g, 64)
    g.fill((48, 0, 0), (63, 15, 7), 0.3, True)  # half-float tile values
    g.saveFloatAsHalf = True; grids.append(g)

    g = vdb.FloatGrid(); g.name = "scaled"; sparse(g, n=50)
    g.transform = vdb.createLinearTransform(
        [[0.5, 0, 0, 0], [0, 2, 0, 0], [0, 0, 3, 0], [1, 2, 3, 1]])
    grids.append(g)

    g = vdb.FloatGrid(); g.name = "rotated"; sparse(g, n=5)
    g.transform = vdb.createLinearTransform(
        [[0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    grids.append(g)

    g = vdb.Vec3SGrid(); g.name = "velocity"
    g.getAccessor().setValueOn((1, 2, 3), (1.0, 2.0, 3.0)); grids.append(g)
    g = vdb.BoolGrid(); g.name = "mask"; g.getAccessor().setValueOn((1, 2, 3), True)
    grids.append(g)
    g = vdb.FloatGrid(); g.name = "empty"; grids.append(g)
    g = vdb.FloatGrid(); g.name = "huge"; g.fill((0, 0, 0), (4095, 4095, 4095), 1.0, True)
    grids.append(g)

    vdb.write(out + "/gen.vdb", grids)
    ref = {}
    for g in grids:
        if g.valueTypeName != "float" or g.name in ("empty", "huge", "rotated"):
            continue
        lo, hi = g.evalActiveVoxelBoundingBox()
        arr = np.zeros(tuple(h - l + 1 for l, h in zip(lo, hi)), np.float32)
        g.copyToArray(arr, ijk=lo)
        act = np.zeros(arr.shape, bool)
        for it in g.citerOnValues():
            a = np.maximum(it.min, lo) - np.array(lo)
            b = np.minimum(it.max, hi) - np.array(lo) + 1
            act[a[0]:b[0], a[1]:b[1], a[2]:b[2]] = True
        n = g.name
        ref.update({n + ".dense": arr, n + ".active": act, n + ".lo": np.array(lo),
                    n + ".hi": np.array(hi), n + ".count": np.array(g.activeVoxelCount()),
                    n + ".origin": np.array(g.transform.indexToWorld((0, 0, 0))),
                    n + ".unit": np.array(g.transform.indexToWorld((1, 1, 1))),
                    n + ".background": np.array(g.background)})
    np.savez_compressed(out + "/gen_ref.npz", **ref)
    """
)


@pytest.fixture(scope="module")
def openvdb_files(tmp_path_factory):
    """``(gen.vdb, reference arrays)`` written by the OpenVDB library, or a skip."""
    if not Path(SYSTEM_PYTHON).is_file():
        pytest.skip(f"{SYSTEM_PYTHON} is absent")
    probe = subprocess.run([SYSTEM_PYTHON, "-c", "import pyopenvdb"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip("the system Python has no pyopenvdb (apt-get install python3-openvdb)")
    out = tmp_path_factory.mktemp("openvdb")
    subprocess.run([SYSTEM_PYTHON, "-c", _GEN_SCRIPT, str(out)], check=True, timeout=120)
    with np.load(out / "gen_ref.npz") as z:
        ref = {k: z[k] for k in z.files}
    return out / "gen.vdb", ref


@pytest.mark.parametrize("name", ["density", "inactive", "levelset", "half", "scaled"])
def test_matches_openvdb_copy_to_array(openvdb_files, name):
    path, ref = openvdb_files
    g = read_vdb(path, name)
    want = ref[name + ".dense"]
    if name == "half":
        # stored as half floats: what comes back is OpenVDB's value rounded to half
        assert g.saved_as_half
        want = want.astype(np.float16).astype(np.float32)
    np.testing.assert_array_equal(g.index_min, ref[name + ".lo"])
    np.testing.assert_array_equal(g.index_max, ref[name + ".hi"])
    np.testing.assert_array_equal(g.dense, want)
    np.testing.assert_array_equal(g.active_mask, ref[name + ".active"])
    assert g.active_voxel_count == int(ref[name + ".count"]) == g.metadata["file_voxel_count"]
    assert g.background == float(ref[name + ".background"])
    np.testing.assert_allclose(g.translation, ref[name + ".origin"], rtol=1e-12)
    np.testing.assert_allclose(g.voxel_size + g.translation, ref[name + ".unit"], rtol=1e-12)


def test_openvdb_tiles_levelset_and_transform(openvdb_files):
    path, _ = openvdb_files
    assert read_vdb(path, "density").tile_count >= 2  # 8^3 and 128^3 tiles
    ls = read_vdb(path, "levelset")
    assert ls.background == 1.5 and ls.dense.min() < 0  # -background inside
    with pytest.raises(ShfitIOError, match="negative"):
        load_volume(path, grid="levelset")
    sc = read_vdb(path, "scaled")
    assert sc.map_type == "ScaleTranslateMap"
    np.testing.assert_allclose(sc.voxel_size, [0.5, 2, 3])
    v = load_volume(path, grid="scaled")
    np.testing.assert_allclose(np.asarray(v.bbox_min), (sc.index_min - 0.5) * [0.5, 2, 3]
                               + [1, 2, 3], rtol=1e-6)


def test_openvdb_grid_list(openvdb_files):
    path, _ = openvdb_files
    names = dict(list_vdb_grids(path))
    assert names["half"] == "Tree_float_5_4_3_HalfFloat" and names["velocity"] == "Tree_vec3s_5_4_3"


@pytest.mark.parametrize(
    "grid, msg",
    [
        ("rotated", "rotation"),
        ("velocity", "unsupported type 'Tree_vec3s"),
        ("mask", "unsupported type 'Tree_bool"),
        ("huge", "too large"),
        ("nope", "no grid named 'nope'.*'velocity'"),
    ],
)
def test_openvdb_errors(openvdb_files, grid, msg):
    path, _ = openvdb_files
    with pytest.raises(ShfitIOError, match=msg) as e:
        read_vdb(path, grid)
    assert str(path) in str(e.value)


def test_openvdb_empty_grid(openvdb_files):
    path, _ = openvdb_files
    empty = read_vdb(path, "empty")
    assert empty.shape == (0, 0, 0) and empty.active_voxel_count == 0
    with pytest.raises(ShfitIOError, match="no active voxels"):
        load_volume(path, grid="empty")


# ---------------------------------------------------------------------------------------
# 3. Tiny files written here: zip / none / raw chunks, double trees
# ---------------------------------------------------------------------------------------


def _mask_bytes(mask: np.ndarray) -> bytes:
    return np.packbits(mask.astype(np.uint8), bitorder="little").tobytes()


def _vstr(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def _write_vdb(path: Path, leaves: dict, *, compression: int, value_type="float",
               half=False, raw_chunks=False, background=0.0,
               transform=("UniformScaleMap", (2.0, 2.0, 2.0), (0.0, 0.0, 0.0))):
    """A minimal one-grid OpenVDB file (version 224, Tree_<type>_5_4_3).

    ``leaves`` maps leaf origins (multiples of 8 inside [0, 128)^3, one level-1 and one
    level-2 node) to ``(values (8,8,8), active (8,8,8) bool)``. Leaves are written with
    mask code 0 (inactive = background) when every inactive value is the background,
    else code 6 (all values).
    """
    vdt = np.dtype("<f4" if value_type == "float" else "<f8")
    sdt = np.dtype("<f2") if half else vdt

    def chunk(arr: np.ndarray) -> bytes:
        data = np.ascontiguousarray(arr, sdt).tobytes()
        if half and arr.size == 0:
            return b""
        if compression & 1:
            if raw_chunks:
                return struct.pack("<q", -len(data)) + data
            z = zlib.compress(data)
            return struct.pack("<q", len(z)) + z
        return data

    def values(vals: np.ndarray, active: np.ndarray) -> bytes:
        flat, on = vals.reshape(-1), active.reshape(-1)
        if compression & 2 and np.all(flat[~on] == background):
            return b"\x00" + chunk(flat[on])
        return b"\x06" + chunk(flat)

    def internal(log2, child_offsets):
        n = 1 << (3 * log2)
        cm = np.zeros(n, bool)
        cm[child_offsets] = True
        vm = np.zeros(n, bool)
        return _mask_bytes(cm) + _mask_bytes(vm) + values(np.zeros(n), vm)

    origins = sorted(leaves)
    assert all(0 <= c < 128 and c % 8 == 0 for o in origins for c in o)
    offs4 = [(o[0] // 8) * 256 + (o[1] // 8) * 16 + o[2] // 8 for o in origins]
    topo = struct.pack("<i", 1) + np.array([background], vdt).tobytes()
    topo += struct.pack("<II", 0, 1) + struct.pack("<3i", 0, 0, 0)
    topo += internal(5, [0]) + internal(4, sorted(offs4))
    by_off = dict(zip(offs4, origins, strict=True))
    topo += b"".join(_mask_bytes(leaves[by_off[k]][1]) for k in sorted(by_off))
    bufs = b"".join(_mask_bytes(leaves[by_off[k]][1]) + values(*leaves[by_off[k]])
                    for k in sorted(by_off))
    count = sum(int(a.sum()) for _, a in leaves.values())
    meta = struct.pack("<i", 2)
    meta += _vstr("class") + _vstr("string") + _vstr("fog volume")
    meta += _vstr("file_voxel_count") + _vstr("int64") + struct.pack("<Iq", 8, count)
    mtype, scale, trans = transform
    xf = _vstr(mtype)
    if "Translate" in mtype:
        xf += struct.pack("<3d", *trans)
    s = np.asarray(scale, np.float64)
    xf += np.concatenate([s, np.abs(s), 1 / s, 1 / s**2, 0.5 / s]).astype("<f8").tobytes()
    grid = struct.pack("<I", compression) + meta + xf + topo + bufs

    gtype = f"Tree_{value_type}_5_4_3" + ("_HalfFloat" if half else "")
    head = struct.pack("<qIIIB", 0x56444220, 224, 10, 0, 1) + b"0" * 36
    head += struct.pack("<i", 0) + struct.pack("<i", 1)
    desc = _vstr("density") + _vstr(gtype) + _vstr("")
    gpos = len(head) + len(desc) + 24
    desc += struct.pack("<qqq", gpos, gpos, gpos + len(grid))
    path.write_bytes(head + desc + grid)
    return path


def _random_leaves(rng, n=5, inactive_junk=False):
    origins = {tuple(int(c) for c in 8 * rng.integers(0, 16, size=3)) for _ in range(n)}
    leaves = {}
    for o in origins:
        active = rng.random((8, 8, 8)) < 0.4
        vals = np.where(active, rng.random((8, 8, 8)), 0.0)
        if inactive_junk:
            vals = np.where(active, vals, rng.random((8, 8, 8)))
        leaves[o] = (vals, active)
    return leaves


def _expected_dense(leaves, background=0.0):
    on = np.concatenate([np.argwhere(a) + np.array(o) for o, (_, a) in leaves.items()])
    lo, hi = on.min(axis=0), on.max(axis=0)
    dense = np.full(hi - lo + 1, background)
    active = np.zeros(hi - lo + 1, bool)
    for o, (v, a) in leaves.items():
        a0, b0 = np.maximum(o, lo), np.minimum(np.array(o) + 8, hi + 1)
        if np.all(b0 > a0):
            dst = tuple(slice(x - l, y - l) for x, y, l in zip(a0, b0, lo, strict=True))
            src = tuple(slice(x - p, y - p) for x, y, p in zip(a0, b0, o, strict=True))
            dense[dst], active[dst] = v[src], a[src]
    return dense, active, lo, hi


@pytest.mark.parametrize(
    "compression,raw_chunks,half,value_type,junk",
    [
        (0x1 | 0x2, False, False, "float", False),  # zip + active mask
        (0x1 | 0x2, True, False, "float", True),  # zip chunks stored raw, code 6
        (0x1, False, False, "double", False),  # zip, no mask compression
        (0x0, False, False, "float", True),  # no compression at all
        (0x2, False, True, "float", False),  # half, active mask
        (0x1 | 0x2, False, True, "double", True),  # half double, zip
    ],
)
def test_synthetic_vdb_roundtrip(tmp_path, compression, raw_chunks, half, value_type, junk):
    rng = np.random.default_rng(7)
    leaves = _random_leaves(rng, inactive_junk=junk)
    path = _write_vdb(tmp_path / "t.vdb", leaves, compression=compression, half=half,
                      raw_chunks=raw_chunks, value_type=value_type)
    g = read_vdb(path)
    dense, active, lo, hi = _expected_dense(leaves)
    dt = np.float32 if value_type == "float" else np.float64
    if half:
        dense = dense.astype(np.float16)
    assert g.dense.dtype == dt and g.value_type == value_type
    np.testing.assert_array_equal(g.index_min, lo)
    np.testing.assert_array_equal(g.index_max, hi)
    np.testing.assert_array_equal(g.dense, dense.astype(dt))
    np.testing.assert_array_equal(g.active_mask, active)
    assert g.active_voxel_count == g.metadata["file_voxel_count"]


def test_synthetic_vdb_negative_scale_and_translation(tmp_path):
    rng = np.random.default_rng(3)
    leaves = _random_leaves(rng, n=3)
    path = _write_vdb(tmp_path / "t.vdb", leaves, compression=0x2,
                      transform=("ScaleTranslateMap", (-1.0, 0.5, 2.0), (10.0, 0.0, -4.0)))
    g = read_vdb(path)
    v = load_volume(path)
    lo, hi = g.index_min, g.index_max
    # x has a negative scale: the world box runs from index_max's outer face
    np.testing.assert_allclose(np.asarray(v.bbox_min), [-(hi[0] + 0.5) + 10,
                               (lo[1] - 0.5) * 0.5, (lo[2] - 0.5) * 2 - 4], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(v.bbox_max), [-(lo[0] - 0.5) + 10,
                               (hi[1] + 0.5) * 0.5, (hi[2] + 0.5) * 2 - 4], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(v.density), g.dense[::-1].astype(np.float32))


def test_unsupported_transform_and_bad_chunk(tmp_path):
    rng = np.random.default_rng(4)
    leaves = _random_leaves(rng, n=2)
    path = _write_vdb(tmp_path / "t.vdb", leaves, compression=0x3,
                      transform=("NonlinearFrustumMap", (1.0, 1.0, 1.0), (0, 0, 0)))
    with pytest.raises(ShfitIOError, match="unsupported transform 'NonlinearFrustumMap'"):
        read_vdb(path)
    path = _write_vdb(tmp_path / "z.vdb", leaves, compression=0x3)
    raw = bytearray(path.read_bytes())
    at = raw.rindex(b"\x78\x9c")  # the last zlib stream header: garble it
    raw[at:at + 8] = b"\xff" * 8
    path.write_bytes(bytes(raw))
    with pytest.raises(ShfitIOError, match="zip chunk"):
        read_vdb(path)


def test_missing_blosc_is_a_clear_error(tmp_path, monkeypatch):
    import sys

    src = H.shared_file("wdas_cloud_sixteenth_blosc.vdb")
    monkeypatch.setitem(sys.modules, "blosc", None)  # import blosc -> ImportError
    with pytest.raises(ShfitIOError, match="install the 'blosc' package"):
        read_vdb(src)
