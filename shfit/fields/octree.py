"""Octree-refined local polynomial fits: the local partition of unity with cells
refined where the weighted residual is (`fit_octree`, `OctreePoly`; docs/design.md,
"fields"; issue 11 item 2).

The model. A coarse lattice of root cells (``base`` cells on the long axis of the
occupancy box, others in proportion, as `shfit.fields.poly.fit_local`) is refined as an octree:
a leaf at level ``l`` is a box of size ``s_l = cell_size / 2^l`` at integer position
``g`` of the level-``l`` lattice, centred at ``c = grid_lo + (g + 1/2) s_l``. Each leaf
carries one local polynomial (Legendre, the graded basis of `shfit.fields.poly.poly_basis`,
in ``u = (x - c) / s_l``) and one C1 bump, the tensor product of the smooth hats
``b(x) = prod_i (1 - S(|x_i - c_i| / s_l))``, ``S(t) = 3t^2 - 2t^3``, whose support is
the leaf's box enlarged by half its size on every side (the hat of
`shfit.fields.poly.LocalPoly`, two cells wide). The field is the normalised blend
``f(x) = sum_j b_j(x) p_j(x) / sum_j b_j(x)``: a partition of unity over leaves of any
mix of sizes. Where the leaves are of one size the bumps already sum to one, so a tree
that never split is `shfit.fields.poly.LocalPoly` on the same lattice. Inside the leaves' union
the denominator is at least ``(1 - S(1/2))^3 = 1/8`` (a point's own leaf), so the
blend is C1 wherever the bumps are, across level jumps included; a point that no
leaf's support reaches (empty space) gets the `background` global fit of degree
``<= 2``, as `shfit.fields.poly.LocalPoly` does.

The fit. Each leaf solves its own weighted least squares over the samples in its
support, windowed by its bump: ``A = P^T W P`` with ``W = w_i b(x_i)`` (the sample
weights from ``[fit] weights`` times the bump), one equilibrated LU per leaf and band
group shared by all K channels (`shfit.fields.poly.factor_batched`/`solve_batched`; the
per-band degrees ``(d_01, d_2)`` as `shfit.fields.poly.fit_local`: one Gram at the larger
degree, each group solved on its leading block, the graded basis being nested). A
leaf's fit depends only on its own box, so the tree is refined leaf by leaf:

1. Every leaf's *held-out* error is its leave-one-out residual, exact for a linear
   least-squares fit: ``r_i / (1 - h_i)``, ``h_i = W_i p_i^T A^-1 p_i`` (leverage
   clipped at `LEVERAGE_MAX`), summed as ``E = sum_i W_i sum_k c_k r_k^2`` (channel
   weights ``c`` from ``[fit] channel_weights``, else 1), with the window mass
   ``M = sum_i W_i``. No sample is held back from the fit, and the run's probes stay
   the test set.
2. Each round takes the leaves (below ``max_depth``, not yet refused) with the largest
   ``E`` (the top `SPLIT_FRACTION`, at most what the ``max_cells`` budget allows) and
   fits their 8 children on the parent's support samples. A child whose support holds
   no occupied voxel (no sample, without an occupancy volume) is dropped: empty space
   needs no fit.
3. A child *fits* when it has at least ``margin * m`` samples (``m`` the basis size of
   the larger degree) and an equilibrated Gram below `shfit.fields.poly.cond_limit`. A split
   is accepted when at least one child fits and the fitting children's held-out error
   per unit window mass is below `SPLIT_GAIN` times the parent's (``sum E_c / sum M_c
   < 0.9 E_p / M_p``); otherwise the parent is refused for good. A child too thin to
   fit (the cloud's fringe) *inherits* its parent's polynomial, re-expressed exactly in
   its own coordinates (`_restriction`), and is not split again. A leaf already at
   round-off (`ERR_FLOOR`) is never split. So no leaf is ever ill conditioned by a
   split: the rule, not a ridge, keeps every cell conditioned.
4. A root cell that is ill conditioned at the requested degree (a sliver of cloud in a
   corner) fits the next lower degree, down to 0 (its higher coefficients are zero in
   the nested basis); a root cell with no sample at all is dropped. `fit_octree`
   counts them (``OctreePoly.leaf_degree``).

Evaluation (jittable, static shapes, chunked over points with padding, float32 by
default). The tree is stored as a root grid ``(gx, gy, gz)`` and a child table
``(n_internal + 1, 8)`` of int32 codes: ``>= 0`` an internal node, ``-1`` nothing,
``<= -2`` leaf ``-code - 2``. For each level ``l <= depth`` a point has the 8
level-``l`` lattice cells around it (as `shfit.fields.poly.LocalPoly`'s 8 cells); each is
looked up by descending ``l`` steps from the root (a fixed number of gathers, no Python
loop over points) and is a candidate when it is a leaf at exactly that level. Support
boundaries lie on the level-``depth + 1`` lattice, so the number of leaves whose bump
is positive is constant inside each of its cells: `fit_octree` counts it at every
such cell's centre, and that maximum is the static ``max_candidates``; evaluation keeps
the ``max_candidates`` largest bumps of the ``8 (depth + 1)`` (`jax.lax.top_k`) and
evaluates only those polynomials, where that saves at least half (`TOPK_FRACTION`).
``storage_bytes`` counts the coefficients, the root grid, the child table, the box
and the background (the per-leaf condition numbers, levels, degrees and centres are
diagnostics, not read at render time).

Rendering: the two-pass packed path, as `shfit.fields.poly.LocalPoly` (a blend of several
polynomials per sample costs more in-line than packed; `shfit.render.shading.two_pass_by_default`),
with the light folded into every leaf's coefficients (`OctreePoly.fold_light`). The
per-pixel clamp at zero of `shfit.render.shading` is what keeps radiance non-negative; the
octree changes nothing there (a fit of a non-negative field can still dip below zero).

Measured (default scene, configs/default.toml: sphere cloud 64^3, 2000 density
samples, 96x96 FLIP against the reference, direct sun (its transmittance fitted by the
same model), local degree (2, 1), unweighted, float32; the run's own stages
(`shfit.app.run.stage_fit`) from a /tmp script on a 2-core CPU at load ~20, so
times are noisy and only ratios within one process mean anything):

=====================  =======  =======  ============  =========  ========
field                  FLIP     storage  precompute s  render s   max cond
=====================  =======  =======  ============  =========  ========
local, 10 cells        0.0227   232 kB   14.6          0.75       9.9e4
octree 3/512, m 3      0.0266   192 kB   43.3          4.90       9.2e4
octree 4/512, m 3      0.0260   204 kB   32.1          2.61       9.9e4
octree 3/512, m 2      0.0228   206 kB   27.6          2.41       9.2e4
octree 3/512, m 1.5    0.0220   204 kB   24.1          2.75       9.2e4
octree 4/512, m 2      0.0234   205 kB   11.6          4.65       9.9e4
octree 3/384, m 2      0.0237   154 kB    8.9          2.77       9.2e4
=====================  =======  =======  ============  =========  ========

(``octree b/L, m``: ``base_cells`` / ``max_cells``, ``margin``; the first four rows
in one process, the last three in a second.) At ``margin``
1.5 the octree is 3% better in FLIP than the fixed lattice with 12% less storage, and
at 384 leaves it is 4% worse with 34% less: a small gain, not a new regime. It
renders about 3x slower (16-18 positive bumps per sample, 24 looked up at depth 2,
against `shfit.fields.poly.LocalPoly`'s 8; these renders used `jax.lax.top_k` to 16-18,
`TOPK_FRACTION` now blends all 24, 16% faster). No leaf is ill conditioned in
any run (the split rule), no pixel is negative. Before children could inherit (a
split then needed every child to fit), refinement stalled at ~80 leaves on the cloud's
fringe: FLIP 0.0525 at 31 kB whatever the budget. The defaults (`DEFAULT_BASE_CELLS`
3, `DEFAULT_MAX_CELLS` 512, `DEFAULT_MARGIN` 1.5, `DEFAULT_MAX_DEPTH` 3) are the best of
these at the lattice's storage (``margin`` 1.5: 15 samples for the 10 terms of
degree 2; conditioning is checked on its own). Not measured: the Disney cloud (no
time at this load).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from shfit.core.volume import Volume
from shfit.fields.base import (
    TransferField,
    check_storage_dtype,
    compute_dtype,
    float16_rounding,
    read,
)
from shfit.fields.poly import (
    LOCAL_RIDGE,
    GlobalPoly,
    IllConditionedFitWarning,
    basis_amplification,
    basis_sup,
    cond_limit,
    factor_batched,
    fit_polynomial,
    fold_cells_light,
    num_terms,
    poly_basis,
    poly_exponents,
    solve_batched,
)

__all__ = [
    "OctreePoly",
    "fit_octree",
    "DEFAULT_BASE_CELLS",
    "DEFAULT_MAX_DEPTH",
    "DEFAULT_MAX_CELLS",
    "DEFAULT_MARGIN",
    "SPLIT_FRACTION",
    "LEVERAGE_MAX",
    "TOPK_FRACTION",
    "SPLIT_GAIN",
    "ERR_FLOOR",
    "BATCH_SLOTS",
    "MAX_DEPTH",
]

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
#: Largest supported ``max_depth`` (the finest lattice is ``base * 2^depth`` cells on
#: the long axis; int32 lattice codes).
MAX_DEPTH = 8
#: Fraction of the refinable leaves (largest held-out error first) split per round.
SPLIT_FRACTION = 0.25
#: A split must cut the held-out error per unit window mass to below this fraction of
#: the parent's (a split that gains less only spends storage).
SPLIT_GAIN = 0.9
#: A leaf whose held-out mean-square error is below this fraction of the values' mean
#: square is at round-off already (float32: (100 eps)^2): it is never split.
ERR_FLOOR = 1.4e-10
#: Leverage clip of the leave-one-out residual ``r / (1 - h)``: a sample that alone
#: pins a coefficient (``h -> 1``) counts at most 20x its fitted residual.
LEVERAGE_MAX = 0.95
#: Sample slots (boxes x samples per box) of one batched box fit: bounds its memory
#: (``slots * R`` values gathered) and fixes its shape.
BATCH_SLOTS = 1 << 16
#: Largest finest-half-lattice grid on which `fit_octree` counts the candidates (2^21
#: cells: a 128^3 lattice, depth 4 from 4 root cells); beyond it every level's 8
#: cells are blended (exact as well, only slower).
COUNT_POINTS_MAX = 1 << 21
#: Highest local degree (as `shfit.fields.poly.fit_local`).
MAX_DEGREE_BLOCK = 4
#: Evaluation keeps only the ``max_candidates`` largest bumps (`jax.lax.top_k`) when
#: that is at most this fraction of the ``8 (depth + 1)`` candidates; otherwise it
#: blends them all (zero bumps add nothing). Measured on the default scene's tree
#: (507 leaves, depth 2, 16 of 24 candidates, folded, 200k points, 2-core CPU):
#: top_k 1.56 s, all 1.31 s (`shfit.fields.poly.LocalPoly` of 10 cells: 0.43 s).
TOPK_FRACTION = 0.5
#: Points per evaluation chunk (static).
DEFAULT_CHUNK = 4096
#: Rounds of refinement at most (each round at least one split or it stops).
_MAX_ROUNDS = 64

_OFFS8 = np.stack(np.meshgrid(*[np.arange(0, 2, dtype=np.int32)] * 3, indexing="ij"),
                  -1).reshape(-1, 3)

def _hat(t):
    """``1 - S(t)`` for ``t`` in [0, 1], ``S = 3t^2 - 2t^3`` (C1, ``1`` at 0, ``0`` at 1)."""
    return 1.0 - t * t * (3.0 - 2.0 * t)


def _bucket(n: int, lo: int = 8) -> int:
    """The next power of two ``>= max(n, lo)`` (fewer compiles of the batched fits)."""
    return 1 << max(int(math.ceil(math.log2(max(n, 1)))), int(math.log2(lo)))


# ------------------------------------------------------------------------- fitting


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


class _Fitter:
    """The batched box fits of one `fit_octree` call (samples on device, shapes
    bucketed)."""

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


class _Occupied:
    """Whether a box overlaps a voxel of positive density: a summed-volume table of the
    occupancy (`Volume` given), else whether it holds a positive-weight sample."""

    def __init__(self, volume: Volume | None, pts_np, w_np):
        self.pts = pts_np[w_np > 0]
        self.table = None
        if volume is not None:
            occ = np.asarray(volume.density) > 0
            self.shape = np.asarray(occ.shape)
            self.lo = np.asarray(volume.bbox_min, np.float64)
            self.vs = (np.asarray(volume.bbox_max, np.float64) - self.lo) / self.shape
            t = np.zeros(tuple(self.shape + 1), np.int64)
            t[1:, 1:, 1:] = occ.cumsum(0).cumsum(1).cumsum(2)
            self.table = t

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


# --------------------------------------------------------------------------- field


class OctreePoly(TransferField):
    """Octree-refined partition of unity of local polynomials (module docstring).

    Attributes:
        coeffs: ``(L, m_1, R_1)`` per-leaf coefficients in ``u = (x - c) / s_l`` (all
            ``R = K * C`` columns, or bands 0-1's with ``coeffs_hi``), in the storage
            dtype.
        coeffs_hi: ``(L, m_2, R - R_1)`` the bands >= 2 block, or None.
        root: ``(gx, gy, gz)`` int32 codes of the root cells (``>= 0`` internal node,
            ``-1`` nothing, ``<= -2`` leaf ``-code - 2``).
        children: ``(n_internal + 1, 8)`` int32 codes of each internal node's octants
            (octant ``4 b_x + 2 b_y + b_z``; the last row is a spare row of ``-1``).
        grid_lo, cell_size: ``(3,)`` root lattice origin and root cell size.
        background: `shfit.fields.poly.GlobalPoly` where no leaf's bump reaches.
        cond_cells: ``(L,)`` equilibrated Gram condition numbers (diagnostic).
        leaf_level: ``(L,)`` int32 level of each leaf (diagnostic).
        leaf_degree: ``(L,)`` int32 degree fitted (lower than ``degree`` where a root
            cell fell back; diagnostic).
        leaf_centre: ``(L, 3)`` each leaf's centre (diagnostic).
        depth: deepest level present (static); max_candidates: leaves with a positive
            bump at any point, at most (static).
        refine_stats: static ``((name, count), ...)``: splits made, refused for too
            few samples / ill conditioning / no gain, and children that inherited.
    """

    _stored: ClassVar[tuple[str, ...]] = ("coeffs", "coeffs_hi", "background")

    coeffs: Float[Array, "L m R"]
    root: Int[Array, "gx gy gz"]
    children: Int[Array, "N 8"]
    grid_lo: Float[Array, "3"]
    cell_size: Float[Array, "3"]
    background: GlobalPoly
    cond_cells: Float[Array, " L"]
    leaf_level: Int[Array, " L"]
    leaf_degree: Int[Array, " L"]
    leaf_centre: Float[Array, "L 3"]
    value_shape: tuple = eqx.field(static=True)
    degree: int = eqx.field(static=True, default=2)
    depth: int = eqx.field(static=True, default=0)
    max_candidates: int = eqx.field(static=True, default=8)
    basis: str = eqx.field(static=True, default="legendre")
    chunk: int = eqx.field(static=True, default=DEFAULT_CHUNK)
    coeffs_hi: Array | None = None
    degrees: tuple | None = eqx.field(static=True, default=None)
    refine_stats: tuple = eqx.field(static=True, default=())

    # -- lookup
    def _lookup(self, gc, lev):
        """Leaf id of the level-``lev`` lattice cells ``gc`` ``(..., 3)`` (clipped into
        the lattice), ``-1`` where that cell is not a leaf."""
        top = gc >> lev
        e = self.root[top[..., 0], top[..., 1], top[..., 2]]
        for k in range(1, lev + 1):
            b = (gc >> (lev - k)) & 1
            octant = b[..., 0] * 4 + b[..., 1] * 2 + b[..., 2]
            e = jnp.where(e >= 0, self.children[jnp.maximum(e, 0), octant], -1)
        return jnp.where(e <= -2, -e - 2, -1)

    def _candidates(self, x):
        """Every level's 8 cells around ``x`` ``(Q, 3)``: bump weights ``(Q, 8 (D+1))``
        (0 where not a leaf), leaf ids and local coordinates ``(Q, 8 (D+1), 3)``."""
        dims0 = np.asarray(self.root.shape)
        offs = jnp.asarray(_OFFS8)
        ws, ids, us = [], [], []
        for lev in range(self.depth + 1):
            s = self.cell_size / (2.0 ** lev)
            g = (x - self.grid_lo) / s - 0.5
            g0 = jnp.floor(g)
            t = jnp.clip(g - g0, 0.0, 1.0)
            gi = g0.astype(jnp.int32)[:, None, :] + offs[None]  # (Q, 8, 3)
            dims = jnp.asarray(dims0 * 2 ** lev, jnp.int32)
            inside = jnp.all((gi >= 0) & (gi < dims), -1)
            leaf = self._lookup(jnp.clip(gi, 0, dims - 1), lev)
            ok = inside & (leaf >= 0)
            w_ax = jnp.where(offs[None] == 1, 1.0 - _hat(t)[:, None, :], _hat(t)[:, None, :])
            ws.append(jnp.prod(w_ax, -1) * ok)
            ids.append(jnp.where(ok, leaf, 0))
            centre = self.grid_lo + (gi.astype(x.dtype) + 0.5) * s
            us.append((x[:, None, :] - centre) / s)
        return jnp.concatenate(ws, 1), jnp.concatenate(ids, 1), jnp.concatenate(us, 1)

    def _eval_chunk(self, x):
        dt = x.dtype
        w, ids, u = self._candidates(x)
        if TOPK_FRACTION * w.shape[1] >= self.max_candidates:
            w, k = jax.lax.top_k(w, self.max_candidates)
            ids = jnp.take_along_axis(ids, k, 1)
            u = jnp.take_along_axis(u, k[..., None], 1)
        P = poly_basis(u, self.degree, self.basis)  # (Q, Kc, m): graded, nested degrees
        m1 = self.coeffs.shape[1]  # cast on read, after the gather (shfit.fields.base)
        local = jnp.einsum("qcm,qcmr->qcr", P[..., :m1], read(self.coeffs[ids], dt))
        if self.coeffs_hi is not None:
            m2 = self.coeffs_hi.shape[1]
            local = jnp.concatenate([local, jnp.einsum(
                "qcm,qcmr->qcr", P[..., :m2], read(self.coeffs_hi[ids], dt))], -1)
        wsum = jnp.sum(w, -1)
        blended = jnp.einsum("qc,qcr->qr", w, local) / jnp.where(wsum > 0, wsum, 1.0)[:, None]
        bgp = self.background
        bg = (poly_basis((x - bgp.centre.astype(dt)) / bgp.half.astype(dt), bgp.degree,
                         bgp.basis) @ read(bgp.coeffs, dt))
        return jnp.where((wsum > 0)[:, None], blended, bg)

    def _eval(self, points):
        out = _map_chunks(self._eval_chunk, points, self.chunk)
        return out.reshape((points.shape[0],) + self.value_shape)

    @property
    def _compute_dtype(self):
        return compute_dtype(self.coeffs.dtype)

    def eval(self, points: Float[ArrayLike, "n 3"]) -> Float[Array, "n ..."]:
        """Field at ``points`` ``(n, 3)``: ``(n, K)`` (or ``(n, K, C)``), in the
        compute dtype (float32, or float64 when stored in float64). Jitted."""
        return _eval_jit(self, jnp.asarray(points, self._compute_dtype))

    def support_count(self, points: Float[ArrayLike, "n 3"]) -> Int[Array, " n"]:
        """Leaves whose bump is positive at each point (all ``8 (depth + 1)``
        candidates counted; `fit_octree` takes ``max_candidates`` from this). Jitted."""
        return _count_jit(self, jnp.asarray(points, self._compute_dtype))

    def blend_weights(self, points: Float[ArrayLike, "n 3"]
                      ) -> tuple[Float[Array, "n c"], Int[Array, "n c"]]:
        """The normalised blending weights ``(n, max_candidates)`` (summing to one where
        any leaf reaches, zero elsewhere) and their leaf ids: the partition of unity."""
        return _weights_jit(self, jnp.asarray(points, self._compute_dtype))

    # -- properties
    @property
    def cond(self) -> float:
        """Largest per-leaf condition number (equilibrated Gram)."""
        return float(jnp.max(self.cond_cells))

    @property
    def n_cells(self) -> int:
        return int(self.coeffs.shape[0])

    @property
    def storage_bytes(self) -> int:
        arrays = [self.coeffs, self.root, self.children, self.grid_lo, self.cell_size]
        if self.coeffs_hi is not None:
            arrays.append(self.coeffs_hi)
        return int(sum(a.size * a.dtype.itemsize for a in arrays)
                   + self.background.storage_bytes)

    @property
    def bands(self) -> int:
        return int(round(math.sqrt(self.value_shape[0])))

    @property
    def float16_amplification(self) -> float:
        """`shfit.fields.poly.basis_amplification` of the leaves' degree (the blend is convex
        and each leaf is read at ``|u| <= 1``), at least the background's."""
        return max(basis_amplification(self.degree, self.basis),
                   self.background.float16_amplification)

    def float16_error_bound(self) -> float:
        """The largest per-leaf bound ``max_r Σ_j sup|φ_j| δ(c_jr)`` (the blend is
        convex) or the background's (`shfit.fields.base`)."""
        sup = basis_sup(self.degree, self.basis)
        b = [self.background.float16_error_bound()]
        for c in (self.coeffs, self.coeffs_hi):
            if c is not None and c.size:
                d = float16_rounding(c)
                b.append(float(np.max(np.einsum("m,lmr->lr", sup[: d.shape[1]], d))))
        return max(b)

    @property
    def name(self) -> str:
        if self.degrees is not None:
            return f"octree_poly{self.degrees[0]}_{self.degrees[1]}"
        return f"octree_poly{self.degree}"

    def fold_light(self, light_sh: Float[ArrayLike, "K 3"]) -> OctreePoly | None:
        """The blend of ``t @ light_sh`` (every leaf's and the background's coefficients
        folded, both band blocks into one of the larger degree; read from storage and
        returned in the compute dtype, `shfit.fields.base`), or None unless the values are
        plain SH vectors ``(K,)``."""
        return fold_cells_light(self, light_sh)


def _map_chunks(fn, points, chunk):
    """``fn`` over padded chunks of ``chunk`` points (padding repeats row 0), results
    concatenated and cut to ``n``: bounded memory, no Python loop over points."""
    n = points.shape[0]
    chunk = min(chunk, max(n, 1))
    n_ch = max(1, -(-n // chunk))
    pad = n_ch * chunk - n
    p = jnp.concatenate([points, jnp.broadcast_to(points[:1], (pad, 3))]) if pad else points
    out = jax.lax.map(fn, p.reshape(n_ch, chunk, 3))
    return out.reshape((n_ch * chunk,) + out.shape[2:])[:n]


@eqx.filter_jit
def _eval_jit(field, points):
    return field._eval(points)


@eqx.filter_jit
def _count_jit(field, points):
    return _map_chunks(lambda x: jnp.sum(field._candidates(x)[0] > 0, -1), points,
                       field.chunk)


@eqx.filter_jit
def _weights_jit(field, points):
    w, ids, _ = field._candidates(points)
    if field.max_candidates < w.shape[1]:
        w, k = jax.lax.top_k(w, field.max_candidates)
        ids = jnp.take_along_axis(ids, k, 1)
    s = jnp.sum(w, -1, keepdims=True)
    return w / jnp.where(s > 0, s, 1.0), ids


# ------------------------------------------------------------------------ building


def _check_int(fn, name, v, lo, hi=None):
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo \
            or (hi is not None and v > hi):
        rng = f">= {lo}" if hi is None else f"in {lo}..{hi}"
        raise ValueError(f"{fn}: {name}={v!r}: expected an int {rng}")
    return int(v)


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
    """An octree-refined partition of unity of local fits (module docstring).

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
    d01, d2, pair = _check_degrees(fn, degree)
    base_cells = _check_int(fn, "base_cells", base_cells, 1, 256)
    max_depth = _check_int(fn, "max_depth", max_depth, 0, MAX_DEPTH)
    max_cells = _check_int(fn, "max_cells", max_cells, 1)
    chunk = _check_int(fn, "chunk", chunk, 1)
    if not (np.isfinite(margin) and margin >= 1.0):
        raise ValueError(f"{fn}: margin={margin!r}: expected a finite value >= 1")
    if basis not in ("legendre", "monomial"):
        raise ValueError(f"{fn}: basis={basis!r}: expected 'legendre' or 'monomial'")
    if not (np.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"{fn}: ridge={ridge!r}: expected a finite value >= 0")
    check_storage_dtype(storage_dtype, f"{fn}: storage_dtype")
    if occupancy is not None and not isinstance(occupancy, Volume):
        raise ValueError(f"{fn}: occupancy must be a shfit.Volume; got {type(occupancy)}")
    points, values, w, value_shape = _check_values(fn, points, values, weights)
    R = values.shape[1]
    K = value_shape[0]
    C = R // K
    dt = points.dtype
    cw = jnp.ones((K,), dt) if channel_weights is None else jnp.asarray(channel_weights, dt)
    if cw.shape != (K,) or not bool(jnp.all(jnp.isfinite(cw) & (cw >= 0))):
        raise ValueError(f"{fn}: channel_weights must be ({K},) finite and >= 0;"
                         f" got shape {cw.shape}")
    cw = jnp.repeat(cw, C)  # (R,): the flat layout is (K, C) row-major
    r1 = min(4, K) * C
    degrees = (d01, d2) if pair and r1 < R else None
    if degrees is None:
        d01 = d2 = max(d01, d2) if not pair else (d01 if r1 == R else max(d01, d2))
    dmax = max(d01, d2)
    m = num_terms(dmax)
    need = int(math.ceil(margin * m))
    pts_np = np.asarray(points, np.float64)
    w_np = np.asarray(w, np.float64)
    fitter = _Fitter(points, values, w, cw, ridge, degrees, r1, basis, pts_np, w_np)
    occupied = _Occupied(occupancy, pts_np, w_np)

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
    h0 = extent / dims0

    def boxes(level, g):
        s = h0 / 2.0 ** level
        c = lo + (np.asarray(g, np.float64) + 0.5) * s
        return c, np.broadcast_to(s, c.shape).copy()

    # root cells: support overlaps the occupancy (or samples)
    g_all = np.argwhere(np.ones(tuple(dims0), bool))
    c_all, s_all = boxes(0, g_all)
    keep = occupied(c_all - s_all, c_all + s_all)
    g_root = g_all[keep]
    if len(g_root) == 0:
        raise ValueError(f"{fn}: no root cell overlaps the occupancy (or the samples)")
    c_r, s_r = boxes(0, g_root)
    rows_r = fitter.support_rows(c_r, s_r)
    fitter.set_width(max(len(r) for r in rows_r))

    # leaf table (python lists, one entry per leaf)
    leaves = []  # dict(level, g, coeffs [blocks], cond, count, mass, err, deg, rows, final)

    def add_fits(level, gs, fits, rows, deg):
        for i, g in enumerate(gs):
            leaves.append(dict(level=level, g=tuple(int(a) for a in g),
                               coeffs=[c[i] for c in fits.coeffs], cond=float(fits.cond[i]),
                               count=int(fits.count[i]), mass=float(fits.mass[i]),
                               err=float(fits.err[i]), deg=deg, rows=rows[i],
                               final=deg < dmax))

    limit = fitter.limit
    todo = np.flatnonzero([len(r) > 0 for r in rows_r])
    for d in range(dmax, -1, -1):  # root fallback: lower degree where ill conditioned
        if not todo.size:
            break
        dd01, dd2 = min(d01, d), min(d2, d)
        fits = fitter.fit(c_r[todo], s_r[todo], [rows_r[i] for i in todo], dd01, dd2)
        good = ((fits.cond <= limit) & (fits.count >= num_terms(d)) if d > 0
                else np.ones(todo.size, bool))
        sel = np.flatnonzero(good)
        # lower-degree blocks padded to the full sizes (the graded basis is nested)
        full = [_pad_block(c, num_terms(dg)) for c, dg in
                zip(fits.coeffs, (d01, d2) if degrees is not None else (dmax,), strict=True)]
        add_fits(0, g_root[todo[sel]], _Fits([f[sel] for f in full], fits.cond[sel],
                                             fits.count[sel], fits.mass[sel], fits.err[sel]),
                 [rows_r[i] for i in todo[sel]], d)
        todo = todo[~good]

    # refinement
    stats = dict(splits=0, refused_samples=0, refused_cond=0, refused_gain=0, inherited=0)
    oct_offsets = _OFFS8
    floor = ERR_FLOOR * float(jnp.sum(w[:, None] * cw * values ** 2) / jnp.sum(w))
    for lf in leaves:
        lf["final"] |= lf["err"] <= floor * lf["mass"]
    for _ in range(_MAX_ROUNDS):
        cand = [i for i, lf in enumerate(leaves)
                if not lf["final"] and lf["level"] < max_depth]
        room = (max_cells - len(leaves)) // 7
        if not cand or room < 1:
            break
        cand.sort(key=lambda i: -leaves[i]["err"])
        take = cand[: max(1, min(room, int(math.ceil(SPLIT_FRACTION * len(cand)))))]
        kids_g, kids_par, kids_rows = [], [], []
        for i in take:
            lf = leaves[i]
            g = np.asarray(lf["g"]) * 2 + oct_offsets  # (8, 3)
            c, s = boxes(lf["level"] + 1, g)
            occ = occupied(c - s, c + s)
            for j in np.flatnonzero(occ):
                kids_g.append(g[j])
                kids_par.append(i)
                kids_rows.append(lf["rows"])
        if not kids_g:
            for i in take:
                leaves[i]["final"] = True
            continue
        kids_g = np.asarray(kids_g)
        kids_lev = np.asarray([leaves[i]["level"] + 1 for i in kids_par])
        c = lo + (kids_g + 0.5) * (h0 / 2.0 ** kids_lev[:, None])
        s = np.broadcast_to(h0, c.shape) / 2.0 ** kids_lev[:, None]
        # each child's samples: those of its parent's support inside its own
        rows = [r[np.all(np.abs(pts_np[r] - ci) < si, -1)] if len(r) else r
                for r, ci, si in zip(kids_rows, c, s, strict=True)]
        # (a child with no sample fits on the zero-weight padding row: count 0, refused)
        fits = fitter.fit(c, s, [r if len(r) else np.asarray([fitter.pad]) for r in rows],
                          d01, d2)
        kids_par = np.asarray(kids_par)
        remove = []
        for i in take:
            sel = np.flatnonzero(kids_par == i)
            lf = leaves[i]
            fits_ok = (fits.count[sel] >= need) & (fits.cond[sel] <= limit)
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
            add_fits(lf["level"] + 1, kids_g[own],
                     _Fits([cc[own] for cc in fits.coeffs], fits.cond[own], fits.count[own],
                           fits.mass[own], fits.err[own]), [rows[j] for j in own], dmax)
            for lf_new in leaves[-own.size:]:
                lf_new["final"] |= lf_new["err"] <= floor * lf_new["mass"]
            # a child too thin to fit inherits its parent's polynomial (re-expressed in
            # its own coordinates: exact, the same polynomial), and is not split again
            for j in sel[~fits_ok]:
                octant = kids_g[j] - 2 * np.asarray(lf["g"])
                blocks = [_restrict(c, octant, basis) for c in lf["coeffs"]]
                leaves.append(dict(level=lf["level"] + 1, g=tuple(int(a) for a in kids_g[j]),
                                   coeffs=blocks, cond=lf["cond"], count=int(fits.count[j]),
                                   mass=0.0, err=0.0, deg=lf["deg"], rows=rows[j],
                                   final=True))
                stats["inherited"] += 1
        drop = set(remove)
        leaves = [lf for i, lf in enumerate(leaves) if i not in drop]

    field = _assemble(leaves, dims0, lo, h0, dt, value_shape, dmax, degrees, basis, chunk,
                      points, values, w, ridge)
    field = dataclasses.replace(field, refine_stats=tuple(stats.items()))
    # exact largest number of positive bumps: at every finest-half-lattice cell centre
    # (above COUNT_POINTS_MAX cells, all 8 (depth + 1) candidates are kept: exact too)
    D = field.depth
    res = dims0 * 2 ** (D + 1)
    if int(np.prod(res)) <= COUNT_POINTS_MAX:
        ax = [lo[a] + (np.arange(res[a]) + 0.5) * (extent[a] / res[a]) for a in range(3)]
        grid = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
        cnt = field.support_count(jnp.asarray(grid, dt))
        field = dataclasses.replace(field, max_candidates=max(1, int(jnp.max(cnt))))
    bad = int(np.sum(np.asarray(field.cond_cells) > limit))
    if bad:  # only a root cell of degree 0 can get here (its fit is a weighted mean)
        warnings.warn(IllConditionedFitWarning(
            f"{fn}: {bad} of {field.n_cells} leaves are above the condition limit"
            f" {limit:.0e}", cond=field.cond), stacklevel=2)
    return field.with_storage(storage_dtype)


@functools.cache
def _restriction(degree: int, basis: str, octant: tuple) -> np.ndarray:
    """``T`` ``(m, m)`` with ``c_child = T c_parent``: a parent's polynomial in the
    coordinates of its child at ``octant`` (``u_parent = u_child / 2 + (octant - 1/2) /
    2``; total degree is kept by an affine map, so the fit on the ``(d + 1)^3``
    Gauss-Legendre nodes is exact), float64."""
    ex = poly_exponents(degree).astype(np.int64)
    x, _ = np.polynomial.legendre.leggauss(degree + 1)
    nodes = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1).reshape(-1, 3)

    def design(u):
        if basis == "legendre":
            V = np.polynomial.legendre.legvander(u, degree) * np.sqrt(2 * np.arange(degree + 1)
                                                                      + 1.0)
        else:
            V = np.polynomial.polynomial.polyvander(u, degree)
        return V[:, 0, ex[:, 0]] * V[:, 1, ex[:, 1]] * V[:, 2, ex[:, 2]]

    off = (np.asarray(octant, np.float64) - 0.5) / 2.0
    T, *_ = np.linalg.lstsq(design(nodes), design(nodes / 2.0 + off), rcond=None)
    return T


def _restrict(c, octant, basis):
    """A coefficient block ``(m_g, r)`` re-expressed in its child's coordinates."""
    m = c.shape[0]
    degree = next(d for d in range(MAX_DEGREE_BLOCK + 1) if num_terms(d) == m)
    T = _restriction(degree, basis, tuple(int(o) for o in octant))
    return (T @ np.asarray(c, np.float64)).astype(c.dtype)


def _pad_block(c, m):
    """Zero-pad a coefficient block ``(B, m_g, r)`` to ``m`` rows (a lower-degree fit in
    the nested graded basis)."""
    return np.pad(c, ((0, 0), (0, m - c.shape[1]), (0, 0)))


def _assemble(leaves, dims0, lo, h0, dt, value_shape, dmax, degrees, basis, chunk,
              points, values, w, ridge) -> OctreePoly:
    """The `OctreePoly` of the leaf list: the root grid and the child table."""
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
    blocks = [jnp.asarray(np.stack([lf["coeffs"][b] for lf in leaves]), dt)
              for b in range(len(leaves[0]["coeffs"]))]
    n = points.shape[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IllConditionedFitWarning)
        bg = fit_polynomial(points, values.reshape((n,) + value_shape), min(2, dmax),
                            basis=basis, ridge=ridge, weights=w)
    depth = max(lf["level"] for lf in leaves)
    return OctreePoly(
        blocks[0], jnp.asarray(root), jnp.asarray(np.stack(table)), jnp.asarray(lo, dt),
        jnp.asarray(h0, dt), bg, jnp.asarray([lf["cond"] for lf in leaves], dt),
        jnp.asarray([lf["level"] for lf in leaves], jnp.int32),
        jnp.asarray([lf["deg"] for lf in leaves], jnp.int32),
        jnp.asarray([lo + (np.asarray(lf["g"]) + 0.5) * h0 / 2.0 ** lf["level"]
                     for lf in leaves], dt), value_shape, int(dmax),
        int(depth), 8 * (depth + 1), basis, int(chunk),
        coeffs_hi=blocks[1] if len(blocks) > 1 else None,
        degrees=None if degrees is None else tuple(degrees))
