"""The Gram solver of every polynomial fit: normal equations with one shared LU.

With a design row ``p(x_i)`` per sample, the Gram matrix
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
``numpy.linalg.lstsq``'s minimum-norm solution (tests/fields/test_poly.py).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.scipy.linalg import lu_factor, lu_solve
from jaxtyping import Array, ArrayLike, Float, Int

__all__ = [
    "GramFactor",
    "factor_batched",
    "solve_batched",
    "gram_solve",
    "IllConditionedFitWarning",
    "COND_LIMIT_F32",
    "COND_LIMIT_F64",
    "LOCAL_RIDGE",
    "cond_limit",
]

#: Condition limit of the equilibrated Gram in float32: normal equations lose
#: ``log10 cond`` digits of float32's ~7 (eps 1.2e-7), so at 1e5 the coefficients keep
#: about 2 digits and the fitted values (less sensitive) about 3-4.
COND_LIMIT_F32 = 1e5
#: float64 (eps 2.2e-16): at 1e10 the coefficients keep about 6 digits.
COND_LIMIT_F64 = 1e10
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
