"""Argument checks of the Tucker fits: the grid, its box and shape, the rank, weights,
channel weights and storage dtype; each error names the function (where it has one),
the argument and what was expected (docs/design.md, "Numerical rules")."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from shfit.fields.base import check_storage_dtype, storage_dtype_for


def grid_shape(bbox_min, bbox_max, resolution) -> tuple[int, int, int]:
    """Nodes per axis: ``resolution`` an int (nodes on the box's longest axis, the
    others in proportion, at least 2) or three ints >= 2."""
    if isinstance(resolution, int | np.integer) and not isinstance(resolution, bool):
        res = int(resolution)
        if res < 2:
            raise ValueError(f"grid_resolution={resolution!r}: expected an int >= 2 or"
                             " three ints >= 2")
        ext = np.asarray(bbox_max, np.float64) - np.asarray(bbox_min, np.float64)
        return tuple(max(2, int(round(res * e / ext.max()))) for e in ext)
    try:
        res = tuple(resolution)
    except TypeError:
        res = ()
    if len(res) != 3 or any(isinstance(r, bool) or int(r) != r or int(r) < 2 for r in res):
        raise ValueError(f"grid_resolution={resolution!r}: expected an int >= 2 or three"
                         " ints >= 2")
    return tuple(int(r) for r in res)


def check_rank(rank, shape) -> tuple[int, int, int, int]:
    """Validate a Tucker ``rank = (r_x, r_y, r_z, r_sh)`` against the grid ``shape``
    ``(g_x, g_y, g_z, K)``: four positive ints, ``r_a <= shape[a]``. Raises ValueError
    naming ``rank``."""
    try:
        r = tuple(rank)
    except TypeError:
        raise ValueError(f"rank={rank!r}: expected four positive ints [r_x, r_y, r_z, r_sh]"
                         ) from None
    if len(r) != 4 or any(isinstance(v, bool) or not isinstance(v, int | np.integer)
                          for v in r):
        raise ValueError(f"rank={rank!r}: expected four positive ints [r_x, r_y, r_z, r_sh]")
    r = tuple(int(v) for v in r)
    names = ("r_x", "r_y", "r_z", "r_sh")
    for a in range(4):
        if r[a] < 1:
            raise ValueError(f"rank={list(r)}: {names[a]} = {r[a]} must be positive")
        if r[a] > shape[a]:
            raise ValueError(f"rank={list(r)}: {names[a]} = {r[a]} exceeds the grid's"
                             f" {shape[a]} along that axis (grid shape {tuple(shape)})")
    return r


def _check_storage(storage_dtype, dt):
    """`shfit.fields.base.storage_dtype_for`: float16, or the fit's dtype (float32/64)."""
    check_storage_dtype(storage_dtype)
    return storage_dtype_for(storage_dtype, dt)


def _check_grid(grid):
    G = jnp.asarray(grid)
    if not jnp.issubdtype(G.dtype, jnp.floating):
        G = G.astype(jnp.float32)
    if G.ndim != 4:
        raise ValueError(f"tucker_from_grid: grid must be (g_x, g_y, g_z, K); got {G.shape}")
    K = G.shape[-1]
    if int(round(math.sqrt(K))) ** 2 != K:
        raise ValueError(f"tucker_from_grid: grid's last axis must be L*L SH coefficients;"
                         f" got {K}")
    bad = int(jnp.sum(~jnp.isfinite(G)))
    if bad:
        raise ValueError(f"tucker_from_grid: grid holds {bad} NaN/Inf values")
    return G


def _check_box(box, dt, who):
    try:
        lo, hi = box
    except (TypeError, ValueError):
        raise ValueError(f"{who}: box must be (bbox_min, bbox_max); got {box!r}") from None
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo))
                                                    and np.all(np.isfinite(hi))
                                                    and np.all(lo < hi)):
        raise ValueError(f"{who}: box must be two finite 3-vectors with bbox_min < bbox_max;"
                         f" got {lo.tolist()}, {hi.tolist()}")
    return jnp.asarray(lo, dt), jnp.asarray(hi, dt)


def _check_weights(weights, shape, dt, who, name="weights"):
    if weights is None:
        return jnp.ones(shape, dt)
    w = jnp.asarray(weights, dt)
    if w.shape != tuple(shape):
        if w.size == int(np.prod(shape)):
            w = w.reshape(shape)
        else:
            raise ValueError(f"{who}: {name} must have shape {tuple(shape)}; got {w.shape}")
    bad = int(jnp.sum(~jnp.isfinite(w)))
    if bad:
        raise ValueError(f"{who}: {name} holds {bad} NaN/Inf values; expected finite >= 0")
    if float(jnp.min(w)) < 0:
        raise ValueError(f"{who}: {name} must be >= 0; min is {float(jnp.min(w))}")
    if not float(jnp.max(w)) > 0:
        raise ValueError(f"{who}: {name} are all zero: nothing to fit")
    return w / jnp.mean(w)


def _check_channel_weights(cw, K, dt, who):
    if cw is None:
        return jnp.ones((K,), dt)
    c = jnp.asarray(cw, dt)
    if c.shape != (K,):
        raise ValueError(f"{who}: channel_weights must have shape ({K},); got {c.shape}")
    if not bool(jnp.all(jnp.isfinite(c))) or not float(jnp.min(c)) > 0:
        raise ValueError(f"{who}: channel_weights must be finite and > 0 (floor them, as"
                         f" channel_weights does); got min {float(jnp.min(c))}")
    return c / jnp.mean(c)
