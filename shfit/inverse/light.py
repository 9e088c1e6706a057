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

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from shfit.core.volume import Volume, default_step
from shfit.fields.base import Exact
from shfit.fields.poly import GramFactor, factor_batched, solve_batched
from shfit.render.image import Camera, TransferImages, relight, transfer_images
from shfit.scene.phase import check_g

from ._checks import check_image
from .columns import PHASE_CHUNK as PHASE_CHUNK
from .columns import _check_extra, _design, _unit_sun_dir
from .columns import phase_columns as phase_columns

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
from .sun import SUN_MARCH_CHUNK as SUN_MARCH_CHUNK
from .sun import SUN_MAX_STEPS as SUN_MAX_STEPS
from .sun import SUN_SCAN_DIRECTIONS as SUN_SCAN_DIRECTIONS
from .sun import SUN_TOL as SUN_TOL
from .sun import SunDirFit as SunDirFit
from .sun import _fit_sun_direction
from .sun import sun_channel_image as sun_channel_image
from .sun import with_sun_channel as with_sun_channel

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


# --------------------------------------------------------------------------------------
# Light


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
