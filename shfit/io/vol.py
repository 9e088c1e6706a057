"""Mitsuba 3 grid volumes (``.vol``): `read_vol` / `write_vol`, float32, any channels.

`shfit.io.volumes.load_volume` / `save_volume` use these for ``.vol`` density volumes (one
channel); multi-channel grids go through `read_vol` / `write_vol` directly. Writes are
atomic (`shfit.io.volumes.atomic_path`).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from shfit.io.files import ShfitIOError, atomic_path

__all__ = ["read_vol", "write_vol"]


_VOL_HEADER = struct.Struct("<3sBiiiii6f")  # 48 bytes
_VOL_FLOAT32 = 1


def read_vol(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a Mitsuba 3 grid-volume ``.vol`` file (float32 encoding).

    Layout: ``b"VOL"``, uint8 version 3, int32 encoding (1 = float32), int32
    ``xres, yres, zres, channels``, float32 bbox ``xmin ymin zmin xmax ymax zmax``, then
    little-endian float32 data with x fastest:
    ``data[((z * yres + y) * xres + x) * channels + c]``.

    Returns:
        ``(data, bbox_min, bbox_max)``: ``data`` float32 ``(nx, ny, nz)`` for one channel
        or ``(nx, ny, nz, channels)`` otherwise, converted to x, y, z index order;
        ``bbox_min``/``bbox_max`` float64 ``(3,)`` as stored.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ShfitIOError(f"{path}: cannot read ({e.strerror or e})") from e
    if len(raw) < _VOL_HEADER.size:
        raise ShfitIOError(
            f"{path}: truncated .vol file ({len(raw)} bytes, header needs {_VOL_HEADER.size})"
        )
    magic, version, enc, nx, ny, nz, ch, *bbox = _VOL_HEADER.unpack_from(raw)
    if magic != b"VOL":
        raise ShfitIOError(f"{path}: not a Mitsuba .vol file (magic {magic!r}, expected b'VOL')")
    if version != 3:
        raise ShfitIOError(f"{path}: unsupported .vol version {version} (expected 3)")
    if enc != _VOL_FLOAT32:
        raise ShfitIOError(
            f"{path}: unsupported .vol encoding {enc} (only 1 = float32 is supported)"
        )
    if min(nx, ny, nz, ch) < 1:
        raise ShfitIOError(f"{path}: bad .vol resolution {(nx, ny, nz)} x {ch} channels")
    n = nx * ny * nz * ch
    if len(raw) - _VOL_HEADER.size < 4 * n:
        raise ShfitIOError(
            f"{path}: truncated .vol file: {nx}x{ny}x{nz}x{ch} float32 needs"
            f" {_VOL_HEADER.size + 4 * n} bytes, file has {len(raw)}"
        )
    data = np.frombuffer(raw, "<f4", count=n, offset=_VOL_HEADER.size)
    data = data.reshape(nz, ny, nx, ch).transpose(2, 1, 0, 3).astype(np.float32)
    if ch == 1:
        data = data[..., 0]
    data = np.ascontiguousarray(data)
    return data, np.asarray(bbox[:3], np.float64), np.asarray(bbox[3:], np.float64)


def write_vol(path: str | os.PathLike, data, bbox_min, bbox_max) -> None:
    """Write a Mitsuba 3 ``.vol`` file (float32, layout as in `read_vol`), atomically.

    Args:
        data: ``(nx, ny, nz)`` or ``(nx, ny, nz, channels)`` values in x, y, z order.
        bbox_min, bbox_max: ``(3,)`` world extent of the grid (cell corners).
    """
    path = Path(path)
    d = np.asarray(data, dtype=np.float32)
    if d.ndim == 3:
        d = d[..., None]
    if d.ndim != 4 or min(d.shape) < 1:
        raise ShfitIOError(
            f"{path}: .vol data must be (nx, ny, nz) or (nx, ny, nz, C); got shape {d.shape}"
        )
    lo = np.asarray(bbox_min, np.float64).reshape(-1)
    hi = np.asarray(bbox_max, np.float64).reshape(-1)
    if lo.shape != (3,) or hi.shape != (3,):
        raise ShfitIOError(f"{path}: bbox_min and bbox_max must have shape (3,)")
    nx, ny, nz, ch = d.shape
    header = _VOL_HEADER.pack(b"VOL", 3, _VOL_FLOAT32, nx, ny, nz, ch, *lo, *hi)
    body = np.ascontiguousarray(d.transpose(2, 1, 0, 3), dtype="<f4").tobytes()
    with atomic_path(path) as tmp:
        tmp.write_bytes(header + body)
