"""The relighting page's light, in Python: what the page sums and the light its controls
make (the page's JS does the same; the browser test checks the two agree).

Phase and direct sun (docs/design.md, physics). With ``phase_g != 0`` each ray sees its
own effective light, still linear in the light's SH, so the page holds *light basis
images* ``B_i``, the in-scattered image of the unit light ``e_i`` (`light_basis`), and
sums ``Σ_i l_i B_i``: relighting keeps the run's phase. A direct sun's transmittance was
computed for the run's sun direction only: the page holds its image per unit irradiance
and scales its strength (not its direction). As `shfit.render.image.relight` does, the page
clamps a pixel's in-scattered light at zero (a ringing fit can sum below it) before the
background is added.

The page's light (`page_light` is its Python twin) is the run's SH light, scaled and
turned about ``+z`` by an azimuth (`rotate_sh_z`), plus an optional sun: a von
Mises-Fisher lobe of power ``strength`` per channel and ``κ = 1/size²`` (the same lobe as
`shfit.scene.lighting.sky`), projected in closed form (`sun_sh`). Background
(`page_background`): the run's environment map looked up along each ray (bilinear, as
`shfit.scene.lighting.Environment.radiance`), turned and scaled with the light, plus the
added sun's lobe; or the light's band-limited radiance ``Σ l_k Y_k(d)`` (what `relight`
does with an SH light); or black.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from shfit.core.sh import sh_basis
from shfit.scene.lighting import Environment
from shfit.scene.phase import effective_light, hg, phase_light

from .store import ViewerError

__all__ = [
    "light_basis",
    "rotate_sh_z",
    "vmf_legendre",
    "sun_sh",
    "page_light",
    "page_background",
    "sun_lobe_radiance",
]

#: Extra terms of the backward continued fraction in `vmf_legendre` beyond
#: ``max(bands, κ)`` (its error falls geometrically past ``l ≈ κ``).
_VMF_EXTRA_TERMS = 64


def light_basis(images, *, phase_g: float = 0.0, sun_dir=None):
    """What the page sums: ``(B (H, W, K), U (H, W, 3) or None)`` with the in-scattered
    radiance of `shfit.render.image.relight` ``= Σ_i l_i B_i + E U`` (before albedo, clamp and
    background), i.e. ``B_i`` is the image of the unit light ``e_i``.

    ``phase_g = 0``: the transfer channels themselves. Otherwise each ray's effective
    light (`shfit.scene.phase.phase_light` of the identity, `shfit.scene.phase.effective_light`, the
    sum `shfit.render.transfer.compose_lit` does). ``U`` is the direct sun per unit irradiance,
    ``P_sun 4π p(s·d)`` towards ``sun_dir`` (the direction the images' sun channel was
    rendered for), or None without a sun channel.
    """
    P = np.asarray(images.transfer)
    has_sun = bool(getattr(images, "has_sun", False))
    K = P.shape[2] - int(has_sun)
    bands = int(round(math.sqrt(K)))
    dirs = jnp.asarray(images.dirs, P.dtype)
    if phase_g == 0.0:
        B = P[..., :K]
    else:
        M = 4 * math.pi * phase_light(jnp.eye(K, dtype=P.dtype), phase_g, bands)
        B = np.asarray(jnp.einsum("hwk,hwkc->hwc", jnp.asarray(P[..., :K]),
                                  effective_light(M, dirs)))
    U = None
    if has_sun:
        if sun_dir is None:
            raise ViewerError("transfer images with a sun channel need the run's sun_dir")
        s = np.asarray(sun_dir, np.float64)
        p = np.asarray(hg(dirs @ jnp.asarray(s / np.linalg.norm(s), P.dtype), phase_g))
        U = np.repeat(P[..., K:] * (4 * math.pi * p)[..., None], 3, axis=-1)
    return B, U


def rotate_sh_z(light_sh, angle: float) -> np.ndarray:
    """SH coefficients of a light turned by ``angle`` radians about ``+z``
    (``L'(φ) = L(φ - angle)``): each ``(m, -m)`` pair turns by ``m · angle``."""
    sh = np.asarray(light_sh, np.float64)
    bands = int(round(math.sqrt(sh.shape[0])))
    out = sh.copy()
    for l in range(1, bands):
        for m in range(1, l + 1):
            c, s = math.cos(m * angle), math.sin(m * angle)
            a, b = sh[l * l + l + m], sh[l * l + l - m]
            out[l * l + l + m] = a * c - b * s
            out[l * l + l - m] = a * s + b * c
    return out


def vmf_legendre(bands: int, kappa: float) -> np.ndarray:
    """Legendre moments ``A_l = ∫ f P_l(cos γ) dω`` of the normalised von Mises-Fisher
    lobe ``f ∝ exp(κ (cos γ - 1))`` (``∫ f dω = 1``), ``l = 0..bands-1``.

    ``A_l = I_{l+1/2}(κ) / I_{1/2}(κ)``; from the Bessel recurrence the ratios
    ``ρ_l = A_l / A_{l-1}`` obey ``ρ_l = 1 / ((2l+1)/κ + ρ_{l+1})``, run backwards from
    ``ρ = 0`` far enough out (stable for every ``κ > 0``; ``A_l → 1`` as ``κ → ∞``).
    """
    if not (kappa > 0 and math.isfinite(kappa)):
        raise ValueError(f"vmf_legendre(kappa={kappa}): expected a finite value > 0")
    n = int(bands + math.ceil(kappa) + _VMF_EXTRA_TERMS)
    rho = 0.0
    ratios = np.zeros(bands)
    for l in range(n, 0, -1):
        rho = 1.0 / ((2 * l + 1) / kappa + rho)
        if l < bands:
            ratios[l] = rho
    out = np.ones(bands)
    for l in range(1, bands):
        out[l] = out[l - 1] * ratios[l]
    return out


def sun_sh(bands: int, direction, size_deg: float, strength, rgb=(1.0, 1.0, 1.0)
           ) -> np.ndarray:
    """SH coefficients ``(bands², 3)`` of `shfit.scene.lighting.sky`'s sun lobe alone, in
    closed form: ``c_lm = strength · rgb · A_l(κ) · Y_lm(s)`` (`vmf_legendre`, the zonal
    rotation of `shfit.core.sh.rotate_zonal`), ``κ = 1/size²`` (size in radians)."""
    s = np.asarray(direction, np.float64)
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.linalg.norm(s) == 0:
        raise ValueError(f"sun_sh(direction={direction!r}): expected a non-zero 3-vector")
    kappa = 1.0 / math.radians(size_deg) ** 2
    A = vmf_legendre(bands, kappa)
    ls = np.repeat(np.arange(bands), 2 * np.arange(bands) + 1)
    Y = np.asarray(sh_basis(np.asarray(s / np.linalg.norm(s), np.float32), bands),
                   np.float64)
    col = np.broadcast_to(np.asarray(strength, np.float64) * np.asarray(rgb, np.float64),
                          (3,))
    return (A[ls] * Y)[:, None] * col[None, :]


def _sun_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


def page_light(base_sh, *, env_scale: float = 1.0, azimuth_deg: float = 0.0,
               sun_azimuth_deg: float = 0.0, sun_elevation_deg: float = 45.0,
               sun_size_deg: float = 3.0, sun_strength: float = 0.0) -> np.ndarray:
    """The page's light for its control values (Python twin of the page's JS):
    ``rotate_sh_z(env_scale · base, azimuth) + sun_sh(...)`` (sun at azimuth/elevation
    in degrees, ``+x`` towards ``+y``, elevation above the ``xy`` plane)."""
    base = np.asarray(base_sh, np.float64)
    bands = int(round(math.sqrt(base.shape[0])))
    out = rotate_sh_z(env_scale * base, math.radians(azimuth_deg))
    if sun_strength > 0:
        out = out + sun_sh(bands, _sun_direction(sun_azimuth_deg, sun_elevation_deg),
                           sun_size_deg, sun_strength)
    return out


def sun_lobe_radiance(dirs, direction, size_deg: float, strength) -> np.ndarray:
    """Radiance ``(..., 3)`` of the page's added sun lobe along ``dirs (..., 3)``:
    ``strength · κ / (2π (1 - e^{-2κ})) · e^{κ (cos γ - 1)}`` (``∫ dω = strength``,
    `shfit.scene.lighting.sky`'s lobe before its rasterisation), white."""
    d = np.asarray(dirs, np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    s = np.asarray(direction, np.float64)
    s = s / np.linalg.norm(s)
    kappa = 1.0 / math.radians(size_deg) ** 2
    lobe = kappa / (2 * math.pi * -math.expm1(-2 * kappa)) * np.exp(kappa * (d @ s - 1))
    return np.repeat((float(strength) * lobe)[..., None], 3, -1)


def page_background(dirs, env_map, *, env_scale: float = 1.0, azimuth_deg: float = 0.0,
                    sun_azimuth_deg: float = 0.0, sun_elevation_deg: float = 45.0,
                    sun_size_deg: float = 3.0, sun_strength: float = 0.0) -> np.ndarray:
    """The page's environment background along ``dirs (..., 3)`` (Python twin of its
    shader): ``env_scale · env(R_z(-azimuth) d)`` (bilinear,
    `shfit.scene.lighting.Environment.radiance`) plus `sun_lobe_radiance`."""
    a = math.radians(azimuth_deg)
    d = np.asarray(dirs, np.float64)
    c, s = math.cos(a), math.sin(a)
    turned = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1],
                       d[..., 2]], -1)
    env = Environment(np.asarray(env_map, np.float32))
    out = env_scale * np.asarray(env.radiance(turned.astype(np.float32)), np.float64)
    if sun_strength > 0:
        out = out + sun_lobe_radiance(d, _sun_direction(sun_azimuth_deg, sun_elevation_deg),
                                      sun_size_deg, sun_strength)
    return out
