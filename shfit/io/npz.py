"""NumPy ``.npz`` archives: the one reader (`read_npz`) every ``.npz`` the package reads
goes through (`shfit.io.volumes.load_volume`, `shfit.io.info.volume_info`, the viewer's
transfer files), so a missing, truncated or corrupt archive is always a `ShfitIOError`
naming the file and the cause, never an internal error.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from shfit.io.files import ShfitIOError

__all__ = ["read_npz"]


def read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` archive, read whole (no pickled objects).

    Returns:
        ``{name: array}`` in the archive's order.

    Raises:
        ShfitIOError: no such file, or not a readable ``.npz`` (not a zip archive, a
            truncated one, a bad checksum or compressed stream, a member that is not an
            ``.npy`` array, pickled data): the message names the file and the cause.
    """
    path = Path(path)
    if not path.is_file():
        raise ShfitIOError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    except Exception as e:  # noqa: BLE001 - zipfile.BadZipFile, zlib.error, ValueError, ...
        raise ShfitIOError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})"
                           ) from e


def _read_density_npz(path: Path) -> dict[str, np.ndarray]:
    """`read_npz` of a density volume: its arrays, with ``density`` present and 3-d
    (``(nx, ny, nz)``; the ``.npz`` layout of `shfit.io.volumes`)."""
    arrays = read_npz(path)
    if "density" not in arrays:
        raise ShfitIOError(f"{path}: .npz has no 'density' array (keys: {sorted(arrays)})")
    d = arrays["density"]
    if d.ndim != 3:
        raise ShfitIOError(f"{path}: 'density' must be 3-d (nx, ny, nz); got shape {d.shape}")
    return arrays
