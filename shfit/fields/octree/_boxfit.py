"""The octree's box fits and their held-out criteria: each box's windowed weighted
least squares, its leave-one-out error and window mass, batched over boxes on device
(`_Fitter`), and the occupancy test of a box (`_Occupied`).

A leaf solves its own weighted least squares over the samples in its support, windowed
by its bump: ``A = P^T W P`` with ``W = w_i b(x_i)`` (the sample weights from
``[fit] weights`` times the bump), one equilibrated LU per leaf and band group shared by
all K channels (`shfit.fields.poly.factor_batched`/`solve_batched`; the per-band degrees
``(d_01, d_2)`` as `shfit.fields.poly.fit_local`: one Gram at the larger degree, each
group solved on its leading block, the graded basis being nested).

Its *held-out* error is the leave-one-out residual, exact for a linear least-squares
fit: ``r_i / (1 - h_i)``, ``h_i = W_i p_i^T A^-1 p_i`` (leverage clipped at
`LEVERAGE_MAX`), summed as ``E = sum_i W_i sum_k c_k r_k^2`` (channel weights ``c`` from
``[fit] channel_weights``, else 1), with the window mass ``M = sum_i W_i``. No sample is
held back from the fit, and the run's probes stay the test set.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from shfit.core.volume import Volume
from shfit.fields.octree._field import _hat
from shfit.fields.poly import cond_limit, factor_batched, num_terms, poly_basis, solve_batched

#: Leverage clip of the leave-one-out residual ``r / (1 - h)``: a sample that alone
#: pins a coefficient (``h -> 1``) counts at most 20x its fitted residual.
LEVERAGE_MAX = 0.95
#: Sample slots (boxes x samples per box) of one batched box fit: bounds its memory
#: (``slots * R`` values gathered) and fixes its shape.
BATCH_SLOTS = 1 << 16


def _bucket(n: int, lo: int = 8) -> int:
    """The next power of two ``>= max(n, lo)`` (fewer compiles of the batched fits)."""
    return 1 << max(int(math.ceil(math.log2(max(n, 1)))), int(math.log2(lo)))


@functools.partial(jax.jit, static_argnames=("degree", "groups", "basis"))
def _fit_boxes_jit(points, values, weights, idx, centre, size, cw, ridge, limit, degree,
                   groups, basis):
    """Each box's windowed fit over its candidate samples ``points[idx[b]]``.

    ``centre``, ``size`` ``(B, 3)`` (bump centre and support half-width), ``idx``
    ``(B, S)`` sample indices (padding points at a zero-weight row), ``cw`` ``(R,)``
    channel weights. ``groups``: static ``((m_g, start, stop), ...)``. Returns the
    coefficient blocks ``[(B, m_g, cols)]``, ``cond (B,)`` (largest over groups),
    ``count (B,)`` (samples in the support with positive weight), ``mass (B,)`` and the
    held-out error ``err (B,)`` (module docstring)."""
    x, y, w = points[idx], values[idx], weights[idx]  # (B, S, 3), (B, S, R), (B, S)
    u = (x - centre[:, None, :]) / size[:, None, :]
    au = jnp.abs(u)
    ok = jnp.all(au < 1.0, -1) & (w > 0)
    win = jnp.prod(_hat(jnp.clip(au, 0.0, 1.0)), -1)
    ww = jnp.where(ok, w * win, 0.0)
    P = poly_basis(jnp.clip(u, -1.0, 1.0), degree, basis)  # (B, S, m)
    Pw = P * ww[..., None]
    # broadcast-and-sum, not batched dot_general: XLA:CPU runs tiny batched matrix
    # products far slower (as shfit.fields.poly's MLS)
    A = jnp.sum(Pw[..., :, None] * P[..., None, :], 1)
    Bm = jnp.sum(Pw[..., :, None] * y[..., None, :], 1)
    coeffs, conds = [], []
    err = jnp.zeros(idx.shape[0], points.dtype)
    for mg, c0, c1 in groups:
        gram = factor_batched(A[:, :mg, :mg], ridge, limit=limit)
        c = solve_batched(gram, Bm[:, :mg, c0:c1])
        Ainv = solve_batched(gram, jnp.broadcast_to(jnp.eye(mg, dtype=A.dtype),
                                                    (A.shape[0], mg, mg)))
        Pg = P[..., :mg]
        resid = y[..., c0:c1] - jnp.sum(Pg[..., :, None] * c[:, None], 2)
        q = jnp.sum(Pg[..., :, None] * Ainv[:, None] * Pg[..., None, :], (2, 3))
        h = jnp.clip(ww * q, 0.0, LEVERAGE_MAX)
        loo = resid / (1.0 - h)[..., None]
        err = err + jnp.sum(ww * jnp.sum(cw[c0:c1] * loo * loo, -1), -1)
        coeffs.append(c)
        conds.append(gram.cond)
    cond = functools.reduce(jnp.maximum, conds)
    return coeffs, cond, jnp.sum(ok, -1), jnp.sum(ww, -1), err


@dataclasses.dataclass
class _Fits:
    """Results of one batch of box fits (numpy, one row per box)."""

    coeffs: list
    cond: np.ndarray
    count: np.ndarray
    mass: np.ndarray
    err: np.ndarray

    def select(self, sel) -> _Fits:
        """The rows ``sel`` (an index array) of every result."""
        return _Fits([c[sel] for c in self.coeffs], self.cond[sel], self.count[sel],
                     self.mass[sel], self.err[sel])


class _Fitter:
    """The batched box fits of one `shfit.fields.octree.fit_octree` call (samples on
    device, shapes bucketed)."""

    def __init__(self, points, values, weights, cw, ridge, degrees, r1, basis, pts_np, w_np):
        self.points = jnp.concatenate([points, points[:1]], 0)  # last row: padding
        self.values = jnp.concatenate([values, values[:1]], 0)
        self.weights = jnp.concatenate([weights, jnp.zeros((1,), weights.dtype)], 0)
        self.pad = points.shape[0]
        self.cw, self.ridge, self.degrees, self.r1, self.basis = cw, ridge, degrees, r1, basis
        self.R = values.shape[1]
        self.pts_np, self.w_np = pts_np, w_np
        self.dt = points.dtype
        self.limit = cond_limit(self.dt)

    def groups(self, d01, d2):
        R, r1 = self.R, self.r1
        if self.degrees is None or r1 == R:
            return max(d01, d2), ((num_terms(d01), 0, R),)
        return max(d01, d2), ((num_terms(d01), 0, r1), (num_terms(d2), r1, R))

    def support_rows(self, centre, size):
        """Indices of the positive-weight samples in each support ``(P, 3)`` boxes: a
        list of int arrays."""
        inside = np.all(np.abs(self.pts_np[None] - centre[:, None]) < size[:, None], -1)
        inside &= self.w_np[None] > 0
        return [np.flatnonzero(r) for r in inside]

    def fit(self, centre, size, rows, d01, d2) -> _Fits:
        """Fit boxes ``centre``, ``size`` ``(B, 3)`` on the sample index lists ``rows``
        (each at most `width` long), in batches of `batch` boxes: one compiled shape
        per build (and degree)."""
        B = centre.shape[0]
        degree, groups = self.groups(d01, d2)
        S, Bb = self.width, self.batch
        nb = -(-B // Bb)
        idx = np.full((nb * Bb, S), self.pad, np.int32)
        for b, r in enumerate(rows):
            idx[b, : len(r)] = r
        cpad = np.concatenate([centre, np.repeat(centre[:1], nb * Bb - B, 0)], 0)
        spad = np.concatenate([size, np.repeat(size[:1], nb * Bb - B, 0)], 0)
        outs = []
        for k in range(nb):
            sl = slice(k * Bb, (k + 1) * Bb)
            outs.append(jax.device_get(_fit_boxes_jit(
                self.points, self.values, self.weights, jnp.asarray(idx[sl]),
                jnp.asarray(cpad[sl], self.dt), jnp.asarray(spad[sl], self.dt), self.cw,
                jnp.asarray(self.ridge, self.dt), jnp.asarray(self.limit, self.dt),
                int(degree), groups, self.basis)))
        cat = lambda i: np.concatenate([o[i] for o in outs], 0)[:B]  # noqa: E731
        coeffs = [np.concatenate([o[0][g] for o in outs], 0)[:B] for g in range(len(groups))]
        return _Fits(coeffs, cat(1), cat(2), cat(3), cat(4))

    def set_width(self, longest: int):
        """The sample slots per box (`_bucket` of the longest support: a root's, since a
        child's support lies inside its parent's) and the boxes per batch (at most
        `BATCH_SLOTS` slots in all, 8..64 boxes)."""
        self.width = _bucket(longest, 64)
        self.batch = int(min(64, max(8, BATCH_SLOTS // self.width)))


def _summed_volume(occ: np.ndarray) -> np.ndarray:
    """The summed-volume table ``(nx+1, ny+1, nz+1)`` of a bool grid (a zero border,
    then the counts of occupied voxels below each corner), summed in place one axis at a
    time in int32 (int64 only where the count could pass 2^31 - 1): 4 bytes a voxel,
    not the 32 of three int64 cumulative sums."""
    dt = np.int32 if occ.size < np.iinfo(np.int32).max else np.int64
    t = np.zeros(tuple(np.asarray(occ.shape) + 1), dt)
    t[1:, 1:, 1:] = occ
    for ax in range(3):
        np.cumsum(t, axis=ax, out=t)
    return t


class _Occupied:
    """Whether a box overlaps a voxel of positive density: a summed-volume table of the
    occupancy (`Volume` given), else whether it holds a positive-weight sample."""

    def __init__(self, volume: Volume | None, pts_np, w_np):
        self.pts = pts_np[w_np > 0]
        self.table = None
        if volume is not None:
            self.table = _summed_volume(np.asarray(volume.density) > 0)
            self.shape = np.asarray(self.table.shape) - 1
            self.lo = np.asarray(volume.bbox_min, np.float64)
            self.vs = (np.asarray(volume.bbox_max, np.float64) - self.lo) / self.shape

    def __call__(self, lo, hi) -> np.ndarray:
        """``(P,)`` bool for the open boxes ``(lo, hi)`` ``(P, 3)``."""
        if self.table is None:
            return np.array([np.any(np.all((self.pts > a) & (self.pts < b), -1))
                             for a, b in zip(lo, hi, strict=True)], bool)
        i0 = np.clip(np.floor((lo - self.lo) / self.vs), 0, self.shape).astype(np.int64)
        i1 = np.clip(np.ceil((hi - self.lo) / self.vs), 0, self.shape).astype(np.int64)
        t = self.table
        x0, y0, z0 = i0.T
        x1, y1, z1 = i1.T
        s = (t[x1, y1, z1] - t[x0, y1, z1] - t[x1, y0, z1] - t[x1, y1, z0]
             + t[x0, y0, z1] + t[x0, y1, z0] + t[x1, y0, z0] - t[x0, y0, z0])
        return s > 0
