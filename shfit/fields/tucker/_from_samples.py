"""Fitting a Tucker field straight to scattered samples (`tucker_from_samples`).

The model of `shfit.fields.tucker` over a grid of ``grid_resolution`` nodes, fitted to
scattered ``(points, values)`` with no dense grid: each point's value is the trilinear
model, so with the other factors fixed it is linear in each factor; ``U_x`` as a whole
(``g_x r_x`` unknowns, each point touching two node rows) solves one normal system,
``U_sh`` one ``(r_sh, r_sh)`` system shared by all SH channels, the core one
``(r_x r_y r_z)^2`` system shared by its ``r_sh`` slices (matrix-free, by conjugate
gradients). Nodes far from every sample are pinned by a second-difference smoothness
penalty along each axis (``smoothness``, relative to the system's mean diagonal) and the
proximal ridge (`shfit.fields.tucker._als`). Init: the first ``r`` DCT-II vectors of each
axis, ``U_sh`` from the weighted PCA of the values. The sweep with the lowest weighted
misfit is returned.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from shfit._internal.checks import check_int_range
from shfit.fields.tucker._als import (
    CORE_CG_ITERATIONS,
    PROX_RIDGE,
    _finish,
    _pcg,
    _prox_solve,
    _qr_absorb,
)
from shfit.fields.tucker._checks import (
    _check_box,
    _check_channel_weights,
    _check_storage,
    _check_weights,
    check_rank,
    grid_shape,
)
from shfit.fields.tucker._field import TuckerField, _axis_weights, _interp_rows

#: ALS sweeps of the fit from scattered samples (`tucker_from_samples`).
DEFAULT_SAMPLE_ITERATIONS = 12
#: Second-difference penalty of the sample fit, relative to the mean diagonal of each
#: spatial factor's normal system (a node row with no sample near it follows its
#: neighbours).
DEFAULT_SMOOTHNESS = 1e-2


def _dct_basis(g, r, dt):
    """First ``r`` orthonormal DCT-II vectors over ``g`` nodes, ``(g, r)``."""
    i = np.arange(g) + 0.5
    k = np.arange(r)
    B = np.cos(np.pi * np.outer(i, k) / g)
    B /= np.linalg.norm(B, axis=0, keepdims=True)
    return jnp.asarray(B, dt)


def _second_difference(g, dt):
    """``D^T D`` ``(g, g)`` of the second-difference operator (zero for g < 3)."""
    if g < 3:
        return jnp.zeros((g, g), dt)
    D = np.zeros((g - 2, g))
    for i in range(g - 2):
        D[i, i:i + 3] = (1.0, -2.0, 1.0)
    return jnp.asarray(D.T @ D, dt)


def _sample_rows(points, lo, hi, shape):
    return [_axis_weights(points[:, a], lo[a], hi[a], shape[a]) for a in range(3)]


def _interp_all(Us, idx):
    return [_interp_rows(Us[a], *idx[a]) for a in range(3)]


def _samples_misfit(Y, w, core, Us, Ush, idx):
    rows = _interp_all(Us, idx)
    pred = jnp.einsum("abde,na,nb,nd,ce->nc", core, *rows, Ush)
    R = Y - pred
    return jnp.sum(w[:, None] * R * R)


@functools.partial(jax.jit, static_argnames=("iterations",))
def _als_samples_jit(Y, w, idx, core, Ux, Uy, Uz, Ush, ridge, smooth, DtD, iterations):
    dt = Y.dtype

    def sweep(state, _):
        core, Ux, Uy, Uz, Ush, best, J_best = state
        Us = [Ux, Uy, Uz]
        Z = Y @ Ush  # (n, rsh): values projected on U_sh's columns (orthonormal)
        for a in range(3):
            rows = _interp_all(Us, idx)
            others = [rows[b] for b in range(3) if b != a]
            # N_p[r_a, e]: the core with the two other axes' interpolated rows applied
            sub = "abde"
            ax = sub[a]
            rest = [sub[b] for b in range(3) if b != a]
            N = jnp.einsum(f"abde,n{rest[0]},n{rest[1]}->n{ax}e", core, *others)
            L = jnp.einsum("n,nae,nbe->nab", w, N, N)  # (n, r, r)
            i0, i1, f = idx[a]
            I = jnp.stack([i0, i1], 1)  # (n, 2)
            c = jnp.stack([1 - f, f], 1)  # (n, 2)
            g, r = Us[a].shape
            A = jnp.zeros((g, g, r, r), dt).at[I[:, :, None], I[:, None, :]].add(
                c[:, :, None, None, None] * c[:, None, :, None, None] * L[:, None, None])
            A = A.transpose(0, 2, 1, 3).reshape(g * r, g * r)
            b = jnp.einsum("n,nae,ne->na", w, N, Z)  # (n, r)
            B = jnp.zeros((g, r), dt).at[I].add(c[:, :, None] * b[:, None, :]).reshape(-1, 1)
            lam = smooth * jnp.trace(A) / (g * r)
            A = A + lam * jnp.kron(DtD[a], jnp.eye(r, dtype=dt))
            U_new, _ = _prox_solve(A, B, Us[a].reshape(-1, 1), ridge)
            Us[a], core = _qr_absorb(U_new.reshape(g, r), core, a)
        rows = _interp_all(Us, idx)
        # U_sh: one (rsh, rsh) matrix shared by all K channels
        Nt = jnp.einsum("abde,na,nb,nd->ne", core, *rows)
        A = jnp.einsum("n,ne,nf->ef", w, Nt, Nt)
        B = jnp.einsum("n,ne,nc->ec", w, Nt, Y)
        Ush_T, _ = _prox_solve(A, B, Ush.T, ridge)
        Ush, core = _qr_absorb(Ush_T.T, core, 3)
        # core: one (rx ry rz)^2 matrix shared by its rsh slices
        core = _core_update_samples(w, Y @ Ush, rows, core, ridge, CORE_CG_ITERATIONS)
        J = _samples_misfit(Y, w, core, Us, Ush, idx)
        better = J < J_best
        new = (core, *Us, Ush)
        best = jax.tree.map(lambda x, y: jnp.where(better, x, y), new, best)
        J_best = jnp.where(better, J, J_best)
        return (core, *Us, Ush, best, J_best), J

    J0 = _samples_misfit(Y, w, core, [Ux, Uy, Uz], Ush, idx)
    st0 = (core, Ux, Uy, Uz, Ush)
    final, Js = jax.lax.scan(sweep, (*st0, st0, J0), None, length=iterations)
    best = final[5]
    return (*best, jnp.concatenate([J0[None], Js]))


def _core_update_samples(w, Z, rows, core, ridge, iters):
    """The core's proximal weighted least squares over the samples by `_pcg`: the
    operator ``X -> Φ^T W Φ X`` with ``Φ`` the rows ``u_x ⊗ u_y ⊗ u_z`` per sample
    (never formed), shared by the core's ``r_sh`` slices."""
    shape = core.shape
    R = shape[3]

    def apply_raw(X):
        pred = jnp.einsum("abde,na,nb,nd->ne", X.reshape(shape), *rows)
        return jnp.einsum("n,ne,na,nb,nd->abde", w, pred, *rows).reshape(-1, R)

    diag = jnp.einsum("n,na,nb,nd->abd", w, *(r * r for r in rows)).reshape(-1)
    mu = ridge * jnp.mean(diag) + jnp.finfo(w.dtype).tiny
    B = jnp.einsum("n,ne,na,nb,nd->abde", w, Z, *rows).reshape(-1, R) + mu * core.reshape(-1, R)
    X = _pcg(lambda X: apply_raw(X) + mu * X, diag + mu, B, core.reshape(-1, R), iters)
    return X.reshape(shape)


@functools.partial(jax.jit, static_argnames=("iters",))
def _init_core_samples(Y, w, idx, Us, Ush, ridge, iters):
    rows = _interp_all(Us, idx)
    core = jnp.zeros(tuple(U.shape[1] for U in Us) + (Ush.shape[1],), Y.dtype)
    return _core_update_samples(w, Y @ Ush, rows, core, ridge, iters)


def tucker_from_samples(points: Float[ArrayLike, "n 3"], values: Float[ArrayLike, "n K"],
                        rank: Sequence[int], grid_resolution, box, *,
                        weights: Float[ArrayLike, " n"] | None = None,
                        channel_weights: Float[ArrayLike, " K"] | None = None,
                        iterations: int = DEFAULT_SAMPLE_ITERATIONS,
                        smoothness: float = DEFAULT_SMOOTHNESS,
                        storage_dtype: str = "float32",
                        ridge: float = PROX_RIDGE) -> TuckerField:
    """A `TuckerField` fitted straight to scattered SH samples (no dense grid): weighted
    ALS over the sample points with trilinear weights (module docstring).

    Args:
        points: ``(n, 3)`` sample positions (those outside ``box`` are ignored: the
            field is zero there). values: ``(n, K)`` SH transfer vectors.
        rank: ``(r_x, r_y, r_z, r_sh)``; grid_resolution: nodes on the box's longest
            axis (int, others in proportion) or ``(g_x, g_y, g_z)`` (`grid_shape`).
        box: ``(bbox_min, bbox_max)``.
        weights: ``(n,)`` point weights ``>= 0`` (default 1); channel_weights: ``(K,)``
            ``> 0`` (default 1).
        iterations: ALS sweeps; smoothness: second-difference penalty, relative
            (`DEFAULT_SMOOTHNESS`); storage_dtype, ridge: as `tucker_from_grid`.

    Returns:
        The sweep with the lowest weighted misfit; ``objective`` holds the misfit after
        init and after each sweep.
    """
    p, Y, w, cw, lo, hi, shape, rank, st = _check_samples(
        points, values, rank, grid_resolution, box, weights, channel_weights, iterations,
        smoothness, ridge, storage_dtype)
    dt = p.dtype
    K = Y.shape[1]
    cws = jnp.sqrt(cw)
    Yt = Y * cws
    idx = _sample_rows(p, lo, hi, shape)
    ridge_a = jnp.asarray(float(ridge), dt)
    core, Us, Ush = _init_samples(Yt, w, idx, shape, rank, ridge_a)
    DtD = tuple(_second_difference(g, dt) for g in shape)
    if iterations:
        core, Ux, Uy, Uz, Ush, objective = _als_samples_jit(
            Yt, w, idx, core, *Us, Ush, ridge_a, jnp.asarray(float(smoothness), dt), DtD,
            iterations=int(iterations))
        Us = [Ux, Uy, Uz]
    else:
        objective = _samples_misfit(Yt, w, core, Us, Ush, idx)[None]
    bands = int(round(math.sqrt(K)))
    return _finish(core, Us + [Ush], cws, lo, hi, bands, st, jnp.full((), jnp.nan, dt),
                   objective)


def _check_samples(points, values, rank, grid_resolution, box, weights, channel_weights,
                   iterations, smoothness, ridge, storage_dtype):
    """`tucker_from_samples`' arguments, checked in order: ``(points, values, weights,
    channel_weights, lo, hi, grid shape, rank, storage dtype)``, the weights normalised
    to mean 1 (`_check_weights`), then zero outside the box."""
    p = jnp.asarray(points)
    if not jnp.issubdtype(p.dtype, jnp.floating):
        p = p.astype(jnp.float32)
    dt = p.dtype
    who = "tucker_from_samples"
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"{who}: points must be (n, 3) with n >= 1; got {p.shape}")
    Y = jnp.asarray(values, dt)
    if Y.ndim != 2 or Y.shape[0] != p.shape[0]:
        raise ValueError(f"{who}: values must be (n, K) with n = {p.shape[0]}; got {Y.shape}")
    K = Y.shape[1]
    if int(round(math.sqrt(K))) ** 2 != K:
        raise ValueError(f"{who}: values' last axis must be L*L SH coefficients; got {K}")
    for name, a in (("points", p), ("values", Y)):
        bad = int(jnp.sum(~jnp.isfinite(a)))
        if bad:
            raise ValueError(f"{who}: {name} holds {bad} NaN/Inf values")
    st = _check_storage(storage_dtype, dt)
    lo, hi = _check_box(box, dt, who)
    shape = grid_shape(np.asarray(lo), np.asarray(hi), grid_resolution)
    rank = check_rank(rank, shape + (K,))
    w = _check_weights(weights, (p.shape[0],), dt, who)
    inside = jnp.all((p >= lo) & (p <= hi), axis=-1)
    w = jnp.where(inside, w, 0.0)
    if not float(jnp.max(w)) > 0:
        raise ValueError(f"{who}: no sample with positive weight lies inside the box")
    cw = _check_channel_weights(channel_weights, K, dt, who)
    for name, v in (("smoothness", smoothness), ("ridge", ridge)):
        if not (math.isfinite(float(v)) and float(v) >= 0):
            raise ValueError(f"{who}: {name}={v}: expected a finite value >= 0")
    check_int_range(iterations, "iterations", who, 0)
    return p, Y, w, cw, lo, hi, shape, rank, st


def _init_samples(Yt, w, idx, shape, rank, ridge):
    """The start of the ALS: the first DCT-II vectors of each axis, ``U_sh`` the leading
    right singular vectors of the weighted values (orthonormal), and the core by
    conjugate gradients from zero."""
    dt = Yt.dtype
    Us = [_dct_basis(shape[a], rank[a], dt) for a in range(3)]
    _, _, Vt = jnp.linalg.svd(Yt * jnp.sqrt(w)[:, None], full_matrices=False)
    Ush = Vt[:rank[3]].T  # (K, rsh), orthonormal
    core = _init_core_samples(Yt, w, idx, Us, Ush, ridge, iters=4 * CORE_CG_ITERATIONS)
    return core, Us, Ush
