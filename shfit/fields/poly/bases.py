"""Polynomial bases on the unit box: exponent tables, the per-axis tables and their
products, the sup bounds behind float16 storage, and the map onto ``[-1, 1]^3``.

Polynomials of total degree ``<= d`` in three variables, ``m = (d+1)(d+2)(d+3)/6``
terms, ordered by total degree then lexicographically by exponent (the table
`poly_exponents` is static numpy). Two families on coordinates ``u`` normalised to
``[-1, 1]`` from the sample box:

- ``"legendre"`` (default): tensor products ``q_a(u_x) q_b(u_y) q_c(u_z)`` of
  Legendre polynomials scaled to unit mean square on ``[-1, 1]``
  (``q_k = sqrt(2k+1) P_k``), by the three-term recurrence per axis, then products;
- ``"monomial"``: ``u_x^a u_y^b u_z^c`` (for comparison; badly conditioned at high
  degree).
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from shfit.fields.base import float16_rounding

__all__ = [
    "MAX_DEGREE",
    "BASES",
    "FLAT_AXIS_FRACTION",
    "num_terms",
    "poly_exponents",
    "axis_tables",
    "poly_basis",
    "basis_amplification",
    "basis_sup",
    "unit_box",
]

#: Highest supported total degree (``m = 165`` terms).
MAX_DEGREE = 8
BASES = ("legendre", "monomial")
#: A box axis shorter than this fraction of the longest one is treated as flat
#: (coplanar or collinear points): its half-span is set to the longest half-span, so
#: that coordinate maps near 0 and the degenerate columns are caught by the
#: conditioning check rather than divided by ~0.
FLAT_AXIS_FRACTION = 1e-12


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
