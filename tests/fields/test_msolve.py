"""The converged-bounce solvers (shfit.fields.msolve) on small dense operators with a
known solution (numpy's solve in float64): each reaches its tolerance, the residual it
reports is the true one, a start is used, a budget too small keeps the best iterate,
and bad arguments are named. The bounce operator's own cases are in
tests/fields/test_multiscatter.py.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from shfit.fields.msolve import SOLVERS, solve_converged


def _operator(n=60, rho=0.95, seed=0):
    """A positive, non-symmetric ``K`` of spectral radius ``rho`` (as the bounce
    operator: positive kernel, ``ρ`` below 1), three channels of right-hand side."""
    rng = np.random.default_rng(seed)
    A = rng.random((n, n))
    A = rho * A / np.abs(np.linalg.eigvals(A)).max()
    b = rng.random((n, 3))
    b[:, 2] *= 1e-3  # a small channel converges as the large ones do
    return A, b


def _rel_residual(A, b, x):
    """The channel-normalised relative residual (`shfit.fields.msolve`'s)."""
    r = b - (x - A @ x)
    per = np.linalg.norm(r, axis=0) / np.linalg.norm(b, axis=0)
    return float(np.sqrt(np.mean(per ** 2)))


@pytest.mark.parametrize("solver", SOLVERS)
def test_each_solver_reaches_its_tolerance(solver):
    A, b = _operator()
    Aj = jnp.asarray(A, jnp.float32)
    x, info = solve_converged(lambda v: Aj @ v, jnp.asarray(b, jnp.float32),
                              solver=solver, tol=1e-4, max_iter=2000)
    x = np.asarray(x, np.float64)
    assert info.converged and info.residual <= 1e-4
    # the reported residual is the true one (float32 operator: 1e-5 absolute)
    assert _rel_residual(A, b, x) == pytest.approx(info.residual, abs=1e-5)
    exact = np.linalg.solve(np.eye(len(A)) - A, b)
    bound = np.linalg.norm(np.linalg.inv(np.eye(len(A)) - A), 2) * 1e-4
    for c in range(3):
        err = np.linalg.norm(x[:, c] - exact[:, c]) / np.linalg.norm(b[:, c])
        assert err <= bound * np.sqrt(3) + 1e-5, (c, err)


def test_krylov_beats_the_plain_sum_near_albedo_one():
    A, b = _operator(rho=0.99)
    Aj = jnp.asarray(A, jnp.float32)
    n = {s: solve_converged(lambda v: Aj @ v, jnp.asarray(b, jnp.float32), solver=s,
                            tol=1e-3, max_iter=2000)[1].sweeps for s in SOLVERS}
    # ρ^m <= 1e-3 takes log(1e-3)/log(0.99) = 687 plain sweeps
    assert n["neumann"] >= 600
    assert n["gmres"] * 5 <= n["neumann"] and n["extrapolated"] * 5 <= n["neumann"]


def test_a_start_is_used_and_a_short_budget_keeps_the_best_iterate():
    A, b = _operator()
    Aj = jnp.asarray(A, jnp.float32)
    exact = np.linalg.solve(np.eye(len(A)) - A, b).astype(np.float32)
    for s in SOLVERS:
        _, info = solve_converged(lambda v: Aj @ v, jnp.asarray(b, jnp.float32),
                                  x0=jnp.asarray(exact), solver=s, tol=1e-4)
        # the start's residual and the check; lineax's BiCGStab always takes one
        # iteration (two sweeps) before it looks at the residual
        assert info.converged and info.sweeps <= (4 if s == "bicgstab" else 2), (s, info)
        x, info = solve_converged(lambda v: Aj @ v, jnp.asarray(b, jnp.float32),
                                  solver=s, tol=1e-7, max_iter=4)
        assert not info.converged and info.sweeps <= 4, (s, info)
        assert _rel_residual(A, b, np.asarray(x, np.float64)) == pytest.approx(
            info.residual, abs=1e-5)


@pytest.mark.parametrize("kw, match", [
    (dict(solver="cg"), "solver='cg'"),
    (dict(tol=0.0), "tol=0.0"),
    (dict(tol=1.5), "tol=1.5"),
    (dict(max_iter=0), "max_iter=0"),
])
def test_bad_arguments_are_named(kw, match):
    with pytest.raises(ValueError, match=match):
        solve_converged(lambda v: v, jnp.ones((4, 1)), **kw)


def test_a_zero_right_hand_side_is_solved_by_zero():
    x, info = solve_converged(lambda v: 0.5 * v, jnp.zeros((5, 2)))
    assert info.converged and info.sweeps == 0 and float(jnp.abs(x).max()) == 0.0
