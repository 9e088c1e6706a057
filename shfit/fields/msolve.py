"""Converged multiple scattering: ``(I − K) x = b`` for a bounce operator ``K`` given as
a function (docs/design.md, physics: ``[render] bounces = "all"``).

The sum of every bounce ``Σ_{m>=1} K^m t`` is the solution of one linear system with
``b = K t`` (the first bounce). ``K`` is applied matrix-free, one sweep per
application (`shfit.fields.multiscatter.bounce`), and a sweep costs seconds, so the
solvers here count sweeps and stop at the first one that certifies the tolerance:

- ``"gmres"``: restarted GMRES (Saad and Schultz 1986) with the Arnoldi residual
  estimate checked after every sweep (Givens rotations on the Hessenberg matrix, in
  float64 on the host: it is at most ``restart + 1`` square), classical Gram-Schmidt
  applied twice (float32 vectors stay orthogonal to round-off). It is ours, not
  lineax's: `lineax.GMRES` runs every one of its ``restart`` Arnoldi steps before it
  looks at the residual, and then asks the update to be small as well, which here
  costs whole cycles of sweeps past the tolerance. At the end (and at each restart)
  the residual is recomputed from ``b − (I − K) x`` (one sweep, counted), so the
  reported residual is the true one.
- ``"bicgstab"``: `lineax.BiCGStab` (two sweeps per iteration, and one for the
  initial residual), a scalar absolute tolerance ``tol ||b||`` in the 2-norm; its
  residual is then recomputed (one sweep, counted).
- ``"neumann"``: source iteration ``x_{m+1} = x_m + K^m b``; the residual of ``x_m``
  is the next term ``K^m b``, so it is exact and free. It converges like ``ρ^m`` for
  the operator's spectral radius ``ρ`` (about the albedo times the chance to scatter
  again): hundreds of sweeps at albedo 0.99.
- ``"extrapolated"``: Neumann with a one-parameter extrapolation of its tail. With
  ``u = K^m b`` and ``v = K u`` (the next sweep), ``x_m + c u`` has the residual
  ``(1 − c) u + c v``; the ``c`` that minimises it is ``<u, u − v> / ||u − v||²``, which
  is ``1 / (1 − ρ)`` when ``u`` lies along the dominant eigenvector (the spectral
  radius read from successive bounces). Its residual is exact too.

Every solver works on the channels scaled to unit norm (``K`` acts on each channel
alike, so the scaling commutes with it): the relative residual is then the RMS over
channels of each channel's own relative residual, so the small SH bands converge as
the large ones do. A solve that reaches ``max_iter`` sweeps without the tolerance
returns the iterate of smallest residual, and says so (`SolveInfo.converged`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["SOLVERS", "SolveInfo", "solve_converged"]

#: The solvers `solve_converged` knows (``[render] ms_solver``).
SOLVERS = ("gmres", "bicgstab", "neumann", "extrapolated")


@dataclasses.dataclass(frozen=True)
class SolveInfo:
    """How a converged solve went: ``sweeps`` applications of ``K`` (the first bounce
    ``b`` not included), the relative ``residual`` reached (channel-normalised, module
    docstring), ``converged`` (``residual <= tol``), the residual after each sweep
    (``history``, where the solver knows it) and the wall ``seconds``."""

    solver: str
    tol: float
    sweeps: int
    residual: float
    converged: bool
    seconds: float
    history: tuple[float, ...] = ()

    def as_dict(self) -> dict:
        return dict(solver=self.solver, tol=self.tol, sweeps=self.sweeps,
                    iterations=self.sweeps, residual=self.residual,
                    converged=self.converged, seconds=self.seconds,
                    history=list(self.history))


@jax.jit
def _norm(a):
    return jnp.sqrt(jnp.sum(jnp.square(a.astype(jnp.float32))))


@jax.jit
def _dots(basis, w):
    """``(<v_i, w>)_i`` for the stacked basis ``(j, n)`` and ``w (n,)``."""
    return basis @ w


@jax.jit
def _axpy_all(basis, h, w):
    return w - h @ basis


def _start(apply, b, x0):
    """``(x, r, sweeps)``: the start ``x0`` (zero when None) and its residual
    ``b − (I − K) x0`` (one sweep, unless ``x0`` is None)."""
    if x0 is None:
        return jnp.zeros_like(b), b, 0
    return x0, b - (x0 - apply(x0)), 1


def _gmres(apply, b, x0, tol, max_iter, restart, history):
    """Restarted GMRES on ``(I − K) x = b`` (module docstring); ``b`` flat, unit norm
    per channel already. Returns ``(x, sweeps, residual)``."""
    bnorm = float(_norm(b))
    x, r, sweeps = _start(apply, b, x0)
    rnorm = float(_norm(r))
    if sweeps:
        history.append(rnorm / bnorm)
    best = (x, rnorm / bnorm)
    while True:
        if rnorm / bnorm <= tol or sweeps >= max_iter:
            return best[0], sweeps, best[1]
        V = [r / rnorm]
        H = np.zeros((restart + 1, restart))
        cs, sn = np.zeros(restart), np.zeros(restart)
        g = np.zeros(restart + 1)
        g[0] = rnorm
        k = 0
        while k < restart and sweeps < max_iter - 1:
            w = V[k] - apply(V[k])  # (I − K) v
            sweeps += 1
            B = jnp.stack(V)
            h = np.asarray(_dots(B, w), np.float64)
            w = _axpy_all(B, jnp.asarray(h, w.dtype), w)
            h2 = np.asarray(_dots(B, w), np.float64)  # classical Gram-Schmidt, twice
            w = _axpy_all(B, jnp.asarray(h2, w.dtype), w)
            h = h + h2
            hn = float(_norm(w))
            H[: k + 1, k] = h
            H[k + 1, k] = hn
            for i in range(k):  # the earlier rotations on the new column
                a, c = H[i, k], H[i + 1, k]
                H[i, k], H[i + 1, k] = cs[i] * a + sn[i] * c, -sn[i] * a + cs[i] * c
            d = np.hypot(H[k, k], H[k + 1, k])
            cs[k], sn[k] = (1.0, 0.0) if d == 0 else (H[k, k] / d, H[k + 1, k] / d)
            H[k, k], H[k + 1, k] = d, 0.0
            g[k + 1] = -sn[k] * g[k]
            g[k] = cs[k] * g[k]
            k += 1
            history.append(abs(g[k]) / bnorm)
            if abs(g[k]) / bnorm <= tol or hn <= 1e-30 * bnorm:
                break
            V.append(w / hn)
        if k == 0:  # no sweep left for an Arnoldi step and its check
            return best[0], sweeps, best[1]
        y = np.linalg.solve(np.triu(H[:k, :k]), g[:k])
        x = x + jnp.tensordot(jnp.asarray(y, b.dtype), jnp.stack(V[:k]), axes=1)
        # the true residual: one sweep (the next cycle's start)
        r = b - (x - apply(x))
        sweeps += 1
        rnorm = float(_norm(r))
        history.append(rnorm / bnorm)
        if rnorm / bnorm < best[1]:
            best = (x, rnorm / bnorm)


def _neumann(apply, b, x0, tol, max_iter, history, extrapolate):
    """Source iteration ``x += r, r = K r`` from ``x0`` (module docstring)."""
    bnorm = float(_norm(b))
    x, u, sweeps = _start(apply, b, x0)
    best = (x, float(_norm(u)) / bnorm)
    while sweeps < max_iter:
        v = apply(u)  # K^{m+1} b: the residual of x + u
        sweeps += 1
        x_next, rel = x + u, float(_norm(v)) / bnorm
        if rel < best[1]:
            best = (x_next, rel)
        if extrapolate and sweeps >= 2:
            # x + c u with the residual (1 − c) u + c v (module docstring)
            d = u - v
            dd = float(jnp.vdot(d, d))
            c = float(jnp.vdot(u, d)) / dd if dd > 0 else 1.0
            c = min(max(c, 1.0), 1e4)
            rc = float(_norm((1 - c) * u + c * v)) / bnorm
            if rc < best[1]:
                best = (x + c * u, rc)
        history.append(best[1])
        if best[1] <= tol:
            break
        x, u = x_next, v
    return best[0], sweeps, best[1]


def _bicgstab(apply, b, x0, tol, max_iter, history):
    import lineax as lx
    import optimistix as optx

    bnorm = float(_norm(b))
    op = lx.FunctionLinearOperator(lambda v: v - apply(v),
                                   jax.ShapeDtypeStruct(b.shape, b.dtype))
    solver = lx.BiCGStab(rtol=0.0, atol=tol * bnorm, norm=optx.two_norm,
                         max_steps=max(1, (max_iter - 1) // 2))
    sol = lx.linear_solve(op, b, solver, throw=False,
                          options=None if x0 is None else dict(y0=x0))
    x = sol.value
    sweeps = 1 + 2 * int(sol.stats["num_steps"])
    r = b - (x - apply(x))
    sweeps += 1
    rel = float(_norm(r)) / bnorm
    history.append(rel)
    if not np.isfinite(rel):  # breakdown: nothing better than the start
        return (jnp.zeros_like(b) if x0 is None else x0), sweeps, float("nan")
    return x, sweeps, rel


def solve_converged(apply: Callable, b, *, x0=None, solver: str = "gmres",
                    tol: float = 1e-3, max_iter: int = 200,
                    restart: int = 20) -> tuple[jax.Array, SolveInfo]:
    """``x`` with ``(I − K) x = b`` to the relative residual ``tol`` (module docstring).

    Args:
        apply: ``K``, a linear map of arrays shaped like ``b`` (``(..., C)``: its last
            axis the channels, each treated alike by ``K``).
        b: the right-hand side (the first bounce ``K t``).
        x0: a start (e.g. a coarser grid's solution at these nodes; its residual costs
            one sweep), or None for zero.
        solver: one of `SOLVERS`.
        tol: the relative residual to reach, in ``(0, 1)``.
        max_iter: the most sweeps (applications of ``K``) to spend.
        restart: GMRES's Krylov basis size before a restart (memory: that many copies
            of ``b``).

    Returns:
        ``(x, SolveInfo)``; when ``tol`` is not reached, the iterate of smallest
        residual with ``converged`` False (the caller warns).
    """
    if solver not in SOLVERS:
        raise ValueError(f"solve_converged(solver={solver!r}): expected one of"
                         f" {', '.join(SOLVERS)}")
    if not 0.0 < float(tol) < 1.0:
        raise ValueError(f"solve_converged(tol={tol!r}): expected a number in (0, 1)")
    if int(max_iter) < 1 or int(restart) < 1:
        raise ValueError(f"solve_converged(max_iter={max_iter!r}, restart={restart!r}):"
                         " expected integers >= 1")
    b = jnp.asarray(b)
    shape, C = b.shape, b.shape[-1]
    cn = np.sqrt(np.asarray(jnp.sum(jnp.square(b.reshape(-1, C).astype(jnp.float32)),
                                    axis=0), np.float64))
    live = cn > 0
    if not np.any(live):
        return jnp.zeros_like(b), SolveInfo(solver, float(tol), 0, 0.0, True, 0.0)
    scale = jnp.asarray(np.where(live, cn, 1.0), b.dtype)

    def k_flat(v):
        return (apply(v.reshape(shape) * scale) / scale).reshape(-1)

    bf = (b / scale).reshape(-1)
    xf = None if x0 is None else (jnp.asarray(x0, b.dtype) / scale).reshape(-1)
    t0 = time.perf_counter()
    hist: list[float] = []
    if solver == "gmres":
        x, n, rel = _gmres(k_flat, bf, xf, float(tol), int(max_iter), int(restart), hist)
    elif solver == "bicgstab":
        x, n, rel = _bicgstab(k_flat, bf, xf, float(tol), int(max_iter), hist)
    else:
        x, n, rel = _neumann(k_flat, bf, xf, float(tol), int(max_iter), hist,
                             solver == "extrapolated")
    x = jax.block_until_ready(x.reshape(shape) * scale)
    info = SolveInfo(solver, float(tol), int(n), float(rel), bool(rel <= tol),
                     time.perf_counter() - t0, tuple(float(h) for h in hist))
    return x, info
