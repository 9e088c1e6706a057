"""Fitting a Tucker field to a dense grid (`tucker_from_grid`).

HOSVD (sequentially truncated: the leading left singular vectors of each unfolding,
mode by mode, then the core by projection) and then weighted alternating least squares
on the objective

    J = Σ_{ijk} w_{ijk} Σ_c cw_c (G[i,j,k,c] - Ĝ[i,j,k,c])^2

with node weights ``w >= 0`` (e.g. `shfit.fields.weights.point_weights` at the nodes)
and channel weights ``cw > 0`` (`shfit.fields.weights.channel_weights`). The channel
weights are a change of variables (``G' = G sqrt(cw)``, ``U_sh' = diag(sqrt(cw))
U_sh``), so each sweep works with uniform channel weights. A sweep updates, each with
the others fixed:

- each spatial factor: node row ``i`` of ``U_x`` solves an ``(r_x, r_x)`` normal system
  summed over all SH channels (its weights are row ``i``'s), all rows as one batch
  (`shfit.fields.poly.factor_batched` / `shfit.fields.poly.solve_batched`: one factor
  per row);
- ``U_sh``: ONE ``(r_sh, r_sh)`` normal matrix ``Ñ^T W Ñ`` shared by all ``K`` SH
  channels (``K`` right-hand sides, `shfit.fields.poly.GramFactor`);
- the core: with ``U_sh`` orthonormal the core's ``r_sh`` slices share one normal
  operator ``X -> Σ w (u_x ⊗ u_y ⊗ u_z)(u_x ⊗ u_y ⊗ u_z)^T X`` (``(r_x r_y r_z)^2``,
  4096^2 at rank 16: too big to factor every sweep), applied matrix-free as two
  multilinear products and solved for all ``r_sh`` right-hand sides at once by
  Jacobi-preconditioned conjugate gradients (`CORE_CG_ITERATIONS` per sweep, warm
  started from the last core: CG lowers the quadratic at every step).

Every solve is proximal and every factor re-orthonormalised (`shfit.fields.tucker._als`),
so no step increases ``J``. A sweep whose ``J`` still rose (round-off, or the automatic
ridge of `shfit.fields.poly.GramFactor` on an ill-conditioned system) is rejected:
``objective`` is non-increasing by construction, and each step is checked.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from shfit._internal.checks import check_int_range
from shfit.fields.tucker._als import (
    CORE_CG_ITERATIONS,
    PROX_RIDGE,
    _finish,
    _pcg,
    _prox_solve,
    _prox_solve_rows,
    _qr_absorb,
)
from shfit.fields.tucker._checks import (
    _check_box,
    _check_channel_weights,
    _check_grid,
    _check_storage,
    _check_weights,
    check_rank,
)
from shfit.fields.tucker._field import TuckerField, _mode, _multi

#: Weighted ALS sweeps after HOSVD (`tucker_from_grid`).
DEFAULT_ITERATIONS = 6
#: A rejected sweep is one whose objective rose by more than this fraction (float
#: round-off of J's sum; a rise below it is kept as equal).
_RISE_TOL = {"float32": 1e-6, "float64": 1e-13}


@functools.partial(jax.jit, static_argnames=("rank",))
def _hosvd(G, rank):
    """Sequentially truncated HOSVD (Vannieuwenhoven, Vandebril & Meerbergen 2012): mode
    by mode, the SH mode first (it compresses most), the leading eigenvectors of the
    unfolding's Gram ``X X^T`` of the tensor already projected on the earlier modes;
    the last projection is the core. Exact on a tensor of multilinear rank <= ``rank``;
    costs ``O(g_x g_y g_z K r_sh)`` for the first mode and less for the rest."""
    Us = [None] * 4
    T = G
    for a in (3, 0, 1, 2):
        X = jnp.moveaxis(T, a, 0).reshape(T.shape[a], -1)
        _, V = jnp.linalg.eigh(X @ X.T)
        U = V[:, ::-1][:, :rank[a]]
        Us[a] = U
        T = _mode(T, U.T, a)
    return T, Us

def _objective(G, w, core, Us):
    R = G - _multi(core, Us)
    return jnp.sum(w[..., None] * R * R)


def _core_update(w, Z, Us, core, ridge):
    """The core's proximal weighted least squares (module docstring) by `_pcg`."""
    shape = core.shape
    R = shape[3]
    Ut = [U.T for U in Us]

    def apply_raw(X):
        Y = _multi(X.reshape(shape), Us)
        return _multi(w[..., None] * Y, Ut).reshape(-1, R)

    diag = _multi(w, [U.T * U.T for U in Us]).reshape(-1)
    mu = ridge * jnp.mean(diag) + jnp.finfo(w.dtype).tiny
    B = _multi(w[..., None] * Z, Ut).reshape(-1, R) + mu * core.reshape(-1, R)
    X = _pcg(lambda X: apply_raw(X) + mu * X, diag + mu, B, core.reshape(-1, R),
             CORE_CG_ITERATIONS)
    return X.reshape(shape)


@functools.partial(jax.jit, static_argnames=("iterations",))
def _als_grid_jit(G, w, core, Ux, Uy, Uz, Ush, ridge, iterations):
    """Weighted ALS sweeps (module docstring) on the channel-transformed grid ``G``
    (uniform channel weights). Returns the factors, the objective history and the
    last accepted sweep's largest condition number."""
    dt = G.dtype
    rise = _RISE_TOL.get(jnp.dtype(dt).name, 1e-6)

    def sweep(state, _):
        core, Ux, Uy, Uz, Ush, J_old, cond_old = state
        Us = [Ux, Uy, Uz]
        conds = []
        Z = _mode(G, Ush.T, 3)  # (gx, gy, gz, rsh): G projected on U_sh's columns
        for a in range(3):
            # N: the model with every factor but axis a applied, axis a left on the core
            others = [None if b == a else Us[b] for b in range(3)]
            N = _multi(core, others)  # (.. r_a at axis a .., rsh)
            Na = jnp.moveaxis(N, a, 0)  # (r_a, g.., g.., rsh)
            Za = jnp.moveaxis(Z, a, 0)  # (g_a, g.., g.., rsh)
            wa = jnp.moveaxis(w, a, 0)  # (g_a, g.., g..)
            A = jnp.einsum("ijk,ajke,bjke->iab", wa, Na, Na)
            B = jnp.einsum("ijk,ijke,ajke->ia", wa, Za, Na)
            U_new, c = _prox_solve_rows(A, B, Us[a], ridge)
            conds.append(c)
            Us[a], core = _qr_absorb(U_new, core, a)
        # U_sh: one (rsh, rsh) normal matrix shared by all K channels
        Nt = _multi(core, Us)  # (gx, gy, gz, rsh)
        A = jnp.einsum("ijk,ijke,ijkf->ef", w, Nt, Nt)
        B = jnp.einsum("ijk,ijke,ijkc->ec", w, Nt, G)
        Ush_T, c = _prox_solve(A, B, Ush.T, ridge)
        conds.append(c)
        Ush, core = _qr_absorb(Ush_T.T, core, 3)
        # core: one normal operator shared by its rsh slices (U_sh orthonormal),
        # ``X -> (w ⊙ (X ×123 U)) ×123 U^T``, by warm-started PCG
        Z = _mode(G, Ush.T, 3)
        core = _core_update(w, Z, Us, core, ridge)
        J = _objective(G, w, core, Us + [Ush])
        accept = J <= J_old * (1 + rise)
        cond = jnp.nanmax(jnp.stack(conds))
        new = (core, *Us, Ush, J, cond)
        old = state
        out = jax.tree.map(lambda n, o: jnp.where(accept, n, o), new, old)
        return out, out[5]

    J0 = _objective(G, w, core, [Ux, Uy, Uz, Ush])
    init = (core, Ux, Uy, Uz, Ush, J0, jnp.full((), jnp.nan, dt))
    final, Js = jax.lax.scan(sweep, init, None, length=iterations)
    core, Ux, Uy, Uz, Ush, _, cond = final
    return core, Ux, Uy, Uz, Ush, jnp.concatenate([J0[None], Js]), cond


def tucker_from_grid(grid: Float[ArrayLike, "gx gy gz K"], box, rank: Sequence[int], *,
                     weights: Float[ArrayLike, "gx gy gz"] | None = None,
                     channel_weights: Float[ArrayLike, " K"] | None = None,
                     iterations: int = DEFAULT_ITERATIONS,
                     storage_dtype: str = "float32",
                     ridge: float = PROX_RIDGE) -> TuckerField:
    """Tucker factorisation of a dense SH grid: HOSVD, then ``iterations`` sweeps of
    weighted ALS (module docstring).

    Args:
        grid: ``(g_x, g_y, g_z, K)`` cell-centred SH grid (e.g.
            `shfit.fields.dense.dense_grid_sweep`); its dtype is the fit's.
        box: ``(bbox_min, bbox_max)`` of the grid.
        rank: ``(r_x, r_y, r_z, r_sh)``, each in ``1..`` the grid's size on that axis.
        weights: ``(g_x, g_y, g_z)`` node weights ``>= 0``, not all zero (default 1);
            normalised to mean 1.
        channel_weights: ``(K,)`` weights ``> 0`` per SH coefficient (default 1).
        iterations: ALS sweeps (0: HOSVD only). With no weights and uniform channel
            weights a sweep is the unweighted refinement (HOOI-like).
        storage_dtype: ``"float32"`` or ``"float16"`` (evaluated in float32). A float64
            grid with ``"float32"`` keeps float64.
        ridge: proximal ridge of every solve, relative (`PROX_RIDGE`).

    Returns:
        A `TuckerField` with ``objective`` (the weighted objective after HOSVD and after
        each sweep, non-increasing) and ``cond``.
    """
    G = _check_grid(grid)
    dt = G.dtype
    st = _check_storage(storage_dtype, dt)
    rank = check_rank(rank, G.shape)
    check_int_range(iterations, "iterations", "tucker_from_grid", 0)
    ridge = float(ridge)
    if not (math.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"tucker_from_grid: ridge={ridge}: expected a finite value >= 0")
    lo, hi = _check_box(box, dt, "tucker_from_grid")
    w = _check_weights(weights, G.shape[:3], dt, "tucker_from_grid")
    cw = _check_channel_weights(channel_weights, G.shape[3], dt, "tucker_from_grid")
    cws = jnp.sqrt(cw)
    Gt = G * cws
    core, Us = _hosvd(Gt, tuple(rank))
    if iterations:
        core, Ux, Uy, Uz, Ush, objective, cond = _als_grid_jit(
            Gt, w, core, *Us, jnp.asarray(ridge, dt), iterations=int(iterations))
        Us = [Ux, Uy, Uz, Ush]
    else:
        objective = _objective(Gt, w, core, Us)[None]
        cond = jnp.full((), jnp.nan, dt)
    bands = int(round(math.sqrt(G.shape[3])))
    return _finish(core, Us, cws, lo, hi, bands, st, cond, objective)
