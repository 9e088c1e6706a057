"""Density volumes by extension: `load_volume` / `save_volume`, and ``.npy``/``.npz``.

`load_volume` dispatches on the file extension and always returns a `Volume` whose
``density`` has shape ``(nx, ny, nz)`` in x, y, z index order and whose bbox is the
world-space extent of the voxel cells (voxel centres at
``bbox_min + (index + 0.5) * voxel_size``, docs/design.md). Axes are never re-oriented
here: a y-up OpenVDB file stays y-up (a scene's ``up`` setting turns it later).

=========  ====  =====  ================================================================
extension  load  save   notes
=========  ====  =====  ================================================================
``.npz``   yes   yes    keys ``density`` (required), ``bbox_min``, ``bbox_max``,
                        ``sigma_scale``, ``albedo`` (optional; defaults as for `.npy`)
``.npy``   yes   no     density only; bbox ``[0, shape]``, i.e. unit voxels, origin 0
``.vol``   yes   yes    Mitsuba 3 grid volume, float32, one channel (`shfit.io.vol`)
``.vdb``   yes   no     OpenVDB float/half/double fog volume, by grid name (`shfit.io.vdb`)
=========  ====  =====  ================================================================

``sigma_scale`` and ``albedo`` only survive a round trip through ``.npz``; the other
formats load with ``sigma_scale=1`` and ``albedo=1``.

This module is also the public home of the file error type `ShfitIOError` and of the
atomic writers `atomic_path` / `atomic_write` (defined in `shfit.io.files`, below the format
modules, so that `shfit.io.vol`, `shfit.io.vdb` and `shfit.io.images` can use them while this
module imports those). Images are in `shfit.io.images`; ``.npz`` archives are read by
`shfit.io.npz.read_npz` (as `shfit.io.info` reads them).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from shfit.core.volume import Volume
from shfit.io.files import ShfitIOError, atomic_path, atomic_write
from shfit.io.npz import _read_density_npz
from shfit.io.vdb import read_vdb
from shfit.io.vol import read_vol, write_vol

__all__ = [
    "ShfitIOError",
    "atomic_path",
    "atomic_write",
    "load_volume",
    "save_volume",
]


_VOLUME_LOADERS = (".vdb", ".vol", ".npy", ".npz")
_VOLUME_SAVERS = (".vol", ".npz")


def load_volume(path: str | os.PathLike, grid: str = "density") -> Volume:
    """Load a density volume, choosing the format by extension.

    Args:
        path: a ``.vdb``, ``.vol``, ``.npy`` or ``.npz`` file (see the module docstring
            for what each stores).
        grid: the grid name, for OpenVDB files only (ignored otherwise).

    Returns:
        A `Volume` with ``density`` ``(nx, ny, nz)`` float32 in the file's own axes and
        ``bbox_min``/``bbox_max`` ``(3,)`` its world-space cell extent. For OpenVDB the
        box is the active voxel bbox through the grid's transform:
        ``(index_min - 0.5) * voxel_size + translation`` to
        ``(index_max + 0.5) * voxel_size + translation``.

    Raises:
        ShfitIOError: unknown extension, missing or unparsable file, missing grid, or
            contents that are not a valid density (negative or non-finite values).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in _VOLUME_LOADERS:
        raise ShfitIOError(
            f"{path}: unknown volume format {ext or '(no extension)'!r};"
            f" expected one of {', '.join(_VOLUME_LOADERS)}"
        )
    if not path.is_file():
        raise ShfitIOError(f"{path}: no such file")
    if ext == ".vdb":
        g = read_vdb(path, grid)
        if g.active_voxel_count == 0:
            raise ShfitIOError(f"{path}: grid {g.name!r} has no active voxels")
        density, lo, hi = g.world_dense()
        fields = dict(density=density.astype(np.float32, copy=False), bbox_min=lo, bbox_max=hi)
    elif ext == ".vol":
        data, lo, hi = read_vol(path)
        if data.ndim != 3:
            raise ShfitIOError(
                f"{path}: .vol has {data.shape[-1]} channels; a density volume needs 1"
            )
        fields = dict(density=data, bbox_min=lo, bbox_max=hi)
    elif ext == ".npy":
        fields = _read_npy(path)
    else:
        fields = _read_npz(path)
    try:
        return Volume(**fields)
    except ValueError as e:
        raise ShfitIOError(f"{path}: not a valid density volume: {e}") from e


def save_volume(path: str | os.PathLike, volume: Volume) -> None:
    """Save ``volume`` as ``.npz`` (everything) or Mitsuba ``.vol`` (density and bbox).

    The write is atomic (temporary file, then `os.replace`).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in _VOLUME_SAVERS:
        raise ShfitIOError(
            f"{path}: cannot save a volume as {ext or '(no extension)'!r};"
            f" expected one of {', '.join(_VOLUME_SAVERS)}"
        )
    density = np.asarray(volume.density)
    lo, hi = np.asarray(volume.bbox_min), np.asarray(volume.bbox_max)
    if ext == ".vol":
        write_vol(path, density, lo, hi)
        return
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(
            f,
            density=density,
            bbox_min=lo,
            bbox_max=hi,
            sigma_scale=np.asarray(volume.sigma_scale),
            albedo=np.asarray(volume.albedo),
        )


def _read_npy(path: Path) -> dict:
    try:
        d = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise ShfitIOError(f"{path}: not a readable .npy file ({e})") from e
    if not isinstance(d, np.ndarray) or d.ndim != 3:
        raise ShfitIOError(
            f"{path}: .npy must hold a 3-d (nx, ny, nz) density array; got shape"
            f" {getattr(d, 'shape', None)}"
        )
    return dict(density=d, bbox_min=np.zeros(3), bbox_max=np.asarray(d.shape, np.float64))


def _read_npz(path: Path) -> dict:
    arrays = _read_density_npz(path)
    d = arrays["density"]
    out = dict(
        density=d,
        bbox_min=arrays.get("bbox_min", np.zeros(3)),
        bbox_max=arrays.get("bbox_max", np.asarray(d.shape, np.float64)),
    )
    for k in ("sigma_scale", "albedo"):
        if k in arrays:
            out[k] = arrays[k]
    return out
