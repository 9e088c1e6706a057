"""The fitted models: one table, one entry per ``[fit] model`` value.

`MODELS` maps each model's name (also its method name in a run's ``metrics.json``) to a
`FitModel`: the function that fits it from a config (`fit_model` calls it), the config
keys it reads, its own degree key (the ``degree`` a run records and the ablation plots
sweep; None for a model without one), whether it fits the dense grid rather than the
scattered samples, and its plot marker and colour. `shfit.app.config.FIT_MODELS`,
`fit_model`, the run's stages and `shfit.app.plots` all read the table, so a new model
is one entry here.

This module imports no numerical stack at import time (`shfit.app.config` reads the
table while it is imported): each fit function imports its fitter when called.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from shfit.app.config import Config

__all__ = ["FitModel", "MODELS", "fit_model", "fit_weights", "field_degree"]

#: Keys every model reads (besides its own): the importance weights and storage dtype.
_WEIGHT_KEYS = ("fit.weights", "fit.weight_views", "fit.storage_dtype")


@dataclasses.dataclass(frozen=True)
class FitModel:
    """One fitted model of the table (module docstring).

    ``fit(cfg, points, values, volume, *, camera, light_sh, grid, storage_dtype, ridge)``
    returns the fitted `shfit.fields.base.TransferField` (``ridge``: ``[fit] ridge``, or
    None for the model's own default); ``keys`` the ``"section.key"`` config keys it
    reads; ``degree_key`` its own polynomial degree's key or None; ``from_grid`` True
    when it fits the SH grid at ``[fit] grid_resolution`` nodes (``grid``, default
    swept) and uses no samples (the run then fits its sun and bounces on that grid
    too); ``marker`` and ``color`` its matplotlib marker and colour in the plots."""

    name: str
    fit: Callable[..., Any]
    keys: tuple[str, ...]
    degree_key: str | None
    marker: str
    color: str
    from_grid: bool = False


def fit_weights(cfg: Config, volume, points, camera=None):
    """``[fit] weights`` at ``points`` ``(n, 3)`` (`shfit.fields.weights.point_weights`,
    mean 1), or None for ``"none"``."""
    from shfit.app.config import ConfigError
    from shfit.fields import weights as wts

    kind = cfg.fit.weights
    if kind == "none":
        return None
    try:
        return wts.point_weights(volume, points, kind, camera=camera,
                                 views=cfg.fit.weight_views)
    except ValueError as e:
        raise ConfigError(f"[fit] weights: {e}") from None


def _channel_weights(cfg: Config, light_sh, K: int):
    """``[fit] channel_weights`` for ``K`` SH coefficients, or None (uniform, or a
    one-channel fit such as the sun's transmittance)."""
    from shfit.app.config import ConfigError
    from shfit.fields import weights as wts

    if cfg.fit.channel_weights == "uniform" or K == 1:
        return None
    if light_sh is None:
        raise ConfigError("[fit] channel_weights = 'light' needs the run's light")
    return wts.channel_weights("light", light_sh)


def _tucker_rank(cfg: Config, shape) -> tuple[int, int, int, int]:
    """``[fit] rank`` checked against the grid ``shape`` ``(g_x, g_y, g_z, K)``
    (``r_sh`` capped at ``K``: a one-channel grid, the sun's ``T``, has rank 1 there)."""
    from shfit.app.config import ConfigError
    from shfit.fields import tucker as tk

    r = list(cfg.fit.rank)
    if shape[3] == 1:
        r[3] = 1
    try:
        return tk.check_rank(r, shape)
    except ValueError as e:
        raise ConfigError(f"[fit] rank: {e}") from None


def _local_degree(fc):
    """The local and octree models' degree: one, or per band group (bands 0-1, 2+)."""
    return (fc.local_degree if fc.local_degree_high < 0
            else (fc.local_degree, fc.local_degree_high))


def _with_ridge(kw: dict, ridge) -> dict:
    """``kw`` with ``ridge`` when one is set (else the fitter's own default)."""
    return kw if ridge is None else dict(kw, ridge=ridge)


def _fit_global(cfg, points, values, volume, *, camera, light_sh, grid, storage_dtype,
                ridge):
    from shfit.fields import poly

    fc = cfg.fit
    return poly.fit_polynomial(points, values, fc.degree, basis=fc.basis, ridge=ridge,
                               weights=fit_weights(cfg, volume, points, camera),
                               storage_dtype=storage_dtype)


def _fit_mls(cfg, points, values, volume, *, camera, light_sh, grid, storage_dtype, ridge):
    from shfit.fields import poly

    fc = cfg.fit
    w = fit_weights(cfg, volume, points, camera)
    kw = dict(degree=fc.mls_degree, neighbors=fc.neighbors, weights=w,
              storage_dtype=storage_dtype)
    return poly.fit_mls(points, values, **_with_ridge(kw, ridge))


def _fit_local(cfg, points, values, volume, *, camera, light_sh, grid, storage_dtype,
               ridge):
    from shfit.fields import poly

    fc = cfg.fit
    w = fit_weights(cfg, volume, points, camera)
    kw = dict(cells=fc.cells, degree=_local_degree(fc), basis=fc.basis, occupancy=volume,
              weights=w, storage_dtype=storage_dtype)
    return poly.fit_local(points, values, **_with_ridge(kw, ridge))


def _fit_octree(cfg, points, values, volume, *, camera, light_sh, grid, storage_dtype,
                ridge):
    import numpy as np

    from shfit.app.config import ConfigError
    from shfit.fields import octree

    fc = cfg.fit
    w = fit_weights(cfg, volume, points, camera)
    kw = dict(base_cells=fc.octree_cells, max_depth=fc.octree_max_depth,
              max_cells=fc.octree_max_cells, margin=fc.octree_margin,
              degree=_local_degree(fc), basis=fc.basis, occupancy=volume, weights=w,
              channel_weights=_channel_weights(cfg, light_sh, int(np.shape(values)[1])),
              storage_dtype=storage_dtype)
    try:
        return octree.fit_octree(points, values, **_with_ridge(kw, ridge))
    except ValueError as e:
        raise ConfigError(f"[fit] model = 'octree': {e}") from None


def _fit_tucker(cfg, points, values, volume, *, camera, light_sh, grid, storage_dtype,
                ridge):
    """Tucker from the SH grid ``grid`` (default: swept at ``[fit] grid_resolution``);
    the samples are ignored."""
    from shfit.app.run.setup import _step
    from shfit.fields import tucker as tk
    from shfit.fields import weights as wts
    from shfit.fields.dense import dense_grid_sweep

    fc = cfg.fit
    box = (volume.bbox_min, volume.bbox_max)
    if grid is None:
        res = tk.grid_shape(*box, fc.grid_resolution)
        grid = dense_grid_sweep(volume, res, cfg.sh.bands,
                                directions=cfg.visibility.directions,
                                step=_step(volume, cfg.visibility.step))
    rank = _tucker_rank(cfg, grid.shape)
    w = None if fc.weights == "none" else wts.node_weights(
        volume, grid.shape[:3], fc.weights, camera=camera, views=fc.weight_views)
    return tk.tucker_from_grid(grid, box, rank, weights=w,
                               channel_weights=_channel_weights(cfg, light_sh,
                                                                grid.shape[3]),
                               storage_dtype=storage_dtype)


def _fit_tucker_samples(cfg, points, values, volume, *, camera, light_sh, grid,
                        storage_dtype, ridge):
    import numpy as np

    from shfit.fields import tucker as tk

    fc = cfg.fit
    box = (volume.bbox_min, volume.bbox_max)
    w = fit_weights(cfg, volume, points, camera)
    K = int(np.shape(values)[1])
    shape = tk.grid_shape(*box, fc.grid_resolution) + (K,)
    return tk.tucker_from_samples(points, values, _tucker_rank(cfg, shape),
                                  fc.grid_resolution, box, weights=w,
                                  channel_weights=_channel_weights(cfg, light_sh, K),
                                  storage_dtype=storage_dtype)


_LOCAL_KEYS = ("fit.local_degree", "fit.local_degree_high", "fit.basis", "fit.ridge")
_TUCKER_KEYS = ("fit.grid_resolution", "fit.rank", "fit.channel_weights")


def _entry(name, fit, keys, degree_key, marker, color, *, from_grid=False) -> FitModel:
    """A `FitModel` reading ``keys`` and the keys every model reads (weights, storage)."""
    return FitModel(name, fit, tuple(keys) + _WEIGHT_KEYS, degree_key, marker, color,
                    from_grid)


#: The fitted models, in the order `shfit.app.config.FIT_MODELS` lists them.
MODELS: dict[str, FitModel] = {m.name: m for m in (
    _entry("global", _fit_global, ("fit.degree", "fit.basis", "fit.ridge"), "fit.degree",
           "o", "tab:blue"),
    _entry("mls", _fit_mls, ("fit.mls_degree", "fit.neighbors", "fit.ridge"),
           "fit.mls_degree", "^", "tab:purple"),
    _entry("local", _fit_local, ("fit.cells",) + _LOCAL_KEYS, "fit.local_degree", "s",
           "tab:green"),
    _entry("tucker", _fit_tucker,
           _TUCKER_KEYS + ("sh.bands", "visibility.directions", "visibility.step"), None,
           "v", "tab:brown", from_grid=True),
    _entry("tucker_samples", _fit_tucker_samples, _TUCKER_KEYS, None, "P", "tab:olive"),
    _entry("octree", _fit_octree,
           ("fit.octree_cells", "fit.octree_max_depth", "fit.octree_max_cells",
            "fit.octree_margin", "fit.channel_weights") + _LOCAL_KEYS,
           "fit.local_degree", "D", "tab:cyan"),
)}


def field_degree(model: str, cfg: Config) -> int | None:
    """``model``'s own polynomial degree under ``cfg`` (its `FitModel.degree_key`), or
    None for a model without one (Tucker) or a name that is not in the table."""
    m = MODELS.get(model)
    if m is None or m.degree_key is None:
        return None
    section, key = m.degree_key.split(".")
    return getattr(getattr(cfg, section), key)


def fit_model(model: str, cfg: Config, points, values, volume, *, camera=None,
              light_sh=None, grid=None, storage_dtype: str | None = None):
    """Fit the ``[fit]`` model ``model`` (one of `MODELS`) to the transfer ``values``
    ``(n, K)`` at ``points`` ``(n, 3)``; ``volume`` is the local model's occupancy and
    the weights' medium; ``camera`` and ``light_sh`` feed ``[fit] weights`` and
    ``channel_weights``. ``"tucker"`` factorises ``grid`` ``(g_x, g_y, g_z, C)`` (default:
    the SH grid swept at ``[fit] grid_resolution``) and ignores the samples. The field
    is stored in ``storage_dtype`` (default ``[fit] storage_dtype``; `shfit.fields.base`)."""
    from shfit.app.config import ConfigError
    from shfit.fields.base import STORAGE_DTYPES

    fc = cfg.fit
    st = fc.storage_dtype if storage_dtype is None else storage_dtype
    if st not in STORAGE_DTYPES:
        raise ConfigError(f"[fit] storage_dtype: {st!r}: expected one of {STORAGE_DTYPES}")
    entry = MODELS.get(model)
    if entry is None:
        raise ConfigError(f"[fit] model {model!r} is not one of {', '.join(MODELS)}")
    return entry.fit(cfg, points, values, volume, camera=camera, light_sh=light_sh,
                     grid=grid, storage_dtype=st, ridge=fc.ridge if fc.ridge > 0 else None)
