"""Transfer images: a view rendered once into per-pixel transfer vectors, relit by a
matrix product, and the packed two-pass path that renders them for any field.

Both render paths (`shfit.render.image`) give a per-pixel *transfer image*
``P_k = 1/(4π) Σ_n w_n t_k(x_n)`` (`TransferImages`), and the image is
``albedo * P @ l + T_far L_env(d)`` (`relight`): relighting a fixed view is one matrix
product.

With a Henyey-Greenstein phase the light of each pixel is its ray's effective light
(`shfit.scene.phase.effective_light`): ``albedo * Σ_k P_k 4π l'_k(d) + T_far L_env(d)``, still
linear in ``l``; a direct sun's channel ``P_sun = 1/(4π) Σ_n w_n T(x_n → sun)``
(``has_sun``, the last channel) adds ``albedo * P_sun 4π E p(s·d)`` (`compose_lit`).

Positivity: the in-scattered radiance of a non-negative light is >= 0, but a fitted
field can ring below zero. `compose` and `compose_lit` (so `relight`, and every
`shfit.render.image.render_image` path) clamp each pixel's in-scattered radiance (sky plus
sun, per channel) at 0 before the background is added: moving a negative estimate of
a non-negative value to 0 can only shrink its error. The transfer images themselves
stay unclamped (linear in the light; tests/render/test_positivity.py checks both). A
clamp per march sample instead was worse (FLIP on the Disney cloud with the local model;
not a committed result): it drops the negative half of a zero-mean ringing error along
the ray.

*Two passes* (`packed_transfer_images`: `shfit.fields.base.Exact`, `shfit.fields.poly.MLS`,
`shfit.fields.poly.LocalPoly`, the reference, or ``fused=False``). Pass 1
(`shfit.transport.march.march_record`) records each ray's samples with ``w_n > 0`` (step index
and weight); pass 2 packs those of the whole image on the host and evaluates the field
on them in fixed-size padded chunks (`DEFAULT_FIELD_CHUNK`), so an expensive field runs
only where density is non-zero and light still reaches the eye. The result does not
depend on the chunk sizes (each ray's samples depend only on the ray and the occupancy
grid).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from shfit._internal.chunks import pad_rows
from shfit._internal.constants import FOUR_PI
from shfit._internal.parallel import sharded, sharded_chunks, shards
from shfit.core.camera import Camera
from shfit.core.volume import Volume, default_step, is_concrete
from shfit.scene.lighting import Environment, project_sh, sh_radiance
from shfit.scene.phase import check_g, effective_light, hg, phase_light
from shfit.transport.march import (
    DEFAULT_RAY_CHUNK,
    Occupancy,
    Rays,
    check_chunk,
    march_record,
    segment,
    setup_rays,
)

__all__ = [
    "TransferImages",
    "relight",
    "compose",
    "compose_lit",
    "light_coefficients",
    "resolve_background",
    "background_radiance",
    "packed_transfer_images",
    "DEFAULT_FIELD_CHUNK",
]

#: Samples per transfer-field evaluation chunk (the two-pass path).
DEFAULT_FIELD_CHUNK = 8192


class TransferImages(eqx.Module):
    """A fixed view rendered once, relightable by a matrix product (`relight`).

    Attributes:
        transfer: ``(H, W, C)``: ``1/(4π) Σ_n w_n f_c(x_n)`` per pixel, where ``f`` is the
            transfer field (``C = K`` SH coefficients) or, for the reference, the
            in-scattered RGB radiance (``C = 3``).
        t_far: ``(H, W)`` transmittance of each pixel's ray through the volume.
        dirs: ``(H, W, 3)`` unit ray directions (for the background).
        albedo: ``(3,)`` RGB single-scattering albedo (kept apart from ``transfer``).
        samples: number of shaded samples (the work pass 2 did).
        has_sun: the last channel of ``transfer`` is a direct sun's
            ``1/(4π) Σ_n w_n T(x_n → sun)`` (`shfit.transport.sun`).
    """

    transfer: Array
    t_far: Array
    dirs: Array
    albedo: Array
    samples: int = eqx.field(static=True, default=0)
    has_sun: bool = eqx.field(static=True, default=False)


# --------------------------------------------------------------------------------------
# Light and background


def light_coefficients(light, bands: int, dtype) -> Array:
    """``light`` as ``(bands^2, 3)`` SH coefficients: an `Environment` is projected
    (`shfit.scene.lighting.project_sh`), an array is checked."""
    if isinstance(light, Environment):
        return project_sh(light, bands).astype(dtype)
    l = jnp.asarray(light, dtype)
    if l.shape != (bands * bands, 3):
        raise ValueError(f"light must be an Environment or ({bands * bands}, 3) SH"
                         f" coefficients for a {bands}-band field; got shape {l.shape}")
    return l


def resolve_background(background, light):
    """``background`` argument -> an `Environment`, ``None`` (black) or ``"sh"`` (the
    band-limited radiance of an SH light): ``"light"`` is ``light`` itself when it is an
    `Environment`, else ``"sh"``."""
    if isinstance(background, str):
        if background != "light":
            raise ValueError(f"background={background!r}: expected 'light', None or an"
                             " Environment")
        return light if isinstance(light, Environment) else "sh"
    if background is None or isinstance(background, Environment):
        return background
    raise ValueError(f"background={type(background).__name__}: expected 'light', None or"
                     " an Environment")


def background_radiance(bg, light_sh, dirs):
    """Radiance ``(..., 3)`` along ``dirs`` of a resolved background (`resolve_background`;
    ``light_sh`` is the SH light of ``"sh"``)."""
    if bg is None:
        return jnp.zeros(dirs.shape, dirs.dtype)
    if isinstance(bg, str):
        return sh_radiance(light_sh, dirs).astype(dirs.dtype)
    return bg.radiance(dirs).astype(dirs.dtype)


@eqx.filter_jit
def compose(images: TransferImages, l, bg, light_sh=None) -> Float[Array, "H W 3"]:
    """``albedo * (transfer @ l) + T_far L_bg(d)``; ``bg`` resolved
    (`resolve_background`), ``light_sh`` the SH light of an ``"sh"`` background (default
    ``l``). With ``l = eye(3)`` the transfer's channels are RGB already."""
    bgr = background_radiance(bg, l if light_sh is None else light_sh, images.dirs)
    rad = jnp.maximum(images.transfer @ l, 0.0)  # positivity (module docstring)
    return images.albedo * rad + images.t_far[..., None] * bgr


@eqx.filter_jit
def compose_lit(images: TransferImages, l, bg, M, sun_dir, sun_E, g,
                light_sh=None) -> Float[Array, "H W 3"]:
    """`compose` with a HG phase and a direct sun (module docstring): ``M`` is ``4π``
    times `shfit.scene.phase.phase_light` of ``l`` (or None: ``P @ l``), ``sun_E`` the sun's
    RGB irradiance (or None: its channel, if any, is left out), ``g`` the asymmetry."""
    P = images.transfer
    K = P.shape[-1] - int(images.has_sun)
    if M is None:
        rad = P[..., :K] @ l
    else:
        rad = jnp.einsum("hwk,hwkc->hwc", P[..., :K], effective_light(M, images.dirs))
    if images.has_sun and sun_E is not None:
        p = hg(images.dirs @ sun_dir, g)
        rad = rad + P[..., K:] * (FOUR_PI * p)[..., None] * sun_E
    bgr = background_radiance(bg, l if light_sh is None else light_sh, images.dirs)
    rad = jnp.maximum(rad, 0.0)  # positivity (module docstring)
    return images.albedo * rad + images.t_far[..., None] * bgr


def relight(images: TransferImages, light_sh: Float[Array, "K 3"] | Environment, *,
            background: Environment | str | None = "light", phase_g: float = 0.0,
            sun=None) -> Float[Array, "H W 3"]:
    """Image of a fixed view under new lighting: ``albedo * max(0, P @ l) + T_far
    L_bg(d)`` (the in-scattered part clamped per pixel: module docstring, positivity).

    Args:
        images: from `shfit.render.image.transfer_images`.
        light_sh: ``(K, 3)`` SH lighting (or an `Environment`, projected here).
        background: ``"light"`` (the environment itself, or the SH light's band-limited
            radiance when ``light_sh`` is an array), ``None`` (black) or an
            `Environment`.
        phase_g: HG asymmetry in ``(-1, 1)``: each pixel's light is its ray's effective
            light (0: ``P @ l``, the isotropic case, unchanged).
        sun: a `shfit.transport.sun.Sun` whose transmittance the images carry (``has_sun``): its
            irradiance may change; its direction must be the one the images were
            rendered with (a new direction needs a new transmittance field). ``None``
            leaves the sun out.

    Returns:
        ``(H, W, 3)`` linear HDR radiance.
    """
    g = check_g(phase_g)
    K = images.transfer.shape[-1] - int(images.has_sun)
    bands = int(round(math.sqrt(K)))
    l = light_coefficients(light_sh, bands, images.transfer.dtype)
    bg = resolve_background(background, light_sh)
    if sun is not None and not images.has_sun:
        raise ValueError("relight(sun=...): these transfer images carry no sun channel"
                         " (render them with a sun)")
    if g == 0.0 and sun is None and not images.has_sun:
        return compose(images, l, bg)
    dt = images.transfer.dtype
    M = None if g == 0.0 else FOUR_PI * phase_light(l, g, bands)
    s = None if sun is None else jnp.asarray(sun.direction, dt)
    E = None if sun is None else jnp.asarray(sun.irradiance, dt)
    return compose_lit(images, l, bg, M, s, E, jnp.asarray(g, dt))


# --------------------------------------------------------------------------------------
# The packed two-pass path


def _march_all(volume, rays: Rays, h, chunk):
    """Pass 1 over all chunks: ``tau (n_pix,)`` and the packed samples
    ``(pix (M,), step (M,), w (M,))``, numpy arrays. Under a mesh of ``D > 1`` devices
    (`shfit.app.parallel`) ``D`` chunks are marched at once, one per device
    (`_record_sharded`; the chunk count padded with empty rays, ``t_end = t_start``):
    each chunk is the one-device loop's, so each ray's samples are unchanged, and only
    ``D`` chunks' record buffers ``(chunk, max_steps)`` are held at a time."""
    taus, pix, steps, ws = [], [], [], []
    h_arr = jnp.asarray(h, rays.o.dtype)
    D = shards()
    n_chunks = sharded_chunks(rays.o.shape[0] // chunk)
    group = D * chunk
    n = n_chunks * chunk
    o, d = pad_rows(rays.o, n), pad_rows(rays.d, n)
    t_start, t_end = pad_rows(rays.t_start, n, 0.0), pad_rows(rays.t_end, n, 0.0)
    shaped = [a.reshape((n_chunks // D, group) + a.shape[1:]) for a in (o, d, t_start, t_end)]
    for c in range(n_chunks // D):
        args = tuple(a[c] for a in shaped)
        if D > 1:
            tau, w_buf, i_buf, count = _record_sharded(volume, *args, h_arr, rays.max_steps)
        else:
            tau, w_buf, i_buf, count = march_record(volume, *args, h_arr, rays.max_steps)
        taus.append(tau)
        w_np = np.asarray(w_buf)
        r, s = np.nonzero(np.arange(w_np.shape[1])[None, :] < np.asarray(count)[:, None])
        pix.append(r + c * group)
        steps.append(np.asarray(i_buf)[r, s])
        ws.append(w_np[r, s])
    tau = np.concatenate([np.asarray(t) for t in taus])[: rays.n_pix]
    pix = np.concatenate(pix)
    keep = pix < rays.n_pix
    return tau, (pix[keep], np.concatenate(steps)[keep], np.concatenate(ws)[keep])


@eqx.filter_jit
def _record_sharded(volume, o, d, t_start, t_end, h, max_steps):
    """`march_record` of ``D`` chunks at once, one per device of the mesh in context
    (`shfit._internal.parallel.sharded`): the chunks' buffers concatenated."""
    return sharded(lambda o, d, ts, te: march_record(volume, o, d, ts, te, h, max_steps),
                   "split", o, d, t_start, t_end)


@jax.jit
def _accumulate(acc, pix, w, values):
    return acc.at[pix].add(w[:, None] * values)


@jax.jit
def _packed_points(o, d, t_start, t_end, h, pix, step):
    x, _, _ = segment(o[pix], d[pix], t_start[pix], t_end[pix], step.astype(o.dtype), h)
    return x


def _shade_packed(rays: Rays, h, samples, fn, channels, field_chunk, dtype):
    """``Σ_n w_n fn(x_n)`` per pixel over packed samples: ``(n_pix, channels)``."""
    pix, step, w = samples
    M = pix.shape[0]
    acc = jnp.zeros((rays.n_pix, channels), dtype)
    F = check_chunk("field_chunk", field_chunk, M)
    h_arr = jnp.asarray(h, dtype)
    for c0 in range(0, M, F):
        p = pix[c0:c0 + F]
        s = step[c0:c0 + F]
        ww = w[c0:c0 + F]
        pad = F - p.shape[0]
        if pad:  # padded entries carry weight 0 and read pixel 0
            p = np.concatenate([p, np.zeros(pad, p.dtype)])
            s = np.concatenate([s, np.zeros(pad, s.dtype)])
            ww = np.concatenate([ww, np.zeros(pad, ww.dtype)])
        x = _packed_points(rays.o, rays.d, rays.t_start, rays.t_end, h_arr,
                           jnp.asarray(p), jnp.asarray(s))
        vals = jnp.asarray(fn(x), dtype)
        if vals.shape != (F, channels):
            raise ValueError(f"transfer field returned shape {vals.shape};"
                             f" expected ({F}, {channels})")
        acc = _accumulate(acc, jnp.asarray(p), jnp.asarray(ww, dtype), vals)
    return acc


def packed_transfer_images(volume: Volume, fn: Callable[[Array], Array], channels: int,
                           camera: Camera, *, step: float | None = None,
                           chunk: int = DEFAULT_RAY_CHUNK,
                           field_chunk: int = DEFAULT_FIELD_CHUNK,
                           occupancy: Occupancy | None = None,
                           has_sun: bool = False) -> TransferImages:
    """`TransferImages` of ``fn`` (``points (F, 3) -> values (F, channels)``) by the two
    passes: march and record the samples with ``w_n > 0``, then evaluate ``fn`` on the
    packed samples in chunks of ``field_chunk``.

    Args:
        volume: the medium (concrete density).
        fn: the per-sample values (a field's ``eval``, or the reference's quadrature).
        channels: ``fn``'s number of values.
        camera: the view.
        step: camera-ray step in world units (default `shfit.core.volume.default_step`).
        chunk: rays per march chunk; field_chunk: samples per ``fn`` call.
        occupancy: empty-space skipping grid (default: `shfit.transport.march.build_occupancy`).
        has_sun: ``fn``'s last value is ``T(x → sun)`` (marks the images' sun channel).
    """
    if not is_concrete(volume.density):
        raise ValueError("transfer_images needs a concrete density; use"
                         " render_image(..., differentiable=True) under jit/grad")
    chunk = check_chunk("chunk", chunk, camera.width * camera.height)
    field_chunk = check_chunk("field_chunk", field_chunk)
    h = default_step(volume, step)
    dt = volume.density.dtype
    rays = setup_rays(volume, camera, h, occupancy, chunk)
    tau, samples = _march_all(volume, rays, h, chunk)
    acc = _shade_packed(rays, h, samples, fn, channels, field_chunk, dt) / FOUR_PI
    H, W = camera.height, camera.width
    return TransferImages(acc.reshape(H, W, channels), jnp.asarray(np.exp(-tau).reshape(H, W)),
                          rays.d[: rays.n_pix].reshape(H, W, 3), volume.albedo_rgb,
                          int(samples[0].shape[0]), bool(has_sun))
