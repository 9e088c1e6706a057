"""The paper's global polynomial: one fit of every SH coefficient over the sample box
(`fit_polynomial`, stable API), and its smooth fixed-box form for differentiating
through the fit (`fit_polynomial_in_box`, `shfit.sampling.refine`).

The Gram and the right-hand sides of all coefficients are accumulated in one pass over
fixed-size sample chunks and solved with one factor (`shfit.fields.poly.gram`).
Storage (``storage_dtype``, `shfit.fields.base`' one mechanism): the coefficients are
stored in float16 or float32 and cast to float32 on read inside the jitted ``eval``;
the error bound is `shfit.fields.base.TransferField.float16_error_bound` with the
basis' amplification `basis_amplification`.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from shfit._internal.checks import check_chunk
from shfit._internal.chunks import bucket, chunked_map, chunked_sum, pad_chunks, pad_rows
from shfit.fields.base import TransferField, check_storage_dtype, compute_dtype, read
from shfit.fields.poly.bases import (
    _check_basis,
    _check_degree,
    _poly_f16_bound,
    basis_amplification,
    num_terms,
    poly_basis,
    unit_box,
)
from shfit.fields.poly.checks import _check_inputs, _check_ridge, _is_concrete
from shfit.fields.poly.common import _bands_of, _eval_jit, _fold, _nbytes
from shfit.fields.poly.gram import GramFactor, IllConditionedFitWarning, cond_limit

__all__ = [
    "GlobalPoly",
    "fit_polynomial",
    "fit_polynomial_in_box",
    "DEFAULT_POINTS_PER_CHUNK",
]

#: Default sample points per chunk of Gram assembly and of evaluation (static).
DEFAULT_POINTS_PER_CHUNK = 4096


@functools.partial(jax.jit, static_argnames=("degree", "basis", "chunk"))
def _global_fit_jit(points, values, weights, centre, half, ridge, limit, degree, basis,
                    chunk):
    """Assemble, solve, and measure residuals. ``values`` ``(n, R)``."""
    R = values.shape[1]
    m = num_terms(degree)
    dt = points.dtype
    P_ch = pad_chunks(points, chunk, fill=0.0)
    Y_ch = pad_chunks(values, chunk, fill=0.0)
    W_ch = pad_chunks(weights, chunk, fill=0.0)  # zero weight on padding

    def assemble(carry, xs):
        A, B = carry
        x, y, w = xs
        P = poly_basis((x - centre) / half, degree, basis)
        Pw = P * w[:, None]
        return A + Pw.T @ P, B + Pw.T @ y

    # Each device's partial Gram and right-hand side, summed by psum under a mesh
    # (the normal equations make this exact up to the order of additions).
    A, B = chunked_sum(assemble, (jnp.zeros((m, m), dt), jnp.zeros((m, R), dt)),
                       (P_ch, Y_ch, W_ch))
    gram = GramFactor.factor(A, ridge, limit=limit)
    coeffs, cond, ridge_used = gram.solve(B), gram.cond, gram.ridge

    def resid(carry, xs):
        num, den = carry
        x, y, w = xs
        r = poly_basis((x - centre) / half, degree, basis) @ coeffs - y
        return num + jnp.sum(w[:, None] * r * r), den + jnp.sum(w[:, None] * y * y)

    num, den = chunked_sum(resid, (jnp.zeros((), dt), jnp.zeros((), dt)), (P_ch, Y_ch, W_ch))
    rel = jnp.sqrt(num / jnp.where(den > 0, den, 1.0))
    return coeffs, cond, ridge_used, rel



class GlobalPoly(TransferField):
    """One polynomial of total degree ``degree`` over the sample box (the paper).

    Attributes:
        coeffs: ``(m, K * C)`` coefficients (``C = 1`` for plain SH values).
        centre, half: ``(3,)`` normalisation ``u = (x - centre) / half``.
        cond_estimate: ``()`` condition number of the equilibrated Gram.
        ridge_used: ``()`` relative ridge applied (user's or automatic).
        residual: ``()`` weighted relative RMS residual on the samples.
        value_shape, degree, basis, chunk: static.
    """

    coeffs: Float[Array, "m R"]
    centre: Float[Array, "3"]
    half: Float[Array, "3"]
    cond_estimate: Float[Array, ""]
    ridge_used: Float[Array, ""]
    residual: Float[Array, ""]
    value_shape: tuple = eqx.field(static=True)
    degree: int = eqx.field(static=True)
    basis: str = eqx.field(static=True, default="legendre")
    chunk: int = eqx.field(static=True, default=DEFAULT_POINTS_PER_CHUNK)
    _stored: ClassVar[tuple[str, ...]] = ("coeffs",)

    def eval(self, points: Float[ArrayLike, "n 3"]) -> Float[Array, "n ..."]:
        """Field at ``points`` ``(n, 3)``: ``(n, K)`` (or ``(n, K, C)``), in the compute
        dtype (float32 for float16 storage). Jitted."""
        return _eval_jit(self, jnp.asarray(points, compute_dtype(self.coeffs.dtype)))

    def _eval(self, points):
        dt = points.dtype  # the compute dtype: geometry read in it too
        c, centre, half = (read(a, dt) for a in (self.coeffs, self.centre, self.half))
        out = chunked_map(lambda x: poly_basis((x - centre) / half, self.degree,
                                               self.basis) @ c,
                          points, min(self.chunk, max(points.shape[0], 1)))
        return out.reshape((points.shape[0],) + self.value_shape)

    @property
    def cond(self) -> float:
        """Condition-number estimate of the equilibrated Gram matrix (2-norm)."""
        return float(self.cond_estimate)

    @property
    def storage_bytes(self) -> int:
        return _nbytes(self.coeffs, self.centre, self.half)

    @property
    def float16_amplification(self) -> float:
        """`basis_amplification` on the sample box (``|u| <= 1``)."""
        return basis_amplification(self.degree, self.basis)

    def float16_error_bound(self) -> float:
        """``max_r Σ_j sup|φ_j| δ(c_jr)`` on the sample box: the per-coefficient form
        of `shfit.fields.base.TransferField.float16_error_bound` (at most ``A`` times the
        largest coefficient's ``δ``)."""
        return _poly_f16_bound(self.coeffs, self.degree, self.basis)

    @property
    def bands(self) -> int:
        return _bands_of(self.value_shape)

    @property
    def name(self) -> str:
        return f"global_poly{self.degree}"

    def fold_light(self, light_sh: Float[ArrayLike, "K 3"]) -> GlobalPoly | None:
        """The polynomial of ``t(x) @ light_sh`` (coefficients ``(m, K) @ (K, 3)``), or
        None unless the values are plain SH vectors ``(K,)``."""
        light_sh = jnp.asarray(light_sh)
        if self.value_shape != (light_sh.shape[0],):
            return None
        return dataclasses.replace(self, coeffs=_fold(self.coeffs, light_sh),
                                   value_shape=(3,))


def fit_polynomial(points: ArrayLike, values: ArrayLike,
                   degree: int, *, basis: str = "legendre", ridge: float | None = None,
                   weights: ArrayLike | None = None,
                   normalise: bool = True, chunk: int = DEFAULT_POINTS_PER_CHUNK,
                   storage_dtype: str = "float32") -> GlobalPoly:
    """The paper's global least-squares polynomial fit of every SH coefficient.

    (Array arguments are annotated ``ArrayLike`` and validated here, so bad shapes get
    the ValueErrors below rather than a type-checker error.)

    Args:
        points: ``(n, 3)`` sample positions (world units).
        values: ``(n, K)`` SH vectors at the samples, or ``(n, K, C)`` with colour
            channels (``(n,)`` is taken as ``(n, 1)``). Cast to ``points``' dtype.
        degree: total degree ``0..8`` (static).
        basis: ``"legendre"`` (default) or ``"monomial"``.
        ridge: relative Tikhonov ridge on the equilibrated Gram (``ridge * trace/m``);
            ``None`` for none. Needed when ``n`` is below the number of terms.
        weights: ``(n,)`` non-negative sample weights, default all ones.
        normalise: map the sample box to ``[-1, 1]^3`` (default; ``False`` fits on raw
            coordinates, only to show why one should not).
        chunk: samples per assembly chunk (static); the result does not depend on it
            beyond round-off.
        storage_dtype: ``"float32"`` (a float64 fit stays float64) or ``"float16"``:
            the coefficients' storage (`shfit.fields.base.TransferField.with_storage`),
            evaluated in float32.

    Returns:
        A `GlobalPoly` with ``.eval``, ``.cond``, ``.residual``, ``.storage_bytes``.

    Raises:
        ValueError: bad shapes, NaN/Inf in ``points``/``values``/``weights``, or fewer
            samples than basis terms without a ridge.

    Warns:
        IllConditionedFitWarning: the equilibrated Gram's condition number exceeded
            `cond_limit` of the dtype and a ridge was added (the warning carries
            ``cond`` and ``ridge``).
    """
    fn = "fit_polynomial"
    _check_degree(degree)
    _check_basis(basis)
    check_storage_dtype(storage_dtype, f"{fn}: storage_dtype")
    ridge = _check_ridge(fn, ridge)
    chunk = check_chunk("chunk", chunk)
    points, values, weights, value_shape = _check_inputs(fn, points, values, weights)
    n, m = points.shape[0], num_terms(int(degree))
    if n < m and ridge is None:
        raise ValueError(
            f"{fn}: {n} samples (points.shape[0]) are fewer than the {m} basis terms of"
            f" degree {degree}; pass more samples, a lower degree, or ridge=...")
    if normalise:
        centre, half = unit_box(points)
    else:
        centre, half = jnp.zeros(3, points.dtype), jnp.ones(3, points.dtype)
    limit = cond_limit(points.dtype)
    size = bucket(n)  # one compile serves nearby counts: padding rows weigh zero
    coeffs, cond, ridge_used, rel = _global_fit_jit(
        pad_rows(points, size), pad_rows(values, size, 0.0), pad_rows(weights, size, 0.0),
        centre, half, jnp.asarray(ridge or 0.0, points.dtype),
        jnp.asarray(limit, points.dtype), int(degree), basis, min(chunk, size))
    field = GlobalPoly(coeffs, centre, half, cond, ridge_used, rel, value_shape,
                       int(degree), basis, chunk)
    if _is_concrete(cond) and float(cond) > limit:
        warnings.warn(IllConditionedFitWarning(
            f"{fn}(degree={degree}, basis={basis!r}): the equilibrated Gram matrix has"
            f" condition number {float(cond):.3g} > {limit:.0e} ({points.dtype}); added a"
            f" ridge of {float(ridge_used):.3g} * trace/m (fitted values stay close to the"
            " least-squares ones; coefficients are not unique)",
            cond=float(cond), ridge=float(ridge_used)), stacklevel=2)
    return field.with_storage(storage_dtype)


def fit_polynomial_in_box(points: Float[ArrayLike, "n 3"], values: Float[ArrayLike, "n K"],
                          degree: int, centre: Float[ArrayLike, "3"],
                          half: Float[ArrayLike, "3"], *, ridge: float,
                          basis: str = "legendre") -> GlobalPoly:
    """A global polynomial fit that is a smooth, traceable function of the samples.

    Unlike `fit_polynomial`, the box ``u = (x - centre) / half`` is given (it does not
    move with the samples), nothing is validated or warned about, and the Gram is
    solved with a fixed relative ``ridge`` (`GramFactor` without the condition
    estimate, so no eigensolve and no switch to an automatic ridge): the fit can be
    differentiated in ``points`` and ``values`` (`shfit.sampling.refine` moves samples by
    differentiating through it). One Gram ``P^T P`` ``(m, m)``, one factor for all
    columns of ``values`` ``(n, R)``. ``GlobalPoly.cond_estimate`` and ``residual``
    are NaN (not computed). ``degree``, ``basis`` static.
    """
    _check_degree(degree)
    _check_basis(basis)
    points = jnp.asarray(points)
    dt = points.dtype
    values = jnp.asarray(values, dt)
    centre, half = jnp.asarray(centre, dt), jnp.asarray(half, dt)
    value_shape = tuple(values.shape[1:])
    y = values.reshape(values.shape[0], -1)
    P = poly_basis((points - centre) / half, int(degree), basis)
    gram = GramFactor.factor(P.T @ P, ridge, estimate_cond=False)
    nan = jnp.full((), jnp.nan, dt)
    return GlobalPoly(gram.solve(P.T @ y), centre, half, nan, gram.ridge, nan, value_shape,
                      int(degree), basis)
