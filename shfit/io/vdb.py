"""OpenVDB (``.vdb``) reader: `read_vdb` gives a dense `VDBGrid`; `list_vdb_grids`.

`read_vdb` is a pure-numpy reader for OpenVDB files of format versions 222-224
(OpenVDB 3.x-12.x, Houdini 16+): scalar ``float`` / ``double`` trees of any node
configuration (``Tree_float_5_4_3`` and friends), optionally saved as half floats
(``..._HalfFloat``); no / zip (zlib) / Blosc compression, with or without
active-mask compression; linear transforms without rotation (uniform or per-axis scale,
with or without translation, or an axis-aligned ``AffineMap``). It returns a `VDBGrid`
holding the dense values of the active voxel bounding box. There is no specification of
the format beyond the OpenVDB library's source; the byte layout followed here is:

* header: int64 magic ``0x56444220``, uint32 file version, uint32 library major/minor,
  uint8 "has grid offsets", 36-byte ASCII UUID, file metadata, int32 grid count, then
  per grid a descriptor (name, type, instance-parent name, int64 grid/block/end offsets);
* grid: uint32 compression flags (``ZIP=1``, ``ACTIVE_MASK=2``, ``BLOSC=4``), metadata,
  transform (map type name + doubles), then the tree *topology* (root background and
  tiles, then every internal node's child mask, value mask and tile values, and every
  leaf's value mask), then the tree *buffers* (every leaf's value mask and voxel values,
  depth first, root children in ascending coordinate order);
* value arrays go through "readCompressedValues": one metadata byte saying how inactive
  values are restored (0..6, see ``_MASK_*``), up to two full-precision inactive values,
  an optional selection bitmask, then the active values (all values for code 6 or
  without active-mask compression), half floats when the grid was saved as half, each
  compressed chunk preceded by an int64 byte count (``<= 0``: stored raw, ``-count``
  bytes). A half-float chunk with no values is not written at all.

`shfit.io.volumes.load_volume` reads ``.vdb`` density volumes through `read_vdb` and
`VDBGrid.world_dense`.
"""

from __future__ import annotations

import os
import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shfit.io.files import ShfitIOError

__all__ = ["VDBGrid", "list_vdb_grids", "read_vdb"]


_VDB_MAGIC = 0x56444220
_VDB_MIN_VERSION = 222  # OPENVDB_FILE_VERSION_NODE_MASK_COMPRESSION: per-grid compression
_VDB_MAX_VERSION = 224  # OPENVDB_FILE_VERSION_MULTIPASS_IO (current as of OpenVDB 12)
_VDB_UUID_LEN = 36

_COMPRESS_ZIP = 0x1
_COMPRESS_ACTIVE_MASK = 0x2
_COMPRESS_BLOSC = 0x4

# Per-node "metadata" byte of readCompressedValues: how inactive values are restored.
_MASK_NO_MASK_OR_INACTIVE_VALS = 0  # all inactive = +background
_MASK_NO_MASK_AND_MINUS_BG = 1  # all inactive = -background
_MASK_NO_MASK_AND_ONE_INACTIVE_VAL = 2  # all inactive = one stored value
_MASK_MASK_AND_NO_INACTIVE_VALS = 3  # selection mask picks -background / +background
_MASK_MASK_AND_ONE_INACTIVE_VAL = 4  # selection mask picks stored value / +background
_MASK_MASK_AND_TWO_INACTIVE_VALS = 5  # selection mask picks between two stored values
_MASK_NO_MASK_AND_ALL_VALS = 6  # every value stored, no mask compression

_GRID_NAME_SEP = "\x1e"  # GridDescriptor: unique names are "name\x1eN"
_HALF_SUFFIX = "_HalfFloat"
_TREE_RE = re.compile(r"^Tree_(?P<type>[A-Za-z0-9]+)_(?P<dims>\d+(?:_\d+)*)$")
_VALUE_DTYPES = {"float": np.dtype("<f4"), "double": np.dtype("<f8")}

_META_SCALARS = {
    "bool": "<?",
    "int32": "<i4",
    "int64": "<i8",
    "float": "<f4",
    "double": "<f8",
}
_META_VECTORS = {
    f"vec{n}{c}": (n, {"i": "<i4", "s": "<f4", "d": "<f8"}[c]) for n in (2, 3, 4) for c in "isd"
}
_META_VECTORS.update({"mat4s": (16, "<f4"), "mat4d": (16, "<f8")})

# A dense array larger than this is refused (float32 + bool mask: 5 bytes a voxel).
_MAX_DENSE_VOXELS = 1 << 28


@dataclass(frozen=True, eq=False)
class VDBGrid:
    """One OpenVDB grid, densified over its active voxel bounding box.

    Attributes:
        path: the file it came from.
        name: the grid name.
        value_type: ``"float"`` or ``"double"``.
        saved_as_half: True when the file stored values as 16-bit half floats.
        file_version: OpenVDB file format version (222..224).
        library_version: ``(major, minor)`` of the OpenVDB library that wrote the file.
        compression: the grid's compression flags (``1`` zip, ``2`` active mask,
            ``4`` blosc), and ``compression_str`` the same in words.
        background: the tree's background value.
        dense: ``(nx, ny, nz)`` values (float32, or float64 for double grids) at index
            ``index_min + [i, j, k]``: every voxel's value in the tree, active or not
            (inactive voxels normally hold the background, 0 for fog volumes; tiles are
            filled with their values), as OpenVDB's ``copyToDense`` gives.
        active_mask: ``(nx, ny, nz)`` bool, True at active voxels (active tiles included).
        index_min, index_max: ``(3,)`` int64 inclusive active voxel bbox in index space.
        map_type: the transform's map type (e.g. ``"UniformScaleMap"``).
        voxel_size: ``(3,)`` float64 scale of the index-to-world map (its sign is kept;
            a voxel's world size is ``abs(voxel_size)``).
        translation: ``(3,)`` float64; voxel ``ijk``'s centre is
            ``ijk * voxel_size + translation`` in world space.
        metadata: the grid's metadata (``file_bbox_min``, ``file_voxel_count``, ``class``
            ...), values decoded to Python scalars/tuples (unknown types as bytes).
        file_metadata: the file-level metadata.
        leaf_count, tile_count: number of leaf nodes and of (non-background or active)
            tiles in the tree.
    """

    path: Path
    name: str
    value_type: str
    saved_as_half: bool
    file_version: int
    library_version: tuple[int, int]
    compression: int
    background: float
    dense: np.ndarray
    active_mask: np.ndarray
    index_min: np.ndarray
    index_max: np.ndarray
    map_type: str
    voxel_size: np.ndarray
    translation: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    file_metadata: dict[str, Any] = field(default_factory=dict)
    leaf_count: int = 0
    tile_count: int = 0

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.dense.shape)

    @property
    def active_voxel_count(self) -> int:
        return int(np.count_nonzero(self.active_mask))

    @property
    def compression_str(self) -> str:
        if self.compression == 0:
            return "none"
        parts = [n for b, n in ((_COMPRESS_ZIP, "zip"), (_COMPRESS_BLOSC, "blosc"),
                                (_COMPRESS_ACTIVE_MASK, "active values")) if self.compression & b]
        return " + ".join(parts)

    def world_dense(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(density (nx, ny, nz), bbox_min (3,), bbox_max (3,))`` in world space.

        The box is the cell-centred extent of the active index bbox through the
        transform; an axis with a negative scale is flipped so that index 0 is the
        world-space minimum.
        """
        s, t = self.voxel_size, self.translation
        a = (self.index_min - 0.5) * s + t
        b = (self.index_max + 0.5) * s + t
        d = self.dense
        for ax in range(3):
            if s[ax] < 0:
                d = np.flip(d, axis=ax)
        return np.ascontiguousarray(d), np.minimum(a, b), np.maximum(a, b)


class _Stream:
    """Little-endian reader over the bytes of one file, with bounds-checked reads."""

    __slots__ = ("buf", "pos", "path")

    def __init__(self, data: bytes, path: Path):
        self.buf = memoryview(data)
        self.pos = 0
        self.path = path

    def fail(self, msg: str):
        raise ShfitIOError(f"{self.path}: {msg}")

    def take(self, n: int, what: str) -> memoryview:
        if n < 0 or self.pos + n > len(self.buf):
            self.fail(
                f"truncated or corrupt file: reading {what} needs {n} bytes at offset"
                f" {self.pos}, but the file has {len(self.buf)} bytes"
            )
        v = self.buf[self.pos:self.pos + n]
        self.pos += n
        return v

    def seek(self, pos: int, what: str):
        if not 0 <= pos <= len(self.buf):
            self.fail(f"corrupt file: {what} offset {pos} lies outside the file "
                      f"({len(self.buf)} bytes)")
        self.pos = pos

    def unpack(self, fmt: str, what: str):
        st = struct.Struct("<" + fmt)
        return st.unpack(self.take(st.size, what))

    def u8(self, what):
        return self.unpack("B", what)[0]

    def i32(self, what):
        return self.unpack("i", what)[0]

    def u32(self, what):
        return self.unpack("I", what)[0]

    def i64(self, what):
        return self.unpack("q", what)[0]

    def string(self, what) -> str:
        n = self.u32(f"length of {what}")
        if n > len(self.buf) - self.pos:
            self.fail(f"truncated or corrupt file: {what} claims {n} bytes at offset {self.pos}")
        return bytes(self.take(n, what)).decode("utf-8", errors="replace")

    def array(self, count: int, dtype, what) -> np.ndarray:
        dt = np.dtype(dtype)
        return np.frombuffer(self.take(count * dt.itemsize, what), dt, count=count)

    def mask(self, nbits: int, what) -> np.ndarray:
        """A NodeMask: ``nbits/64`` little-endian uint64 words, bit i of the mask is bit
        ``i % 64`` of word ``i // 64``."""
        b = np.frombuffer(self.take(nbits // 8, what), np.uint8)
        return np.unpackbits(b, bitorder="little").view(bool)


def _decode_meta(typ: str, raw: bytes):
    if typ == "string":
        return raw.decode("utf-8", errors="replace")
    if typ in _META_SCALARS:
        dt = np.dtype(_META_SCALARS[typ])
        if len(raw) == dt.itemsize:
            return np.frombuffer(raw, dt)[0].item()
    elif typ in _META_VECTORS:
        n, dt = _META_VECTORS[typ]
        dt = np.dtype(dt)
        if len(raw) == n * dt.itemsize:
            v = tuple(np.frombuffer(raw, dt).tolist())
            return tuple(v[i:i + 4] for i in range(0, 16, 4)) if n == 16 else v
    return bytes(raw)  # unknown type (e.g. "__delayedload") or unexpected size


def _read_metamap(s: _Stream, what: str) -> dict[str, Any]:
    count = s.i32(f"{what} count")
    if count < 0:
        s.fail(f"corrupt file: negative {what} count {count}")
    meta = {}
    for _ in range(count):
        name = s.string(f"{what} name")
        typ = s.string(f"type of {what} {name!r}")
        size = s.u32(f"size of {what} {name!r}")
        meta[name] = _decode_meta(typ, bytes(s.take(size, f"value of {what} {name!r}")))
    return meta


@dataclass
class _Descriptor:
    name: str
    unique_name: str
    grid_type: str
    half: bool
    instance_parent: str
    grid_pos: int
    block_pos: int
    end_pos: int


def _read_header(s: _Stream) -> dict:
    magic = s.i64("magic number")
    if magic != _VDB_MAGIC:
        s.fail(f"not an OpenVDB file (magic number {magic:#x}, expected {_VDB_MAGIC:#x})")
    version = s.u32("file version")
    if not _VDB_MIN_VERSION <= version <= _VDB_MAX_VERSION:
        s.fail(
            f"unsupported OpenVDB file version {version}; this reader handles versions"
            f" {_VDB_MIN_VERSION}-{_VDB_MAX_VERSION}"
        )
    lib = (s.u32("library major version"), s.u32("library minor version"))
    has_offsets = s.u8("grid-offsets flag") != 0
    uuid = bytes(s.take(_VDB_UUID_LEN, "UUID")).decode("ascii", errors="replace")
    return dict(version=version, library=lib, has_offsets=has_offsets, uuid=uuid)


def _read_descriptor(s: _Stream) -> _Descriptor:
    unique = s.string("grid name")
    gtype = s.string(f"type of grid {unique!r}")
    half = gtype.endswith(_HALF_SUFFIX)
    if half:
        gtype = gtype[: -len(_HALF_SUFFIX)]
    parent = s.string(f"instance parent of grid {unique!r}")
    gpos, bpos, epos = s.unpack("qqq", f"offsets of grid {unique!r}")
    return _Descriptor(unique.split(_GRID_NAME_SEP)[0], unique, gtype, half, parent,
                       gpos, bpos, epos)


def _read_file_index(path: Path) -> tuple[_Stream, dict, dict, list[_Descriptor]]:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ShfitIOError(f"{path}: cannot read ({e.strerror or e})") from e
    s = _Stream(data, path)
    head = _read_header(s)
    fmeta = _read_metamap(s, "file metadata")
    if not head["has_offsets"]:
        s.fail("OpenVDB stream without grid offsets is not supported (write it with File)")
    count = s.i32("grid count")
    if count < 0:
        s.fail(f"corrupt file: negative grid count {count}")
    descs = []
    for _ in range(count):
        d = _read_descriptor(s)
        if not (s.pos <= d.grid_pos <= d.block_pos <= d.end_pos <= len(s.buf)):
            s.fail(
                f"truncated or corrupt file: grid {d.unique_name!r} spans bytes"
                f" {d.grid_pos}..{d.end_pos}, file has {len(s.buf)}"
            )
        descs.append(d)
        s.seek(d.end_pos, f"end of grid {d.unique_name!r}")
    return s, head, fmeta, descs


def list_vdb_grids(path: str | os.PathLike) -> list[tuple[str, str]]:
    """``[(name, type), ...]`` of the grids in an OpenVDB file (type with ``_HalfFloat``
    when saved as half)."""
    _, _, _, descs = _read_file_index(Path(path))
    return [(d.name, d.grid_type + (_HALF_SUFFIX if d.half else "")) for d in descs]


def _read_transform(s: _Stream, gname: str):
    mtype = s.string(f"transform type of grid {gname!r}")
    zero, one = np.zeros(3), np.ones(3)
    if mtype in ("UniformScaleMap", "ScaleMap"):
        v = np.asarray(s.unpack("15d", f"{mtype} of grid {gname!r}"))
        return mtype, v[0:3], zero
    if mtype in ("UniformScaleTranslateMap", "ScaleTranslateMap"):
        v = np.asarray(s.unpack("18d", f"{mtype} of grid {gname!r}"))
        return mtype, v[3:6], v[0:3]
    if mtype == "TranslationMap":
        return mtype, one, np.asarray(s.unpack("3d", f"{mtype} of grid {gname!r}"))
    if mtype == "AffineMap":
        # Row-vector convention: world = [i j k 1] @ M, translation in the last row.
        m = np.asarray(s.unpack("16d", f"{mtype} of grid {gname!r}")).reshape(4, 4)
        lin = m[:3, :3]
        if np.any(lin - np.diag(np.diag(lin))) or np.any(m[:3, 3]) or m[3, 3] != 1:
            s.fail(f"grid {gname!r} has an AffineMap with rotation, shear or projection;"
                   " only axis-aligned transforms are supported")
        return mtype, np.diag(lin).copy(), m[3, :3].copy()
    s.fail(
        f"grid {gname!r} has an unsupported transform {mtype!r}; supported: UniformScaleMap,"
        " UniformScaleTranslateMap, ScaleMap, ScaleTranslateMap, TranslationMap, and"
        " axis-aligned AffineMap"
    )


class _TreeReader:
    """Reads one grid's tree (topology pass, then buffer pass) into flat lists."""

    def __init__(self, s: _Stream, gname: str, log2dims: list[int], dtype: np.dtype,
                 half: bool, compression: int):
        self.s, self.gname = s, gname
        self.log2 = log2dims  # internal levels from the top, then the leaf
        # totals[l]: log2 of the edge (in voxels) of a node at depth l
        self.totals = [sum(log2dims[i:]) for i in range(len(log2dims))]
        self.dtype = dtype
        self.half = half
        self.compression = compression
        self.background = dtype.type(0)
        self.tiles: list[tuple[np.ndarray, int, float, bool]] = []  # origin, edge, value, on
        self.leaf_origins: list[np.ndarray] = []
        self.leaf_masks: list[np.ndarray] = []  # each leaf's packed topology value mask
        self.root_children: list[tuple[tuple[int, int, int], list[int]]] = []

    # -- values ---------------------------------------------------------------------
    def _read_chunk(self, count: int, what: str) -> np.ndarray:
        """``count`` stored values (half or full), decompressed."""
        s = self.s
        dt = np.dtype("<f2") if self.half else self.dtype
        if self.half and count < 1:
            return np.zeros(0, dt)  # HalfReader writes nothing for an empty chunk
        nbytes = count * dt.itemsize
        comp = self.compression
        if comp & (_COMPRESS_BLOSC | _COMPRESS_ZIP):
            kind = "blosc" if comp & _COMPRESS_BLOSC else "zip"
            n = s.i64(f"{kind} chunk size of {what}")
            if n <= 0:
                if -n != nbytes:
                    s.fail(f"corrupt file: {what} at offset {s.pos} holds {-n} raw bytes,"
                           f" expected {nbytes}")
                raw = bytes(s.take(-n, what))
            else:
                packed = bytes(s.take(n, f"{kind}-compressed {what}"))
                raw = _blosc_decompress(packed, s) if kind == "blosc" else _unzip(packed, s)
                if len(raw) != nbytes:
                    s.fail(f"corrupt file: {kind} chunk of {what} at offset {s.pos}"
                           f" decompressed to {len(raw)} bytes, expected {nbytes}")
        else:
            raw = s.take(nbytes, what)
        return np.frombuffer(raw, dt, count=count)

    def read_values(self, nvalues: int, value_mask: np.ndarray, what: str) -> np.ndarray:
        """readCompressedValues: ``(nvalues,)`` values in this grid's dtype."""
        s = self.s
        code = s.u8(f"mask-compression byte of {what}")
        if code > _MASK_NO_MASK_AND_ALL_VALS:
            s.fail(f"corrupt file: mask-compression byte {code} of {what} at offset"
                   f" {s.pos - 1} (expected 0..6)")
        bg = self.background
        inactive1 = bg
        inactive0 = bg if code == _MASK_NO_MASK_OR_INACTIVE_VALS else -bg
        if code in (_MASK_NO_MASK_AND_ONE_INACTIVE_VAL, _MASK_MASK_AND_ONE_INACTIVE_VAL,
                    _MASK_MASK_AND_TWO_INACTIVE_VALS):
            # inactive values are stored at full precision, even in half-float grids
            inactive0 = s.array(1, self.dtype, f"inactive value of {what}")[0]
            if code == _MASK_MASK_AND_TWO_INACTIVE_VALS:
                inactive1 = s.array(1, self.dtype, f"second inactive value of {what}")[0]
        selection = None
        if code in (_MASK_MASK_AND_NO_INACTIVE_VALS, _MASK_MASK_AND_ONE_INACTIVE_VAL,
                    _MASK_MASK_AND_TWO_INACTIVE_VALS):
            selection = s.mask(nvalues, f"selection mask of {what}")
        count = nvalues
        if self.compression & _COMPRESS_ACTIVE_MASK and code != _MASK_NO_MASK_AND_ALL_VALS:
            count = int(np.count_nonzero(value_mask))
        vals = self._read_chunk(count, f"values of {what}")
        if count == nvalues:
            return vals.astype(self.dtype)
        if selection is None:
            out = np.full(nvalues, inactive0, self.dtype)
        else:
            out = np.where(selection, self.dtype.type(inactive1), self.dtype.type(inactive0))
        out[value_mask] = vals
        return out

    # -- topology ------------------------------------------------------------------
    def read_topology(self):
        s, g = self.s, self.gname
        buffer_count = s.i32(f"buffer count of grid {g!r}")
        if buffer_count != 1:
            s.fail(f"grid {g!r} has {buffer_count} buffers per leaf; only 1 is supported")
        self.background = s.array(1, self.dtype, f"background of grid {g!r}")[0]
        ntiles = s.u32(f"root tile count of grid {g!r}")
        nchildren = s.u32(f"root child count of grid {g!r}")
        edge = 1 << self.totals[0]
        tile_rec = np.dtype([("xyz", "<i4", 3), ("v", self.dtype), ("on", "u1")])
        if ntiles:
            recs = np.frombuffer(
                s.take(ntiles * tile_rec.itemsize, f"root tiles of grid {g!r}"), tile_rec)
            for r in recs:
                self._add_tile(r["xyz"].astype(np.int64), edge, r["v"], bool(r["on"]))
        for _ in range(nchildren):
            origin = np.asarray(s.unpack("3i", f"root child origin of grid {g!r}"), np.int64)
            first = len(self.leaf_origins)
            self._read_internal_topology(0, origin)
            self.root_children.append((tuple(origin.tolist()),
                                       list(range(first, len(self.leaf_origins)))))

    def _add_tile(self, origin, edge, value, active):
        if active or value != self.background:
            self.tiles.append((origin, edge, value, active))

    def _read_internal_topology(self, level: int, origin: np.ndarray):
        s = self.s
        log2 = self.log2[level]
        n = 1 << (3 * log2)
        child_total = self.totals[level + 1]
        what = f"level-{len(self.log2) - 1 - level} node at {tuple(origin.tolist())}"
        child_mask = s.mask(n, f"child mask of {what}")
        value_mask = s.mask(n, f"value mask of {what}")
        values = self.read_values(n, value_mask, f"tile values of {what}")
        dim = 1 << log2

        def offsets(idx):  # the origins of the children/tiles at flat indices ``idx``
            idx = idx.astype(np.int64)
            local = np.stack([idx >> (2 * log2), (idx >> log2) & (dim - 1), idx & (dim - 1)],
                             -1)
            return origin + (local << child_total)

        tile_idx = np.nonzero(~child_mask & (value_mask | (values != self.background)))[0]
        for i, o in zip(tile_idx, offsets(tile_idx), strict=True):
            self._add_tile(o, 1 << child_total, values[i], bool(value_mask[i]))
        leaf_level = level + 1 == len(self.log2) - 1
        for o in offsets(np.nonzero(child_mask)[0]):
            if leaf_level:
                # kept packed (a bit a voxel): the active bbox is known before the buffers
                self.leaf_masks.append(np.frombuffer(s.take(
                    (1 << (3 * self.log2[-1])) // 8, f"leaf value mask under {what}"),
                    np.uint8))
                self.leaf_origins.append(o)
            else:
                self._read_internal_topology(level + 1, o)

    # -- buffers -------------------------------------------------------------------
    def read_buffers(self, write):
        """Every leaf's value mask and voxel values, each handed to ``write(leaf index,
        mask (n,) bool, values (n,))`` as it is read (nothing is kept)."""
        n = 1 << (3 * self.log2[-1])
        for _, leaves in sorted(self.root_children, key=lambda c: c[0]):
            for li in leaves:
                what = f"leaf at {tuple(self.leaf_origins[li].tolist())}"
                pos = self.s.pos
                m = self.s.mask(n, f"value mask of {what}")
                if bytes(self.s.buf[pos:self.s.pos]) != self.leaf_masks[li].tobytes():
                    self.s.fail(f"corrupt file: the value mask of the {what} at offset {pos}"
                                " differs from the one in the tree's topology")
                write(li, m, self.read_values(n, m, f"voxels of {what}"))


def _blosc_decompress(packed: bytes, s: _Stream) -> bytes:
    try:
        import blosc  # optional codec: only Blosc-compressed files need it
    except ImportError:
        s.fail("this grid is Blosc-compressed; install the 'blosc' package to read it")
    try:
        return blosc.decompress(packed)
    except Exception as e:  # noqa: BLE001 - blosc raises various types on bad input
        s.fail(f"corrupt file: Blosc chunk before offset {s.pos} does not decompress ({e})")


def _unzip(packed: bytes, s: _Stream) -> bytes:
    try:
        return zlib.decompress(packed)
    except zlib.error as e:
        s.fail(f"corrupt file: zip chunk before offset {s.pos} does not decompress ({e})")


def read_vdb(path: str | os.PathLike, grid: str = "density") -> VDBGrid:
    """Read one scalar grid of an OpenVDB file into a dense `VDBGrid`.

    Args:
        path: the ``.vdb`` file (format version 222..224).
        grid: the grid's name; the first grid of that name is read.

    Returns:
        A `VDBGrid` whose ``dense`` and ``active_mask`` ``(nx, ny, nz)`` cover the active
        voxel bbox ``index_min..index_max`` (inclusive), x, y, z order, the file's axes.
        A grid with no active voxels gives empty ``(0, 0, 0)`` arrays.

    Raises:
        ShfitIOError: the file is missing, truncated or corrupt, not an OpenVDB file, of
            an unsupported version, grid type or transform, or has no grid ``grid``
            (the message lists the grids it has).
    """
    path = Path(path)
    s, head, fmeta, descs = _read_file_index(path)
    desc = next((d for d in descs if d.name == grid), None)
    if desc is None:
        avail = ", ".join(f"{d.name!r} ({d.grid_type})" for d in descs) or "none"
        s.fail(f"no grid named {grid!r}; the file has: {avail}")
    m = _TREE_RE.match(desc.grid_type)
    if m is None or m["type"] not in _VALUE_DTYPES:
        s.fail(
            f"grid {grid!r} has unsupported type {desc.grid_type!r}; only scalar float and"
            " double trees (e.g. Tree_float_5_4_3, optionally _HalfFloat) are supported"
        )
    if desc.instance_parent:
        s.fail(f"grid {grid!r} is an instance of {desc.instance_parent!r}; instanced grids"
               " are not supported")
    log2dims = [int(x) for x in m["dims"].split("_")]
    if len(log2dims) < 2 or not all(1 <= d <= 12 for d in log2dims) or sum(log2dims) > 30:
        s.fail(f"grid {grid!r} has an implausible tree configuration {desc.grid_type!r}")
    dtype = _VALUE_DTYPES[m["type"]]

    s.seek(desc.grid_pos, f"start of grid {grid!r}")
    compression = s.u32(f"compression flags of grid {grid!r}")
    if compression & ~(_COMPRESS_ZIP | _COMPRESS_ACTIVE_MASK | _COMPRESS_BLOSC):
        s.fail(f"grid {grid!r} has unknown compression flags {compression:#x}")
    meta = _read_metamap(s, f"metadata of grid {grid!r}")
    map_type, scale, translation = _read_transform(s, grid)
    if not (np.all(np.isfinite(scale)) and np.all(scale != 0) and np.all(np.isfinite(translation))):
        s.fail(f"grid {grid!r} has a degenerate transform: scale {scale.tolist()},"
               f" translation {translation.tolist()}")
    tree = _TreeReader(s, grid, log2dims, dtype, desc.half, compression)
    tree.read_topology()
    dense, active, lo, hi = _densify(tree, path)
    if s.pos > desc.end_pos:
        s.fail(f"corrupt file: grid {grid!r} ran past its end offset {desc.end_pos}")
    return VDBGrid(
        path=path,
        name=desc.name,
        value_type=m["type"],
        saved_as_half=desc.half,
        file_version=head["version"],
        library_version=head["library"],
        compression=compression,
        background=float(tree.background),
        dense=dense,
        active_mask=active,
        index_min=lo,
        index_max=hi,
        map_type=map_type,
        voxel_size=scale,
        translation=translation,
        metadata=meta,
        file_metadata=fmeta,
        leaf_count=len(tree.leaf_origins),
        tile_count=len(tree.tiles),
    )


#: Leaves whose unpacked masks `_active_bbox` holds at once (512 bytes each for 8^3
#: leaves, 256 kB a chunk and a few copies): the bbox pass takes O(this), not O(leaves).
_BBOX_CHUNK_LEAVES = 512


def _active_bbox(tree: _TreeReader):
    """The inclusive index bbox ``(lo, hi)`` of the active voxels (leaves' topology
    masks and active tiles), or None when there are none."""
    leaf_dim = 1 << tree.log2[-1]
    los, his = [], []
    for c in range(0, len(tree.leaf_masks), _BBOX_CHUNK_LEAVES):
        packed = np.stack(tree.leaf_masks[c:c + _BBOX_CHUNK_LEAVES])
        m = np.unpackbits(packed, axis=1, bitorder="little").view(bool)
        m = m.reshape(-1, leaf_dim, leaf_dim, leaf_dim)
        has = m.reshape(len(m), -1).any(axis=1)
        if not has.any():
            continue
        oh = np.stack(tree.leaf_origins[c:c + _BBOX_CHUNK_LEAVES])
        mh, oh = (m, oh) if has.all() else (m[has], oh[has])
        lo, hi = np.empty(3, np.int64), np.empty(3, np.int64)
        for ax in range(3):
            occ = mh.any(axis=tuple(a + 1 for a in range(3) if a != ax))  # (L, dim)
            first = occ.argmax(axis=1)
            last = leaf_dim - 1 - occ[:, ::-1].argmax(axis=1)
            lo[ax] = (oh[:, ax] + first).min()
            hi[ax] = (oh[:, ax] + last).max()
        los.append(lo)
        his.append(hi)
    for origin, edge, _, active in tree.tiles:
        if active:
            los.append(origin)
            his.append(origin + edge - 1)
    if not los:
        return None
    return (np.min(np.stack(los), axis=0).astype(np.int64),
            np.max(np.stack(his), axis=0).astype(np.int64))


def _densify(tree: _TreeReader, path: Path):
    """Read the tree's buffers straight into the dense array of its active bbox: the
    dense values and mask are allocated once from the topology, tiles first, then each
    leaf as it is decoded (peak: the dense arrays and one leaf)."""
    leaf_dim = 1 << tree.log2[-1]
    box = _active_bbox(tree)
    if box is None:
        tree.read_buffers(lambda *_: None)  # the buffers still have to check out
        z = np.zeros((0, 0, 0))
        return (z.astype(tree.dtype), z.astype(bool), np.zeros(3, np.int64),
                np.full(3, -1, np.int64))
    lo, hi = box
    shape = tuple((hi - lo + 1).tolist())
    if np.prod(shape, dtype=np.float64) > _MAX_DENSE_VOXELS:
        raise ShfitIOError(
            f"{path}: grid {tree.gname!r} active bbox {lo.tolist()}..{hi.tolist()} is"
            f" {shape} voxels, too large for a dense array (limit {_MAX_DENSE_VOXELS})"
        )
    dense = np.full(shape, tree.background, tree.dtype)
    active = np.zeros(shape, bool)

    def clip(origin, edge):
        a = np.maximum(origin, lo)
        b = np.minimum(origin + edge, hi + 1)
        if np.any(a >= b):
            return None, None
        dst = tuple(slice(int(x), int(y)) for x, y in zip(a - lo, b - lo, strict=True))
        src = tuple(slice(int(x), int(y)) for x, y in zip(a - origin, b - origin, strict=True))
        return dst, src

    for origin, edge, value, on in tree.tiles:
        dst, _ = clip(origin, edge)
        if dst is not None:
            dense[dst] = value
            active[dst] = on

    def write(li, mask, vals):
        dst, src = clip(tree.leaf_origins[li], leaf_dim)
        if dst is not None:
            dense[dst] = vals.reshape(leaf_dim, leaf_dim, leaf_dim)[src]
            active[dst] = mask.reshape(leaf_dim, leaf_dim, leaf_dim)[src]

    tree.read_buffers(write)
    return dense, active, lo, hi
