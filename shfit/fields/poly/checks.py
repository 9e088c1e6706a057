"""Input checks shared by the polynomial fits: sample shapes, dtypes, finiteness and
weights, and the ridge; each error names the fit and the argument."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _is_concrete(*xs):
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _as_float(x, dtype=None):
    x = jnp.asarray(x) if dtype is None else jnp.asarray(x, dtype)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    return x


def _check_inputs(fn, points, values, weights):
    """Shapes, dtypes and finiteness; returns ``points (n,3), values (n,R), weights
    (n,), value_shape``."""
    points = _as_float(points)
    dt = points.dtype
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{fn}: points must have shape (n, 3); got {points.shape}")
    n = points.shape[0]
    if n == 0:
        raise ValueError(f"{fn}: points is empty; expected at least one sample")
    values = jnp.asarray(values, dt)
    if values.ndim == 1:
        values = values[:, None]
    if values.ndim not in (2, 3) or values.shape[0] != n:
        raise ValueError(
            f"{fn}: values must have shape (n, K) or (n, K, C) with n = {n} (points.shape[0]);"
            f" got {values.shape}")
    value_shape = tuple(values.shape[1:])
    values = values.reshape(n, -1)
    if weights is None:
        weights = jnp.ones((n,), dt)
    else:
        weights = jnp.asarray(weights, dt)
        if weights.shape != (n,):
            raise ValueError(f"{fn}: weights must have shape ({n},); got {weights.shape}")
    if _is_concrete(points, values, weights):
        for name, a in (("points", points), ("values", values), ("weights", weights)):
            bad = int(jnp.sum(~jnp.isfinite(a)))
            if bad:
                raise ValueError(f"{fn}: {name} holds {bad} NaN/Inf entries; expected finite")
        if float(jnp.min(weights)) < 0:
            raise ValueError(f"{fn}: weights must be >= 0; min is {float(jnp.min(weights))}")
        if not float(jnp.max(weights)) > 0:
            raise ValueError(f"{fn}: weights are all zero")
        if n > 1 and not float(jnp.max(jnp.max(points, 0) - jnp.min(points, 0))) > 0:
            raise ValueError(
                f"{fn}: all {n} points coincide (in {dt}; a small box far from the origin"
                " may collapse in float32, use float64); expected distinct positions")
    return points, values, weights, value_shape


def _check_ridge(fn, ridge):
    if ridge is None:
        return None
    ridge = float(ridge)
    if not (np.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"{fn}: ridge={ridge}: expected a finite value >= 0")
    return ridge

