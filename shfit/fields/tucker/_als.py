"""The pieces both Tucker fits share: the proximal solves (one shared Gram factor, or one
per node row), Jacobi-preconditioned conjugate gradients for the core, the QR that keeps
every factor orthonormal, and the finishing of a fit into a `TuckerField`.

Every solve carries a *proximal ridge* ``mu ||X - X_old||^2`` with ``mu = PROX_RIDGE *
trace(A) / dim`` (relative to the system's mean diagonal): a node row with no weight
keeps its value instead of becoming singular or NaN, and since each step then minimises
``J + mu ||ΔX||^2`` it never increases ``J``. After each factor update the factor is
re-orthonormalised (QR, ``R`` absorbed into the core: the model is unchanged).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from shfit.fields.base import compute_dtype
from shfit.fields.poly import GramFactor, factor_batched, solve_batched
from shfit.fields.tucker._field import TuckerField, _mode

#: Proximal ridge of every ALS solve, relative to the system's mean diagonal: a bias of
#: about 1e-6 of the equilibrated diagonal (like `shfit.fields.poly.LOCAL_RIDGE`), negligible
#: against float32 fit error, and it keeps rows with zero weight at their value.
PROX_RIDGE = 1e-6
#: Conjugate-gradient steps of each sweep's core update (warm-started from the last
#: sweep's core, so the steps accumulate over the sweeps).
CORE_CG_ITERATIONS = 16
#: Normal systems above this size skip the eigenvalue condition estimate (O(m^3)).
_COND_MAX = 256


def _qr_absorb(U, core, axis):
    """``U = Q R``: returns ``Q`` and ``core ×_axis R`` (the model is unchanged)."""
    Q, R = jnp.linalg.qr(U)
    return Q, _mode(core, R, axis)


def _pow2_scale(x):
    m = float(np.max(np.abs(np.asarray(x, np.float64)))) if x.size else 0.0
    if not m > 0 or not math.isfinite(m):
        return 1.0
    return 2.0 ** math.ceil(math.log2(m))

def _prox_solve(A, B, X_old, ridge):
    """``(A + mu I) X = B + mu X_old`` by one `GramFactor` (``mu = ridge * trace(A)/m``,
    floored at the dtype's tiny): returns ``X`` and ``cond`` of ``A + mu I``."""
    m = A.shape[-1]
    dt = A.dtype
    mu = ridge * jnp.trace(A) / m + jnp.finfo(dt).tiny
    Ar = A + mu * jnp.eye(m, dtype=dt)
    gram = GramFactor.factor(Ar, estimate_cond=m <= _COND_MAX)
    return gram.solve(B + mu * X_old), gram.cond


def _prox_solve_rows(A, B, X_old, ridge):
    """Batched rows: ``A (g, r, r)``, ``B (g, r)``, one factor per row; ``mu`` is
    relative to the mean diagonal over all rows (a row of zero weight keeps its value)."""
    g, r, _ = A.shape
    dt = A.dtype
    mu = ridge * jnp.trace(A, axis1=1, axis2=2).mean() / r + jnp.finfo(dt).tiny
    Ar = A + mu * jnp.eye(r, dtype=dt)[None]
    fac = factor_batched(Ar)
    X = solve_batched(fac, (B + mu * X_old)[..., None])[..., 0]
    return X, jnp.max(fac.cond)


def _pcg(apply, diag, B, X0, iters):
    """Jacobi-preconditioned conjugate gradients on ``A X = B`` for every column of
    ``B`` ``(m, R)`` at once (``A`` SPD, given as ``apply``), from ``X0``, ``iters``
    steps. Each iterate lowers the quadratic ``X^T A X / 2 - B^T X`` (CG minimises it
    over a growing Krylov space), so a warm start never gets worse."""
    dt = B.dtype
    tiny = jnp.finfo(dt).tiny
    R = B - apply(X0)
    Zr = R / diag[:, None]
    P = Zr
    rz = jnp.sum(R * Zr, 0)

    def body(_, st):
        X, R, P, rz = st
        AP = apply(P)
        pap = jnp.sum(P * AP, 0)
        alpha = jnp.where(pap > tiny, rz / jnp.where(pap > tiny, pap, 1.0), 0.0)
        X = X + alpha * P
        R = R - alpha * AP
        Zr = R / diag[:, None]
        rz_new = jnp.sum(R * Zr, 0)
        beta = jnp.where(rz > tiny, rz_new / jnp.where(rz > tiny, rz, 1.0), 0.0)
        return X, R, Zr + beta * P, rz_new

    X, *_ = jax.lax.fori_loop(0, iters, body, (X0, R, P, rz))
    return X


def _finish(core, Us, cw_sqrt, lo, hi, bands, storage, cond, objective):
    """Undo the channel transform, re-orthonormalise every factor, scale the core to
    ``|core| <= 1`` by a power of two and cast to the storage dtype."""
    Us = list(Us)
    Us[3] = Us[3] / cw_sqrt[:, None]
    for a in range(4):
        Us[a], core = _qr_absorb(Us[a], core, a)
    s = _pow2_scale(core)
    dt = core.dtype
    core = core / s
    st = storage if storage is not None else dt
    return TuckerField(core.astype(st), *(U.astype(st) for U in Us),
                       jnp.asarray(s, compute_dtype(dt)), lo, hi, bands,
                       cond=cond, objective=objective)
