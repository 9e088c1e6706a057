"""Inverse rendering: recover the light or the density of a scene from images.

Two problems, both through the forward model of `shfit.render.image` (docs/design.md,
"Physics and conventions"):

**Light from one image** (`fit_light`). For a known medium and camera the image is
linear in the SH light ``l`` ``(K, 3)``::

    I_c(p) = albedo_c * P(p) . l_c + T_far(p) * Y(d_p) . l_c

with ``P (H, W, K)`` the view's transfer images (`shfit.render.image.transfer_images`) and the
second term the background, the band-limited radiance of the same SH light seen through
the medium (``sh_basis(d) @ l``, exactly what `shfit.render.image.relight` composes with
``background="light"``). Keeping the background in the model (``background=True``, the
default) adds, for every pixel the cloud does not cover, a direct look at the sky
along the pixel's direction. Measured (12-16^3 blob, 3 bands, 40-90 degree views,
1% noise): the recovered light's error is 2.5-4.5x *smaller* with the background than
from the in-scattered light alone, although the equilibrated Gram's condition number is
2-10x *larger* (the sky pixels pin the few combinations of ``l`` visible in the view's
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
1e-4 in float32 and stalled the solve 0.5 degrees off), and optimistix's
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
float32 ulps of the residual over ``sigma_min`` (tests/test_inverse.py). Measured on
our reference render of a 32^3 cloud (experiments/bench_inverse.py, 64x64, 3 bands, the
sky's pixels discounted): 0.70 degrees from the scan's guess and from a guess 20
degrees off alike (the SH model's own bias against the full-frequency reference), the
strength to 5.5%, 0.87 degrees under 1% noise (first-order bound 8.8 degrees); a
held-out view relit with the recovered sky and sun, FLIP 0.0058.

**Density from several views** (`fit_density`). Gradient descent on the mean squared
image error over all views, through `shfit.render.image.render_image(..., differentiable=True)`
(a ``lax.scan`` march over every sample, reverse-mode differentiable in the density):

- *Transfer.* Shading needs the SH transfer of the *current* estimate. By default
  (``transfer="exact"``) it is the exact transfer (`shfit.transport.visibility.transfer_at`) of
  the current density at the voxel centres of a coarse grid (``min(level,
  transfer_resolution)^3``, 16^3 by default: `transfer_grid`), a `shfit.fields.base.DenseGrid`
  recomputed **and differentiated** every iteration: the gradient is the full one of
  the image loss (camera-ray attenuation, in-scattering weights and self-shadowing),
  up to the trilinear interpolation of the coarse transfer grid. ``transfer="fixed"``
  rebuilds the transfer at the level's own resolution every ``transfer_every``
  iterations and holds it fixed in between (no gradient through the shadowing). That
  is cheaper per iteration but measured unstable: with the shadowing held fixed, more
  density looks brighter, each rebuild then darkens the estimate and the loss jumps
  up; on an 8^3 blob at learning rate 0.2 the mass ran away to 16x the truth in 80
  iterations, where the exact mode converged (tests/test_inverse.py).
- *Positivity.* ``density = softplus(theta)``; the optimiser works on ``theta``.
- *Optimiser.* Adam (``beta = (0.9, 0.999)``, ``eps = 1e-8``, the values of Mitsuba 3's
  ``mi.ad.Adam`` and optax), written out in `_adam_step` (optax is not installed here;
  the same update as the Mitsuba tutorial's optimiser, so the comparison in
  ``experiments/bench_inverse.py`` is like for like).
- *Coarse to fine.* The default schedule halves the resolution down to at least
  `MIN_LEVEL_RESOLUTION` (32 -> 8, 16, 32), the iterations split evenly between the
  levels; a level starts from the previous ``theta`` trilinearly upsampled
  (``jax.image.resize``, cell-centred: the grid convention of docs/design.md), with a
  fresh Adam state.
- *Memory.* Each view's render and loss is wrapped in ``jax.checkpoint``: the backward
  pass recomputes one view's march at a time instead of keeping every view's residuals.
  Measured (experiments/bench_inverse.py, XLA's compiled memory analysis of the
  gradient step at 32^3, 32x32 views, 3 bands, a 16^3 transfer grid of 32 directions):
  1116 MiB of temporaries for 1 view, 1222 MiB for 4, *the same with and without* the
  checkpoint: the step's memory is the reverse-mode shadow march of the differentiated
  transfer grid (shared by the views; bounded by `DEFAULT_TRANSFER_RESOLUTION` and the
  directions), and each view adds ~36 MiB either way (why the checkpoint saves nothing
  at this size is not established), so 24 GiB holds hundreds of such views at 32^3.
- The camera-ray step is half a voxel of the current level and every ray is marched
  through the whole box (`shfit.render.image.full_occupancy`): empty space may fill in.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from shfit.core.sh import fibonacci_rule, sh_basis
from shfit.core.volume import Volume, default_step, is_concrete
from shfit.fields.base import DenseGrid, Exact
from shfit.fields.poly import GramFactor, factor_batched, solve_batched
from shfit.render.image import Camera, TransferImages, full_occupancy, render_image, transfer_images
from shfit.scene.lighting import Environment, project_sh
from shfit.scene.phase import hg
from shfit.transport.march import DEFAULT_RAY_CHUNK, check_chunk, march_record, segment, setup_rays
from shfit.transport.visibility import DEFAULT_STEP_VOXELS, transfer_at, transmittance

__all__ = [
    "LightFit",
    "SunDirFit",
    "DensityFit",
    "DensityState",
    "fit_light",
    "sun_channel_image",
    "with_sun_channel",
    "fit_density",
    "image_loss",
    "transfer_grid",
    "default_schedule",
    "volume_mass",
    "RIDGE_ULPS",
    "SUN_SCAN_DIRECTIONS",
    "SUN_MAX_STEPS",
    "SUN_TOL",
    "MIN_LEVEL_RESOLUTION",
    "TRANSFER_MODES",
    "DEFAULT_TRANSFER_RESOLUTION",
    "DEFAULT_TRANSFER_DIRECTIONS",
    "ADAM_BETAS",
    "ADAM_EPS",
]

#: The light fit's ridge in units of the dtype's machine epsilon, relative to
#: ``trace / K`` of the equilibrated Gram (module docstring): 16 eps = 1.9e-6 in float32.
RIDGE_ULPS = 16.0
#: Coarsest level of the default coarse-to-fine schedule.
MIN_LEVEL_RESOLUTION = 8
#: `fit_density`'s transfer modes (module docstring).
TRANSFER_MODES = ("exact", "fixed")
#: Largest edge of the differentiated transfer grid (``transfer="exact"``): 16^3 nodes
#: keep the reverse-mode shadow march (nodes x directions x steps residuals) at a few
#: hundred MB for a 32^3 density.
DEFAULT_TRANSFER_RESOLUTION = 16
#: Sphere directions of `fit_density`'s transfer (1/n quadrature error: ~2% at 128,
#: `shfit.transport.visibility`'s measured table).
DEFAULT_TRANSFER_DIRECTIONS = 128
#: Adam's moment decay rates and denominator epsilon (Mitsuba 3's and optax's defaults).
ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8
#: The sun direction's starting guess when none is given: the best-fitting (smallest
#: variable-projection residual) of this many Fibonacci directions, ~sqrt(4π/32) = 36
#: degrees apart (the farthest point of the sphere is ~22 degrees from one of them).
SUN_SCAN_DIRECTIONS = 32
#: Levenberg-Marquardt steps on the sun direction (measured: 5-12 from 20-25 degrees).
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


def _check_image(image, camera: Camera, name="image") -> np.ndarray:
    img = np.asarray(image)
    want = (camera.height, camera.width, 3)
    if img.shape != want:
        raise ValueError(f"{name}: shape {img.shape} does not match the camera's"
                         f" (height, width, 3) = {want}")
    if not np.all(np.isfinite(img)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return img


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


def _design(ti: TransferImages, bands: int, background: bool, sun_dir, phase_g):
    """Columns ``P`` (in-scattering, per unit albedo) and ``Y`` (background, per unit
    ``T_far``) of the design; with a sun channel one more column each (the sun's
    ``4π p(s·d) P_sun`` and, since a directional sun is not seen in the sky, zero)."""
    K = bands * bands
    C = ti.transfer.shape[-1]
    P = ti.transfer.reshape(-1, C)
    dt = P.dtype
    d = ti.dirs.reshape(-1, 3).astype(dt)
    Y = sh_basis(d, bands)
    if ti.has_sun:
        mu = d @ jnp.asarray(sun_dir, dt)
        P = jnp.concatenate([P[:, :K], P[:, K:] * (4 * math.pi * hg(mu, phase_g))[:, None]],
                            axis=1)
        Y = jnp.concatenate([Y, jnp.zeros((Y.shape[0], 1), dt)], axis=1)
    return P, ti.t_far.reshape(-1).astype(dt), Y, jnp.broadcast_to(ti.albedo, (3,)).astype(dt), \
        jnp.asarray(1.0 if background else 0.0, dt)


def fit_light(image: Float[Array, "H W 3"], volume: Volume | None,
              field_or_transfer_images, camera: Camera, *, bands: int | None = None,
              ridge: float | None = None, background: bool = True,
              weights: Float[Array, "H W"] | None = None, sun_dir=None,
              phase_g: float = 0.0, fit_sun_dir: bool = False,
              sun_step: float | None = None) -> LightFit:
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
            map's projection (measured in experiments/bench_inverse.py).
        sun_dir, phase_g: with transfer images that carry a direct sun's channel
            (`shfit.render.image.transfer_images(..., sun=...)`), the sun's strength (RGB) is
            one more linear unknown; its column is ``4π p(s·d)`` times that channel, so
            ``sun_dir`` (towards the sun) is needed when ``phase_g != 0``. The SH part
            is the isotropic one (``phase_g`` only enters the sun's column).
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
    img = _check_image(image, camera)
    if isinstance(field_or_transfer_images, TransferImages):
        ti = field_or_transfer_images
        if ti.transfer.shape[:2] != (camera.height, camera.width):
            raise ValueError(f"field_or_transfer_images: transfer images of shape"
                             f" {ti.transfer.shape[:2]} do not match the camera's"
                             f" {(camera.height, camera.width)}")
    else:
        if volume is None:
            raise ValueError("volume=None: a volume is needed to render the transfer"
                             " images of a field")
        ti = transfer_images(volume, field_or_transfer_images, camera)
    if not isinstance(fit_sun_dir, bool):
        raise ValueError(f"fit_sun_dir={fit_sun_dir!r}: expected True or False")
    if fit_sun_dir:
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
    elif sun_step is not None:
        raise ValueError("sun_step=...: only used with fit_sun_dir=True")
    K = ti.transfer.shape[-1] - int(ti.has_sun)
    have = int(round(math.sqrt(K)))
    if have * have != K or K < 1:
        raise ValueError(f"field_or_transfer_images: {K} channels is not an SH count (L*L)")
    if ti.has_sun and phase_g != 0.0 and sun_dir is None:
        raise ValueError(f"phase_g={phase_g}: the sun's column needs sun_dir=...")
    dir_known = sun_dir is not None or fit_sun_dir
    if sun_dir is not None:
        sd = np.asarray(sun_dir, np.float64)
        if sd.shape != (3,) or not np.all(np.isfinite(sd)) or np.linalg.norm(sd) == 0:
            raise ValueError(f"sun_dir={sun_dir!r}: expected a non-zero 3-vector")
        sun_dir = sd / np.linalg.norm(sd)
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
    if weights is None:
        w = jnp.ones(b.shape[:1], dt)
    else:
        w = np.asarray(weights, np.float64)
        if w.shape != (camera.height, camera.width) or not np.all(np.isfinite(w)) \
                or np.any(w < 0) or not np.any(w > 0):
            raise ValueError(f"weights: expected finite (height, width) ="
                             f" {(camera.height, camera.width)} values >= 0, not all zero;"
                             f" got shape {w.shape}")
        w = jnp.asarray(w.reshape(-1), dt)
    sun_fit = None
    if fit_sun_dir:
        sun_dir, sun_fit, ti = _fit_sun_direction(
            volume, camera, ti, have, b, w, background, float(phase_g), sun_dir, sun_step)
    P, t_far, Y, albedo, bg = _design(ti, have, background, sun_dir, float(phase_g))
    G, rhs = _light_normal_equations(P, t_far, Y, albedo, b, bg, w)
    grey = bool(np.all(np.asarray(albedo) == np.asarray(albedo)[0]))
    if grey:  # one factor for the three channels
        gram = GramFactor.factor(G[0], ridge)
        coeffs, cond, r_used = gram.solve(rhs.T), gram.cond, gram.ridge
        norms = jnp.sqrt(jnp.diagonal(G[0]))
    else:  # one factor per channel
        grams = factor_batched(G, ridge)
        coeffs = solve_batched(grams, rhs[..., None])[..., 0].T
        cond, r_used = jnp.max(grams.cond), jnp.max(grams.ridge)
        norms = jnp.sqrt(jnp.diagonal(G, axis1=1, axis2=2))
    pred = albedo * (P @ coeffs) + bg * t_far[:, None] * (Y @ coeffs)
    sw = jnp.sqrt(w)[:, None]
    den = jnp.linalg.norm(sw * b)
    res = float(jnp.linalg.norm(sw * (pred - b)) / jnp.where(den > 0, den, 1.0))
    sun = coeffs[K] if ti.has_sun else None
    s_out = jnp.asarray(sun_dir, dt) if ti.has_sun and dir_known else None
    return LightFit(coeffs[:K], sun, float(cond), float(r_used), res, norms, s_out, sun_fit)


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
    s = np.asarray(sun_dir, np.float64)
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.linalg.norm(s) == 0:
        raise ValueError(f"sun_dir={sun_dir!r}: expected a non-zero 3-vector")
    s = s / np.linalg.norm(s)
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
        solution would leave ``~cond(G) eps`` in it, measured 1e-4 in float32, which
        stalls the solve ~0.5 degrees from the truth; a ridge's rows would add its
        penalty, which depends on the direction through the column's norm, and bias
        it: measured 0.26 degrees. The final solve at the recovered direction is
        `fit_light`'s own, ridge included.)"""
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


_SUN_RESULTS = ("successful", "max_steps_reached", "nonlinear_max_steps_reached",
                "nonlinear_divergence", "singular", "breakdown", "stagnation", "nonfinite")


def _optx_result_name(result) -> str:
    for name in _SUN_RESULTS:
        item = getattr(optx.RESULTS, name, None)
        if item is not None and bool(result == item):
            return name
    return str(optx.RESULTS[result])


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
                     _optx_result_name(sol.result), r0, r1, moved, float(sig[-1]),
                     time.perf_counter() - t0)
    return s_np, info, ti_sun


# --------------------------------------------------------------------------------------
# Density


def volume_mass(volume: Volume) -> float:
    """``Σ density * voxel volume``: the medium's total density (world units)."""
    return float(jnp.sum(volume.density) * jnp.prod(volume.voxel_size))


def image_loss(volume: Volume, field, light, targets: Sequence[tuple[Camera, Array]], *,
               background: Environment | str | None = "light", step: float | None = None,
               checkpoint: bool = True) -> Array:
    """Mean squared image error over views, through the differentiable renderer.

    ``mean_v mean_pixels |render_image(volume, field, light, camera_v) - target_v|^2``
    (all three channels), every ray marched through the whole box
    (`shfit.render.image.full_occupancy`), each view under ``jax.checkpoint`` when
    ``checkpoint`` (memory of one view's reverse pass at a time). Differentiable in
    ``volume.density`` (with ``field`` held fixed) and in ``light``.
    """
    with jax.ensure_compile_time_eval():
        occ = full_occupancy(volume)
    # Only the density, the field and the light are traced through the checkpoint; the
    # box (which sets the step and the trip count) stays concrete.
    rest = (volume.bbox_min, volume.bbox_max, volume.sigma_scale, volume.albedo)
    total = jnp.zeros((), volume.density.dtype)
    for cam, tgt in targets:
        def one(dens, fld, lt, cam=cam, tgt=tgt):
            # The renderer reads the box with float() (step, trip count, ray
            # intervals): evaluate whatever does not depend on the traced arguments
            # eagerly, so it runs under jit and jax.checkpoint.
            with jax.ensure_compile_time_eval():
                vol = Volume(dens, *rest)
                img = render_image(vol, fld, lt, cam, background=background, step=step,
                                   occupancy=occ, differentiable=True)
            return jnp.mean(jnp.square(img - tgt))

        if checkpoint:
            one = jax.checkpoint(one)
        total = total + one(volume.density, field, light)
    return total / len(targets)


def transfer_grid(volume: Volume, resolution: int, bands: int, *,
                  directions: int = DEFAULT_TRANSFER_DIRECTIONS) -> DenseGrid:
    """The exact SH transfer of ``volume`` (`shfit.transport.visibility.transfer_at`, step half a
    voxel of the volume) at the voxel centres of a ``resolution^3`` grid over its box,
    as a `shfit.fields.base.DenseGrid`. Traceable and differentiable in ``volume.density``
    (the box must be concrete): the transfer `fit_density` differentiates."""
    with jax.ensure_compile_time_eval():
        lo, hi = np.asarray(volume.bbox_min, np.float64), np.asarray(volume.bbox_max, np.float64)
        h = DEFAULT_STEP_VOXELS * float(np.min((hi - lo) / np.asarray(volume.shape)))
        n = int(math.ceil(float(np.linalg.norm(hi - lo)) / h)) + 1
        shape = (int(resolution),) * 3
        t = transfer_at(volume, _cell_centres(lo, hi, shape, volume.density.dtype), bands,
                        directions=directions, step=h, max_steps=n)
    return DenseGrid(t.reshape(shape + (bands * bands,)), volume.bbox_min, volume.bbox_max)


def default_schedule(resolution: int, iterations: int) -> tuple[tuple[int, int], ...]:
    """Coarse to fine: ``((res, iterations), ...)`` halving ``resolution`` down to at
    least `MIN_LEVEL_RESOLUTION` (at most as many levels as iterations), the iterations
    split evenly (the remainder to the finest level)."""
    res = [int(resolution)]
    while res[0] // 2 >= MIN_LEVEL_RESOLUTION and res[0] % 2 == 0:
        res.insert(0, res[0] // 2)
    res = res[-max(1, min(len(res), int(iterations))):]
    n = int(iterations) // len(res)
    its = [n] * len(res)
    its[-1] += int(iterations) - n * len(res)
    return tuple(zip(res, its, strict=True))


def _cell_centres(lo, hi, shape, dtype):
    """``(nx*ny*nz, 3)`` voxel centres ``lo + (index + 0.5) * voxel`` (x-major order)."""
    axes = [lo[a] + (np.arange(shape[a]) + 0.5) * (hi[a] - lo[a]) / shape[a] for a in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return jnp.asarray(g, dtype)


def _softplus_inv(y):
    y = np.asarray(y, np.float64)
    return np.where(y > 20, y, np.log(np.expm1(np.maximum(y, 1e-30))))


def _upsample(theta, res):
    return jax.image.resize(theta, (res,) * 3, method="linear")


@jax.jit
def _adam_step(theta, grad, m, v, t, lr):
    """One Adam update (bias-corrected), ``t`` the 1-based step count."""
    b1, b2 = ADAM_BETAS
    m = b1 * m + (1 - b1) * grad
    v = b2 * v + (1 - b2) * grad * grad
    mhat = m / (1 - b1 ** t)
    vhat = v / (1 - b2 ** t)
    return theta - lr * mhat / (jnp.sqrt(vhat) + ADAM_EPS), m, v


@dataclasses.dataclass
class DensityState:
    """Where `fit_density` stands (what a checkpoint holds; numpy arrays).

    ``level``: index into the schedule; ``step``: iterations done in that level;
    ``theta``, ``m``, ``v``: parameter and Adam moments at that level's resolution;
    ``loss``, ``seconds``: per finished iteration (all levels).
    """

    level: int
    step: int
    theta: np.ndarray
    m: np.ndarray
    v: np.ndarray
    loss: list
    seconds: list

    def to_arrays(self) -> dict:
        return dict(level=np.int64(self.level), step=np.int64(self.step), theta=self.theta,
                    m=self.m, v=self.v, loss=np.asarray(self.loss, np.float64),
                    seconds=np.asarray(self.seconds, np.float64))

    @classmethod
    def from_arrays(cls, a) -> DensityState:
        return cls(int(a["level"]), int(a["step"]), np.asarray(a["theta"]),
                   np.asarray(a["m"]), np.asarray(a["v"]), [float(x) for x in a["loss"]],
                   [float(x) for x in a["seconds"]])


@dataclasses.dataclass(frozen=True)
class DensityFit:
    """The result of `fit_density`.

    Attributes:
        volume: the recovered `Volume` at the finest level's resolution.
        loss: ``(iterations,)`` image loss (mean squared error over views and pixels)
            at each iteration's parameter, before its update.
        seconds: ``(iterations,)`` wall time of each iteration (loss, gradient and
            update; the first of each level includes compilation, a transfer rebuild
            is counted in the iteration that needs it).
        schedule: ``((resolution, iterations), ...)`` as run.
        final_loss: the loss at the returned volume (with its own transfer).
    """

    volume: Volume
    loss: np.ndarray
    seconds: np.ndarray
    schedule: tuple
    final_loss: float

    @property
    def time_per_iteration(self) -> float:
        """Median wall time of the iterations that did not compile."""
        starts, i = set(), 0
        for _, n in self.schedule:
            starts.add(i)
            i += n
        s = [t for j, t in enumerate(self.seconds) if j not in starts]
        return float(np.median(s)) if s else float("nan")


class _LRU:
    """A small least-recently-used map (the compiled gradients of recent problems)."""

    def __init__(self, size: int):
        self.size, self.items = size, {}

    def get(self, key):
        v = self.items.pop(key, None)
        if v is not None:
            self.items[key] = v
        return v

    def put(self, key, value):
        self.items.pop(key, None)
        self.items[key] = value
        while len(self.items) > self.size:
            self.items.pop(next(iter(self.items)))


#: `fit_density`'s jitted value-and-gradient by problem content (`_problem_key`): a fit
#: resumed from its checkpoint, or run again on the same targets, reuses the compiled
#: function (the jit cache is per function object, and each call makes a new closure).
_COMPILED = _LRU(2)


def _problem_key(tgt, l_sh, background, lo, hi, sigma_scale, albedo, bands, transfer,
                 transfer_resolution, transfer_directions, dt) -> tuple:
    """Everything the loss closes over, as a hashable key (array contents by digest)."""

    def digest(a):
        a = np.ascontiguousarray(np.asarray(a))
        return (a.shape, str(a.dtype), hashlib.sha256(a.tobytes()).hexdigest())

    cams = tuple((tuple(np.asarray(c.origin, np.float64).tolist()),
                  tuple(np.asarray(c.target, np.float64).tolist()), c.fov, c.width,
                  c.height) for c, _ in tgt)
    bg = ("light",) if isinstance(background, str) else ("env", digest(background.map))
    return (cams, tuple(digest(im) for _, im in tgt), digest(l_sh), bg,
            tuple(lo.tolist()), tuple(hi.tolist()), float(sigma_scale),
            tuple(np.broadcast_to(np.asarray(albedo, np.float64), (3,)).tolist()),
            int(bands), transfer, int(transfer_resolution), int(transfer_directions),
            str(dt))


def _check_targets(targets):
    if not isinstance(targets, list | tuple) or not targets:
        raise ValueError("targets: expected a non-empty list of (camera, image) pairs")
    out = []
    for i, t in enumerate(targets):
        if not (isinstance(t, tuple | list) and len(t) == 2 and isinstance(t[0], Camera)):
            raise ValueError(f"targets[{i}]: expected a (Camera, image) pair")
        out.append((t[0], _check_image(t[1], t[0], f"targets[{i}] image")))
    return out


def fit_density(targets: Sequence[tuple[Camera, Array]], light, *, bbox,
                resolution: int = 32, iterations: int = 64, learning_rate: float = 0.05,
                sigma_scale: float = 1.0, albedo=1.0, bands: int | None = None,
                schedule: Sequence[tuple[int, int]] | None = None,
                init_density: float = 0.05, transfer: str = "exact",
                transfer_resolution: int = DEFAULT_TRANSFER_RESOLUTION,
                transfer_directions: int = DEFAULT_TRANSFER_DIRECTIONS,
                transfer_every: int = 8, dtype=jnp.float32,
                state: DensityState | None = None,
                on_iteration: Callable[[DensityState], None] | None = None) -> DensityFit:
    """Recover a density grid from several views by gradient descent (module docstring).

    Args:
        targets: ``[(camera, image (H, W, 3)), ...]`` linear HDR views of the medium.
        light: an `Environment` (its SH projection shades, the map itself is the
            background, as in `shfit.render.image.render_reference`) or ``(K, 3)`` SH
            coefficients (background: their band-limited radiance).
        bbox: ``(bbox_min, bbox_max)`` of the grid (world units).
        resolution: the finest grid, ``resolution^3`` (32 by default).
        iterations: total gradient steps over all levels.
        learning_rate: Adam's step size on ``theta`` (``density = softplus(theta)``).
        sigma_scale, albedo: the medium's known extinction scale and albedo.
        bands: SH bands of the shading (default 3 for an `Environment`, else from
            ``light``'s shape).
        schedule: ``((res, iterations), ...)`` coarse to fine (default
            `default_schedule`); its iterations must sum to ``iterations``.
        init_density: the constant density everything starts from.
        transfer: ``"exact"`` (default): the transfer of the current density at the
            nodes of a ``min(level, transfer_resolution)^3`` grid, recomputed and
            differentiated every iteration (the full gradient); ``"fixed"``: the
            transfer at the level's own voxel centres, rebuilt every
            ``transfer_every`` iterations and held fixed (no gradient through the
            shadowing; cheaper, but it can diverge: module docstring).
        transfer_resolution, transfer_directions: the transfer grid's largest edge and
            its sphere quadrature.
        transfer_every: (``transfer="fixed"``) rebuild period in iterations.
        dtype: float32 (default) or float64 (needs ``jax_enable_x64``).
        state: resume from this `DensityState` (a checkpoint) instead of the start.
        on_iteration: called with the `DensityState` after every iteration (e.g. to
            write a checkpoint).

    Returns:
        `DensityFit` (volume, per-iteration loss and seconds, schedule, final loss).
    """
    tg = _check_targets(targets)
    dt = jnp.dtype(dtype)
    if dt == jnp.float64 and not jax.config.read("jax_enable_x64"):
        raise ValueError("dtype=float64 needs jax_enable_x64")
    lo, hi = (np.asarray(b, np.float64) for b in bbox)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ValueError(f"bbox={bbox!r}: expected (bbox_min, bbox_max), two 3-vectors"
                         " with bbox_min < bbox_max")
    for name, v in (("iterations", iterations), ("resolution", resolution),
                    ("transfer_every", transfer_every),
                    ("transfer_resolution", transfer_resolution),
                    ("transfer_directions", transfer_directions)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"{name}={v!r}: expected an integer >= 1")
    if transfer not in TRANSFER_MODES:
        raise ValueError(f"transfer={transfer!r}: expected one of {TRANSFER_MODES}")
    if not (math.isfinite(learning_rate) and learning_rate > 0):
        raise ValueError(f"learning_rate={learning_rate!r}: expected a number > 0")
    if not (math.isfinite(init_density) and init_density > 0):
        raise ValueError(f"init_density={init_density!r}: expected a number > 0")
    sched = default_schedule(resolution, iterations) if schedule is None else \
        tuple((int(r), int(n)) for r, n in schedule)
    if sum(n for _, n in sched) != iterations or any(r < 2 or n < 0 for r, n in sched):
        raise ValueError(f"schedule={sched}: resolutions >= 2 and iterations summing to"
                         f" iterations={iterations}")
    if isinstance(light, Environment):
        bands = 3 if bands is None else int(bands)
        l_sh = project_sh(light, bands).astype(dt)
        background = Environment(light.map.astype(dt))
    else:
        l_sh = jnp.asarray(light, dt)
        K = l_sh.shape[0]
        bands = int(round(math.sqrt(K))) if bands is None else int(bands)
        if l_sh.shape != (bands * bands, 3):
            raise ValueError(f"light: expected an Environment or ({bands * bands}, 3) SH"
                             f" coefficients; got shape {l_sh.shape}")
        background = "light"
    tgt = [(c, jnp.asarray(im, dt)) for c, im in tg]
    lo_j, hi_j = jnp.asarray(lo, dt), jnp.asarray(hi, dt)

    def make_volume(theta):
        return Volume(jax.nn.softplus(theta), lo_j, hi_j, sigma_scale, albedo)

    def loss_exact(theta):
        vol = make_volume(theta)
        field = transfer_grid(vol, min(theta.shape[0], transfer_resolution), bands,
                              directions=transfer_directions)
        return image_loss(vol, field, l_sh, tgt, background=background)

    def loss_fixed(theta, values):
        return image_loss(make_volume(theta), DenseGrid(values, lo_j, hi_j), l_sh, tgt,
                          background=background)

    key = _problem_key(tgt, l_sh, background, lo, hi, sigma_scale, albedo, bands, transfer,
                       transfer_resolution, transfer_directions, dt)
    vg = _COMPILED.get(key)
    if vg is None:  # one compiled gradient per problem (a resumed fit reuses it)
        vg = jax.jit(jax.value_and_grad(loss_exact if transfer == "exact" else loss_fixed))
        _COMPILED.put(key, vg)

    def fixed_transfer(theta):
        return transfer_grid(make_volume(theta), theta.shape[0], bands,
                             directions=transfer_directions).values

    if state is None:
        r0 = sched[0][0]
        theta0 = np.full((r0,) * 3, _softplus_inv(init_density), dt)
        state = DensityState(0, 0, theta0, np.zeros_like(theta0), np.zeros_like(theta0),
                             [], [])
    theta = jnp.asarray(state.theta, dt)
    m, v = jnp.asarray(state.m, dt), jnp.asarray(state.v, dt)
    lr = jnp.asarray(learning_rate, dt)
    for level in range(state.level, len(sched)):
        res, n_it = sched[level]
        if theta.shape != (res,) * 3:  # a new level: upsample, fresh Adam state
            theta = _upsample(theta, res)
            m, v = jnp.zeros_like(theta), jnp.zeros_like(theta)
            state.step = 0
        values = None
        for it in range(state.step, n_it):
            t0 = time.perf_counter()
            if transfer == "exact":
                loss, g = vg(theta)
            else:
                if values is None or it % transfer_every == 0:
                    values = fixed_transfer(theta)
                loss, g = vg(theta, values)
            theta, m, v = _adam_step(theta, g, m, v, jnp.asarray(it + 1, dt), lr)
            theta.block_until_ready()
            state.loss.append(float(loss))
            state.seconds.append(time.perf_counter() - t0)
            state.level, state.step = level, it + 1
            state.theta, state.m, state.v = np.asarray(theta), np.asarray(m), np.asarray(v)
            if on_iteration is not None:
                on_iteration(state)
        if level + 1 < len(sched):
            state.level, state.step = level + 1, 0
    vol = make_volume(theta)
    vol = Volume(jnp.asarray(np.asarray(vol.density)), lo_j, hi_j, sigma_scale, albedo)
    # The final loss by the compiled gradient's value (no second compilation).
    if transfer == "exact":
        final = float(vg(theta)[0])
    else:
        final = float(vg(theta, fixed_transfer(theta))[0])
    return DensityFit(vol, np.asarray(state.loss), np.asarray(state.seconds), sched, final)
