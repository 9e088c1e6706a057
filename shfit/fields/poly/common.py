"""What the polynomial fields share: the one jitted ``eval`` entry, folding stored
coefficients with a light, band counts and byte counts."""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp

from shfit._internal.chunks import bucket, pad_rows
from shfit.fields.base import read


@eqx.filter_jit
def _eval_padded(field, points):
    return field._eval(points)


def _eval_jit(field, points):
    """Every fitted field's ``eval``: one compile per field structure and `bucket` of
    the point count (rows padded with copies of row 0, then cut; each point's value
    is its own)."""
    n = points.shape[0]
    size = bucket(n) if n else 0
    if size == n:  # a bucket size already (fixed render chunks): no copy, no slice
        return _eval_padded(field, points)
    return _eval_padded(field, pad_rows(points, size))[:n]


def _bands_of(value_shape):
    K = value_shape[0]
    return int(round(math.sqrt(K)))


def _fold(a, light):
    """``a (..., K) @ light (K, 3)``: stored values folded with a light (`fold_light`),
    in the compute dtype (`shfit.fields.base.read`)."""
    a = read(a)
    return jnp.einsum("...k,kc->...c", a, jnp.asarray(light).astype(a.dtype))


def _nbytes(*arrays):
    return int(sum(a.size * a.dtype.itemsize for a in arrays))

