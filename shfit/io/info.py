"""What a volume file holds, for ``shfit info FILE`` (docs/design.md, command line).

`volume_info` reads an OpenVDB (``.vdb``), Mitsuba ``.vol``, ``.npy`` or ``.npz`` file
with the same readers as `shfit.io.volumes.load_volume` (``.npz``: `shfit.io.npz.read_npz`)
and reports, per grid: its name and type, shape, world box and voxel size (as
`load_volume` would give them, in the file's own axes), the value range and the fraction
of non-zero voxels. `format_info` prints that as a few lines of text.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from shfit.io.files import ShfitIOError
from shfit.io.npz import _read_density_npz

__all__ = ["volume_info", "format_info"]

_FORMATS = {".vdb": "OpenVDB", ".vol": "Mitsuba .vol", ".npy": "NumPy .npy",
            ".npz": "NumPy .npz"}


def _stats(values: np.ndarray) -> dict:
    v = np.asarray(values)
    finite = np.isfinite(v)
    out = {"nonfinite": int(v.size - np.count_nonzero(finite))}
    if v.size and finite.any():
        f = v[finite]
        out.update(min=float(f.min()), max=float(f.max()), mean=float(f.mean()))
    else:
        out.update(min=None, max=None, mean=None)
    out["nonzero_fraction"] = float(np.count_nonzero(v) / v.size) if v.size else 0.0
    return out


def _grid(name, gtype, data, lo, hi, **extra) -> dict:
    shape = tuple(int(s) for s in data.shape[:3])
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    voxel = (hi - lo) / np.maximum(np.asarray(shape, np.float64), 1)
    return {"name": name, "type": gtype, "shape": list(shape),
            "channels": int(data.shape[3]) if data.ndim == 4 else 1,
            "bbox_min": lo.tolist(), "bbox_max": hi.tolist(), "voxel_size": voxel.tolist(),
            **_stats(data), **extra}


def _vdb(path: Path) -> list[dict]:
    from shfit.io.vdb import list_vdb_grids, read_vdb

    grids = []
    for name, gtype in list_vdb_grids(path):
        try:
            g = read_vdb(path, name)
        except ShfitIOError as e:  # a vector grid, say: listed, not read
            grids.append({"name": name, "type": gtype, "unread": str(e).split(": ", 1)[-1]})
            continue
        if g.active_voxel_count == 0:
            grids.append({"name": name, "type": gtype, "shape": [0, 0, 0],
                          "active_voxels": 0, "nonzero_fraction": 0.0})
            continue
        dense, lo, hi = g.world_dense()
        grids.append(_grid(name, gtype, dense, lo, hi, active_voxels=g.active_voxel_count,
                           index_min=g.index_min.tolist(), index_max=g.index_max.tolist(),
                           background=g.background))
    return grids


def volume_info(path: str | os.PathLike) -> dict:
    """Describe a volume file without turning it into a `shfit.core.volume.Volume`.

    Returns:
        ``{"path", "format", "bytes", "grids": [...]}``; each grid has ``name``,
        ``type``, ``shape`` ``[nx, ny, nz]``, ``channels``, ``bbox_min``/``bbox_max``
        (world box, as `shfit.io.volumes.load_volume` gives it), ``voxel_size``, ``min``,
        ``max``, ``mean``, ``nonfinite`` (count) and ``nonzero_fraction``; OpenVDB grids
        add ``active_voxels``, ``index_min``/``index_max`` and ``background``; a grid of
        a type the reader does not support has ``unread`` (why) instead.

    Raises:
        ShfitIOError: unknown extension, missing file, or a file that does not parse.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in _FORMATS:
        raise ShfitIOError(f"{path}: unknown volume format {ext or '(no extension)'!r};"
                           f" expected one of {', '.join(_FORMATS)}")
    if not path.is_file():
        raise ShfitIOError(f"{path}: no such file")
    if ext == ".vdb":
        grids = _vdb(path)
    elif ext == ".vol":
        from shfit.io.vol import read_vol

        data, lo, hi = read_vol(path)
        grids = [_grid("(data)", "float32", data, lo, hi)]
    elif ext == ".npy":
        try:
            d = np.load(path, allow_pickle=False, mmap_mode="r")
        except (OSError, ValueError, EOFError) as e:
            raise ShfitIOError(f"{path}: not a readable .npy file ({e})") from e
        if d.ndim != 3:
            raise ShfitIOError(f"{path}: .npy must hold a 3-d (nx, ny, nz) array; got"
                               f" shape {d.shape}")
        grids = [_grid("(array)", str(d.dtype), np.asarray(d), np.zeros(3), d.shape)]
    else:
        grids = _npz(path)
    return {"path": str(path), "format": _FORMATS[ext], "bytes": path.stat().st_size,
            "grids": grids}


def _npz(path: Path) -> list[dict]:
    arrays = _read_density_npz(path)
    d = arrays["density"]
    extra = {k: np.asarray(arrays[k]).tolist() for k in ("sigma_scale", "albedo")
             if k in arrays}
    others = sorted(set(arrays) - {"density", "bbox_min", "bbox_max", "sigma_scale",
                                    "albedo"})
    if others:
        extra["other_keys"] = others
    return [_grid("density", str(d.dtype), d, arrays.get("bbox_min", np.zeros(3)),
                  arrays.get("bbox_max", np.asarray(d.shape, np.float64)), **extra)]


def _fmt_vec(v) -> str:
    return "(" + ", ".join(f"{x:.6g}" for x in v) + ")"


def format_info(info: dict) -> str:
    """`volume_info`'s result as text, one block per grid."""
    lines = [f"{info['path']}: {info['format']}, {info['bytes']:,} bytes,"
             f" {len(info['grids'])} grid(s)"]
    for g in info["grids"]:
        head = f"  grid {g['name']!r} ({g['type']})"
        if "unread" in g:
            lines.append(f"{head}: not read ({g['unread']})")
            continue
        if not any(g["shape"]):
            lines.append(f"{head}: empty (no active voxels)")
            continue
        ch = f" x {g['channels']} channels" if g.get("channels", 1) > 1 else ""
        lines.append(f"{head}: shape {' x '.join(map(str, g['shape']))}{ch}")
        lines.append(f"    box {_fmt_vec(g['bbox_min'])} .. {_fmt_vec(g['bbox_max'])},"
                     f" voxel {_fmt_vec(g['voxel_size'])}")
        if "index_min" in g:
            lines.append(f"    index {_fmt_vec(g['index_min'])} .. {_fmt_vec(g['index_max'])},"
                         f" {g['active_voxels']:,} active voxels, background"
                         f" {g['background']:.6g}")
        if g["min"] is None:
            lines.append("    values: none finite")
        else:
            lines.append(f"    values {g['min']:.6g} .. {g['max']:.6g} (mean {g['mean']:.6g}),"
                         f" non-zero {100 * g['nonzero_fraction']:.3g}%")
        if g["nonfinite"]:
            lines.append(f"    {g['nonfinite']:,} NaN/Inf values")
        for k in ("sigma_scale", "albedo", "other_keys"):
            if k in g:
                lines.append(f"    {k}: {g[k]}")
    return "\n".join(lines)
