"""Real spherical harmonics, quadrature on the sphere, and projection.

Convention (docs/design.md, stable). Real, orthonormal on the unit sphere
(``∫ Y_i Y_j dω = δ_ij``), ``L`` bands, ``K = L*L`` coefficients, flat index
``k = l*l + l + m`` with ``m = -l..l``. Graphics sign convention, i.e. *no*
Condon-Shortley phase::

    Y_{l,0}  = N_l^0 P_l^0(z)
    Y_{l,m}  = sqrt(2) N_l^m P_l^m(z) cos(m φ)      (m > 0)
    Y_{l,-m} = sqrt(2) N_l^m P_l^m(z) sin(m φ)      (m > 0)
    N_l^m    = sqrt((2l+1)/(4π) (l-m)!/(l+m)!)

where ``P_l^m`` is the associated Legendre function *without* the ``(-1)^m``
factor, ``z = cos θ`` and ``φ`` the azimuth from ``+x`` towards ``+y``. So
``Y_{1,-1} = sqrt(3/4π) y``, ``Y_{1,0} = sqrt(3/4π) z``, ``Y_{1,1} = sqrt(3/4π) x``.
In terms of scipy's complex ``sph_harm_y(l, m, θ, φ)`` (which includes the
Condon-Shortley phase): ``Y_{l,m} = (-1)^m sqrt(2) Re(sph_harm_y(l, m))`` and
``Y_{l,-m} = (-1)^m sqrt(2) Im(sph_harm_y(l, m))`` for ``m > 0``.

Evaluation uses Cartesian coordinates only (no ``atan2``, no division by
``sin θ``): ``sin^m θ cos(mφ) = Re((x+iy)^m)`` and ``sin^m θ sin(mφ) = Im((x+iy)^m)``
are built by complex multiplication, and ``N_l^m P_l^m(z) / sin^m θ`` by the
standard normalised three-term recurrence in ``l``, which is stable to high band
counts (tested to 16 bands against scipy; float64 holds to well beyond).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = [
    "sh_basis",
    "sh_index",
    "gauss_product_rule",
    "fibonacci_rule",
    "sphere_rule",
    "project",
    "clamped_cosine_zonal",
    "rotate_zonal",
]


def sh_index(l: int, m: int) -> int:
    """Flat index ``k = l*l + l + m`` of band ``l``, order ``m``."""
    if not (0 <= l and -l <= m <= l):
        raise ValueError(f"sh_index(l={l}, m={m}): need l >= 0 and -l <= m <= l")
    return l * l + l + m


@functools.cache
def _recurrence_constants(bands: int):
    """Constants of the normalised Legendre recurrence, as Python floats."""
    # Q_l^m = N_l^m P_l^m(z) / sin^m θ, with sqrt(2) folded in for m > 0.
    qmm = [1.0 / math.sqrt(4.0 * math.pi)]
    for m in range(1, bands):
        qmm.append(qmm[-1] * math.sqrt((2 * m + 1) / (2 * m)))
    a = {}
    b = {}
    for m in range(bands):
        for l in range(m + 2, bands):
            a[l, m] = math.sqrt((4 * l * l - 1) / (l * l - m * m))
            b[l, m] = math.sqrt(((l - 1) ** 2 - m * m) / (4 * (l - 1) ** 2 - 1))
    return qmm, a, b


def sh_basis(dirs: Float[Array, "... 3"], bands: int) -> Float[Array, "... K"]:
    """Real SH values of directions.

    Args:
        dirs: ``(..., 3)`` directions. They are normalised here; a zero vector is
            guarded (treated as ``+z``-free: only ``Y_00`` and the ``z``-only terms of
            the polynomial survive, without NaN).
        bands: static number of bands ``L >= 1``.

    Returns:
        ``(..., L*L)`` values in flat order ``k = l*l + l + m``, same float dtype as
        ``dirs`` (integers become float32).
    """
    if not isinstance(bands, int | np.integer) or bands < 1:
        raise ValueError(f"sh_basis(bands={bands!r}): expected an integer >= 1")
    bands = int(bands)
    dirs = jnp.asarray(dirs)
    if not jnp.issubdtype(dirs.dtype, jnp.floating):
        dirs = dirs.astype(jnp.float32)
    if dirs.shape[-1] != 3:
        raise ValueError(f"sh_basis(dirs=...) needs a last axis of 3; got shape {dirs.shape}")
    dt = dirs.dtype
    r2 = jnp.sum(dirs * dirs, axis=-1, keepdims=True)
    tiny = jnp.finfo(dt).tiny
    ok = r2 > tiny
    # Double `where` so neither value nor gradient is NaN at the zero vector.
    inv_r = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, r2, jnp.ones((), dt))), jnp.zeros((), dt))
    d = dirs * inv_r
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    qmm, a, b = _recurrence_constants(bands)
    sqrt2 = math.sqrt(2.0)
    out = [None] * (bands * bands)
    # c_m + i s_m = (x + i y)^m
    c, s = jnp.ones_like(x), jnp.zeros_like(x)
    for m in range(bands):
        if m > 0:
            c, s = c * x - s * y, c * y + s * x
        # Q_m^m, Q_{m+1}^m, then the three-term recurrence.
        q_prev2 = None
        q_prev = jnp.full_like(z, qmm[m])
        for l in range(m, bands):
            if l == m:
                q = q_prev
            elif l == m + 1:
                q = math.sqrt(2 * m + 3) * z * q_prev
                q_prev2, q_prev = q_prev, q
            else:
                q = a[l, m] * (z * q_prev - b[l, m] * q_prev2)
                q_prev2, q_prev = q_prev, q
            if m == 0:
                out[l * l + l] = q
            else:
                out[l * l + l + m] = sqrt2 * q * c
                out[l * l + l - m] = sqrt2 * q * s
    return jnp.stack(out, axis=-1).astype(dt)


# --------------------------------------------------------------------------------------
# Quadrature rules. Each returns (dirs (N, 3), weights (N,)) with sum(weights) = 4π.


def gauss_product_rule(n_theta: int, n_phi: int | None = None, dtype=jnp.float32):
    """Gauss-Legendre in ``z = cos θ`` times a uniform rule in ``φ``.

    With ``n_theta`` Gauss nodes and ``n_phi >= 2 * n_theta`` azimuths (the default),
    the rule integrates every spherical polynomial of degree ``<= 2 * n_theta - 1``
    exactly (Gauss-Legendre is exact to degree ``2n-1`` in ``z``; ``n_phi`` equally
    spaced azimuths are exact for trigonometric degree ``<= n_phi - 1``). The product
    ``Y_i Y_j`` of two band-``L`` harmonics has degree ``2L - 2``, so
    ``n_theta >= L`` makes the Gram matrix of the first ``L`` bands exact.

    Returns:
        ``dirs (n_theta * n_phi, 3)``, ``weights (n_theta * n_phi,)``.
    """
    if n_theta < 1:
        raise ValueError(f"gauss_product_rule(n_theta={n_theta}): expected >= 1")
    n_phi = 2 * n_theta if n_phi is None else int(n_phi)
    if n_phi < 1:
        raise ValueError(f"gauss_product_rule(n_phi={n_phi}): expected >= 1")
    z, wz = np.polynomial.legendre.leggauss(n_theta)
    phi = (np.arange(n_phi) + 0.5) * (2 * np.pi / n_phi)
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    st = np.sqrt(np.clip(1 - zz * zz, 0, None))
    dirs = np.stack([st * np.cos(pp), st * np.sin(pp), zz], axis=-1).reshape(-1, 3)
    w = np.repeat(wz * (2 * np.pi / n_phi), n_phi)
    return jnp.asarray(dirs, dtype), jnp.asarray(w, dtype)


def fibonacci_rule(n: int, dtype=jnp.float32):
    """Spherical Fibonacci points with equal weights ``4π / n``.

    Near-uniform and cheap; integrates smooth functions with error falling roughly
    as ``n^{-3/4}`` to ``n^{-1}`` for non-band-limited integrands (not exact for any
    degree). Used for visibility, where ``V`` has edges anyway.
    """
    if n < 1:
        raise ValueError(f"fibonacci_rule(n={n}): expected >= 1")
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    golden = (1 + 5**0.5) / 2
    phi = 2 * np.pi * i / golden
    st = np.sqrt(np.clip(1 - z * z, 0, None))
    dirs = np.stack([st * np.cos(phi), st * np.sin(phi), z], axis=-1)
    w = np.full(n, 4 * np.pi / n)
    return jnp.asarray(dirs, dtype), jnp.asarray(w, dtype)


def sphere_rule(n: int, kind: str = "fibonacci", dtype=jnp.float32):
    """A rule of about ``n`` directions: ``"fibonacci"`` (exactly ``n``) or ``"gauss"``
    (the product rule with ``n_theta = round(sqrt(n / 2))``, ``n_phi = 2 n_theta``)."""
    if kind == "fibonacci":
        return fibonacci_rule(n, dtype)
    if kind == "gauss":
        nt = max(1, int(round(math.sqrt(n / 2))))
        return gauss_product_rule(nt, 2 * nt, dtype)
    raise ValueError(f"sphere_rule(kind={kind!r}): expected 'fibonacci' or 'gauss'")


def project(values: Float[Array, "N ..."], dirs: Float[Array, "N 3"],
            weights: Float[Array, " N"], bands: int) -> Float[Array, "K ..."]:
    """Project sampled spherical functions on SH: ``c_k = Σ_n w_n f(ω_n) Y_k(ω_n)``.

    Args:
        values: ``(N, ...)`` function values at the rule's directions (trailing axes,
            e.g. RGB, are carried through).
        dirs, weights: a quadrature rule, ``(N, 3)`` and ``(N,)``.
        bands: number of bands.

    Returns:
        ``(K, ...)`` coefficients.
    """
    Y = sh_basis(dirs, bands) * weights[:, None]
    return jnp.tensordot(Y, values, axes=([0], [0]))


def clamped_cosine_zonal(bands: int) -> np.ndarray:
    """Zonal SH coefficients ``z_l`` of ``max(cos θ, 0)`` about ``+z``, in closed form.

    ``z_0 = sqrt(π)/2``, ``z_1 = sqrt(π/3)``, ``z_l = 0`` for odd ``l > 1`` and, for even
    ``l >= 2``, ``z_l = 2π sqrt((2l+1)/(4π)) * (-1)^(l/2 + 1) (l-2)! / (2^l ((l/2)-1)! ((l/2)+1)!)``
    (Ramamoorthi & Hanrahan 2001). Returns ``(bands,)`` float64.
    """
    out = np.zeros(bands)
    for l in range(bands):
        nl = math.sqrt((2 * l + 1) / (4 * math.pi))
        if l == 0:
            out[l] = math.sqrt(math.pi) / 2
        elif l == 1:
            out[l] = math.sqrt(math.pi / 3)
        elif l % 2 == 1:
            out[l] = 0.0
        else:
            h = l // 2
            val = ((-1) ** (h + 1)) * math.factorial(l - 2) / (
                2**l * math.factorial(h - 1) * math.factorial(h + 1))
            out[l] = 2 * math.pi * nl * val
    return out


def rotate_zonal(zonal: Float[Array, " L"], axis: Float[Array, "3"]) -> Float[Array, " K"]:
    """SH coefficients of a zonal function (coefficients ``z_l`` about ``+z``) turned to
    point along ``axis``: ``c_{lm} = sqrt(4π/(2l+1)) z_l Y_{lm}(axis)``."""
    zonal = jnp.asarray(zonal)
    L = zonal.shape[0]
    ls = np.repeat(np.arange(L), 2 * np.arange(L) + 1)
    scale = jnp.asarray(np.sqrt(4 * np.pi / (2 * ls + 1)), zonal.dtype)
    return scale * zonal[ls] * sh_basis(jnp.asarray(axis, zonal.dtype), L)
