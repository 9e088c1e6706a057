"""Least-squares SH transfer fields: polynomial bases, normal equations with one shared
LU, the paper's global polynomial, moving least squares and a local partition of unity.

Bases (`poly_exponents`, `poly_basis`). Polynomials of total degree ``<= d`` in three
variables, ``m = (d+1)(d+2)(d+3)/6`` terms, ordered by total degree then
lexicographically by exponent (the table `poly_exponents` is static numpy). Two
families on coordinates ``u`` normalised to ``[-1, 1]`` from the sample box:

- ``"legendre"`` (default): tensor products ``q_a(u_x) q_b(u_y) q_c(u_z)`` of
  Legendre polynomials scaled to unit mean square on ``[-1, 1]``
  (``q_k = sqrt(2k+1) P_k``), by the three-term recurrence per axis, then products;
- ``"monomial"``: ``u_x^a u_y^b u_z^c`` (for comparison; badly conditioned at high
  degree).

The solve (the paper's). With a design row ``p(x_i)`` per sample, the Gram matrix
``A = sum_i w_i p(x_i) p(x_i)^T`` ``(m, m)`` and ``B = sum_i w_i p(x_i) y_i^T``
``(m, K*C)`` for *all* SH coefficients (and colour channels) are accumulated in one
pass over fixed-size sample chunks, so memory is ``O(chunk * m + m^2 + m K C)``
whatever ``n``. ``A`` is equilibrated (``D A D`` with ``D = diag(A)^-1/2``, so its
diagonal is one and ``trace/m = 1``), optionally regularised with a ridge
``ridge * I`` on the equilibrated matrix (Tikhonov scaled to ``trace(A)/m``),
factored **once** by LU (`jax.scipy.linalg.lu_factor`) and every right-hand side is
solved with that one factor: `GramFactor` (``factor`` -> factor, ``cond``, ridge;
``solve(B)``) is the one solver of every fit here and of `shfit.sampling.refine`, one factor
per system when batched (`factor_batched`, `solve_batched`); `gram_solve` is the
one-call form.

Conditioning. Normal equations square the condition number of the design matrix
(``cond(A) = cond(X)^2``), so float32 loses ``log10 cond(A)`` of its ~7 digits. The
2-norm condition number of the equilibrated Gram is computed from its eigenvalues
inside the jitted solve (cheap: ``m <= 165``) and returned. When it exceeds
`cond_limit` of the dtype (`COND_LIMIT_F32`, `COND_LIMIT_F64`) the solve adds the
ridge ``lambda_max / cond_limit`` automatically (so the regularised system's
condition is about the limit) and the Python entry point warns with
`IllConditionedFitWarning` carrying the condition number. Rank deficiency (points on
a quadric, coplanar or duplicated points) lands here: the coefficients are then not
unique but the fitted values at the samples are, and those agree with
``numpy.linalg.lstsq``'s minimum-norm solution (tests/test_fit.py).

Fields (all `shfit.fields.base.TransferField`, jittable ``eval`` chunked over points):

- `GlobalPoly`: one polynomial over the sample box (`fit_polynomial`, stable API).
- `MLS`: moving least squares; per query a weighted local fit over its ``k`` nearest
  samples with a Wendland C2 kernel (`fit_mls`).
- `LocalPoly`: a partition of unity of local fits on a coarse sparse grid of cells
  that exist only where samples (or density) are (`fit_local`).

Storage (``storage_dtype``, `shfit.fields.base`' one mechanism): the coefficients (MLS: the
normalised samples, their values and weights) are stored in float16 or float32 and
cast to float32 on read inside the jitted ``eval``; the error bound is
`shfit.fields.base.TransferField.float16_error_bound` with the basis' amplification
`basis_amplification` (global, local) or the local fits' Lebesgue constant
(`MLS.lebesgue`).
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
from jax.scipy.linalg import lu_factor, lu_solve
from jaxtyping import Array, ArrayLike, Float, Int

from shfit.core.volume import Volume
from shfit.fields.base import (
    TransferField,
    check_storage_dtype,
    compute_dtype,
    float16_rounding,
    read,
)

__all__ = [
    "GlobalPoly",
    "MLS",
    "LocalPoly",
    "BORROW_ROUNDS",
    "fit_polynomial",
    "fit_polynomial_in_box",
    "fit_mls",
    "fit_local",
    "fold_cells_light",
    "poly_exponents",
    "poly_basis",
    "basis_amplification",
    "basis_sup",
    "axis_tables",
    "num_terms",
    "unit_box",
    "gram_solve",
    "GramFactor",
    "factor_batched",
    "solve_batched",
    "IllConditionedFitWarning",
    "COND_LIMIT_F32",
    "COND_LIMIT_F64",
    "cond_limit",
    "BASES",
    "MAX_DEGREE",
]

#: Highest supported total degree (``m = 165`` terms).
MAX_DEGREE = 8
BASES = ("legendre", "monomial")
#: Condition limit of the equilibrated Gram in float32: normal equations lose
#: ``log10 cond`` digits of float32's ~7 (eps 1.2e-7), so at 1e5 the coefficients keep
#: about 2 digits and the fitted values (less sensitive) about 3-4.
COND_LIMIT_F32 = 1e5
#: float64 (eps 2.2e-16): at 1e10 the coefficients keep about 6 digits.
COND_LIMIT_F64 = 1e10
#: Default sample points per chunk of Gram assembly and of evaluation (static).
DEFAULT_POINTS_PER_CHUNK = 4096
#: A box axis shorter than this fraction of the longest one is treated as flat
#: (coplanar or collinear points): its half-span is set to the longest half-span, so
#: that coordinate maps near 0 and the degenerate columns are caught by the
#: conditioning check rather than divided by ~0.
FLAT_AXIS_FRACTION = 1e-12
#: Default relative ridge of the small per-query (MLS) and per-cell (local) systems:
#: a bias of about 1e-6 of the equilibrated diagonal, negligible against float32 fit
#: error, which keeps degenerate neighbourhoods (coplanar, duplicated) solvable.
LOCAL_RIDGE = 1e-6


class IllConditionedFitWarning(UserWarning):
    """The Gram matrix was ill conditioned and a ridge was added automatically.

    Attributes:
        cond: condition-number estimate of the equilibrated Gram matrix.
        ridge: the relative ridge that was applied.
    """

    def __init__(self, message: str, cond: float = math.inf, ridge: float = 0.0):
        super().__init__(message)
        self.cond = cond
        self.ridge = ridge


def cond_limit(dtype) -> float:
    """`COND_LIMIT_F64` for float64, `COND_LIMIT_F32` otherwise."""
    return COND_LIMIT_F64 if jnp.dtype(dtype) == jnp.float64 else COND_LIMIT_F32


# --------------------------------------------------------------------------- bases


def num_terms(degree: int) -> int:
    """Number of 3-variable monomials of total degree ``<= degree``."""
    return (degree + 1) * (degree + 2) * (degree + 3) // 6


@functools.cache
def _exponents(degree: int) -> np.ndarray:
    rows = []
    for total in range(degree + 1):
        for a in range(total, -1, -1):
            for b in range(total - a, -1, -1):
                rows.append((a, b, total - a - b))
    out = np.asarray(rows, np.int32).reshape(-1, 3)
    out.setflags(write=False)
    return out


def poly_exponents(degree: int) -> np.ndarray:
    """Static exponent table ``(m, 3)`` of total degree ``<= degree``, graded order
    (row 0 is the constant, rows 1-3 are x, y, z)."""
    _check_degree(degree)
    return _exponents(int(degree))


def _check_degree(degree, name="degree"):
    if not isinstance(degree, int | np.integer) or not 0 <= int(degree) <= MAX_DEGREE:
        raise ValueError(f"{name}={degree!r}: expected an int in 0..{MAX_DEGREE}")


def _check_basis(basis):
    if basis not in BASES:
        raise ValueError(f"basis={basis!r}: expected one of {BASES}")


def axis_tables(u: Float[ArrayLike, "... 3"], degree: int, basis: str = "legendre"
                ) -> Float[Array, "... 3 d1"]:
    """Per-axis 1-D basis values ``(..., 3, degree+1)`` at normalised coordinates
    ``u`` ``(..., 3)``: entry ``[..., i, k]`` is ``q_k(u_i)`` (scaled Legendre,
    ``sqrt(2k+1) P_k``) or ``u_i^k`` (monomial). `poly_basis` is the product of these
    tables over the exponents of `poly_exponents`. ``degree`` and ``basis`` static;
    not validated here (`poly_basis` validates)."""
    u = jnp.asarray(u)
    cols = [jnp.ones_like(u)]
    if degree >= 1:
        cols.append(u)
    for k in range(1, degree):
        if basis == "legendre":
            cols.append(((2 * k + 1) * u * cols[k] - k * cols[k - 1]) / (k + 1))
        else:
            cols.append(cols[k] * u)
    T = jnp.stack(cols, -1)
    if basis == "legendre":
        scale = np.sqrt(2 * np.arange(degree + 1) + 1.0)
        T = T * jnp.asarray(scale, u.dtype)
    return T


def poly_basis(u: Float[ArrayLike, "... 3"], degree: int, basis: str = "legendre"
               ) -> Float[Array, "... m"]:
    """Basis values at normalised coordinates ``u`` ``(..., 3)`` (meant for
    ``[-1, 1]^3``): ``(..., m)`` with ``m = num_terms(degree)``, columns in the order
    of `poly_exponents`. ``degree`` and ``basis`` are static."""
    _check_degree(degree)
    u = jnp.asarray(u)
    _check_basis(basis)
    ex = _exponents(int(degree))
    T = axis_tables(u, int(degree), basis)
    return T[..., 0, ex[:, 0]] * T[..., 1, ex[:, 1]] * T[..., 2, ex[:, 2]]


def basis_amplification(degree: int, basis: str = "legendre") -> float:
    """``A = sup_{u in [-1, 1]^3} Σ_j |φ_j(u)|`` of `poly_basis`: how much a change
    ``δ`` in every coefficient can move the polynomial (the float16 storage bound,
    `shfit.fields.base`). Scaled Legendre: ``|P_k| <= 1`` with equality at ``u = 1``, so
    ``A = Σ_{a+b+c<=d} sqrt((2a+1)(2b+1)(2c+1))`` (1, 6.2, 21.9, 58.3 for d = 0..3, 1244 at d = 8);
    monomial: ``A = m`` (``u = 1``)."""
    return float(np.sum(basis_sup(degree, basis)))


def basis_sup(degree: int, basis: str = "legendre") -> np.ndarray:
    """``sup_{u in [-1, 1]^3} |φ_j(u)|`` per basis function ``(m,)`` (float64):
    ``sqrt((2a+1)(2b+1)(2c+1))`` (scaled Legendre), 1 (monomial)."""
    _check_degree(degree)
    _check_basis(basis)
    ex = _exponents(int(degree))
    if basis == "monomial":
        return np.ones(ex.shape[0])
    return np.sqrt(np.prod(2.0 * ex + 1.0, axis=1))


def _poly_f16_bound(coeffs, degree, basis) -> float:
    """``max_r Σ_j sup|φ_j| δ(c_jr)`` over the columns of ``coeffs`` ``(..., m_g, R)``
    (its leading ``m_g`` basis functions; leading axes: cells): the float16 bound of a
    polynomial, at most `basis_amplification` times the largest ``δ``."""
    c = np.asarray(coeffs, np.float64)
    sup = basis_sup(degree, basis)[: c.shape[-2]]
    return float(np.max(np.einsum("m,...mr->...r", sup, float16_rounding(c)))) if c.size \
        else 0.0


def unit_box(points: Float[ArrayLike, "n 3"]) -> tuple[Array, Array]:
    """The map a fit uses onto its unit box: centre ``(3,)`` and half-span ``(3,)``
    taking the points' bounding box onto ``[-1, 1]^3`` (``u = (x - centre) / half``).
    (Not `shfit.core.volume.normalized_box`, which rescales a volume's world box.) Flat
    axes (span below `FLAT_AXIS_FRACTION` of the longest, or all points equal) get the
    longest half-span (or 1)."""
    points = jnp.asarray(points)
    lo, hi = jnp.min(points, 0), jnp.max(points, 0)
    centre = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    hmax = jnp.max(half)
    hmax = jnp.where(hmax > 0, hmax, jnp.ones_like(hmax))
    half = jnp.where(half > FLAT_AXIS_FRACTION * hmax, half, hmax)
    return centre, half


# ------------------------------------------------------------------ shared helpers


@eqx.filter_jit
def _eval_jit(field, points):
    """Every fitted field's ``eval``: one compile per field structure and shape."""
    return field._eval(points)


def _chunked(fn, points, chunk, *extra):
    """``fn(points_chunk, *extra_chunks)`` over padded chunks of the leading axis;
    results concatenated and cut to ``n``. Padding repeats row 0."""
    n = points.shape[0]
    n_chunks = max(1, -(-n // chunk))
    pad = n_chunks * chunk - n

    def padded(a):
        if pad:
            a = jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])], 0)
        return a.reshape((n_chunks, chunk) + a.shape[1:])

    args = (padded(points),) + tuple(padded(e) for e in extra)
    out = jax.lax.map(lambda xs: fn(*xs), args)
    return jax.tree_util.tree_map(lambda o: o.reshape((n_chunks * chunk,) + o.shape[2:])[:n],
                                  out)


def _pad_chunks(a, chunk, fill=0.0):
    n = a.shape[0]
    n_chunks = max(1, -(-n // chunk))
    pad = n_chunks * chunk - n
    if pad:
        a = jnp.concatenate([a, jnp.full((pad,) + a.shape[1:], fill, a.dtype)], 0)
    return a.reshape((n_chunks, chunk) + a.shape[1:])


class GramFactor(eqx.Module):
    """One factored Gram system, the solver of every fit ("factor once, solve many,
    cond returned", as in lineax): `GramFactor.factor` equilibrates the Gram ``A``
    ``(m, m)`` (``D A D`` with ``D = diag(A)^-1/2``, unit diagonal, ``trace/m = 1``),
    optionally estimates its 2-norm condition number from the eigenvalues and adds the
    automatic ridge, and LU-factors it once; `solve` then takes any right-hand sides
    ``B`` ``(m, R)`` with that one factor. A PyTree: jittable, vmappable (batched
    systems, one factor per system: `factor_batched`), differentiable.

    Attributes:
        lu, piv: the LU factor of the equilibrated, ridged Gram
            (`jax.scipy.linalg.lu_factor`).
        dinv: ``(m,)`` equilibration ``diag(A)^-1/2`` (1 where the diagonal is 0).
        cond: ``()`` condition number of the equilibrated Gram (before the ridge), or
            NaN when not estimated (``estimate_cond=False``).
        ridge: ``()`` relative ridge applied (the given one, or the automatic
            ``lambda_max / limit`` when that is larger).
    """

    lu: Float[Array, "m m"]
    piv: Int[Array, " m"]
    dinv: Float[Array, " m"]
    cond: Float[Array, ""]
    ridge: Float[Array, ""]

    @classmethod
    def factor(cls, A: Float[ArrayLike, "m m"], ridge: float | ArrayLike = 0.0, *,
               limit: float | ArrayLike | None = None, estimate_cond: bool = True
               ) -> GramFactor:
        """Equilibrate, (estimate ``cond``,) ridge and LU-factor ``A`` ``(m, m)``.

        Args:
            A: symmetric positive semi-definite Gram matrix.
            ridge: relative ridge, a multiple of the equilibrated matrix's
                ``trace/m = 1`` (``ridge * diag(A)`` on the raw Gram).
            limit: condition limit (default `cond_limit` of the dtype): above it the
                ridge ``lambda_max / limit`` is added. Only with ``estimate_cond``.
            estimate_cond: compute the eigenvalues of the (symmetrised) equilibrated
                Gram for ``cond`` and the automatic ridge (``O(m^3)``, an eigensolve
                per system); ``False`` is a plain ridged LU (``cond`` is NaN), for the
                per-query MLS systems and the refinement's smooth fit (static).
        """
        A = jnp.asarray(A)
        dt = A.dtype
        diag = jnp.diagonal(A)
        dinv = jnp.where(diag > 0, jax.lax.rsqrt(jnp.where(diag > 0, diag, 1.0)), 1.0)
        As = A * dinv[:, None] * dinv[None, :]
        ridge = jnp.asarray(ridge, dt)
        if estimate_cond:
            limit = cond_limit(dt) if limit is None else limit
            As = 0.5 * (As + As.T)
            ev = jnp.linalg.eigvalsh(As)
            lmax = jnp.maximum(ev[-1], jnp.finfo(dt).tiny)
            lmin = jnp.maximum(ev[0], 0.0)
            cond = jnp.where(lmin > 0, lmax / jnp.where(lmin > 0, lmin, 1.0), jnp.inf)
            auto = jnp.where(cond > limit, lmax / limit, 0.0)
            ridge = jnp.maximum(ridge, auto)
        else:
            cond = jnp.full((), jnp.nan, dt)
        lu, piv = lu_factor(As + ridge * jnp.eye(A.shape[0], dtype=dt))
        return cls(lu, piv, dinv, cond, ridge)

    def solve(self, B: Float[ArrayLike, "m R"]) -> Float[Array, "m R"]:
        """``A^-1 B`` (of the ridged system) for every column of ``B`` ``(m, R)``."""
        B = jnp.asarray(B, self.lu.dtype)
        dinv = self.dinv.reshape(self.dinv.shape + (1,) * (B.ndim - 1))
        return lu_solve((self.lu, self.piv), B * dinv) * dinv


def factor_batched(A: Float[ArrayLike, "b m m"], ridge: float | ArrayLike = 0.0, *,
                   limit: float | ArrayLike | None = None, estimate_cond: bool = True
                   ) -> GramFactor:
    """`GramFactor.factor` of each system of a batch ``(b, m, m)``: a `GramFactor` with a
    leading batch axis on every leaf (solve with `solve_batched`)."""
    A = jnp.asarray(A)
    limit = cond_limit(A.dtype) if (limit is None and estimate_cond) else limit
    return jax.vmap(lambda a: GramFactor.factor(a, ridge, limit=limit,
                                                estimate_cond=estimate_cond))(A)


def solve_batched(factors: GramFactor, B: Float[ArrayLike, "b m R"]) -> Float[Array, "b m R"]:
    """Each system's right-hand sides ``B[i]`` with its own factor ``factors[i]``."""
    return jax.vmap(GramFactor.solve)(factors, jnp.asarray(B, factors.lu.dtype))


@functools.partial(jax.jit, static_argnames=("degree", "basis", "chunk"))
def _global_fit_jit(points, values, weights, centre, half, ridge, limit, degree, basis,
                    chunk):
    """Assemble, solve, and measure residuals. ``values`` ``(n, R)``."""
    R = values.shape[1]
    m = num_terms(degree)
    dt = points.dtype
    P_ch = _pad_chunks(points, chunk)
    Y_ch = _pad_chunks(values, chunk)
    W_ch = _pad_chunks(weights, chunk)  # zero weight on padding

    def assemble(carry, xs):
        A, B = carry
        x, y, w = xs
        P = poly_basis((x - centre) / half, degree, basis)
        Pw = P * w[:, None]
        return (A + Pw.T @ P, B + Pw.T @ y), None

    (A, B), _ = jax.lax.scan(assemble, (jnp.zeros((m, m), dt), jnp.zeros((m, R), dt)),
                             (P_ch, Y_ch, W_ch))
    gram = GramFactor.factor(A, ridge, limit=limit)
    coeffs, cond, ridge_used = gram.solve(B), gram.cond, gram.ridge

    def resid(carry, xs):
        num, den = carry
        x, y, w = xs
        r = poly_basis((x - centre) / half, degree, basis) @ coeffs - y
        return (num + jnp.sum(w[:, None] * r * r), den + jnp.sum(w[:, None] * y * y)), None

    (num, den), _ = jax.lax.scan(resid, (jnp.zeros((), dt), jnp.zeros((), dt)),
                                 (P_ch, Y_ch, W_ch))
    rel = jnp.sqrt(num / jnp.where(den > 0, den, 1.0))
    return coeffs, cond, ridge_used, rel


def gram_solve(A: Float[ArrayLike, "m m"], B: Float[ArrayLike, "m R"], *, ridge: float = 0.0,
               limit: float | None = None) -> tuple[Array, Array, Array]:
    """One equilibrated LU of the Gram ``A`` ``(m, m)`` for all right-hand sides
    ``B`` ``(m, R)`` (`GramFactor.factor` then `GramFactor.solve`): returns
    ``(coeffs (m, R), cond (), ridge_used ())``. ``ridge`` is
    relative to ``trace/m`` of the equilibrated matrix; above ``limit`` (default
    `cond_limit` of the dtype) the ridge ``lambda_max / limit`` is added. Jittable and
    vmappable (batched systems: one factor per system)."""
    gram = GramFactor.factor(A, ridge, limit=limit)
    return gram.solve(B), gram.cond, gram.ridge


# -------------------------------------------------------------------- validation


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


def _check_chunk(chunk):
    if not isinstance(chunk, int | np.integer) or chunk < 1:
        raise ValueError(f"chunk={chunk!r}: expected a positive int")
    return int(chunk)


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


# -------------------------------------------------------------------- GlobalPoly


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
        out = _chunked(lambda x: poly_basis((x - centre) / half, self.degree,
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
    chunk = _check_chunk(chunk)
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
    coeffs, cond, ridge_used, rel = _global_fit_jit(
        points, values, weights, centre, half, jnp.asarray(ridge or 0.0, points.dtype),
        jnp.asarray(limit, points.dtype), int(degree), basis, min(chunk, n))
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


# --------------------------------------------------------------------------- MLS


def _wendland_c2(r):
    """Wendland C2 kernel ``(1 - r)^4 (4 r + 1)`` for ``r < 1``, else 0."""
    s = jnp.clip(1.0 - r, 0.0, None)
    return s**4 * (4.0 * r + 1.0)


def _mls_chunk(q, samples, values, k, degree, margin, ridge, limit, with_cond=False,
               sample_weights=None):
    """MLS at normalised queries ``q`` ``(Q, 3)``: returns ``(values (Q, R), cond (Q,))``
    (``cond`` only when ``with_cond``; else zeros). ``sample_weights`` ``(n,)`` multiply
    the kernel weights (importance-weighted least squares)."""
    d2 = (jnp.sum(q * q, -1)[:, None] - 2.0 * q @ samples.T
          + jnp.sum(samples * samples, -1)[None, :])
    # The barrier stops XLA:CPU from fusing the (Q, n) distance computation into the
    # consumers of top_k's outputs (measured 10x slower without it).
    neg, idx = jax.lax.optimization_barrier(jax.lax.top_k(-d2, k))  # (Q, k), nearest first
    h = margin * jnp.sqrt(jnp.maximum(-neg[:, -1], 0.0))
    h = jnp.maximum(h, jnp.finfo(q.dtype).eps)
    local = (samples[idx] - q[:, None, :]) / h[:, None, None]  # (Q, k, 3)
    w = _wendland_c2(jnp.linalg.norm(local, axis=-1))  # (Q, k)
    if sample_weights is not None:
        w = w * sample_weights[idx]
    P = poly_basis(local, degree, "monomial")  # (Q, k, m)
    Pw = P * w[..., None]
    # broadcast-and-sum: XLA:CPU runs tiny batched dot_generals far slower
    A = jnp.sum(Pw[..., :, None] * P[..., None, :], 1)
    B = jnp.sum(Pw[..., :, None] * values[idx][..., None, :], 1)
    # with_cond: one eigensolve per query for the estimate; else a plain ridged LU (a
    # batched eigensolve would cost more than the fit).
    gram = factor_batched(A, ridge, limit=limit, estimate_cond=with_cond)
    c = solve_batched(gram, B)
    cond = gram.cond if with_cond else jnp.zeros(q.shape[0], q.dtype)
    return c[:, 0, :], cond  # monomial basis: p(0) = e_0


class MLS(TransferField):
    """Moving least squares: at each query a local polynomial (degree 1 or 2, monomials
    in coordinates centred on the query and scaled by the support radius) fitted to the
    ``neighbors`` nearest samples with Wendland C2 weights, radius ``margin`` times the
    distance to the farthest of them; one small LU per query shared by all K.

    Neighbours are found by brute force over all samples, in query chunks (``O(n)``
    per query; fine up to ~1e4 samples). Distances are measured in the sample box's
    normalised coordinates.

    Attributes:
        samples: ``(n, 3)`` normalised sample positions; values ``(n, K * C)``.
        centre, half: ``(3,)`` normalisation.
    """

    samples: Float[Array, "n 3"]
    values: Float[Array, "n R"]
    centre: Float[Array, "3"]
    half: Float[Array, "3"]
    value_shape: tuple = eqx.field(static=True)
    degree: int = eqx.field(static=True, default=1)
    neighbors: int = eqx.field(static=True, default=32)
    margin: float = eqx.field(static=True, default=1.2)
    ridge: float = eqx.field(static=True, default=LOCAL_RIDGE)
    chunk: int = eqx.field(static=True, default=256)
    sample_weights: Float[Array, " n"] | None = None
    _stored: ClassVar[tuple[str, ...]] = ("samples", "values", "sample_weights")

    @property
    def _compute_dtype(self):
        return compute_dtype(self.values.dtype)

    def _eval_with_cond(self, points, with_cond=True, values=None):
        dt = self._compute_dtype
        points = jnp.asarray(points, dt)
        q = (points - self.centre.astype(dt)) / self.half.astype(dt)
        limit = cond_limit(dt)
        samples, sw = read(self.samples, dt), read(self.sample_weights, dt)
        values = read(self.values, dt) if values is None else values
        return _chunked(lambda x: _mls_chunk(x, samples, values, self.neighbors,
                                             self.degree, self.margin, self.ridge, limit,
                                             with_cond, sw),
                        q, min(self.chunk, max(points.shape[0], 1)))

    def eval(self, points: Float[ArrayLike, "n 3"]) -> Float[Array, "n ..."]:
        """Field at ``points`` ``(n, 3)``: ``(n, K)`` (or ``(n, K, C)``), in the compute
        dtype (float32 for float16 storage). Jitted."""
        return _eval_jit(self, jnp.asarray(points, self._compute_dtype))

    @property
    def float16_amplification(self) -> float:
        """MLS has no one amplification: its float16 bound is the local fits'
        Lebesgue constant at each query (`lebesgue`) times the rounding of the values
        and of the positions (``|∇y|``), `shfit.fields.base`."""
        raise NotImplementedError("MLS: the float16 bound is MLS.lebesgue(q) * (δ(y) +"
                                  " |∇_u y|_1 δ(u)) at each query (shfit.fields.base)")

    def lebesgue(self, points: Float[ArrayLike, "q 3"]) -> Float[Array, " q"]:
        """The local fits' Lebesgue constant ``Λ(q) = Σ_i |a_i(q)|`` at ``points``
        ``(q, 3)``, with ``eval(q) = Σ_i a_i(q) y_i`` (the fit is linear in the sample
        values ``y``): how much a change in the stored values can move the field
        (`shfit.fields.base`, float16 storage). Evaluates the fit of the identity, so
        ``O(q n^2)``: a diagnostic for small ``n``."""
        n = self.samples.shape[0]
        a, _ = self._eval_with_cond(points, with_cond=False,
                                    values=jnp.eye(n, dtype=self._compute_dtype))
        return jnp.sum(jnp.abs(a), -1)

    def _eval(self, points):
        v, _ = self._eval_with_cond(points, with_cond=False)
        return v.reshape((v.shape[0],) + self.value_shape)

    @property
    def cond(self) -> float:
        """Largest local condition number over (up to 256 of) the sample positions."""
        n = self.samples.shape[0]
        sel = read(self.samples[:: max(1, n // 256)])
        _, c = self._eval_with_cond(sel * self.half + self.centre)
        return float(jnp.max(c))

    @property
    def storage_bytes(self) -> int:
        extra = () if self.sample_weights is None else (self.sample_weights,)
        return _nbytes(self.samples, self.values, self.centre, self.half, *extra)

    @property
    def bands(self) -> int:
        return _bands_of(self.value_shape)

    @property
    def name(self) -> str:
        return f"mls{self.degree}"

    def fold_light(self, light_sh: Float[ArrayLike, "K 3"]) -> MLS | None:
        """The MLS fit of ``t @ light_sh`` (the fit is linear in the sample values), or
        None unless the values are plain SH vectors ``(K,)``."""
        light_sh = jnp.asarray(light_sh)
        if self.value_shape != (light_sh.shape[0],):
            return None
        return dataclasses.replace(self, values=_fold(self.values, light_sh), value_shape=(3,))


def fit_mls(points: ArrayLike, values: ArrayLike, *,
            degree: int = 1, neighbors: int = 32, margin: float = 1.2,
            ridge: float = LOCAL_RIDGE, chunk: int = 256,
            weights: ArrayLike | None = None, storage_dtype: str = "float32") -> MLS:
    """A moving-least-squares field over the samples (nothing is solved until ``eval``).

    Args:
        points: ``(n, 3)`` sample positions; values ``(n, K)`` or ``(n, K, C)``.
        degree: local degree, 1 or 2 (static).
        neighbors: samples per local fit (static), at least the local basis size
            (4 for degree 1, 10 for degree 2) and at most ``n``.
        margin: support radius over the distance to the ``neighbors``-th sample (> 1,
            so every neighbour has positive weight).
        ridge: relative ridge of each local equilibrated Gram (`LOCAL_RIDGE`).
        chunk: queries per chunk at evaluation (memory ``~ chunk * n``).
        weights: ``(n,)`` sample weights ``>= 0`` (not all zero) multiplying each local
            fit's kernel weights; stored with the samples (default: none).
        storage_dtype: ``"float32"`` or ``"float16"``: the stored normalised samples,
            values and weights (as `fit_polynomial`).
    """
    fn = "fit_mls"
    check_storage_dtype(storage_dtype, f"{fn}: storage_dtype")
    if degree not in (1, 2):
        raise ValueError(f"{fn}: degree={degree!r}: expected 1 or 2")
    points, values, sw, value_shape = _check_inputs(fn, points, values, weights)
    n, m = points.shape[0], num_terms(degree)
    if not isinstance(neighbors, int | np.integer) or not m <= neighbors <= n:
        raise ValueError(f"{fn}: neighbors={neighbors!r}: expected an int in {m}..{n}"
                         f" (local basis size .. number of samples)")
    if not (np.isfinite(margin) and margin > 1):
        raise ValueError(f"{fn}: margin={margin!r}: expected a finite value > 1")
    ridge = _check_ridge(fn, ridge)
    centre, half = unit_box(points)
    return MLS((points - centre) / half, values, centre, half, value_shape, int(degree),
               int(neighbors), float(margin), float(ridge), _check_chunk(chunk),
               None if weights is None else sw / jnp.mean(sw)).with_storage(storage_dtype)


# ---------------------------------------------------------------------- LocalPoly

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
        v = _chunked(self._eval_chunk, points, min(self.chunk, max(points.shape[0], 1)))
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
        return (A, B, cnt), None

    init = (jnp.zeros((n_cells + 1, m, m), dt), jnp.zeros((n_cells + 1, m, R), dt),
            jnp.zeros((n_cells + 1,), jnp.int32))
    (A, B, cnt), _ = jax.lax.scan(body, init, (_pad_chunks(points, chunk),
                                              _pad_chunks(values, chunk),
                                              _pad_chunks(weights, chunk)))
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
#: degree 2; on the default scene (2000 density samples) every cell is below
#: `COND_LIMIT_F32` after at most 3 rounds.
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


def _mark_cells(pos, lo, h, dims):
    """Grid cells whose weight support (two cells wide, centred on the cell) contains
    any of ``pos`` ``(p, 3)``: the 8 cells around each position."""
    g0 = np.floor((pos - lo) / h - 0.5).astype(np.int64)
    gi = (g0[:, None, :] + _OFFS8[None]).reshape(-1, 3)
    gi = gi[np.all((gi >= 0) & (gi < dims), -1)]
    mark = np.zeros(tuple(dims), bool)
    mark[gi[:, 0], gi[:, 1], gi[:, 2]] = True
    return mark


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
            reaches). On sphere_cloud 48^3 with 4000 samples 1.0 and 1.25 tie at 16
            cells and 1.0 wins at 8 (experiments/bench_fit.py).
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
    R = values.shape[1]
    r1 = min(4, value_shape[0]) * (R // value_shape[0])  # bands 0-1 columns
    if degrees is not None:
        if r1 == R or degrees[0] == degrees[1]:  # one group (no band >= 2, or one degree)
            degree, degrees = degrees[0], None
        else:
            degree = max(degrees)
    degree = int(degree)
    groups = ([(num_terms(degrees[0]), slice(0, r1)), (num_terms(degrees[1]), slice(r1, R))]
              if degrees is not None else [(num_terms(degree), slice(0, R))])
    n, m = points.shape[0], num_terms(degree)
    min_samples = max(2 * m, 8) if min_samples is None else int(min_samples)
    if n < m:
        raise ValueError(f"{fn}: {n} samples (points.shape[0]) are fewer than the {m} terms"
                         f" of a degree-{degree} cell; pass more samples or a lower degree")
    min_samples = min(max(min_samples, m), n)
    dt = points.dtype
    pts_np = np.asarray(points, np.float64)
    if occupancy is not None:
        if not isinstance(occupancy, Volume):
            raise ValueError(f"{fn}: occupancy must be a shfit.Volume; got {type(occupancy)}")
        lo = np.asarray(occupancy.bbox_min, np.float64)
        hi = np.asarray(occupancy.bbox_max, np.float64)
    else:
        lo, hi = pts_np.min(0), pts_np.max(0)
        pad = 1e-6 * max(float((hi - lo).max()), 1e-30)
        lo, hi = lo - pad, hi + pad
        hi = np.where(hi - lo > 1e-9 * (hi - lo).max(), hi, lo + (hi - lo).max())
    dims, h = _grid_for(lo, hi, cells)
    if occupancy is not None:
        dens = np.asarray(occupancy.density)
        vs = (hi - lo) / np.asarray(dens.shape)
        occ = np.argwhere(dens > 0)
        corners = ((occ[:, None, :] + _OFFS8[None]) * vs + lo).reshape(-1, 3)
        mark = _mark_cells(corners, lo, h, dims)
    else:
        mark = _mark_cells(pts_np, lo, h, dims)
    index_np = np.full(tuple(dims), -1, np.int32)
    active = np.argwhere(mark)
    n_cells = len(active)
    if n_cells == 0:
        raise ValueError(f"{fn}: no active cells (occupancy has no positive density"
                         " inside the grid)")
    index_np[tuple(active.T)] = np.arange(n_cells, dtype=np.int32)
    index = jnp.asarray(index_np)
    grid_lo, cell_size = jnp.asarray(lo, dt), jnp.asarray(h, dt)
    A, B, cnt = _local_assemble_jit(points, values, weights, index, grid_lo, cell_size,
                                    jnp.asarray(overlap, dt), n_cells, int(degree), basis,
                                    min(_check_chunk(chunk), n))
    scale = jnp.full((n_cells,), overlap, dt)
    limit = cond_limit(dt)
    borrowed = np.zeros(n_cells, bool)

    def borrow(A, B, scale, need, k):
        nb = 1 << int(math.ceil(math.log2(need.size)))  # bucket: fewer compiles
        sel = np.concatenate([need, np.full(nb - need.size, need[0])])
        centres = jnp.asarray(lo + (active[sel] + 0.5) * h, dt)
        Ab, Bb, sb = _borrow_jit(centres, points, values, weights, cell_size, int(k),
                                 int(degree), basis)
        borrowed[need] = True
        return (A.at[need].set(Ab[: need.size]), B.at[need].set(Bb[: need.size]),
                scale.at[need].set(sb[: need.size]))

    def solve(A, B):
        out = [_batched_solve_jit(A[:, :mg, :mg], B[:, :mg, cols], jnp.asarray(ridge, dt),
                                  jnp.asarray(limit, dt)) for mg, cols in groups]
        cond = functools.reduce(jnp.maximum, [c for _, c, _ in out])
        return [c for c, _, _ in out], cond, functools.reduce(jnp.maximum,
                                                              [r for _, _, r in out])

    need, k = np.flatnonzero(np.asarray(cnt) < min_samples), min_samples
    if need.size:
        A, B, scale = borrow(A, B, scale, need, k)
    coeffs, cond, ridge_used = solve(A, B)
    first = (A, B, scale, borrowed.copy())
    for _ in range(BORROW_ROUNDS):
        need = np.flatnonzero(np.asarray(cond) > limit)
        if not need.size or k >= n:
            break
        k = min(2 * k, n)
        A, B, scale = borrow(A, B, scale, need, k)
        coeffs, cond, ridge_used = solve(A, B)
    bad = np.flatnonzero(np.asarray(cond) > limit)
    if bad.size and k > min_samples:  # borrowing did not help them: their own samples
        A, B = A.at[bad].set(first[0][bad]), B.at[bad].set(first[1][bad])
        scale = scale.at[bad].set(first[2][bad])
        borrowed[bad] = first[3][bad]
        coeffs, cond, ridge_used = solve(A, B)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IllConditionedFitWarning)
        bg = fit_polynomial(points, values.reshape((n,) + value_shape), min(2, degree),
                            basis=basis, ridge=ridge, weights=weights)
    field = LocalPoly(coeffs[0], scale, index, grid_lo, cell_size, bg, cond,
                      jnp.asarray(borrowed), value_shape, int(degree), basis,
                      coeffs_hi=coeffs[1] if len(coeffs) > 1 else None,
                      degrees=None if degrees is None else tuple(int(d) for d in degrees))
    n_bad = int(jnp.sum(cond > limit))
    if n_bad:
        warnings.warn(IllConditionedFitWarning(
            f"{fn}: {n_bad} of {n_cells} cells had equilibrated Gram condition numbers above"
            f" {limit:.0e} (max {float(jnp.max(cond)):.3g}) after borrowing up to {k}"
            " nearest samples, and were regularised",
            cond=float(jnp.max(cond)), ridge=float(jnp.max(ridge_used))), stacklevel=2)
    return field.with_storage(storage_dtype)
