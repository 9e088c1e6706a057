"""The octree field: `OctreePoly`, its evaluation (the per-level candidate lookup and the
normalised blend) and its storage facts.

Evaluation (jittable, static shapes, chunked over points with padding, float32 by
default). The tree is stored as a root grid ``(gx, gy, gz)`` and a child table
``(n_internal + 1, 8)`` of int32 codes: ``>= 0`` an internal node, ``-1`` nothing,
``<= -2`` leaf ``-code - 2``. For each level ``l <= depth`` a point has the 8
level-``l`` lattice cells around it (as `shfit.fields.poly.LocalPoly`'s 8 cells); each is
looked up by descending ``l`` steps from the root (a fixed number of gathers, no Python
loop over points) and is a candidate when it is a leaf at exactly that level. Support
boundaries lie on the level-``depth + 1`` lattice, so the number of leaves whose bump
is positive is constant inside each of its cells: `shfit.fields.octree.fit_octree`
counts it at every such cell's centre, and that maximum is the static
``max_candidates``; evaluation keeps the ``max_candidates`` largest bumps of the
``8 (depth + 1)`` (`jax.lax.top_k`) and evaluates only those polynomials, where that
saves at least half (`TOPK_FRACTION`). ``storage_bytes`` counts the coefficients, the
root grid, the child table, the box and the background (the per-leaf condition
numbers, levels, degrees and centres are diagnostics, not read at render time).

Rendering: the two-pass packed path, as `shfit.fields.poly.LocalPoly` (a blend of
several polynomials per sample costs more in-line than packed;
`shfit.render.shading.two_pass_by_default`), with the light folded into every leaf's
coefficients (`OctreePoly.fold_light`). The per-pixel clamp at zero of
`shfit.render.shading` is what keeps radiance non-negative; the octree changes nothing
there (a fit of a non-negative field can still dip below zero).
"""

from __future__ import annotations

import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from shfit._internal.chunks import chunked_map
from shfit.fields.base import TransferField, compute_dtype, float16_rounding, read
from shfit.fields.poly import (
    GlobalPoly,
    basis_amplification,
    basis_sup,
    fold_cells_light,
    poly_basis,
)

#: Evaluation keeps only the ``max_candidates`` largest bumps (`jax.lax.top_k`) when
#: that is at most this fraction of the ``8 (depth + 1)`` candidates; otherwise it
#: blends them all (zero bumps add nothing): on the default scene's tree (16 of 24
#: candidates at depth 2) blending all was the faster.
TOPK_FRACTION = 0.5
#: Points per evaluation chunk (static).
DEFAULT_CHUNK = 4096

#: The 8 corner offsets ``(8, 3)`` of a lattice cell, octant ``4 b_x + 2 b_y + b_z``.
_OFFS8 = np.stack(np.meshgrid(*[np.arange(0, 2, dtype=np.int32)] * 3, indexing="ij"),
                  -1).reshape(-1, 3)


def _hat(t):
    """``1 - S(t)`` for ``t`` in [0, 1], ``S = 3t^2 - 2t^3`` (C1, ``1`` at 0, ``0`` at 1)."""
    return 1.0 - t * t * (3.0 - 2.0 * t)


class OctreePoly(TransferField):
    """Octree-refined partition of unity of local polynomials (`shfit.fields.octree`).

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
        # the chunk cut to n first, so that a small call pads nothing
        out = chunked_map(self._eval_chunk, points, min(self.chunk, max(points.shape[0], 1)))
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
        candidates counted; `shfit.fields.octree.fit_octree` takes ``max_candidates``
        from this). Jitted."""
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


@eqx.filter_jit
def _eval_jit(field, points):
    return field._eval(points)


@eqx.filter_jit
def _count_jit(field, points):
    return chunked_map(lambda x: jnp.sum(field._candidates(x)[0] > 0, -1), points,
                       min(field.chunk, max(points.shape[0], 1)))


@eqx.filter_jit
def _weights_jit(field, points):
    w, ids, _ = field._candidates(points)
    if field.max_candidates < w.shape[1]:
        w, k = jax.lax.top_k(w, field.max_candidates)
        ids = jnp.take_along_axis(ids, k, 1)
    s = jnp.sum(w, -1, keepdims=True)
    return w / jnp.where(s > 0, s, 1.0), ids
