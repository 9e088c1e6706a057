"""A leaf's polynomial re-expressed in a child's coordinates (`restriction`): what a
child too thin to fit inherits from its parent, and the zero padding of a lower-degree
fit in the nested graded basis."""

from __future__ import annotations

import functools

import numpy as np

from shfit._internal.checks import check_int_range
from shfit.fields.poly import num_terms, poly_exponents

#: Highest local degree (as `shfit.fields.poly.fit_local`).
MAX_DEGREE_BLOCK = 4


def restriction(degree: int, basis: str, octant) -> np.ndarray:
    """The exact change of coordinates of a local polynomial from a cell to its child.

    A cell's polynomial ``p(u_parent) = phi(u_parent) . c_parent`` (the graded basis
    ``phi`` of `shfit.fields.poly.poly_basis`, total degree ``degree``, in the cell's
    coordinates ``u_parent`` in ``[-1, 1]^3``) is, on the child at ``octant``, the same
    polynomial ``phi(u_child) . (T c_parent)`` in the child's coordinates, with
    ``u_parent = u_child / 2 + (octant - 1/2) / 2`` (an affine map keeps the total
    degree, so the fit on the ``(d + 1)^3`` Gauss-Legendre nodes is exact).

    Args:
        degree: total degree 0..`MAX_DEGREE_BLOCK`.
        basis: ``"legendre"`` or ``"monomial"``.
        octant: the child's position ``(b_x, b_y, b_z)``, each 0 or 1.

    Returns:
        ``T`` ``(m, m)`` float64 (``m`` the basis size of ``degree``), with
        ``c_child = T @ c_parent``.
    """
    fn = "restriction"
    degree = check_int_range(degree, "degree", fn, 0, MAX_DEGREE_BLOCK)
    if basis not in ("legendre", "monomial"):
        raise ValueError(f"{fn}: basis={basis!r}: expected 'legendre' or 'monomial'")
    o = tuple(octant) if isinstance(octant, list | tuple | np.ndarray) else ()
    if len(o) != 3 or any(isinstance(b, bool) or b not in (0, 1) for b in o):
        raise ValueError(f"{fn}: octant={octant!r}: expected three ints, each 0 or 1")
    return _restriction(degree, basis, tuple(int(b) for b in o)).copy()


@functools.cache
def _restriction(degree: int, basis: str, octant: tuple) -> np.ndarray:
    """`restriction` unchecked and cached (the returned array is shared: not to be
    written)."""
    ex = poly_exponents(degree).astype(np.int64)
    x, _ = np.polynomial.legendre.leggauss(degree + 1)
    nodes = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1).reshape(-1, 3)

    def design(u):
        if basis == "legendre":
            V = np.polynomial.legendre.legvander(u, degree) * np.sqrt(2 * np.arange(degree + 1)
                                                                      + 1.0)
        else:
            V = np.polynomial.polynomial.polyvander(u, degree)
        return V[:, 0, ex[:, 0]] * V[:, 1, ex[:, 1]] * V[:, 2, ex[:, 2]]

    off = (np.asarray(octant, np.float64) - 0.5) / 2.0
    T, *_ = np.linalg.lstsq(design(nodes), design(nodes / 2.0 + off), rcond=None)
    return T


def _restrict(c, octant, basis):
    """A coefficient block ``(m_g, r)`` re-expressed in its child's coordinates."""
    m = c.shape[0]
    degree = next(d for d in range(MAX_DEGREE_BLOCK + 1) if num_terms(d) == m)
    T = _restriction(degree, basis, tuple(int(o) for o in octant))
    return (T @ np.asarray(c, np.float64)).astype(c.dtype)


def _pad_block(c, m):
    """Zero-pad a coefficient block ``(B, m_g, r)`` to ``m`` rows (a lower-degree fit in
    the nested graded basis)."""
    return np.pad(c, ((0, 0), (0, m - c.shape[1]), (0, 0)))
