"""The local partition of unity: a coarse sparse grid of cells, each with its own
polynomial, blended by C1 smooth hats (`LocalPoly`; fitted by
`shfit.fields.poly.local_fit.fit_local`), and the light fold every field of per-cell
polynomials shares (`fold_cells_light`).

Storage (``storage_dtype``, `shfit.fields.base`' one mechanism): the cells' and the
background's coefficients are stored in float16 or float32 and cast to float32 on read
inside the jitted ``eval``; the error bound uses the basis' amplification
`basis_amplification`.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from shfit._internal.chunks import chunked_map
from shfit.fields.base import TransferField, compute_dtype, read
from shfit.fields.poly.bases import _poly_f16_bound, basis_amplification, num_terms, poly_basis
from shfit.fields.poly.common import _bands_of, _eval_jit, _fold, _nbytes
from shfit.fields.poly.global_fit import GlobalPoly

__all__ = ["LocalPoly", "fold_cells_light"]

#: Offsets of the 27 cells around a sample's own cell (supports with overlap <= 1.5
#: reach at most one cell further on each side).
_OFFS27 = np.stack(np.meshgrid(*[np.arange(-1, 2, dtype=np.int32)] * 3, indexing="ij"),
                   -1).reshape(-1, 3)
_OFFS8 = np.stack(np.meshgrid(*[np.arange(0, 2, dtype=np.int32)] * 3, indexing="ij"),
                  -1).reshape(-1, 3)


def _smooth_hat_pair(t):
    """Weights of the lower and upper cell along one axis at fraction ``t`` in [0, 1]
    between their centres: ``(1 - S(t), S(t))`` with ``S = 3t^2 - 2t^3`` (a C1
    partition of unity)."""
    S = t * t * (3.0 - 2.0 * t)
    return 1.0 - S, S


class LocalPoly(TransferField):
    """A partition of unity of local polynomial fits on a coarse sparse grid.

    Cells of size ``cell_size`` tile ``[grid_lo, grid_lo + dims * cell_size]``; cell
    ``c`` (grid index ``g``) is centred at ``grid_lo + (g + 0.5) * cell_size``. Its
    weight is the tensor product of C1 smooth hats ``1 - S(|x - c| / h)`` (support two
    cells wide), so at any point the 8 surrounding cells' weights sum to one; inactive
    cells are dropped and the rest renormalised. A point with no active cell around it
    falls back to ``background`` (a global degree-<=2 fit).

    Per-band capacity (``degrees = (d_01, d_2)``): the values of SH bands 0-1 (the
    first ``4 C`` columns) carry degree ``d_01``, the higher bands degree ``d_2``, each
    group with its own coefficient block of the graded basis (``coeffs`` and
    ``coeffs_hi``); ``degree`` is the larger of the two.

    Attributes:
        coeffs: ``(C_a, m, R_1)`` per-active-cell coefficients in local coordinates
            ``u = (x - centre_c) / (scale_c * cell_size)`` (all ``R = K * C`` columns,
            or the bands 0-1 ones with ``coeffs_hi``).
        coeffs_hi: ``(C_a, m_2, R - R_1)`` the bands >= 2 block, or None.
        scale: ``(C_a,)`` per-cell support half-width in cells (``overlap``, or larger
            where the cell borrowed samples).
        index: ``(gx, gy, gz)`` int32 active-cell id per grid cell, -1 if inactive.
        grid_lo, cell_size: ``(3,)``.
        background: `GlobalPoly` used where no active cell covers a point.
        cond_cells: ``(C_a,)`` equilibrated Gram condition numbers.
        borrowed: ``(C_a,)`` bool, cells whose support was enlarged.
    """

    coeffs: Float[Array, "Ca m R"]
    scale: Float[Array, " Ca"]
    index: Int[Array, "gx gy gz"]
    grid_lo: Float[Array, "3"]
    cell_size: Float[Array, "3"]
    background: GlobalPoly
    cond_cells: Float[Array, " Ca"]
    borrowed: Array
    value_shape: tuple = eqx.field(static=True)
    degree: int = eqx.field(static=True, default=2)
    basis: str = eqx.field(static=True, default="legendre")
    chunk: int = eqx.field(static=True, default=4096)
    coeffs_hi: Array | None = None
    degrees: tuple | None = eqx.field(static=True, default=None)
    _stored: ClassVar[tuple[str, ...]] = ("coeffs", "coeffs_hi", "background")

    def _eval_chunk(self, x):
        dt = x.dtype  # the compute dtype: geometry and the gathered cells read in it
        grid_lo, cell_size = self.grid_lo.astype(dt), self.cell_size.astype(dt)
        dims = jnp.asarray(self.index.shape)
        g = (x - grid_lo) / cell_size - 0.5
        g0 = jnp.floor(g)
        t = jnp.clip(g - g0, 0.0, 1.0)
        lo_w, hi_w = _smooth_hat_pair(t)  # (Q, 3)
        g0 = g0.astype(jnp.int32)
        offs = jnp.asarray(_OFFS8)  # (8, 3)
        gi = g0[:, None, :] + offs[None]  # (Q, 8, 3)
        inside = jnp.all((gi >= 0) & (gi < dims), -1)
        gc = jnp.clip(gi, 0, dims - 1)
        cid = self.index[gc[..., 0], gc[..., 1], gc[..., 2]]
        valid = inside & (cid >= 0)
        w_axes = jnp.where(offs[None] == 1, hi_w[:, None, :], lo_w[:, None, :])
        w = jnp.prod(w_axes, -1) * valid  # (Q, 8)
        cid = jnp.where(valid, cid, 0)
        centre = grid_lo + (gi.astype(dt) + 0.5) * cell_size
        u = (x[:, None, :] - centre) / (self.scale[cid][..., None].astype(dt) * cell_size)
        P = poly_basis(u, self.degree, self.basis)  # (Q, 8, m), graded: nested degrees
        m1 = self.coeffs.shape[1]
        local = jnp.einsum("qcm,qcmr->qcr", P[..., :m1], read(self.coeffs[cid], dt))
        if self.coeffs_hi is not None:
            m2 = self.coeffs_hi.shape[1]
            local = jnp.concatenate(
                [local, jnp.einsum("qcm,qcmr->qcr", P[..., :m2],
                                   read(self.coeffs_hi[cid], dt))], -1)
        wsum = jnp.sum(w, -1)
        blended = jnp.einsum("qc,qcr->qr", w, local) / jnp.where(wsum > 0, wsum, 1.0)[:, None]
        bg = poly_basis((x - self.background.centre.astype(dt))
                        / self.background.half.astype(dt),
                        self.background.degree, self.background.basis
                        ) @ read(self.background.coeffs, dt)
        return jnp.where((wsum > 0)[:, None], blended, bg)

    def eval(self, points: Float[ArrayLike, "n 3"]) -> Float[Array, "n ..."]:
        """Field at ``points`` ``(n, 3)``: ``(n, K)`` (or ``(n, K, C)``), in the compute
        dtype (float32 for float16 storage). Jitted."""
        return _eval_jit(self, jnp.asarray(points, compute_dtype(self.coeffs.dtype)))

    def _eval(self, points):
        v = chunked_map(self._eval_chunk, points, min(self.chunk, max(points.shape[0], 1)))
        return v.reshape((points.shape[0],) + self.value_shape)

    @property
    def cond(self) -> float:
        """Largest per-cell condition number (equilibrated Gram)."""
        return float(jnp.max(self.cond_cells))

    @property
    def n_cells(self) -> int:
        return int(self.coeffs.shape[0])

    @property
    def storage_bytes(self) -> int:
        hi = () if self.coeffs_hi is None else (self.coeffs_hi,)
        return (_nbytes(self.coeffs, *hi, self.scale, self.index, self.grid_lo,
                        self.cell_size) + self.background.storage_bytes)

    @property
    def float16_amplification(self) -> float:
        """`basis_amplification` of the cells' degree (the blend is convex and each
        cell is read at ``|u| <= 1``), at least the background's."""
        return max(basis_amplification(self.degree, self.basis),
                   self.background.float16_amplification)

    def float16_error_bound(self) -> float:
        """The largest per-cell polynomial bound (``max_r Σ_j sup|φ_j| δ(c_jr)`` over
        every cell and block: the blend is convex) or the background's."""
        b = [_poly_f16_bound(self.coeffs, self.degree, self.basis),
             self.background.float16_error_bound()]
        if self.coeffs_hi is not None:
            b.append(_poly_f16_bound(self.coeffs_hi, self.degree, self.basis))
        return max(b)

    @property
    def bands(self) -> int:
        return _bands_of(self.value_shape)

    @property
    def name(self) -> str:
        if self.degrees is not None:
            return f"local_poly{self.degrees[0]}_{self.degrees[1]}"
        return f"local_poly{self.degree}"

    def fold_light(self, light_sh: Float[ArrayLike, "K 3"]) -> LocalPoly | None:
        """The partition of unity of ``t @ light_sh`` (every cell's and the background's
        coefficients folded; with per-band degrees both blocks fold into one block of
        the larger degree), or None unless the values are plain SH vectors ``(K,)``."""
        return fold_cells_light(self, light_sh)


def fold_cells_light(field, light_sh: Float[ArrayLike, "K 3"]):
    """``fold_light`` of a field of per-cell polynomials with a background fit and
    optional per-band blocks (fields ``coeffs (cells, m, K1)``, ``coeffs_hi``,
    ``background``, ``degree``, ``degrees``, ``value_shape``: `LocalPoly`,
    `shfit.fields.octree.OctreePoly`): every cell's and the background's coefficients folded
    with the light in the compute dtype, both band blocks into one block of the larger
    degree; None unless the values are plain SH vectors ``(K,)``."""
    light_sh = jnp.asarray(light_sh)
    if field.value_shape != (light_sh.shape[0],):
        return None
    bg = dataclasses.replace(field.background, coeffs=_fold(field.background.coeffs, light_sh),
                             value_shape=(3,))
    r1 = field.coeffs.shape[-1]
    coeffs = _fold(field.coeffs, light_sh[:r1])
    if field.coeffs_hi is not None:
        m = num_terms(field.degree)
        hi = _fold(field.coeffs_hi, light_sh[r1:])
        pad = lambda a: jnp.pad(a, ((0, 0), (0, m - a.shape[1]), (0, 0)))  # noqa: E731
        coeffs = pad(coeffs) + pad(hi)
    return dataclasses.replace(field, coeffs=coeffs, background=bg, value_shape=(3,),
                               coeffs_hi=None, degrees=None)
