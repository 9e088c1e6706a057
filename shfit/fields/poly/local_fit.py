"""Fitting the local partition of unity (`fit_local`, a `shfit.fields.poly.local.LocalPoly`):
the active cells of a coarse grid, each cell's Gram assembled in one jitted pass over
sample chunks, one batched LU per band group, and condition-driven borrowing of more
samples for the cells whose Grams are ill conditioned (`BORROW_ROUNDS`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike

from shfit._internal.checks import check_chunk
from shfit._internal.chunks import chunked_sum, pad_chunks
from shfit.core.volume import Volume
from shfit.fields.base import check_storage_dtype
from shfit.fields.poly.bases import _check_basis, _check_degree, num_terms, poly_basis
from shfit.fields.poly.checks import _check_inputs, _check_ridge
from shfit.fields.poly.global_fit import fit_polynomial
from shfit.fields.poly.gram import (
    LOCAL_RIDGE,
    IllConditionedFitWarning,
    cond_limit,
    factor_batched,
    solve_batched,
)
from shfit.fields.poly.local import _OFFS27, LocalPoly, _smooth_hat_pair

__all__ = ["fit_local", "BORROW_ROUNDS", "occupied_cells"]


@functools.partial(jax.jit, static_argnames=("n_cells", "degree", "basis", "chunk"))
def _local_assemble_jit(points, values, weights, index, grid_lo, cell_size, overlap,
                        n_cells, degree, basis, chunk):
    """Per-cell Gram ``(C_a, m, m)``, RHS ``(C_a, m, R)`` and sample counts ``(C_a,)``
    over samples within each cell's enlarged support (Chebyshev half-width
    ``overlap * cell_size``), weighted by the cell's smooth hat stretched over that
    support, scattered sample by sample over the 27 nearby cells."""
    m = num_terms(degree)
    R = values.shape[1]
    dt = points.dtype
    dims = jnp.asarray(index.shape)
    offs = jnp.asarray(_OFFS27)

    def body(carry, xs):
        A, B, cnt = carry
        x, y, w = xs
        own = jnp.floor((x - grid_lo) / cell_size).astype(jnp.int32)
        gi = own[:, None, :] + offs[None]  # (Q, 27, 3)
        inside = jnp.all((gi >= 0) & (gi < dims), -1)
        gc = jnp.clip(gi, 0, dims - 1)
        cid = index[gc[..., 0], gc[..., 1], gc[..., 2]]
        centre = grid_lo + (gi.astype(dt) + 0.5) * cell_size
        u = (x[:, None, :] - centre) / (overlap * cell_size)
        ok = inside & (cid >= 0) & jnp.all(jnp.abs(u) <= 1.0, -1) & (w[:, None] > 0)
        # Window: the cell's own smooth hat stretched over its support, so the fit is
        # most accurate where the cell's blending weight is largest.
        win = jnp.prod(_smooth_hat_pair(jnp.clip(jnp.abs(u), 0.0, 1.0))[0], -1)
        ww = jnp.where(ok, w[:, None] * win, 0.0)
        cid = jnp.where(ok, cid, n_cells)  # dump row
        P = poly_basis(u, degree, basis)  # (Q, 27, m)
        Pw = P * ww[..., None]
        A = A.at[cid].add(Pw[..., :, None] * P[..., None, :])
        B = B.at[cid].add(Pw[..., :, None] * y[:, None, None, :])
        cnt = cnt.at[cid].add(ok.astype(jnp.int32))
        return A, B, cnt

    init = (jnp.zeros((n_cells + 1, m, m), dt), jnp.zeros((n_cells + 1, m, R), dt),
            jnp.zeros((n_cells + 1,), jnp.int32))
    # Under a mesh each device assembles every cell's Gram from its own samples and one
    # psum adds them (a copy of the cells' Grams per device).
    A, B, cnt = chunked_sum(body, init, (pad_chunks(points, chunk, fill=0.0),
                                         pad_chunks(values, chunk, fill=0.0),
                                         pad_chunks(weights, chunk, fill=0.0)))
    return A[:-1], B[:-1], cnt[:-1]


@functools.partial(jax.jit, static_argnames=("k", "degree", "basis"))
def _borrow_jit(centres, points, values, weights, cell_size, k, degree, basis):
    """Grams for cells that borrow their ``k`` nearest samples (Chebyshev distance in
    cell units): ``(A, B, scale)`` with the support half-width ``scale`` in cells just
    enclosing those samples."""
    d = jnp.max(jnp.abs(points[None] - centres[:, None]) / cell_size, -1)  # (Cb, n)
    neg, idx = jax.lax.optimization_barrier(jax.lax.top_k(-d, k))
    scale = jnp.maximum(-neg[:, -1], 0.5) * (1.0 + 1e-3)
    u = (points[idx] - centres[:, None]) / (scale[:, None, None] * cell_size)
    P = poly_basis(u, degree, basis)
    Pw = P * weights[idx][..., None]
    return (jnp.einsum("ckm,ckn->cmn", Pw, P), jnp.einsum("ckm,ckr->cmr", Pw, values[idx]),
            scale)


@jax.jit
def _batched_solve_jit(A, B, ridge, limit):
    """One equilibrated LU per cell (batched), all right-hand sides of a cell per
    factor: ``(coeffs, cond, ridge_used)``."""
    gram = factor_batched(A, ridge, limit=limit)
    return solve_batched(gram, B), gram.cond, gram.ridge


#: Rounds of condition-driven borrowing in `fit_local` (each doubles the samples an
#: ill-conditioned cell borrows): 4 rounds reach 16x ``min_samples``, 320 samples at
#: degree 2, a round to spare on the default scene (2000 density samples), where every
#: cell ends below `COND_LIMIT_F32` before the last (tests/fields/test_poly.py,
#: ``test_local_borrows_until_well_conditioned``, checks that the rounds get there).
BORROW_ROUNDS = 4


def _check_local_degree(fn, degree):
    """``None`` for one degree 0..4, else the pair ``(d_01, d_2)`` (both 0..4)."""
    if isinstance(degree, int | np.integer) and not isinstance(degree, bool):
        _check_degree(degree)
        if degree > 4:
            raise ValueError(f"{fn}: degree={degree}: expected 0..4 for local fits")
        return None
    d = tuple(degree) if isinstance(degree, list | tuple) else ()
    if len(d) != 2 or not all(isinstance(x, int | np.integer) and not isinstance(x, bool)
                              and 0 <= x <= 4 for x in d):
        raise ValueError(f"{fn}: degree={degree!r}: expected an int 0..4 or a pair"
                         " (bands 0-1, bands >= 2) of ints 0..4")
    return tuple(int(x) for x in d)


def _grid_for(lo, hi, cells):
    extent = hi - lo
    if isinstance(cells, int | np.integer):
        if cells < 1:
            raise ValueError(f"fit_local: cells={cells!r}: expected >= 1")
        dims = np.maximum(1, np.round(cells * extent / extent.max())).astype(int)
    else:
        dims = np.asarray(cells, int)
        if dims.shape != (3,) or dims.min() < 1:
            raise ValueError(f"fit_local: cells={cells!r}: expected an int or three ints >= 1")
    if int(np.prod(dims)) > 256**3:
        raise ValueError(f"fit_local: cells={cells!r} gives {dims.tolist()} cells; too many")
    return dims, extent / dims


def _dilate_seeds(seed):
    """Cells ``(gx, gy, gz)`` bool from seeds ``(gx + 1, gy + 1, gz + 1)``: a seed at
    ``g0 + 1`` (``g0`` the lowest of the 8 cells around a position, -1..g-1) marks the
    cells ``g0 + {0, 1}`` on each axis, so cell ``g`` is marked by seeds ``g`` and
    ``g + 1``."""
    for axis in range(3):
        seed = (seed[(slice(None),) * axis + (slice(None, -1),)]
                | seed[(slice(None),) * axis + (slice(1, None),)])
    return seed


def _mark_cells(pos, lo, h, dims):
    """Grid cells whose weight support (two cells wide, centred on the cell) contains
    any of ``pos`` ``(p, 3)``: the 8 cells around each position (those inside the
    grid), as seeds on the cell grid dilated by one cell."""
    g0 = np.floor((pos - lo) / h - 0.5).astype(np.int64)
    s = g0[np.all((g0 >= -1) & (g0 < dims), -1)] + 1  # a seed marks at least one cell
    seed = np.zeros(tuple(dims + 1), bool)
    seed[s[:, 0], s[:, 1], s[:, 2]] = True
    return _dilate_seeds(seed)


def _scatter_any(out, occ, m, axis):
    """``out[s] |= any(occ[v] for m[v] == s)`` along ``axis``, for a nondecreasing
    ``m`` (entries outside ``out`` dropped): one `np.logical_or.reduceat` over the runs
    of equal ``m``."""
    keep = np.flatnonzero((m >= 0) & (m < out.shape[axis]))  # contiguous: m is monotone
    if not keep.size:
        return
    a, b = keep[0], keep[-1] + 1
    mm = m[a:b]
    starts = np.flatnonzero(np.concatenate([[True], mm[1:] != mm[:-1]]))
    red = np.logical_or.reduceat(occ[(slice(None),) * axis + (slice(a, b),)], starts,
                                 axis=axis)
    np.moveaxis(out, axis, 0)[mm[starts]] |= np.moveaxis(red, axis, 0)


def occupied_cells(occupancy: Volume, dims) -> np.ndarray:
    """The cells of a ``dims`` ``(gx, gy, gz)`` grid over ``occupancy``'s box that
    `fit_local` creates: those whose weight support (two cells wide, centred on the
    cell) holds a corner of a voxel of positive density. ``(gx, gy, gz)`` bool.

    The same cells as the 8 cells around each of the 8 corners of each occupied
    voxel, without expanding the voxels: the cell around a corner depends on one
    coordinate per axis and is nondecreasing in it, so the occupancy is OR-pooled onto
    the cell seeds one axis at a time (the axes that shrink most first) and the seeds
    are dilated by one cell (`_dilate_seeds`). Memory: the ``(nx, ny, nz)`` bool
    occupancy plus pooled slabs no larger than it or the cell grid (at most 3 bytes
    per voxel when cells are coarser than voxels, `tests/fields/test_memory.py`), where
    the corner expansion held ``64`` int64 triples per occupied voxel (1.5 kB, twice
    over)."""
    dens = np.asarray(occupancy.density)
    lo = np.asarray(occupancy.bbox_min, np.float64)
    hi = np.asarray(occupancy.bbox_max, np.float64)
    dims = np.asarray(dims, int)
    shape = np.asarray(dens.shape)
    vs, h = (hi - lo) / shape, (hi - lo) / dims
    occ = dens > 0
    for axis in np.argsort((dims + 1) / shape, kind="stable"):
        c = np.arange(shape[axis] + 1, dtype=np.int64)  # corner coordinates on the axis
        f = np.floor((c * vs[axis] + lo[axis] - lo[axis]) / h[axis] - 0.5).astype(np.int64)
        out = np.zeros(occ.shape[:axis] + (dims[axis] + 1,) + occ.shape[axis + 1:], bool)
        _scatter_any(out, occ, f[:-1] + 1, axis)  # each voxel's lower corner
        _scatter_any(out, occ, f[1:] + 1, axis)  # and its upper corner
        occ = out
    return _dilate_seeds(occ)


def _band_groups(degree, degrees, R, value_shape):
    """The cells' degree, the per-band pair (None when it collapses to one degree: no
    band >= 2, or equal degrees) and the band groups ``[(m_g, columns)]`` of ``R``
    value columns, one factor per cell per group."""
    r1 = min(4, value_shape[0]) * (R // value_shape[0])  # bands 0-1 columns
    if degrees is not None:
        if r1 == R or degrees[0] == degrees[1]:  # one group (no band >= 2, or one degree)
            degree, degrees = degrees[0], None
        else:
            degree = max(degrees)
    degree = int(degree)
    groups = ([(num_terms(degrees[0]), slice(0, r1)), (num_terms(degrees[1]), slice(r1, R))]
              if degrees is not None else [(num_terms(degree), slice(0, R))])
    return degree, degrees, groups


def _min_samples(fn, n, degree, min_samples):
    """The samples a cell needs before it borrows (default ``max(2 m, 8)``), between the
    ``m`` terms of a cell and the ``n`` samples; too few samples for one cell is an
    error."""
    m = num_terms(degree)
    min_samples = max(2 * m, 8) if min_samples is None else int(min_samples)
    if n < m:
        raise ValueError(f"{fn}: {n} samples (points.shape[0]) are fewer than the {m} terms"
                         f" of a degree-{degree} cell; pass more samples or a lower degree")
    return min(max(min_samples, m), n)


def _grid_box(occupancy, pts_np):
    """``(lo, hi)`` float64 of a cell grid: ``occupancy``'s box, else the samples'
    ``pts_np`` padded by 1e-6 of its size, no axis flat."""
    if occupancy is not None:
        lo = np.asarray(occupancy.bbox_min, np.float64)
        hi = np.asarray(occupancy.bbox_max, np.float64)
    else:
        lo, hi = pts_np.min(0), pts_np.max(0)
        pad = 1e-6 * max(float((hi - lo).max()), 1e-30)
        lo, hi = lo - pad, hi + pad
        hi = np.where(hi - lo > 1e-9 * (hi - lo).max(), hi, lo + (hi - lo).max())
    return lo, hi


def _active_cells(fn, pts_np, occupancy, cells):
    """The grid over ``occupancy``'s box (else the samples' ``pts_np``, padded) and its
    active cells, those whose weight support holds samples (or positive voxels):
    ``(lo (3,), h (3,), active (C_a, 3), index (gx, gy, gz) int32, -1 if inactive)``."""
    if occupancy is not None and not isinstance(occupancy, Volume):
        raise ValueError(f"{fn}: occupancy must be a shfit.Volume; got {type(occupancy)}")
    lo, hi = _grid_box(occupancy, pts_np)
    dims, h = _grid_for(lo, hi, cells)
    if occupancy is not None:
        mark = occupied_cells(occupancy, dims)
    else:
        mark = _mark_cells(pts_np, lo, h, dims)
    index_np = np.full(tuple(dims), -1, np.int32)
    active = np.argwhere(mark)
    n_cells = len(active)
    if n_cells == 0:
        raise ValueError(f"{fn}: no active cells (occupancy has no positive density"
                         " inside the grid)")
    index_np[tuple(active.T)] = np.arange(n_cells, dtype=np.int32)
    return lo, h, active, jnp.asarray(index_np)


@dataclasses.dataclass(frozen=True)
class _CellSolver:
    """The active cells' systems: `borrow` refits cells on their nearest samples (and
    marks them in ``borrowed``), `solve` factors every cell once per band group."""

    points: jax.Array
    values: jax.Array
    weights: jax.Array
    lo: np.ndarray
    h: np.ndarray
    active: np.ndarray
    cell_size: jax.Array
    degree: int
    basis: str
    groups: list
    ridge: float
    limit: float
    borrowed: np.ndarray  # (C_a,) bool, updated in place by `borrow`

    def borrow(self, A, B, scale, need, k):
        """Cells ``need`` on their ``k`` nearest samples: ``(A, B, scale)`` updated."""
        dt = self.points.dtype
        nb = 1 << int(math.ceil(math.log2(need.size)))  # bucket: fewer compiles
        sel = np.concatenate([need, np.full(nb - need.size, need[0])])
        centres = jnp.asarray(self.lo + (self.active[sel] + 0.5) * self.h, dt)
        Ab, Bb, sb = _borrow_jit(centres, self.points, self.values, self.weights,
                                 self.cell_size, int(k), int(self.degree), self.basis)
        self.borrowed[need] = True
        return (A.at[need].set(Ab[: need.size]), B.at[need].set(Bb[: need.size]),
                scale.at[need].set(sb[: need.size]))

    def solve(self, A, B):
        """``(coeffs per group, cond (C_a,), ridge_used (C_a,))``: the largest over the
        groups."""
        dt = self.points.dtype
        out = [_batched_solve_jit(A[:, :mg, :mg], B[:, :mg, cols], jnp.asarray(self.ridge, dt),
                                  jnp.asarray(self.limit, dt)) for mg, cols in self.groups]
        cond = functools.reduce(jnp.maximum, [c for _, c, _ in out])
        return [c for c, _, _ in out], cond, functools.reduce(jnp.maximum,
                                                              [r for _, _, r in out])


def _solve_cells(solver, A, B, cnt, scale, min_samples):
    """Borrow for cells with fewer than ``min_samples`` samples, solve, then up to
    `BORROW_ROUNDS` rounds of borrowing twice as many for the cells still above the
    condition limit; cells borrowing did not help go back to their first support.
    Returns ``(coeffs, cond, ridge_used, scale, k)`` (``k``: the most samples borrowed)."""
    n, limit = solver.points.shape[0], solver.limit
    need, k = np.flatnonzero(np.asarray(cnt) < min_samples), min_samples
    if need.size:
        A, B, scale = solver.borrow(A, B, scale, need, k)
    coeffs, cond, ridge_used = solver.solve(A, B)
    first = (A, B, scale, solver.borrowed.copy())
    for _ in range(BORROW_ROUNDS):
        need = np.flatnonzero(np.asarray(cond) > limit)
        if not need.size or k >= n:
            break
        k = min(2 * k, n)
        A, B, scale = solver.borrow(A, B, scale, need, k)
        coeffs, cond, ridge_used = solver.solve(A, B)
    bad = np.flatnonzero(np.asarray(cond) > limit)
    if bad.size and k > min_samples:  # borrowing did not help them: their own samples
        A, B = A.at[bad].set(first[0][bad]), B.at[bad].set(first[1][bad])
        scale = scale.at[bad].set(first[2][bad])
        solver.borrowed[bad] = first[3][bad]
        coeffs, cond, ridge_used = solver.solve(A, B)
    return coeffs, cond, ridge_used, scale, k


def _warn_ill_cells(fn, cond, limit, k, ridge_used):
    """The summary `IllConditionedFitWarning` for cells still above ``limit`` (issued
    at the caller of ``fn``)."""
    n_bad = int(jnp.sum(cond > limit))
    if n_bad:
        warnings.warn(IllConditionedFitWarning(
            f"{fn}: {n_bad} of {cond.shape[0]} cells had equilibrated Gram condition numbers"
            f" above {limit:.0e} (max {float(jnp.max(cond)):.3g}) after borrowing up to {k}"
            " nearest samples, and were regularised",
            cond=float(jnp.max(cond)), ridge=float(jnp.max(ridge_used))), stacklevel=3)


def fit_local(points: ArrayLike, values: ArrayLike, *,
              cells: int | tuple[int, int, int] = 12,
              degree: int | tuple[int, int] = 2,
              overlap: float = 1.0, occupancy: Volume | None = None,
              basis: str = "legendre", ridge: float = LOCAL_RIDGE,
              min_samples: int | None = None,
              weights: ArrayLike | None = None,
              chunk: int = 1024, storage_dtype: str = "float32") -> LocalPoly:
    """A partition of unity of local polynomial fits: the model that models only what
    a scene needs.

    The grid spans ``occupancy``'s box if given, else the sample box; ``cells`` cells
    along its longest axis (others in proportion) or an explicit ``(gx, gy, gz)``. A
    cell is created only where its weight support holds samples (or, with
    ``occupancy``, voxels of positive density). Each active cell fits ``degree`` on the
    samples within its support (Chebyshev half-width ``overlap`` cells), weighted by the
    cell's smooth hat stretched over that support, with a relative ``ridge``; one LU
    per cell (per band group) shared by all K. A cell with fewer than
    ``min_samples`` samples there (default ``max(2 m, 8)``) borrows from a larger
    support: its ``min_samples`` nearest samples (Chebyshev distance), the support
    grown just enough to hold them. Too few samples is also what leaves a cell's Gram
    ill conditioned (its samples one-sided or nearly coplanar), so a cell whose Gram
    exceeds `cond_limit` borrows again with twice as many nearest samples, up to
    `BORROW_ROUNDS` times; a cell still above the limit after that (its samples on a
    sheet, say, however many) keeps its first support and gets the automatic ridge,
    and a summary `IllConditionedFitWarning` says how many.

    Args:
        points: ``(n, 3)`` samples; values ``(n, K)`` or ``(n, K, C)``.
        cells: grid resolution (int along the longest axis, or three ints).
        degree: local total degree 0..4 (static), or ``(d_01, d_2)``: degree ``d_01``
            for SH bands 0-1 (the values' first 4 coefficients) and ``d_2`` for bands
            >= 2 (the image error under a soft sky sits in bands 0-1); one Gram per
            cell at the larger degree, one factor per cell per band group (its leading
            block: the graded basis is nested).
        overlap: support half-width in cells, in ``[1, 1.5]`` (1, the default, is the
            blending weight's own support; 1.5 is the most the 27-cell assembly
            reaches). On sphere_cloud a wider support fitted no better than 1.0 (an
            uncommitted comparison; `experiments/bench_fit.py` does not vary ``overlap``).
        occupancy: optional `Volume`; cells are created where its density is positive.
        basis: local basis (``"legendre"`` or ``"monomial"``, both well conditioned on
            ``[-1, 1]``).
        ridge: relative ridge of each cell's equilibrated Gram.
        min_samples: samples a cell needs before it borrows.
        weights: ``(n,)`` sample weights.
        chunk: samples per assembly chunk (static).
        storage_dtype: ``"float32"`` or ``"float16"``: every cell's and the
            background's coefficients (as `fit_polynomial`).
    """
    fn = "fit_local"
    check_storage_dtype(storage_dtype, f"{fn}: storage_dtype")
    degrees = _check_local_degree(fn, degree)
    _check_basis(basis)
    if not (np.isfinite(overlap) and 1.0 <= overlap <= 1.5):
        raise ValueError(f"{fn}: overlap={overlap!r}: expected a value in [1, 1.5]")
    ridge = _check_ridge(fn, ridge)
    points, values, weights, value_shape = _check_inputs(fn, points, values, weights)
    degree, degrees, groups = _band_groups(degree, degrees, values.shape[1], value_shape)
    n, dt = points.shape[0], points.dtype
    min_samples = _min_samples(fn, n, degree, min_samples)
    lo, h, active, index = _active_cells(fn, np.asarray(points, np.float64), occupancy, cells)
    n_cells = len(active)
    grid_lo, cell_size = jnp.asarray(lo, dt), jnp.asarray(h, dt)
    A, B, cnt = _local_assemble_jit(points, values, weights, index, grid_lo, cell_size,
                                    jnp.asarray(overlap, dt), n_cells, degree, basis,
                                    min(check_chunk("chunk", chunk), n))
    solver = _CellSolver(points, values, weights, lo, h, active, cell_size, degree, basis,
                         groups, ridge, cond_limit(dt), np.zeros(n_cells, bool))
    coeffs, cond, ridge_used, scale, k = _solve_cells(
        solver, A, B, cnt, jnp.full((n_cells,), overlap, dt), min_samples)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IllConditionedFitWarning)
        bg = fit_polynomial(points, values.reshape((n,) + value_shape), min(2, degree),
                            basis=basis, ridge=ridge, weights=weights)
    field = LocalPoly(coeffs[0], scale, index, grid_lo, cell_size, bg, cond,
                      jnp.asarray(solver.borrowed), value_shape, degree, basis,
                      coeffs_hi=coeffs[1] if len(coeffs) > 1 else None,
                      degrees=None if degrees is None else tuple(int(d) for d in degrees))
    _warn_ill_cells(fn, cond, solver.limit, k, ridge_used)
    return field.with_storage(storage_dtype)
