"""Dense SH transfer grids, the paper's baseline: transfer vectors at the nodes of a
cell-centred grid over the volume's box, trilinearly interpolated at render time
(`shfit.fields.base.DenseGrid`, built by `dense_field`).

`dense_grid_naive` marches from every node; `dense_field`'s default builds the grid by
the one-direction sweep (`shfit.transport.sweep.dense_grid_sweep`, which this module
re-exports with the sweep's other names for the callers of the dense baseline).
"""

from __future__ import annotations

from jaxtyping import Array, Float

from shfit.core.volume import Volume
from shfit.fields.base import DenseGrid, check_storage_dtype
from shfit.transport.sweep import (
    check_resolution,
    dense_grid_sweep,
    grid_points,
    sweep_lookups,
    transmittance_grid_sweep,
)
from shfit.transport.visibility import transfer_at

__all__ = [
    "grid_points",
    "dense_grid_naive",
    "dense_grid_sweep",
    "dense_field",
    "sweep_lookups",
    "transmittance_grid_sweep",
    "check_resolution",
]


def dense_grid_naive(volume: Volume, resolution, bands: int, **kw) -> Float[Array, "gx gy gz K"]:
    """The paper's baseline: `transfer_at` at every node of a cell-centred grid.

    ``resolution``: an int or ``(gx, gy, gz)``; ``kw`` go to `transfer_at`.
    Returns ``(gx, gy, gz, bands**2)`` values for `shfit.fields.base.DenseGrid`.
    """
    g = grid_points(volume, resolution)
    t = transfer_at(volume, g.reshape(-1, 3), bands, **kw)
    return t.reshape(g.shape[:3] + (t.shape[-1],))


def dense_field(volume: Volume, resolution, bands: int, *, method: str = "sweep",
                storage_dtype: str = "float32", **kw):
    """A `shfit.fields.base.DenseGrid` over the volume's box, built by ``method``
    (``"sweep"``: `dense_grid_sweep`; ``"naive"``: `dense_grid_naive`), stored in
    ``storage_dtype`` (``"float32"``: the volume's dtype when that is float64, or
    ``"float16"``; evaluated in float32: `shfit.fields.base.TransferField.with_storage`)."""
    check_storage_dtype(storage_dtype, "dense_field: storage_dtype")
    if method == "sweep":
        values = dense_grid_sweep(volume, resolution, bands, **kw)
    elif method == "naive":
        values = dense_grid_naive(volume, resolution, bands, **kw)
    else:
        raise ValueError(f"dense_field(method={method!r}): expected 'sweep' or 'naive'")
    return DenseGrid(values, volume.bbox_min, volume.bbox_max).with_storage(storage_dtype)

