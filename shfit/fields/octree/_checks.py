"""`shfit.fields.octree.fit_octree`'s argument checks: each error names the function, the
argument and what was expected (docs/design.md, "Numerical rules")."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from shfit._internal.checks import check_int_range
from shfit.core.volume import Volume
from shfit.fields.base import check_storage_dtype

#: Largest supported ``max_depth`` (the finest lattice is ``base * 2^depth`` cells on
#: the long axis; int32 lattice codes).
MAX_DEPTH = 8


def _check_options(fn, degree, base_cells, max_depth, max_cells, chunk, margin, basis,
                   ridge, storage_dtype, occupancy):
    """The scalar options checked in order: ``(d_01, d_2, pair?, base_cells, max_depth,
    max_cells, chunk)``."""
    d01, d2, pair = _check_degrees(fn, degree)
    base_cells = check_int_range(base_cells, "base_cells", fn, 1, 256)
    max_depth = check_int_range(max_depth, "max_depth", fn, 0, MAX_DEPTH)
    max_cells = check_int_range(max_cells, "max_cells", fn, 1)
    chunk = check_int_range(chunk, "chunk", fn, 1)
    if not (np.isfinite(margin) and margin >= 1.0):
        raise ValueError(f"{fn}: margin={margin!r}: expected a finite value >= 1")
    if basis not in ("legendre", "monomial"):
        raise ValueError(f"{fn}: basis={basis!r}: expected 'legendre' or 'monomial'")
    if not (np.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"{fn}: ridge={ridge!r}: expected a finite value >= 0")
    check_storage_dtype(storage_dtype, f"{fn}: storage_dtype")
    if occupancy is not None and not isinstance(occupancy, Volume):
        raise ValueError(f"{fn}: occupancy must be a shfit.Volume; got {type(occupancy)}")
    return d01, d2, pair, base_cells, max_depth, max_cells, chunk


def _check_degrees(fn, degree):
    """``(d_01, d_2, pair?)`` from an int 0..4 or a pair of ints 0..4."""
    ok = lambda d: isinstance(d, int | np.integer) and not isinstance(d, bool) \
        and 0 <= d <= 4  # noqa: E731
    if ok(degree):
        return int(degree), int(degree), False
    d = tuple(degree) if isinstance(degree, list | tuple) else ()
    if len(d) != 2 or not all(ok(x) for x in d):
        raise ValueError(f"{fn}: degree={degree!r}: expected an int 0..4 or a pair"
                         " (bands 0-1, bands >= 2) of ints 0..4")
    return int(d[0]), int(d[1]), d[0] != d[1]


def _check_values(fn, points, values, weights):
    points = jnp.asarray(points)
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = points.astype(jnp.float32)
    dt = points.dtype
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise ValueError(f"{fn}: points must have shape (n, 3), n >= 1; got {points.shape}")
    n = points.shape[0]
    values = jnp.asarray(values, dt)
    if values.ndim == 1:
        values = values[:, None]
    if values.ndim not in (2, 3) or values.shape[0] != n:
        raise ValueError(f"{fn}: values must have shape (n, K) or (n, K, C) with n = {n};"
                         f" got {values.shape}")
    value_shape = tuple(values.shape[1:])
    values = values.reshape(n, -1)
    w = jnp.ones((n,), dt) if weights is None else jnp.asarray(weights, dt)
    if w.shape != (n,):
        raise ValueError(f"{fn}: weights must have shape ({n},); got {w.shape}")
    for name, a in (("points", points), ("values", values), ("weights", w)):
        bad = int(jnp.sum(~jnp.isfinite(a)))
        if bad:
            raise ValueError(f"{fn}: {name} holds {bad} NaN/Inf entries; expected finite")
    if float(jnp.min(w)) < 0 or not float(jnp.max(w)) > 0:
        raise ValueError(f"{fn}: weights must be >= 0 and not all zero")
    return points, values, w, value_shape


def _channel_weights(fn, channel_weights, K, C, dt):
    """The per-SH-coefficient weights ``(K,)`` (default 1) repeated over the ``C``
    columns of each: ``(R,)``, the flat layout being ``(K, C)`` row-major."""
    cw = jnp.ones((K,), dt) if channel_weights is None else jnp.asarray(channel_weights, dt)
    if cw.shape != (K,) or not bool(jnp.all(jnp.isfinite(cw) & (cw >= 0))):
        raise ValueError(f"{fn}: channel_weights must be ({K},) finite and >= 0;"
                         f" got shape {cw.shape}")
    return jnp.repeat(cw, C)
