"""Henyey-Greenstein phase function, its spherical harmonics, and the per-ray
effective light of an SH environment (docs/design.md, physics).

**Convention.** ``p(μ)`` with ``μ`` the cosine between the propagation direction of the
incident light and that of the scattered light. At a sample on a camera ray of
direction ``d`` (from the camera into the scene), light from direction ``ω`` (a unit
vector pointing *towards* the light, as in ``L_env(ω)`` and ``sun_dir``) travels along
``-ω`` and leaves towards the camera along ``-d``, so ``μ = (-ω)·(-d) = ω·d``. ``g > 0``
scatters forward: a cloud is brightest looking towards the light (``d ≈ ω``, the
silver lining). Mitsuba 3's ``hg`` evaluates the same function with both vectors
pointing away from the scattering point, ``1 + g² + 2g (wi·wo)``.

**Henyey-Greenstein.** ``p(μ) = (1 - g²) / (4π (1 + g² - 2gμ)^{3/2})`` for
``g ∈ (-1, 1)``: ``∫ p dω = 1`` and ``∫ p μ dω = g`` (mean cosine); ``g = 0`` is the
isotropic ``1/(4π)``. Its Legendre series is ``p(μ) = Σ_l (2l+1)/(4π) g^l P_l(μ)``, so
in our orthonormal SH (``Y_{l0} = sqrt((2l+1)/(4π)) P_l``) the zonal coefficients about
``+z`` are ``z_l = g^l sqrt((2l+1)/(4π))`` (`hg_zonal`). Turned to an axis ``d``
(`shfit.core.sh.rotate_zonal`), ``ω ↦ p(ω·d)`` has coefficients
``p_{lm}(d) = sqrt(4π/(2l+1)) z_l Y_{lm}(d) = g^l Y_{lm}(d)`` (`hg_sh`).

**Effective light.** The in-scattered radiance at ``x`` towards the camera is
``L_s(x, d) = σ_s(x) ∫ L(ω) V(x, ω) p(ω·d) dω``. With the transfer vector
``t_k(x) = ∫ V Y_k dω`` truncated to ``K = L²`` coefficients,
``L_s ≈ σ_s Σ_{k<K} t_k l'_k(d)`` with the *effective light*
``l'_k(d) = ∫ L(ω) p(ω·d) Y_k(ω) dω``: the SH projection of the light times the
phase. For a light ``L = Σ_i l_i Y_i`` of ``K_a = L_a²`` coefficients and the phase's
series ``p(ω·d) = Σ_j g^{l_j} Y_j(d) Y_j(ω)``::

    l'_k(d) = Σ_{i,j} G_{kij} l_i g^{l_j} Y_j(d),      G_{kij} = ∫ Y_k Y_i Y_j dω

(`triple_product`, the real Gaunt tensor, computed once per band triple by an exact
Gauss product rule). ``G_{kij} = 0`` unless ``l_j <= l_k + l_i``, so with
``L_p = L + L_a - 1`` phase bands (the default) the sum is *exact* for the
band-limited light: no truncation of the phase. The light is folded once
(`phase_light`: ``M_{kjc} = Σ_i G_{kij} l_{ic} g^{l_j}``), then each camera ray pays one
``(K, K_p) x (K_p,)`` product per channel (`effective_light`; ``16 x 49 x 3`` for four
bands) and each shading sample the usual ``t · l'`` dot product. At ``g = 0`` only
``j = 0`` survives and ``G_{ki0} = δ_{ki} / sqrt(4π)``: ``l' = l / (4π)``, today's
isotropic ``L_s = σ_s/(4π) Σ_k l_k t_k``.

What remains is the light's own truncation at ``L_a`` bands (terms ``l_i >= L_a`` reach
the first ``L`` output bands through phase bands ``l_j >= L_a - L + 1``, weighted by
``|g|^{l_j}``): project the light to more bands than the transfer to shrink it.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from shfit._internal.constants import FOUR_PI
from shfit.core.sh import gauss_product_rule, sh_basis
from shfit.core.volume import is_concrete

__all__ = [
    "hg",
    "hg_zonal",
    "hg_sh",
    "check_g",
    "triple_product",
    "phase_light",
    "effective_light",
    "band_of",
]


def check_g(g, who: str = "phase_g") -> float:
    """``g`` as a float in ``(-1, 1)``, or a clear ``ValueError`` naming ``who``."""
    try:
        gf = float(g)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{who}={g!r}: expected a number in (-1, 1)") from e
    if not (-1.0 < gf < 1.0):
        raise ValueError(f"{who}={g!r}: expected a number in (-1, 1) (Henyey-Greenstein"
                         " asymmetry; 0 is isotropic)")
    return gf


def _check_bands(bands, who):
    if isinstance(bands, bool) or not isinstance(bands, int | np.integer) or bands < 1:
        raise ValueError(f"{who}={bands!r}: expected an integer >= 1")
    return int(bands)


def hg(cos_theta: Float[Array, "..."], g) -> Float[Array, "..."]:
    """Henyey-Greenstein ``p(μ) = (1 - g²) / (4π (1 + g² - 2gμ)^{3/2})``.

    Args:
        cos_theta: ``(...)`` cosine ``μ`` between the incident light's propagation
            direction and the scattered light's (for in-scattering towards a camera ray
            of direction ``d`` of light from direction ``ω``: ``μ = ω·d``).
        g: asymmetry in ``(-1, 1)`` (a float, or a traced scalar: not checked then);
            ``g > 0`` forward.

    Returns:
        ``(...)`` in the dtype of ``cos_theta`` (float32 for integers); per steradian,
        ``∫ p dω = 1``.
    """
    mu = jnp.asarray(cos_theta)
    if not jnp.issubdtype(mu.dtype, jnp.floating):
        mu = mu.astype(jnp.float32)
    if is_concrete(g):
        check_g(g, "hg(g)")
    g = jnp.asarray(g, mu.dtype)
    denom = 1.0 + g * g - 2.0 * g * mu
    return (1.0 - g * g) / (FOUR_PI * denom * jnp.sqrt(denom))


def hg_zonal(g, bands: int) -> np.ndarray:
    """Zonal SH coefficients of HG about ``+z``: ``z_l = g^l sqrt((2l+1)/(4π))``,
    ``(bands,)`` float64 (for `shfit.core.sh.rotate_zonal`)."""
    g = check_g(g, "hg_zonal(g)")
    bands = _check_bands(bands, "hg_zonal(bands)")
    l = np.arange(bands)
    return g ** l * np.sqrt((2 * l + 1) / FOUR_PI)


def band_of(K: int) -> np.ndarray:
    """The band ``l`` of each flat SH index ``k < K`` (``K = L²``), ``(K,)`` int."""
    L = int(round(math.sqrt(K)))
    if L * L != K:
        raise ValueError(f"band_of(K={K}): expected a square coefficient count (L*L)")
    return np.repeat(np.arange(L), 2 * np.arange(L) + 1)


def _g_powers(g, L, dtype):
    """``[1, g, g², ..., g^{L-1}]`` by products (a negative ``g`` is fine; ``g`` may be
    traced)."""
    g = jnp.asarray(g, dtype)
    p = [jnp.ones((), dtype)]
    for _ in range(1, L):
        p.append(p[-1] * g)
    return jnp.stack(p)


def hg_sh(g, axis: Float[Array, "... 3"], bands: int) -> Float[Array, "... K"]:
    """SH coefficients of ``ω ↦ p(ω·axis)``: ``g^l Y_{lm}(axis)``, ``(..., bands²)``.

    Equal to ``rotate_zonal(hg_zonal(g, bands), axis)`` for one axis (tested); this
    form batches over axes and lets ``g`` be traced."""
    bands = _check_bands(bands, "hg_sh(bands)")
    if is_concrete(g):
        check_g(g, "hg_sh(g)")
    Y = sh_basis(axis, bands)
    return Y * _g_powers(g, bands, Y.dtype)[band_of(bands * bands)]


@functools.cache
def triple_product(bands: int, bands_a: int | None = None,
                   bands_b: int | None = None) -> np.ndarray:
    """Real Gaunt tensor ``G_{kij} = ∫ Y_k Y_i Y_j dω``, ``(L², L_a², L_b²)`` float64.

    Computed once per band triple (cached) by the Gauss product rule
    (`shfit.core.sh.gauss_product_rule`) with ``n_θ = ceil((deg + 1) / 2)`` nodes for the
    integrand's degree ``deg = (L-1) + (L_a-1) + (L_b-1)``, which integrates it exactly
    (to float64 round-off). ``bands_a`` and ``bands_b`` default to ``bands``. The
    returned array is read-only (it is shared by the cache)."""
    L = _check_bands(bands, "triple_product(bands)")
    La = L if bands_a is None else _check_bands(bands_a, "triple_product(bands_a)")
    Lb = L if bands_b is None else _check_bands(bands_b, "triple_product(bands_b)")
    deg = (L - 1) + (La - 1) + (Lb - 1)
    n_theta = max(1, (deg + 2) // 2)
    with jax.ensure_compile_time_eval(), jax.enable_x64(True):
        dirs, w = gauss_product_rule(n_theta, 2 * n_theta, dtype=jnp.float64)
        Y = np.asarray(sh_basis(dirs, max(L, La, Lb)), np.float64)
    w = np.asarray(w, np.float64)
    G = np.einsum("n,nk,ni,nj->kij", w, Y[:, : L * L], Y[:, : La * La], Y[:, : Lb * Lb])
    G[np.abs(G) < 1e-13] = 0.0  # selection rules: exact zeros, not round-off
    G.setflags(write=False)
    return G


def phase_light(light_sh: Float[Array, "Ka C"], g, bands: int,
                phase_bands: int | None = None) -> Float[Array, "K Kp C"]:
    """The light folded with the phase's series, once per light:
    ``M_{kjc} = Σ_i G_{kij} l_{ic} g^{l_j}`` (module docstring), so that the effective
    light of a ray is ``l'(d) = M · Y(d)`` (`effective_light`).

    Args:
        light_sh: ``(K_a, C)`` SH of the light (``K_a = L_a²``, any band count; ``C``
            channels, e.g. RGB).
        g: HG asymmetry in ``(-1, 1)`` (a float, or traced).
        bands: ``L``, the bands of the transfer vectors the effective light meets.
        phase_bands: ``L_p``, the phase's bands (default ``L + L_a - 1``: exact for the
            band-limited light).

    Returns:
        ``(L², L_p², C)`` in the light's dtype.
    """
    light_sh = jnp.asarray(light_sh)
    if light_sh.ndim != 2:
        raise ValueError(f"phase_light(light_sh=...): expected (K, C); got {light_sh.shape}")
    if is_concrete(g):
        check_g(g, "phase_light(g)")
    L = _check_bands(bands, "phase_light(bands)")
    La = int(round(math.sqrt(light_sh.shape[0])))
    if La * La != light_sh.shape[0]:
        raise ValueError(f"phase_light(light_sh=...): the first axis must be L*L; got"
                         f" {light_sh.shape[0]}")
    Lp = L + La - 1 if phase_bands is None else _check_bands(phase_bands,
                                                              "phase_light(phase_bands)")
    dt = light_sh.dtype if jnp.issubdtype(light_sh.dtype, jnp.floating) else jnp.float32
    G = jnp.asarray(triple_product(L, La, Lp), dt)
    gp = _g_powers(g, Lp, dt)[band_of(Lp * Lp)]
    return jnp.einsum("kij,ic,j->kjc", G, light_sh.astype(dt), gp)


def effective_light(M: Float[Array, "K Kp C"], dirs: Float[Array, "... 3"]
                    ) -> Float[Array, "... K C"]:
    """Per-ray effective light ``l'_k(d) = ∫ L(ω) p(ω·d) Y_k(ω) dω`` from the folded
    `phase_light` ``M`` ``(K, K_p, C)`` at camera-ray directions ``dirs (..., 3)``:
    ``(..., K, C)``, so ``L_s = σ_s Σ_k t_k l'_k(d)``."""
    Kp = M.shape[1]
    Lp = int(round(math.sqrt(Kp)))
    Y = sh_basis(jnp.asarray(dirs, M.dtype), Lp)
    return jnp.einsum("kjc,...j->...kc", M, Y)
