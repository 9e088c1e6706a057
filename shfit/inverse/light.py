"""Inverse rendering of the light: the SH light (and a direct sun) recovered from one image.

Through the forward model of `shfit.render.image` (docs/design.md, "Physics and
conventions"); the density from several views is `shfit.inverse.density`.

**Light from one image** (`fit_light`). For a known medium and camera the image is
linear in the SH light ``l`` ``(K, 3)``::

    I_c(p) = albedo_c * P(p) . l_c + T_far(p) * Y(d_p) . l_c

with ``P (H, W, K)`` the view's transfer images (`shfit.render.image.transfer_images`) and the
second term the background, the band-limited radiance of the same SH light seen through
the medium (``sh_basis(d) @ l``, exactly what `shfit.render.image.relight` composes with
``background="light"``). Keeping the background in the model (``background=True``, the
default) adds, for every pixel the cloud does not cover, a direct look at the sky
along the pixel's direction. On small blobs under 1% noise the recovered light's error
was *smaller* with the background than from the in-scattered light alone, although the
equilibrated Gram's condition number was *larger* (an observation, not a committed
measurement: the sky pixels pin the few combinations of ``l`` visible in the view's
cone far more tightly than the in-scattered light pins the rest, so the spread of
eigenvalues grows while every one of them grows too).

The least-squares problem ``min_l ||X l - b||^2`` is solved by its normal equations
with **one** factor for all three colour channels (the design ``X`` is the same for
every channel when the albedo is grey): ``G = X^T X`` ``(K, K)`` and
``X^T b`` ``(K, 3)`` go to `shfit.fields.poly.GramFactor` (the fits' own solver), which
equilibrates ``G`` (unit diagonal), adds the ridge, factors once, returns the 2-norm
condition number of the equilibrated Gram and solves the three right-hand sides with
that one factor. With an RGB albedo the design differs per channel and each channel
gets its own factor (`shfit.fields.poly.factor_batched`, three systems).

**Phase and bounces: the forward physics.** With an HG phase of asymmetry ``g`` every
pixel sees its ray's effective light ``l'(d) = E(d) l`` (`shfit.scene.phase`:
``E_{ki}(d) = 4π Σ_j G_{kij} g^{l_j} Y_j(d)``, linear in ``l``), so the SH columns of
the design are the *phase-folded* transfer images ``X_i(p) = Σ_k P_k(p) E_{ki}(d_p)``
(`phase_columns`; ``g = 0`` leaves ``P`` as it is), the same for the three colours, and
the solve stays one factor. The bounces (``extra_images``: the transfer images of
`shfit.fields.multiscatter.ms_fields`, the diffuse part with ``g = 0`` and the forward
part with the run's ``g``, as `shfit.render.image.ms_image` shades them) are linear in
the light too: their folded columns add to the single-scattering ones, and their sun
channels to the sun's column. The model is then exactly the forward renderer's image
before its per-part clamp at zero (`forward_image`), so a target rendered with the
config's bounces and phase is fitted with the same physics. A fit whose forward model
leaves the bounces or the phase out makes up for them with a wrong light (issue 27:
on a held-out cloud at albedo 0.95 and 3 bounces the isotropic single-scattering fit
matched the image to 0.2% while bands 0-1 were 67% off; experiments/bench_inverse_physics.py
measures both).

*Ridge rule.* ``lambda = RIDGE_ULPS * eps(dtype) * trace(G_eq) / K`` on the equilibrated
Gram (``trace(G_eq) / K = 1``): a perturbation of the size of the round-off that forming
``G`` in the working precision already made, so it costs no accuracy the data had (the
solution's eigencomponent ``i`` is shrunk by ``mu_i / (mu_i + lambda)``, a relative bias
of at most ``lambda * cond / mu_max``) and keeps the factorisation positive definite
when columns are nearly dependent. Above `shfit.fields.poly.cond_limit` the solver itself raises
the ridge to ``mu_max / limit`` (reported in ``LightFit.ridge``).

*Error bound.* For ``b = X l`` and a perturbation ``db`` the solution moves by
``dl = X^+ db``, so in the equilibrated coordinates ``z = D^-1 l`` (``D =
diag(G)^-1/2``, i.e. each coefficient weighted by its column's norm)
``||dz|| / ||z|| <= sqrt(cond) * ||db|| / ||b||`` (``sqrt(cond)`` is the condition
number of the design, ``cond`` that of its Gram): `LightFit.error_bound`.

**Sun direction** (``fit_light(..., fit_sun_dir=True)``). With a direct sun
(`shfit.transport.sun`) of unknown direction ``s`` the image is linear in ``l`` and the sun's
strength ``E`` but not in ``s``: its column is ``4π p(s·d) U_s(p)`` with
``U_s = 1/(4π) Σ_n w_n T(x_n → s)`` over the view's camera samples (recorded once:
`shfit.transport.march.march_record`, the samples `shfit.render.image.transfer_images` shades) and
``T`` the exact shadow march (`shfit.transport.visibility.transmittance`, as
`shfit.transport.sun.SunExact`).
*Variable projection*: for each ``s`` the linear unknowns are eliminated, leaving the
projected residual ``(I - Q_s Q_s^T) b_w / ||b_w||`` (a QR of the weighted design per
channel: its round-off is ``~eps ||b||``, where the normal equations' solution left
``~cond(G) eps`` in it and stalled the solve short of the truth), and optimistix's
Levenberg-Marquardt minimises it over two coordinates of the gnomonic chart at the
starting guess ``s0`` (``s = normalise(s0 + u_0 e_1 + u_1 e_2)``: no pole, no radial
null direction), ``jac="fwd"``: the march's ``jax.custom_jvp`` gives the forward
derivative of ``T`` in the direction (the plain march's JVP). The starting guess is
``sun_dir`` if given, else the candidate of smallest projected residual among
`SUN_SCAN_DIRECTIONS` Fibonacci directions (one march of all of them). The light and
the strength are then `fit_light`'s own linear solve at the recovered direction
(`SunDirFit` records the solve). Accuracy: to first order the direction moves by at
most ``||db_w|| / ||b_w|| / sigma_min`` radians (``sigma_min``: the projected
residual's Jacobian's smallest singular value per radian,
`SunDirFit.direction_sensitivity`); a noise-free image gives the direction to a few
float32 ulps of the residual over ``sigma_min`` (tests/inverse/test_inverse.py). On our
reference render of a 32^3 cloud (experiments/bench_inverse.py, 64x64, 3 bands, the
sky's pixels discounted) the direction from the scan's guess and from a guess 20
degrees off lands alike, its error the SH model's own bias against the full-frequency
reference, and stays well inside the first-order bound under 1% noise: the angles,
strengths, bounds and a held-out view's FLIP are ``light.sun.rows`` of
experiments/results/bench_inverse.json.
"""

from __future__ import annotations

import dataclasses
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from shfit._internal.chunks import chunked_map
from shfit._internal.optx import result_name
from shfit.core.sh import fibonacci_rule, sh_basis
from shfit.core.volume import Volume, default_step, is_concrete
from shfit.fields.base import Exact
from shfit.fields.poly import GramFactor, factor_batched, solve_batched
from shfit.render.image import Camera, TransferImages, relight, transfer_images
from shfit.scene.phase import check_g, effective_light, hg, phase_light
from shfit.transport.march import DEFAULT_RAY_CHUNK, check_chunk, march_record, segment, setup_rays
from shfit.transport.visibility import transmittance

from ._checks import check_image

# The density's public names, importable from this module's old path
# (experiments/bench_inverse.py); their home is `shfit.inverse.density`.
from .density import ADAM_BETAS as ADAM_BETAS
from .density import ADAM_EPS as ADAM_EPS
from .density import DEFAULT_TRANSFER_DIRECTIONS as DEFAULT_TRANSFER_DIRECTIONS
from .density import DEFAULT_TRANSFER_RESOLUTION as DEFAULT_TRANSFER_RESOLUTION
from .density import MIN_LEVEL_RESOLUTION as MIN_LEVEL_RESOLUTION
from .density import TRANSFER_MODES as TRANSFER_MODES
from .density import DensityFit as DensityFit
from .density import DensityState as DensityState
from .density import default_schedule as default_schedule
from .density import fit_density as fit_density
from .density import image_loss as image_loss
from .density import transfer_grid as transfer_grid
from .density import volume_mass as volume_mass

__all__ = [
    "LightFit",
    "SunDirFit",
    "fit_light",
    "bounce_images",
    "forward_image",
    "phase_columns",
    "sun_channel_image",
    "with_sun_channel",
    "RIDGE_ULPS",
    "SUN_SCAN_DIRECTIONS",
    "SUN_MAX_STEPS",
    "SUN_TOL",
]

#: The light fit's ridge in units of the dtype's machine epsilon, relative to
#: ``trace / K`` of the equilibrated Gram (module docstring): 16 eps = 1.9e-6 in float32.
RIDGE_ULPS = 16.0
#: The sun direction's starting guess when none is given: the best-fitting (smallest
#: variable-projection residual) of this many Fibonacci directions, ~sqrt(4π/32) = 36
#: degrees apart (the farthest point of the sphere is ~22 degrees from one of them).
SUN_SCAN_DIRECTIONS = 32
#: Levenberg-Marquardt steps on the sun direction (the steps taken: ``num_steps`` in
#: experiments/results/bench_inverse.json, ``light.sun.rows``).
SUN_MAX_STEPS = 40
#: Levenberg-Marquardt's rtol = atol on the chart coordinates (radians near the guess)
#: and on the relative residual: 1e-5 rad = 6e-4 degrees, above float32's resolution
#: of the residual (~eps32 / sigma_min, `SunDirFit.direction_sensitivity`).
SUN_TOL = 1e-5
#: Points per chunk of the sun's shadow march (`shfit.transport.visibility.transmittance`'s
#: ``chunk``): one direction per point, so a chunk is this many rays in flight.
SUN_MARCH_CHUNK = 1024


# --------------------------------------------------------------------------------------
# Light


@dataclasses.dataclass(frozen=True)
class SunDirFit:
    """The sun-direction solve of `fit_light` (``fit_sun_dir=True``; module docstring).

    Attributes:
        init_dir: the starting guess (unit, towards the sun).
        init_rule: ``"given"`` (``sun_dir=``) or ``"scan"`` (the best of
            `SUN_SCAN_DIRECTIONS` Fibonacci directions).
        num_steps: Levenberg-Marquardt steps taken; result: optimistix's result name.
        residual_init, residual: relative weighted RMS residual of the variable-projection
            problem at the guess and at the solution.
        moved_deg: angle between the guess and the solution (degrees).
        sigma_min: smallest singular value of the projected residual's Jacobian in the
            chart at the solution (per radian).
        wall_s: seconds of the scan and the solve.
    """

    init_dir: tuple
    init_rule: str
    num_steps: int
    result: str
    residual_init: float
    residual: float
    moved_deg: float
    sigma_min: float
    wall_s: float

    def direction_sensitivity(self, rel_data_error: float) -> float:
        """First-order bound on the direction's error (radians) for a relative weighted
        data error ``||db|| / ||b||``: ``rel_data_error / sigma_min`` (the projected
        residual moves by at most the data error; Golub-Pereyra)."""
        return float(rel_data_error / self.sigma_min) if self.sigma_min > 0 else math.inf


class LightFit(eqx.Module):
    """The light recovered by `fit_light`.

    Attributes:
        light_sh: ``(K, 3)`` SH coefficients in `shfit.core.sh.sh_basis` order.
        sun_strength: ``(3,)`` RGB irradiance of the direct sun when the transfer
            images carry a sun channel (``has_sun``), else ``None``.
        cond: 2-norm condition number of the equilibrated Gram ``X^T X`` (the largest
            over the channels when each has its own design).
        ridge: the relative ridge used (see the module docstring).
        residual: relative RMS image residual ``||X l - b|| / ||b||`` (weighted).
        column_norms: ``(K,)`` or ``(3, K)`` ``sqrt(diag(G))``, the equilibration
            (``z = column_norms * l`` are the coordinates the bound is stated in); one
            more entry (last) for the sun's column.
        sun_dir: ``(3,)`` unit vector towards the sun: the recovered one
            (``fit_sun_dir=True``), the given one with a sun channel, else ``None``.
        sun_fit: how the direction was recovered (`SunDirFit`), or ``None``.
    """

    light_sh: Float[Array, "K 3"]
    sun_strength: Array | None
    cond: float = eqx.field(static=True)
    ridge: float = eqx.field(static=True)
    residual: float = eqx.field(static=True)
    column_norms: Array
    sun_dir: Array | None = None
    sun_fit: SunDirFit | None = eqx.field(static=True, default=None)

    @property
    def bands(self) -> int:
        return int(round(math.sqrt(self.light_sh.shape[0])))

    def error_bound(self, rel_data_error: float) -> float:
        """The perturbation bound ``||dz|| / ||z|| <= sqrt(cond) * ||db|| / ||b||`` for a
        relative data error ``||db|| / ||b||`` (equilibrated coordinates)."""
        return float(math.sqrt(self.cond) * rel_data_error)


@jax.jit
def _light_normal_equations(P, t_far, Y, albedo, b, bg, w):
    """Per-channel design ``X_c = albedo_c P + bg T_far Y``, pixel weights ``w``: Grams
    ``X^T W X`` ``(3, K, K)``, right-hand sides ``X^T W b`` ``(3, K)``."""
    hi = jax.lax.Precision.HIGHEST

    def one(a, bc):
        X = a * P + bg * t_far[:, None] * Y
        Xw = X * w[:, None]
        return jnp.matmul(Xw.T, X, precision=hi), jnp.matmul(Xw.T, bc, precision=hi)

    return jax.vmap(one, in_axes=(0, 1))(albedo, b)


#: Pixels per chunk of `phase_columns` (its per-pixel ``K x K`` effective-light matrix:
#: 4096 x 25 x 25 floats = 10 MB at 5 bands).
PHASE_CHUNK = 4096


def phase_columns(P: Float[Array, "N K"], dirs: Float[Array, "N 3"], phase_g: float,
                  bands: int) -> Float[Array, "N K"]:
    """The phase-folded SH columns of transfer ``P`` (module docstring, "Phase and
    bounces"): ``X_i(p) = Σ_k P_k(p) E_{ki}(d_p)``, so that ``X @ l`` is the image's
    in-scattering ``Σ_k P_k l'_k(d)`` under HG ``phase_g`` (``P`` itself when ``g = 0``).
    Chunked over pixels (`PHASE_CHUNK`)."""
    g = check_g(phase_g)
    if g == 0.0:
        return P
    K = bands * bands
    dt = P.dtype
    M = 4 * math.pi * phase_light(jnp.eye(K, dtype=dt), g, bands)  # (K, Kp, K_light)
    return _phase_columns(P, dirs.astype(dt), M)


@jax.jit
def _phase_columns(P, dirs, M):
    def one(Pc, dc):
        return jnp.einsum("nk,nki->ni", Pc, effective_light(M, dc),
                          precision=jax.lax.Precision.HIGHEST)

    return chunked_map(one, P, min(PHASE_CHUNK, P.shape[0]), dirs)


def _check_extra(ti: TransferImages, extra_images) -> tuple:
    """``extra_images`` as a tuple of ``(TransferImages, g)`` of ``ti``'s view, bands and
    sun channel (`fit_light`)."""
    out = []
    for i, item in enumerate(extra_images):
        if not (isinstance(item, tuple | list) and len(item) == 2
                and isinstance(item[0], TransferImages)):
            raise ValueError(f"extra_images[{i}]: expected (TransferImages, phase_g)")
        tx, gx = item
        if tx.transfer.shape != ti.transfer.shape or tx.has_sun != ti.has_sun:
            raise ValueError(f"extra_images[{i}]: transfer images of shape"
                             f" {tx.transfer.shape} (sun channel: {tx.has_sun}); expected"
                             f" the view's {ti.transfer.shape} (sun channel: {ti.has_sun})")
        out.append((tx, check_g(gx, f"extra_images[{i}] phase_g")))
    return tuple(out)


def _design(ti: TransferImages, bands: int, background: bool, sun_dir, phase_g,
            extra=()):
    """Columns ``P`` (in-scattering, per unit albedo: the phase-folded SH columns of the
    single scattering and of every ``extra`` part, summed) and ``Y`` (background, per
    unit ``T_far``) of the design; with a sun channel one more column each (the sun's
    ``Σ_parts 4π p_g(s·d) P_sun`` and, since a directional sun is not seen in the sky,
    zero)."""
    K = bands * bands
    C = ti.transfer.shape[-1]
    dt = ti.transfer.dtype
    d = ti.dirs.reshape(-1, 3).astype(dt)
    parts = ((ti, phase_g),) + tuple(extra)
    P = sum(phase_columns(tx.transfer.reshape(-1, C)[:, :K], d, gx, bands)
            for tx, gx in parts)
    Y = sh_basis(d, bands)
    if ti.has_sun:
        mu = d @ jnp.asarray(sun_dir, dt)
        col = sum(tx.transfer.reshape(-1, C)[:, K] * (4 * math.pi * hg(mu, gx))
                  for tx, gx in parts)
        P = jnp.concatenate([P, col[:, None]], axis=1)
        Y = jnp.concatenate([Y, jnp.zeros((Y.shape[0], 1), dt)], axis=1)
    return P, ti.t_far.reshape(-1).astype(dt), Y, jnp.broadcast_to(ti.albedo, (3,)).astype(dt), \
        jnp.asarray(1.0 if background else 0.0, dt)


def bounce_images(volume: Volume, bounces, camera: Camera, *, phase_g: float = 0.0,
                  sun=None, **kw) -> tuple:
    """A view's bounce light as `fit_light`'s ``extra_images``: the transfer images of a
    `shfit.fields.multiscatter.Bounces`' ``diffuse`` grid (with ``g = 0``) and, when it
    has one, its ``forward`` grid (with ``phase_g``, the bounces' own), as
    `shfit.render.image.ms_image` renders them (``kw``: `transfer_images`' step,
    occupancy ...; ``sun``: the direct sun whose channel the grids carry)."""
    from shfit.fields.multiscatter import ms_fields

    K = int(bounces.diffuse.shape[-1]) - int(sun is not None)
    bands = int(round(math.sqrt(K)))
    out = []
    for grid, g in ((bounces.diffuse, 0.0), (bounces.forward, check_g(phase_g))):
        if grid is None:
            continue
        sky, sun_T = ms_fields(volume, grid, bands, sun=sun)
        out.append((transfer_images(volume, sky, camera, sun=sun, sun_field=sun_T, **kw),
                    float(g)))
    return tuple(out)


def forward_image(ti: TransferImages, light_sh, *, phase_g: float = 0.0, sun=None,
                  extra_images=(), background="light") -> Float[Array, "H W 3"]:
    """The image `fit_light` models, as the renderer makes it: ``ti`` relit under HG
    ``phase_g`` (`shfit.render.image.relight`, with the background) plus each
    ``(TransferImages, g)`` of ``extra_images`` (the bounces) relit with its own phase
    and no background, each part's in-scattering clamped at zero as the run clamps
    it."""
    img = relight(ti, light_sh, background=background, phase_g=phase_g, sun=sun)
    for tx, gx in _check_extra(ti, extra_images):
        img = img + relight(tx, light_sh, background=None, phase_g=gx, sun=sun)
    return img


def fit_light(image: Float[Array, "H W 3"], volume: Volume | None,
              field_or_transfer_images, camera: Camera, *, bands: int | None = None,
              ridge: float | None = None, background: bool = True,
              weights: Float[Array, "H W"] | None = None, sun_dir=None,
              phase_g: float = 0.0, fit_sun_dir: bool = False,
              sun_step: float | None = None, extra_images=()) -> LightFit:
    """Recover SH environment lighting from one image of a known medium.

    Args:
        image: ``(H, W, 3)`` linear HDR radiance of the view ``camera`` (e.g. an EXR).
        volume: the medium (needed when a field is given; ignored for transfer images).
        field_or_transfer_images: a `shfit.fields.base.TransferField` (its transfer images
            are rendered here with `shfit.render.image.transfer_images`) or precomputed
            `shfit.render.image.TransferImages` of this view.
        camera: the view (its size must match ``image``).
        bands: SH bands of the light (default: the field's / the transfer images');
            checked against them.
        ridge: relative ridge (see the module docstring); default
            ``RIDGE_ULPS * eps(dtype)``.
        background: include the background ``T_far Y(d) . l`` in the model (the image
            shows the SH light's own sky); ``False``: the image has a black background
            (rendered with ``background=None``).
        weights: ``(H, W)`` non-negative pixel weights of the least-squares problem
            (default: all one). ``1 - T_far`` (the cloud's coverage) discounts the
            sky pixels: the SH background ``Y(d) . l`` models a band-limited sky, and a
            real sky's cone of view, fitted with few bands, pulls ``l`` away from the
            map's projection (experiments/bench_inverse.py; ``light.rows`` of
            experiments/results/bench_inverse.json).
        phase_g: the HG asymmetry the image was rendered with (module docstring, "Phase
            and bounces"): the SH columns are the phase-folded transfer images
            (`phase_columns`), and the sun's column is ``4π p(s·d)`` times its channel.
        sun_dir: with transfer images that carry a direct sun's channel
            (`shfit.render.image.transfer_images(..., sun=...)`), the sun's strength (RGB)
            is one more linear unknown; ``sun_dir`` (towards the sun) is needed when any
            part's phase is not isotropic.
        extra_images: further light paths of the same view, each ``(TransferImages,
            phase_g)`` (the bounces: the transfer images of
            `shfit.fields.multiscatter.ms_fields`'s fields, the diffuse part with
            ``g = 0``, the forward part with the run's ``g``), with the sun channel
            exactly when ``field_or_transfer_images`` has one; their folded columns add to
            the design (`forward_image` is the model's image). Not with
            ``fit_sun_dir`` (their sun channel is of one direction).
        fit_sun_dir: also recover the direct sun's *direction* (module docstring, "Sun
            direction"): ``volume`` is needed (the sun's transmittance is marched for
            each candidate direction), a sun channel of the transfer images is
            ignored, and ``sun_dir`` is the starting guess (``None``: the best of a
            coarse scan of `SUN_SCAN_DIRECTIONS` directions). The transfer images
            must have been rendered with the default camera step and occupancy (their
            samples are re-marched here).
        sun_step: (``fit_sun_dir``) the sun's shadow-march step in world units
            (default: the field's ``step`` for `shfit.fields.base.Exact`, which is what
            `shfit.render.image.transfer_images` marches the sun with, else
            `shfit.core.volume.default_step`).

    Returns:
        `LightFit` (``light_sh (K, 3)``, ``sun_strength``, ``cond``, ``ridge``,
        ``residual``, ``sun_dir``, ``sun_fit``).
    """
    img = check_image(image, camera)
    ti = _light_transfer_images(field_or_transfer_images, volume, camera)
    if not isinstance(fit_sun_dir, bool):
        raise ValueError(f"fit_sun_dir={fit_sun_dir!r}: expected True or False")
    if fit_sun_dir:
        ti, sun_step = _sun_dir_inputs(ti, volume, field_or_transfer_images, sun_step)
    elif sun_step is not None:
        raise ValueError("sun_step=...: only used with fit_sun_dir=True")
    K = ti.transfer.shape[-1] - int(ti.has_sun)
    have = int(round(math.sqrt(K)))
    if have * have != K or K < 1:
        raise ValueError(f"field_or_transfer_images: {K} channels is not an SH count (L*L)")
    phase_g = check_g(phase_g)
    if fit_sun_dir and len(extra_images):
        raise ValueError("extra_images with fit_sun_dir=True: the bounces' sun channel is"
                         " of one sun direction (recover the direction without them)")
    extra = _check_extra(ti, extra_images)
    if ti.has_sun and sun_dir is None and any(gx != 0.0 for _, gx in ((ti, phase_g),) + extra):
        raise ValueError(f"phase_g={phase_g}: the sun's column needs sun_dir=...")
    dir_known = sun_dir is not None or fit_sun_dir
    if sun_dir is not None:
        sun_dir = _unit_sun_dir(sun_dir)
    elif not fit_sun_dir:
        sun_dir = np.array([0.0, 0.0, 1.0])  # unused by an isotropic phase
    if bands is not None and int(bands) != have:
        raise ValueError(f"bands={bands}: the transfer images have {have} bands ({K}"
                         " coefficients)")
    dt = ti.transfer.dtype
    if ridge is None:
        ridge = RIDGE_ULPS * float(jnp.finfo(dt).eps)
    if not (isinstance(ridge, int | float) and math.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"ridge={ridge!r}: expected a finite number >= 0")
    b = jnp.asarray(img.reshape(-1, 3), dt)
    w = _pixel_weights(weights, camera, b.shape[0], dt)
    sun_fit = None
    if fit_sun_dir:
        sun_dir, sun_fit, ti = _fit_sun_direction(
            volume, camera, ti, have, b, w, background, float(phase_g), sun_dir, sun_step)
    P, t_far, Y, albedo, bg = _design(ti, have, background, sun_dir, phase_g, extra)
    coeffs, cond, r_used, norms = _solve_light(P, t_far, Y, albedo, b, bg, w, ridge)
    pred = albedo * (P @ coeffs) + bg * t_far[:, None] * (Y @ coeffs)
    sw = jnp.sqrt(w)[:, None]
    den = jnp.linalg.norm(sw * b)
    res = float(jnp.linalg.norm(sw * (pred - b)) / jnp.where(den > 0, den, 1.0))
    sun = coeffs[K] if ti.has_sun else None
    s_out = jnp.asarray(sun_dir, dt) if ti.has_sun and dir_known else None
    return LightFit(coeffs[:K], sun, float(cond), float(r_used), res, norms, s_out, sun_fit)


def _unit_sun_dir(sun_dir) -> np.ndarray:
    """``sun_dir`` as a unit float64 3-vector (checked: finite, non-zero)."""
    s = np.asarray(sun_dir, np.float64)
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.linalg.norm(s) == 0:
        raise ValueError(f"sun_dir={sun_dir!r}: expected a non-zero 3-vector")
    return s / np.linalg.norm(s)


def _light_transfer_images(field_or_transfer_images, volume, camera) -> TransferImages:
    """`fit_light`'s transfer images: the given ones (checked against the camera's size)
    or those of a field, rendered here."""
    if isinstance(field_or_transfer_images, TransferImages):
        ti = field_or_transfer_images
        if ti.transfer.shape[:2] != (camera.height, camera.width):
            raise ValueError(f"field_or_transfer_images: transfer images of shape"
                             f" {ti.transfer.shape[:2]} do not match the camera's"
                             f" {(camera.height, camera.width)}")
        return ti
    if volume is None:
        raise ValueError("volume=None: a volume is needed to render the transfer"
                         " images of a field")
    return transfer_images(volume, field_or_transfer_images, camera)


def _sun_dir_inputs(ti, volume, field_or_transfer_images, sun_step):
    """``fit_sun_dir=True``: ``ti`` without a sun channel (it is re-marched for each
    candidate direction) and the sun's shadow-march step (`fit_light`'s ``sun_step``)."""
    if volume is None:
        raise ValueError("fit_sun_dir=True: volume=None; the sun's transmittance is"
                         " marched through the volume for each candidate direction")
    if ti.has_sun:  # the channel of another direction: re-marched below
        ti = TransferImages(ti.transfer[..., :-1], ti.t_far, ti.dirs, ti.albedo,
                            ti.samples, False)
    if sun_step is None and isinstance(field_or_transfer_images, Exact):
        sun_step = field_or_transfer_images.step
    try:
        sun_step = default_step(volume, sun_step)
    except ValueError as e:
        raise ValueError(f"sun_step: {e}") from None
    return ti, sun_step


def _pixel_weights(weights, camera: Camera, n: int, dt):
    """`fit_light`'s ``weights`` as ``(n,)`` values of ``dt`` (default: all one)."""
    if weights is None:
        return jnp.ones(n, dt)
    w = np.asarray(weights, np.float64)
    if w.shape != (camera.height, camera.width) or not np.all(np.isfinite(w)) \
            or np.any(w < 0) or not np.any(w > 0):
        raise ValueError(f"weights: expected finite (height, width) ="
                         f" {(camera.height, camera.width)} values >= 0, not all zero;"
                         f" got shape {w.shape}")
    return jnp.asarray(w.reshape(-1), dt)


def _solve_light(P, t_far, Y, albedo, b, bg, w, ridge):
    """The light's weighted least squares (module docstring): ``(coeffs (C, 3), cond,
    ridge used, column norms)``, one factor for a grey albedo, else one per channel."""
    G, rhs = _light_normal_equations(P, t_far, Y, albedo, b, bg, w)
    grey = bool(np.all(np.asarray(albedo) == np.asarray(albedo)[0]))
    if grey:  # one factor for the three channels
        gram = GramFactor.factor(G[0], ridge)
        return gram.solve(rhs.T), gram.cond, gram.ridge, jnp.sqrt(jnp.diagonal(G[0]))
    grams = factor_batched(G, ridge)  # one factor per channel
    coeffs = solve_batched(grams, rhs[..., None])[..., 0].T
    return coeffs, jnp.max(grams.cond), jnp.max(grams.ridge), \
        jnp.sqrt(jnp.diagonal(G, axis1=1, axis2=2))


# --------------------------------------------------------------------------------------
# The sun's direction (variable projection, Levenberg-Marquardt)


def _camera_samples(volume: Volume, camera: Camera):
    """The view's shading samples as `shfit.render.image.transfer_images` records them (the
    default step and occupancy; `shfit.transport.march.march_record`, the samples with
    ``w_n > 0``, padded to a multiple of `SUN_MARCH_CHUNK`): pixel index ``(M,)``,
    midpoint ``(M, 3)``, weight ``(M,)``."""
    h = default_step(volume, None)
    dt = volume.density.dtype
    chunk = check_chunk("chunk", DEFAULT_RAY_CHUNK, camera.width * camera.height)
    rays = setup_rays(volume, camera, h, None, chunk)
    h_arr = jnp.asarray(h, dt)
    pix, steps, ws = [], [], []
    for c0 in range(0, rays.o.shape[0], chunk):
        sl = slice(c0, c0 + chunk)
        _, w_buf, i_buf, count = march_record(volume, rays.o[sl], rays.d[sl],
                                              rays.t_start[sl], rays.t_end[sl], h_arr,
                                              rays.max_steps)
        w_np, cnt = np.asarray(w_buf), np.asarray(count)
        r, k = np.nonzero(np.arange(w_np.shape[1])[None, :] < cnt[:, None])
        pix.append(r + c0)
        steps.append(np.asarray(i_buf)[r, k])
        ws.append(w_np[r, k])
    pix, steps, ws = np.concatenate(pix), np.concatenate(steps), np.concatenate(ws)
    keep = pix < rays.n_pix
    pix, steps, ws = pix[keep], steps[keep], ws[keep]
    if pix.size == 0:
        raise ValueError("fit_sun_dir=True: the volume covers no pixel of the camera"
                         " (no sample to shade with the sun)")
    # Padded to whole march chunks (static shapes: views of one size share the
    # compiled solve); padded samples repeat the first one with weight 0.
    pad = (-pix.size) % SUN_MARCH_CHUNK
    pix = np.concatenate([pix, np.full(pad, pix[0])])
    steps = np.concatenate([steps, np.full(pad, steps[0])])
    ws = np.concatenate([ws, np.zeros(pad, ws.dtype)])
    pj = jnp.asarray(pix)
    x, _, _ = segment(rays.o[pj], rays.d[pj], rays.t_start[pj], rays.t_end[pj],
                      jnp.asarray(steps, dt), h_arr)
    return pj, x, jnp.asarray(ws, dt)


def sun_channel_image(volume: Volume, camera: Camera, sun_dir, *,
                      step: float | None = None) -> Float[Array, "H W"]:
    """The direct sun's transfer channel of a view, ``1/(4π) Σ_n w_n T(x_n → sun)``
    per pixel (what `shfit.render.image.transfer_images` appends with ``sun=`` and a
    `shfit.transport.sun.SunExact` of shadow-march step ``step``; the camera samples of the
    default step and occupancy): ``(H, W)``. With `with_sun_channel` it relights a
    view under a sun of another direction without re-rendering the SH channels."""
    s = _unit_sun_dir(sun_dir)
    pix, x, ws = _camera_samples(volume, camera)
    T = transmittance(volume, x, jnp.asarray(s[None], x.dtype), step=step,
                      chunk=SUN_MARCH_CHUNK)[:, 0]
    U = jax.ops.segment_sum(ws * T, pix, num_segments=camera.height * camera.width)
    return (U / (4 * math.pi)).reshape(camera.height, camera.width)


def with_sun_channel(ti: TransferImages, channel: Float[Array, "H W"]) -> TransferImages:
    """``ti`` with its sun channel (if any) replaced by ``channel`` (``has_sun``)."""
    c = jnp.asarray(channel, ti.transfer.dtype)
    if c.shape != ti.t_far.shape:
        raise ValueError(f"channel: shape {c.shape}; expected the images' {ti.t_far.shape}")
    base = ti.transfer[..., :-1] if ti.has_sun else ti.transfer
    return TransferImages(jnp.concatenate([base, c[..., None]], axis=-1), ti.t_far, ti.dirs,
                          ti.albedo, ti.samples, True)


def _tangent_frame(s0):
    """Two unit vectors orthogonal to the unit ``s0`` and to each other (numpy)."""
    a = np.eye(3)[int(np.argmin(np.abs(s0)))]
    e1 = a - (a @ s0) * s0
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(s0, e1)


class _SunProblem(eqx.Module):
    """The sun direction's variable-projection residuals (module docstring) as a PyTree
    for optimistix: for a direction ``s(u)`` (the gnomonic chart at the guess ``s0``,
    ``s = normalise(s0 + u_0 e_1 + u_1 e_2)``) the sun's channel ``U(s)`` is marched, the
    SH light and the sun's strength are the weighted least-squares solution with that
    column (one QR per channel), and the residuals
    are ``sqrt(w) (X l - b) / ||sqrt(w) b||`` (`residual_of`)."""

    volume: Volume
    pix: Array  # (M,) samples' pixels
    x: Array  # (M, 3) sample midpoints
    ws: Array  # (M,) sample weights
    P: Array  # (N, K) transfer images (SH channels)
    t_far: Array
    Y: Array  # (N, K) background basis
    dirs: Array  # (N, 3)
    albedo: Array  # (3,)
    b: Array  # (N, 3)
    bg: Array
    w: Array  # (N,) pixel weights
    s0: Array
    e1: Array
    e2: Array
    scale: Array  # residual scale (1 / the Jacobian's largest singular value at s0)
    g: float = eqx.field(static=True)
    step: float = eqx.field(static=True)
    n_steps: int = eqx.field(static=True)

    def direction(self, u):
        v = self.s0 + u[0] * self.e1 + u[1] * self.e2
        return v / jnp.linalg.norm(v)

    def sun_channel(self, T):
        """``U = 1/(4π) Σ_n w_n T(x_n → sun)`` per pixel from ``T (M, ...)``."""
        ws = self.ws.reshape(self.ws.shape + (1,) * (T.ndim - 1))
        return jax.ops.segment_sum(ws * T, self.pix, num_segments=self.P.shape[0]) \
            / (4 * math.pi)

    def march(self, dirs):
        return transmittance(self.volume, self.x, dirs, step=self.step,
                             max_steps=self.n_steps, chunk=SUN_MARCH_CHUNK)

    def residual_of(self, U, s):
        """The projected residual ``(I - Q Q^T) b_w / ||b_w||`` of each channel (``Q``
        from a QR of the weighted design ``X_w``): the weighted least-squares residual
        for that sun column, with round-off ``~eps ||b||``. (The normal equations'
        solution would leave ``~cond(G) eps`` in it, which in float32 stalls the solve
        short of the truth; a ridge's rows would add its penalty, which depends on the
        direction through the column's norm, and bias it. The final solve at the
        recovered direction is `fit_light`'s own, ridge included.)"""
        dt = self.P.dtype
        col = U * 4 * math.pi * hg(self.dirs @ s, self.g)
        P = jnp.concatenate([self.P, col[:, None]], axis=1)
        Y = jnp.concatenate([self.Y, jnp.zeros((self.Y.shape[0], 1), dt)], axis=1)
        sw = jnp.sqrt(self.w)
        hi = jax.lax.Precision.HIGHEST

        def one(a, bc):
            q, _ = jnp.linalg.qr(sw[:, None] * (a * P + self.bg * self.t_far[:, None] * Y))
            bw = sw * bc
            return bw - jnp.matmul(q, jnp.matmul(q.T, bw, precision=hi), precision=hi)

        r = jax.vmap(one, in_axes=(0, 1), out_axes=1)(self.albedo, self.b)
        den = jnp.linalg.norm(sw[:, None] * self.b)
        return (r / jnp.where(den > 0, den, 1.0)).reshape(-1)

    def __call__(self, u, args=None):
        s = self.direction(u)
        return self.scale * self.residual_of(self.sun_channel(self.march(s[None])[:, 0]), s)


@eqx.filter_jit
def _scan_residuals(problem: _SunProblem, cands):
    """Relative residual norm of each candidate direction ``cands (D, 3)``: ``(D,)``."""
    U = problem.sun_channel(problem.march(cands))  # (N, D)
    return jax.vmap(lambda u, s: jnp.linalg.norm(problem.residual_of(u, s)),
                    in_axes=(1, 0))(U, cands)


@eqx.filter_jit
def _sun_solve(problem: _SunProblem):
    solver = optx.LevenbergMarquardt(rtol=SUN_TOL, atol=SUN_TOL)
    u0 = jnp.zeros(2, problem.P.dtype)
    return optx.least_squares(problem, solver, u0, max_steps=SUN_MAX_STEPS, throw=False)


@eqx.filter_jit
def _sun_jacobian(problem: _SunProblem, u):
    return jax.jacfwd(problem)(u)


@eqx.filter_jit
def _sun_residual_norm(problem: _SunProblem, u):
    return jnp.linalg.norm(problem(u))


def _fit_sun_direction(volume, camera, ti, bands, b, w, background, g, init, step):
    """Recover the sun's direction (module docstring): returns the unit direction
    (numpy), the `SunDirFit` and ``ti`` with the sun's channel at that direction."""
    t0 = time.perf_counter()
    if not is_concrete(volume.density):
        raise ValueError("fit_sun_dir=True needs a concrete volume")
    dt = ti.transfer.dtype
    vol = Volume(jnp.asarray(volume.density, dt), jnp.asarray(volume.bbox_min, dt),
                 jnp.asarray(volume.bbox_max, dt), volume.sigma_scale, volume.albedo)
    pix, x, ws = _camera_samples(vol, camera)
    P, t_far, Y, albedo, bg = _design(ti, bands, background, None, g)
    diag = float(np.linalg.norm(np.asarray(vol.extent, np.float64)))
    n_steps = max(1, int(math.ceil(diag / step)))

    def problem_at(s0, scale=1.0):
        e1, e2 = _tangent_frame(s0)
        return _SunProblem(vol, pix, x, ws, P, t_far, Y, ti.dirs.reshape(-1, 3).astype(dt),
                           albedo, b, bg, w, jnp.asarray(s0, dt), jnp.asarray(e1, dt),
                           jnp.asarray(e2, dt), jnp.asarray(scale, dt), g, float(step),
                           n_steps)

    def sigma(problem, u):
        J = np.asarray(_sun_jacobian(problem, u), np.float64)
        return np.linalg.svd(J, compute_uv=False) if np.all(np.isfinite(J)) \
            else np.array([math.nan])

    if init is None:
        cands = fibonacci_rule(SUN_SCAN_DIRECTIONS, dt)[0]
        probe = problem_at(np.array([0.0, 0.0, 1.0]))
        r = np.asarray(_scan_residuals(probe, cands), np.float64)
        s0, rule = np.asarray(cands[int(np.nanargmin(r))], np.float64), "scan"
    else:
        s0, rule = np.asarray(init, np.float64), "given"
    s0 = s0 / np.linalg.norm(s0)
    u0 = jnp.zeros(2, dt)
    # Scaled so the Jacobian is O(1) at the guess: the relative residual moves by only
    # ~1e-3-1e-2 per radian, and Levenberg-Marquardt's first damping (1) would
    # otherwise take a step below its tolerance and stop there.
    s_max = float(sigma(problem_at(s0), u0)[0])
    scale = 1.0 / s_max if np.isfinite(s_max) and s_max > 0 else 1.0
    problem = problem_at(s0, scale)
    r0 = float(_sun_residual_norm(problem, u0)) / scale
    sol = _sun_solve(problem)
    u = jax.block_until_ready(sol.value)
    s = problem.direction(u)
    r1 = float(_sun_residual_norm(problem, u)) / scale
    if not (np.isfinite(r1) and r1 <= r0):  # never worse than the guess
        u, s, r1 = u0, jnp.asarray(s0, dt), r0
    s_np = np.asarray(s, np.float64)
    s_np = s_np / np.linalg.norm(s_np)
    # Sensitivity in the solution's own chart (at u = 0 the chart's coordinates are
    # radians on the sphere to first order), unscaled.
    sig = sigma(problem_at(s_np), u0)
    U = problem.sun_channel(problem.march(jnp.asarray(s_np[None], dt))[:, 0])
    ti_sun = with_sun_channel(ti, U.reshape(ti.t_far.shape))
    moved = math.degrees(math.acos(float(np.clip(s_np @ s0, -1.0, 1.0))))
    info = SunDirFit(tuple(float(v) for v in s0), rule, int(sol.stats["num_steps"]),
                     result_name(sol.result), r0, r1, moved, float(sig[-1]),
                     time.perf_counter() - t0)
    return s_np, info, ti_sun

