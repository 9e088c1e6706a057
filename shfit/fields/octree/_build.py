"""Building an octree field (`fit_octree`): the root lattice, the root fits with their
degree fallback, and the refinement rounds that split leaves by their held-out error.

A leaf's fit depends only on its own box, so the tree is refined leaf by leaf (each
leaf's held-out error ``E`` and window mass ``M``: `shfit.fields.octree._boxfit`):

1. Each round takes the leaves (below ``max_depth``, not yet refused) with the largest
   ``E`` (the top `SPLIT_FRACTION`, at most what the ``max_cells`` budget allows) and
   fits their 8 children on the parent's support samples. A child whose support holds
   no occupied voxel (no sample, without an occupancy volume) is dropped: empty space
   needs no fit.
2. A child *fits* when it has at least ``margin * m`` samples (``m`` the basis size of
   the larger degree) and an equilibrated Gram below `shfit.fields.poly.cond_limit`. A
   split is accepted when at least one child fits and the fitting children's held-out
   error per unit window mass is below `SPLIT_GAIN` times the parent's (``sum E_c /
   sum M_c < 0.9 E_p / M_p``); otherwise the parent is refused for good. A child too
   thin to fit (the cloud's fringe) *inherits* its parent's polynomial, re-expressed
   exactly in its own coordinates (`restriction`), and is not split again. A leaf
   already at round-off (`ERR_FLOOR`) is never split. So no leaf is ever ill
   conditioned by a split: the rule, not a ridge, keeps every cell conditioned.
3. A root cell that is ill conditioned at the requested degree (a sliver of cloud in a
   corner) fits the next lower degree, down to 0 (its higher coefficients are zero in
   the nested basis); a root cell with no sample at all is dropped. `fit_octree`
   counts them (``OctreePoly.leaf_degree``).

Leaves are held as a Python list of dicts while the tree grows (``level``, ``g``,
``coeffs`` [blocks], ``cond``, ``count``, ``mass``, ``err``, ``deg``, ``rows``,
``final``) and assembled into the root grid and child table of `OctreePoly` at the end.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike

from shfit.core.volume import Volume
from shfit.fields.octree._boxfit import _Fits, _Fitter, _Occupied
from shfit.fields.octree._checks import (
    _channel_weights,
    _check_options,
    _check_values,
)
from shfit.fields.octree._field import _OFFS8, DEFAULT_CHUNK, OctreePoly
from shfit.fields.octree._restriction import _pad_block, _restrict
from shfit.fields.poly import (
    LOCAL_RIDGE,
    IllConditionedFitWarning,
    fit_polynomial,
    num_terms,
)

#: Root cells on the long axis of the box (the coarse lattice the octree refines).
DEFAULT_BASE_CELLS = 3
#: Levels below the root: a leaf is at least ``cell_size / 2^depth``.
DEFAULT_MAX_DEPTH = 3
#: Leaf budget (the storage budget: a leaf of degree (2, 1) at 16 SH coefficients
#: stores 88 floats, 352 bytes in float32).
DEFAULT_MAX_CELLS = 512
#: Samples (in the child's support, positive weight) per basis function a child needs
#: before its parent may split.
DEFAULT_MARGIN = 1.5
#: Fraction of the refinable leaves (largest held-out error first) split per round.
SPLIT_FRACTION = 0.25
#: A split must cut the held-out error per unit window mass to below this fraction of
#: the parent's (a split that gains less only spends storage).
SPLIT_GAIN = 0.9
#: A leaf whose held-out mean-square error is below this fraction of the values' mean
#: square is at round-off already (float32: (100 eps)^2): it is never split.
ERR_FLOOR = 1.4e-10
#: Largest finest-half-lattice grid on which `fit_octree` counts the candidates (2^21
#: cells: a 128^3 lattice, depth 4 from 4 root cells); beyond it every level's 8
#: cells are blended (exact as well, only slower).
COUNT_POINTS_MAX = 1 << 21
#: Rounds of refinement at most (each round at least one split or it stops).
_MAX_ROUNDS = 64


def fit_octree(points: ArrayLike, values: ArrayLike, *,
               base_cells: int = DEFAULT_BASE_CELLS,
               max_depth: int = DEFAULT_MAX_DEPTH,
               max_cells: int = DEFAULT_MAX_CELLS,
               margin: float = DEFAULT_MARGIN,
               degree: int | tuple[int, int] = 2,
               occupancy: Volume | None = None,
               weights: ArrayLike | None = None,
               channel_weights: ArrayLike | None = None,
               basis: str = "legendre", ridge: float = LOCAL_RIDGE,
               storage_dtype: str = "float32",
               chunk: int = DEFAULT_CHUNK) -> OctreePoly:
    """An octree-refined partition of unity of local fits (`shfit.fields.octree`).

    Args:
        points: ``(n, 3)`` samples; values ``(n, K)`` or ``(n, K, C)``.
        base_cells: root cells on the long axis of the box (occupancy's, else the
            samples').
        max_depth: levels below the root at most (0: the root lattice only).
        max_cells: leaf budget; refinement stops before it is exceeded (a root lattice
            above it is kept and not refined).
        margin: a child needs ``margin * m`` samples in its support (``m`` the basis
            size of the larger degree), ``>= 1``.
        degree: local total degree 0..4, or ``(d_01, d_2)`` for SH bands 0-1 and >= 2
            (as `shfit.fields.poly.fit_local`).
        occupancy: optional `Volume`: cells exist where their support overlaps positive
            density (else where it holds samples).
        weights: ``(n,)`` sample weights (``[fit] weights``), ``>= 0``, not all zero.
        channel_weights: ``(K,)`` per-SH-coefficient weights of the held-out error that
            drives the splits (``[fit] channel_weights``; default 1).
        basis: ``"legendre"`` (default) or ``"monomial"``; ridge: relative ridge of each
            leaf's equilibrated Gram.
        storage_dtype: ``"float32"`` (a float64 fit stays float64) or ``"float16"``:
            every leaf's and the background's coefficients as stored, evaluated in
            float32 (`shfit.fields.base`' one mechanism; geometry and the tree stay
            float32 / int32).
        chunk: points per evaluation chunk (static).

    Raises:
        ValueError: bad arguments (naming them) or no cell with samples.
    """
    fn = "fit_octree"
    d01, d2, pair, base_cells, max_depth, max_cells, chunk = _check_options(
        fn, degree, base_cells, max_depth, max_cells, chunk, margin, basis, ridge,
        storage_dtype, occupancy)
    points, values, w, value_shape = _check_values(fn, points, values, weights)
    R = values.shape[1]
    K = value_shape[0]
    dt = points.dtype
    cw = _channel_weights(fn, channel_weights, K, R // K, dt)
    d01, d2, degrees, r1 = _band_degrees(d01, d2, pair, K, R // K, R)
    dmax = max(d01, d2)
    need = int(math.ceil(margin * num_terms(dmax)))
    pts_np = np.asarray(points, np.float64)
    w_np = np.asarray(w, np.float64)
    b = _Build(_Fitter(points, values, w, cw, ridge, degrees, r1, basis, pts_np, w_np),
               _Occupied(occupancy, pts_np, w_np), _lattice(occupancy, pts_np, base_cells),
               d01, d2, degrees, dmax, basis)
    leaves = _root_leaves(fn, b)
    floor = ERR_FLOOR * float(jnp.sum(w[:, None] * cw * values ** 2) / jnp.sum(w))
    leaves, stats = _refine(b, leaves, floor, need, max_depth, max_cells)
    field = _assemble(b, leaves, dt, value_shape, chunk, points, values, w, ridge)
    field = dataclasses.replace(field, refine_stats=tuple(stats.items()))
    field = _count_candidates(field, b.lattice, dt)
    limit = b.fitter.limit
    bad = int(np.sum(np.asarray(field.cond_cells) > limit))
    if bad:  # only a root cell of degree 0 can get here (its fit is a weighted mean)
        warnings.warn(IllConditionedFitWarning(
            f"{fn}: {bad} of {field.n_cells} leaves are above the condition limit"
            f" {limit:.0e}", cond=field.cond), stacklevel=2)
    return field.with_storage(storage_dtype)


def _band_degrees(d01, d2, pair, K, C, R):
    """``(d_01, d_2, degrees, r1)``: the band pair kept (``degrees``) only when bands >= 2
    exist (``r1 < R`` columns are bands 0-1's), else one degree for all columns."""
    r1 = min(4, K) * C
    degrees = (d01, d2) if pair and r1 < R else None
    if degrees is None:
        d01 = d2 = max(d01, d2) if not pair else (d01 if r1 == R else max(d01, d2))
    return d01, d2, degrees, r1


# ------------------------------------------------------------------------- the build


@dataclasses.dataclass(frozen=True)
class _Lattice:
    """The root lattice: origin ``lo``, box ``extent``, ``dims0`` root cells per axis of
    size ``h0`` (numpy, float64)."""

    lo: np.ndarray
    extent: np.ndarray
    dims0: np.ndarray
    h0: np.ndarray

    def boxes(self, level, g):
        """Centres and half-widths ``(P, 3)`` of the level-``level`` cells ``g``."""
        s = self.h0 / 2.0 ** level
        c = self.lo + (np.asarray(g, np.float64) + 0.5) * s
        return c, np.broadcast_to(s, c.shape).copy()


def _lattice(occupancy, pts_np, base_cells) -> _Lattice:
    """``base_cells`` root cells on the long axis of the occupancy's box (else the
    samples', padded by 1e-6 of its size and never flat), the others in proportion."""
    if occupancy is not None:
        lo = np.asarray(occupancy.bbox_min, np.float64)
        hi = np.asarray(occupancy.bbox_max, np.float64)
    else:
        lo, hi = pts_np.min(0), pts_np.max(0)
        pad = 1e-6 * max(float((hi - lo).max()), 1e-30)
        lo, hi = lo - pad, hi + pad
        hi = np.where(hi - lo > 1e-9 * (hi - lo).max(), hi, lo + (hi - lo).max())
    extent = hi - lo
    dims0 = np.maximum(1, np.round(base_cells * extent / extent.max())).astype(np.int64)
    return _Lattice(lo, extent, dims0, extent / dims0)


@dataclasses.dataclass(frozen=True)
class _Build:
    """What every step of one `fit_octree` call shares: the box fits, the occupancy
    test, the root lattice and the degrees (``degrees`` the band pair or None, ``dmax``
    the larger)."""

    fitter: _Fitter
    occupied: _Occupied
    lattice: _Lattice
    d01: int
    d2: int
    degrees: tuple | None
    dmax: int
    basis: str


def _add_fits(leaves, level, gs, fits: _Fits, rows, deg, dmax):
    """Append one leaf per fitted box (cells ``gs`` at ``level``, fitted at ``deg``: a
    fallback degree below ``dmax`` is final)."""
    for i, g in enumerate(gs):
        leaves.append(dict(level=level, g=tuple(int(a) for a in g),
                           coeffs=[c[i] for c in fits.coeffs], cond=float(fits.cond[i]),
                           count=int(fits.count[i]), mass=float(fits.mass[i]),
                           err=float(fits.err[i]), deg=deg, rows=rows[i],
                           final=deg < dmax))


def _root_leaves(fn, b: _Build) -> list:
    """The root cells whose support overlaps the occupancy (or the samples), each fitted
    at the highest degree it is conditioned at (down to 0); a root with no sample is
    dropped. Sets the fitter's width from the roots' supports."""
    lat, fitter = b.lattice, b.fitter
    g_all = np.argwhere(np.ones(tuple(lat.dims0), bool))
    c_all, s_all = lat.boxes(0, g_all)
    keep = b.occupied(c_all - s_all, c_all + s_all)
    g_root = g_all[keep]
    if len(g_root) == 0:
        raise ValueError(f"{fn}: no root cell overlaps the occupancy (or the samples)")
    c_r, s_r = lat.boxes(0, g_root)
    rows_r = fitter.support_rows(c_r, s_r)
    fitter.set_width(max(len(r) for r in rows_r))
    leaves = []
    # lower-degree blocks padded to the full sizes (the graded basis is nested)
    sizes = [num_terms(dg) for dg in ((b.d01, b.d2) if b.degrees is not None else (b.dmax,))]
    todo = np.flatnonzero([len(r) > 0 for r in rows_r])
    for d in range(b.dmax, -1, -1):  # root fallback: lower degree where ill conditioned
        if not todo.size:
            break
        fits = fitter.fit(c_r[todo], s_r[todo], [rows_r[i] for i in todo],
                          min(b.d01, d), min(b.d2, d))
        good = ((fits.cond <= fitter.limit) & (fits.count >= num_terms(d)) if d > 0
                else np.ones(todo.size, bool))
        sel = np.flatnonzero(good)
        full = [_pad_block(c, m) for c, m in zip(fits.coeffs, sizes, strict=True)]
        _add_fits(leaves, 0, g_root[todo[sel]], dataclasses.replace(fits, coeffs=full)
                  .select(sel), [rows_r[i] for i in todo[sel]], d, b.dmax)
        todo = todo[~good]
    return leaves


@dataclasses.dataclass(frozen=True)
class _Kids:
    """The occupied children of one round's leaves to split: cells ``g`` ``(P, 3)``,
    ``parent`` leaf indices ``(P,)``, box centres and half-widths ``c``, ``s`` and each
    child's support samples ``rows``."""

    g: np.ndarray
    parent: np.ndarray
    c: np.ndarray
    s: np.ndarray
    rows: list


def _refine(b: _Build, leaves, floor, need, max_depth, max_cells):
    """Split rounds (module docstring) until nothing is left to split or the budget is
    spent: the final leaves and the counts of splits, refusals and inherited children."""
    stats = dict(splits=0, refused_samples=0, refused_cond=0, refused_gain=0, inherited=0)
    for lf in leaves:
        lf["final"] |= lf["err"] <= floor * lf["mass"]
    for _ in range(_MAX_ROUNDS):
        take = _to_split(leaves, max_depth, max_cells)
        if not take:
            break
        kids = _children(b, leaves, take)
        if kids is None:
            for i in take:
                leaves[i]["final"] = True
            continue
        # (a child with no sample fits on the zero-weight padding row: count 0, refused)
        fits = b.fitter.fit(kids.c, kids.s, [r if len(r) else np.asarray([b.fitter.pad])
                                             for r in kids.rows], b.d01, b.d2)
        drop = set(_judge(b, leaves, take, kids, fits, need, floor, stats))
        leaves = [lf for i, lf in enumerate(leaves) if i not in drop]
    return leaves, stats


def _to_split(leaves, max_depth, max_cells) -> list:
    """This round's leaves to split, largest held-out error first (none when no leaf is
    refinable or the budget has no room for 7 more)."""
    cand = [i for i, lf in enumerate(leaves) if not lf["final"] and lf["level"] < max_depth]
    room = (max_cells - len(leaves)) // 7
    if not cand or room < 1:
        return []
    cand.sort(key=lambda i: -leaves[i]["err"])
    return cand[: max(1, min(room, int(math.ceil(SPLIT_FRACTION * len(cand)))))]


def _children(b: _Build, leaves, take) -> _Kids | None:
    """The occupied children of the leaves ``take``, each with the samples of its
    parent's support inside its own; None when no child is occupied."""
    lat = b.lattice
    kids_g, kids_par, kids_rows = [], [], []
    for i in take:
        lf = leaves[i]
        g = np.asarray(lf["g"]) * 2 + _OFFS8  # (8, 3)
        c, s = lat.boxes(lf["level"] + 1, g)
        occ = b.occupied(c - s, c + s)
        for j in np.flatnonzero(occ):
            kids_g.append(g[j])
            kids_par.append(i)
            kids_rows.append(lf["rows"])
    if not kids_g:
        return None
    kids_g = np.asarray(kids_g)
    kids_lev = np.asarray([leaves[i]["level"] + 1 for i in kids_par])
    c = lat.lo + (kids_g + 0.5) * (lat.h0 / 2.0 ** kids_lev[:, None])
    s = np.broadcast_to(lat.h0, c.shape) / 2.0 ** kids_lev[:, None]
    rows = [r[np.all(np.abs(b.fitter.pts_np[r] - ci) < si, -1)] if len(r) else r
            for r, ci, si in zip(kids_rows, c, s, strict=True)]
    return _Kids(kids_g, np.asarray(kids_par), c, s, rows)


def _judge(b: _Build, leaves, take, kids: _Kids, fits: _Fits, need, floor, stats) -> list:
    """Accept or refuse each split of ``take`` (module docstring, item 2): the accepted
    parents' indices (to remove); their children are appended to ``leaves``."""
    remove = []
    for i in take:
        sel = np.flatnonzero(kids.parent == i)
        lf = leaves[i]
        fits_ok = (fits.count[sel] >= need) & (fits.cond[sel] <= b.fitter.limit)
        if not fits_ok.any():
            lf["final"] = True
            stats["refused_samples" if np.all(fits.count[sel] < need)
                  else "refused_cond"] += 1
            continue
        own = sel[fits_ok]
        if not (fits.err[own].sum() / max(fits.mass[own].sum(), 1e-300)
                < SPLIT_GAIN * lf["err"] / max(lf["mass"], 1e-300)):
            lf["final"] = True
            stats["refused_gain"] += 1
            continue
        remove.append(i)
        stats["splits"] += 1
        _add_fits(leaves, lf["level"] + 1, kids.g[own], fits.select(own),
                  [kids.rows[j] for j in own], b.dmax, b.dmax)
        for lf_new in leaves[-own.size:]:
            lf_new["final"] |= lf_new["err"] <= floor * lf_new["mass"]
        stats["inherited"] += _inherit(b, leaves, lf, kids, fits, sel[~fits_ok])
    return remove


def _inherit(b: _Build, leaves, lf, kids: _Kids, fits: _Fits, thin) -> int:
    """The children ``thin`` (too thin to fit) of the split leaf ``lf`` take its
    polynomial, re-expressed in their own coordinates (exact, the same polynomial), and
    are not split again. Returns how many."""
    for j in thin:
        octant = kids.g[j] - 2 * np.asarray(lf["g"])
        blocks = [_restrict(c, octant, b.basis) for c in lf["coeffs"]]
        leaves.append(dict(level=lf["level"] + 1, g=tuple(int(a) for a in kids.g[j]),
                           coeffs=blocks, cond=lf["cond"], count=int(fits.count[j]),
                           mass=0.0, err=0.0, deg=lf["deg"], rows=kids.rows[j],
                           final=True))
    return len(thin)


# ------------------------------------------------------------------------- assembly


def _tree_tables(leaves, dims0):
    """The root grid ``(gx, gy, gz)`` and the child table ``(n_internal + 1, 8)`` of int32
    codes of the leaf list (`OctreePoly`), internal nodes created as needed."""
    root = np.full(tuple(dims0), -1, np.int32)
    nodes = {}  # (level, g) -> internal node id
    table = []

    def node_of(level, g):
        """Id of the internal node at (level, g), creating it (and its ancestors)."""
        key = (level, g)
        if key in nodes:
            return nodes[key]
        nid = len(table)
        nodes[key] = nid
        table.append(np.full(8, -1, np.int32))
        if level == 0:
            root[g] = nid
        else:
            parent = node_of(level - 1, tuple(a >> 1 for a in g))
            table[parent][(g[0] & 1) * 4 + (g[1] & 1) * 2 + (g[2] & 1)] = nid
        return nid

    for j, lf in enumerate(leaves):
        lev, g = lf["level"], lf["g"]
        if lev == 0:
            root[g] = -2 - j
        else:
            parent = node_of(lev - 1, tuple(a >> 1 for a in g))
            table[parent][(g[0] & 1) * 4 + (g[1] & 1) * 2 + (g[2] & 1)] = -2 - j
    table.append(np.full(8, -1, np.int32))  # spare row (no internal node: still indexable)
    return root, np.stack(table)


def _assemble(b: _Build, leaves, dt, value_shape, chunk, points, values, w,
              ridge) -> OctreePoly:
    """The `OctreePoly` of the leaf list: the tree tables, the coefficient blocks and the
    background fit (degree ``<= 2``) where no leaf reaches."""
    lat, dmax, degrees, basis = b.lattice, b.dmax, b.degrees, b.basis
    root, table = _tree_tables(leaves, lat.dims0)
    lo, h0 = lat.lo, lat.h0
    blocks = [jnp.asarray(np.stack([lf["coeffs"][k] for lf in leaves]), dt)
              for k in range(len(leaves[0]["coeffs"]))]
    n = points.shape[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IllConditionedFitWarning)
        bg = fit_polynomial(points, values.reshape((n,) + value_shape), min(2, dmax),
                            basis=basis, ridge=ridge, weights=w)
    depth = max(lf["level"] for lf in leaves)
    return OctreePoly(
        blocks[0], jnp.asarray(root), jnp.asarray(table), jnp.asarray(lo, dt),
        jnp.asarray(h0, dt), bg, jnp.asarray([lf["cond"] for lf in leaves], dt),
        jnp.asarray([lf["level"] for lf in leaves], jnp.int32),
        jnp.asarray([lf["deg"] for lf in leaves], jnp.int32),
        jnp.asarray([lo + (np.asarray(lf["g"]) + 0.5) * h0 / 2.0 ** lf["level"]
                     for lf in leaves], dt), value_shape, int(dmax),
        int(depth), 8 * (depth + 1), basis, int(chunk),
        coeffs_hi=blocks[1] if len(blocks) > 1 else None,
        degrees=None if degrees is None else tuple(degrees))


def _count_candidates(field: OctreePoly, lat: _Lattice, dt) -> OctreePoly:
    """``max_candidates`` set to the exact largest number of positive bumps: counted at
    every finest-half-lattice cell centre (above `COUNT_POINTS_MAX` cells, all
    ``8 (depth + 1)`` candidates are kept: exact too)."""
    res = lat.dims0 * 2 ** (field.depth + 1)
    if int(np.prod(res)) <= COUNT_POINTS_MAX:
        ax = [lat.lo[a] + (np.arange(res[a]) + 0.5) * (lat.extent[a] / res[a])
              for a in range(3)]
        grid = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
        cnt = field.support_count(jnp.asarray(grid, dt))
        field = dataclasses.replace(field, max_candidates=max(1, int(jnp.max(cnt))))
    return field
