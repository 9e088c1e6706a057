"""Single-scatter environment renderer over any `TransferField`: the public API.

Physics (docs/design.md): along a camera ray ``o + t d``,
``L = ∫ T(t) sigma_s(x)/(4π) Σ_k l_k t_k(x) dt + T_far L_env(d)``, by the quadrature of
`shfit.transport.march` (step ``h``, default half a voxel; second order in ``h``): the image is
``albedo/(4π) Σ_n w_n Σ_k l_k t_k(x_n) + T_far L_env(d)``, and with albedo 1 and
``L_s = L_env = 1`` the weights and ``T_far`` sum to one exactly.

The modules behind it, in import order:

- `shfit.core.camera`: the pinhole `Camera`;
- `shfit.transport.march`: occupancy (empty-space skipping), ray set-up, the one quadrature step
  and the march loops;
- `shfit.render.shading`: how a field is evaluated inside the fused march (a field folds a
  light into itself, `shfit.fields.base.TransferField.fold_light`);
- `shfit.render.transfer`: `TransferImages`, `relight` and the packed two-pass path;
- `shfit.render.reference`: the direct-quadrature reference (`render_reference`).

Paths. After the march's ray set-up, one of two paths shades the samples that matter
(``w_n > 0``):

- *Fused, one pass* (the default for cheap fields whose ``eval`` traces: `DenseGrid`,
  `shfit.fields.poly.GlobalPoly`; ``fused=True`` for any other traceable field). At each step
  with any ``w_n > 0`` in the chunk the field is evaluated at the chunk's sample points
  inside the loop (`shfit.transport.march.march_shaded`) and ``w_n t(x_n) · l`` is accumulated
  straight into RGB (or ``w_n t(x_n)`` into the transfer image when `transfer_images`
  asks). `bare_march` is this loop with no field (the floor every method pays).
- *Two passes* (`shfit.fields.base.Exact`, `shfit.fields.poly.MLS`,
`shfit.fields.poly.LocalPoly`, the
  reference, or ``fused=False``): `shfit.render.transfer.packed_transfer_images`.

Both give `TransferImages`, and the image is ``albedo * P @ l + T_far L_env(d)``
(`relight`). The fused RGB render and the two-pass one agree to round-off (the tests
check dense, global and local fields).

**Positivity.** Every `render_image` path clamps each pixel's in-scattered radiance
(sky plus sun, per channel) at 0 before the background is added
(`shfit.render.transfer.compose`; the differentiable path likewise): a fitted field that
rings negative cannot make a negative pixel. `transfer_images` are unclamped.

**Phase and direct sun** (docs/design.md, physics). ``phase_g != 0`` gives every ray
its own effective light ``l'(d)`` (`shfit.scene.phase`: the SH triple product of the light
and the rotated Henyey-Greenstein lobe, once per ray; the per-sample cost stays one
dot product, `shfit.render.shading.LitShader`), so the light is no longer folded into a dense
grid (a step reads ``K`` channels, not 3). ``sun`` (a `shfit.transport.sun.Sun`) adds
``σ_s E p(s·d) T(x → sun)`` with ``T`` from ``sun_field`` (default `default_sun_field`:
the exact shadow march for `Exact`, else one sweep along the sun on the dense grid's
nodes or the volume's voxels), one scalar lookup per sample. With ``phase_g = 0`` and
no sun every path is the isotropic one, unchanged.

Results do not depend on the chunk sizes (the fused path to float32 round-off, as XLA
vectorises each chunk shape its own way). The *differentiable* path
(`render_image(..., differentiable=True)`, taken automatically when the density is a
tracer) marches every ray over the same samples with a ``lax.scan``
(`shfit.transport.march.march_dense`, reverse-mode differentiable) and shades them all; it agrees
with the packed path to round-off. Gradients flow to the density (through the camera
rays' weights and transmittance, the transfer field held fixed), to the lighting
coefficients and to the environment map (background).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from shfit._internal.chunks import chunked_map, pad_rows
from shfit._internal.constants import FOUR_PI
from shfit._internal.parallel import sharded_chunks, shards
from shfit.core.camera import Camera
from shfit.core.volume import DEFAULT_STEP_VOXELS, Volume, default_step, is_concrete
from shfit.fields.base import DenseGrid, Exact, TransferField
from shfit.fields.multiscatter import ms_fields
from shfit.render.reference import (
    DEFAULT_REFERENCE_DIRECTIONS,
    render_reference,
    render_reference_images,
)
from shfit.render.shading import field_evaluator, make_lit_shader, traceable, two_pass_by_default
from shfit.render.transfer import (
    DEFAULT_FIELD_CHUNK,
    TransferImages,
    background_radiance,
    compose,
    light_coefficients,
    packed_transfer_images,
    relight,
    resolve_background,
)
from shfit.scene.lighting import Environment
from shfit.scene.phase import check_g, effective_light, hg, phase_light
from shfit.transport.march import (
    BRICK,
    DEFAULT_RAY_CHUNK,
    T_CUTOFF,
    Occupancy,
    Rays,
    build_occupancy,
    check_chunk,
    full_occupancy,
    march_dense,
    march_shaded,
    setup_rays,
)
from shfit.transport.sun import Sun, SunExact, sun_grid

__all__ = [
    "Camera",
    "Occupancy",
    "TransferImages",
    "build_occupancy",
    "full_occupancy",
    "transfer_images",
    "relight",
    "render_image",
    "ms_image",
    "fused_march",
    "render_exact_sh",
    "render_reference",
    "render_reference_images",
    "bare_march",
    "default_sun_field",
    "BRICK",
    "T_CUTOFF",
    "DEFAULT_RAY_CHUNK",
    "DEFAULT_FIELD_CHUNK",
    "DEFAULT_STEP_VOXELS",
    "DEFAULT_REFERENCE_DIRECTIONS",
]


def _check_field(field):
    if not hasattr(field, "eval") or not hasattr(field, "bands"):
        raise ValueError(f"field={type(field).__name__}: expected a TransferField"
                         " (with .eval(points) and .bands)")
    return int(field.bands)


def default_sun_field(volume: Volume, field, sun: Sun):
    """The sun's transmittance field for a method: `shfit.transport.sun.SunExact` (the exact
    shadow march, ``field``'s step) for `Exact`, else a `shfit.transport.sun.SunGrid` by one sweep
    along the sun over a `DenseGrid`'s nodes, or the volume's own voxels for any other
    field (`shfit.app.run` gives a fitted model its own fit of ``T`` instead,
    `shfit.transport.sun.SunFitted`)."""
    if isinstance(field, Exact):
        return SunExact(volume, jnp.asarray(sun.direction, volume.density.dtype), field.step)
    res = field.values.shape[:3] if isinstance(field, DenseGrid) else volume.shape
    return sun_grid(volume, res, sun.direction)


def _check_sun(volume, field, sun, sun_field):
    if sun is None:
        if sun_field is not None:
            raise ValueError("sun_field=... needs sun=... (a shfit.transport.sun.Sun)")
        return None
    if not isinstance(sun, Sun):
        raise ValueError(f"sun={type(sun).__name__}: expected a shfit.transport.sun.Sun or None")
    return default_sun_field(volume, field, sun) if sun_field is None else sun_field


def _with_sun(fn, sun_T):
    """``fn`` with ``T(x → sun)`` appended as one more value."""
    if sun_T is None:
        return fn

    def both(x):
        v = fn(x)
        return jnp.concatenate([v, jnp.asarray(sun_T.eval(x), v.dtype)[:, None]], axis=1)

    return both


def _use_fused(field, fused, dtype) -> bool:
    if fused is None:
        return not two_pass_by_default(field) and traceable(field, dtype)
    if not isinstance(fused, bool | np.bool_):
        raise ValueError(f"fused={fused!r}: expected True, False or None (automatic)")
    if fused and not traceable(field, dtype):
        raise ValueError(f"fused=True: field={type(field).__name__} does not trace under"
                         " jit (its eval needs concrete values); use fused=False")
    return bool(fused)


# --------------------------------------------------------------------------------------
# The fused one-pass path and the bare march


def fused_march(volume, rays: Rays, h, chunk, shader, channels):
    """The fused march over all chunks of ``rays`` (`shfit.transport.march.setup_rays`)
    with ``shader`` (`shfit.render.shading`; None marches density alone): ``tau
    (n_pix,)``, ``acc (n_pix, channels)`` (device arrays) and the number of shaded
    samples. The loop `render_image`'s fused path and `bare_march` run; under a mesh of
    several devices (`shfit.app.parallel`) the chunks are split over the devices
    (`_march_sharded`), each ray's result unchanged."""
    dt = rays.o.dtype
    h_arr = jnp.asarray(h, dt)
    max_steps = jnp.asarray(rays.max_steps, jnp.int32)
    n_chunks = rays.o.shape[0] // chunk
    if shards() > 1:
        tau, acc, count = _march_sharded(volume, shader, rays.o, rays.d, rays.t_start,
                                         rays.t_end, h_arr, max_steps, channels, chunk)
        return tau[: rays.n_pix], acc[: rays.n_pix], int(jnp.sum(count))
    shaped = [a.reshape((n_chunks, chunk) + a.shape[1:])
              for a in (rays.o, rays.d, rays.t_start, rays.t_end)]
    outs = [march_shaded(volume, shader, *(a[c] for a in shaped), h_arr, max_steps, channels)
            for c in range(n_chunks)]
    tau = jnp.concatenate([t for t, _, _ in outs])[: rays.n_pix]
    acc = jnp.concatenate([a for _, a, _ in outs])[: rays.n_pix]
    count = sum(int(jnp.sum(c)) for _, _, c in outs)
    return tau, acc, count


@eqx.filter_jit
def _march_sharded(volume, shader, o, d, t_start, t_end, h, max_steps, channels, chunk):
    """`fused_march` under a mesh of several devices: the ray chunks (padded to a
    multiple of the device count with empty rays, ``t_end = t_start``) split over the
    devices, each marching its own chunks one after another
    (`shfit._internal.chunks.chunked_map`), every chunk with its own early termination
    as in the one-device loop."""
    n = sharded_chunks(o.shape[0] // chunk) * chunk
    o, d = pad_rows(o, n), pad_rows(d, n)
    t_start, t_end = pad_rows(t_start, n, 0.0), pad_rows(t_end, n, 0.0)

    def one(o, d, ts, te):
        return march_shaded(volume, shader, o, d, ts, te, h, max_steps, channels)

    return chunked_map(one, o, chunk, d, t_start, t_end)


def _transfer_images_fused(volume, field, light, K, camera, *, step, chunk, occupancy,
                           phase_g=0.0, sun=None, sun_T=None):
    """One-pass `TransferImages` (``light is None``: ``transfer (H, W, K)``, plus the
    sun's channel with a sun) or, with ``light (K, 3)``, the same structure holding RGB
    ``Σ w t·l / 4π`` (``(H, W, 3)``; with the phase and the sun folded in)."""
    if not is_concrete(volume.density):
        raise ValueError("transfer_images needs a concrete density; use"
                         " render_image(..., differentiable=True) under jit/grad")
    chunk = check_chunk("chunk", chunk, camera.width * camera.height)
    h = default_step(volume, step)
    rays = setup_rays(volume, camera, h, occupancy, chunk)
    has_sun = sun is not None and light is None
    channels = (K + int(has_sun)) if light is None else 3
    shader = make_lit_shader(field, light, phase_g=phase_g, sun=sun, sun_T=sun_T)
    tau, acc, count = fused_march(volume, rays, h, chunk, shader, channels)
    H, W = camera.height, camera.width
    return TransferImages((acc / FOUR_PI).reshape(H, W, channels),
                          jnp.exp(-tau).reshape(H, W),
                          rays.d[: rays.n_pix].reshape(H, W, 3), volume.albedo_rgb, count,
                          has_sun)


# --------------------------------------------------------------------------------------
# The dense (differentiable) path


def _render_dense(volume, rays: Rays, h, fn, light_sh, field_chunk, phase_g=0.0,
                  sun=None, sun_T=None):
    """In-scattered radiance per pixel ``(n_pix, 3)`` and ``tau``: every sample shaded,
    the light applied per sample (``w_n (t(x_n) @ l)``, an independent order of
    operations from `relight`'s ``(Σ w t) @ l``; with a phase, each ray's ``4π l'(d)``;
    with a sun, ``w_n T(x_n) 4π E p(s·d)``)."""
    if phase_g != 0.0 or sun is not None:
        return _render_dense_lit(volume, rays, h, fn, light_sh, field_chunk, phase_g, sun,
                                 sun_T)
    n_pix = rays.n_pix
    o, d = rays.o[:n_pix], rays.d[:n_pix]
    ts, te = rays.t_start[:n_pix], rays.t_end[:n_pix]
    n_steps = int(jnp.max(jnp.ceil((te - ts) / h))) if is_concrete(ts) else rays.max_steps
    n_steps = max(1, n_steps)
    w, x, tau = march_dense(volume, o, d, ts, te, jnp.asarray(h, o.dtype), n_steps)
    pts = x.reshape(-1, 3)
    M = pts.shape[0]
    pad = (-M) % field_chunk
    if pad:
        pts = jnp.concatenate([pts, jnp.broadcast_to(pts[:1], (pad, 3))])
    out = []
    for c0 in range(0, pts.shape[0], field_chunk):
        t = fn(pts[c0:c0 + field_chunk])
        out.append(t @ light_sh if light_sh is not None else t)
    vals = jnp.concatenate(out)[:M].reshape(w.shape + (-1,))
    Ls = jnp.sum(w[..., None] * vals, axis=0) / FOUR_PI
    return Ls, tau


def _render_dense_lit(volume, rays, h, fn, light_sh, field_chunk, g, sun, sun_T):
    n_pix = rays.n_pix
    o, d = rays.o[:n_pix], rays.d[:n_pix]
    ts, te = rays.t_start[:n_pix], rays.t_end[:n_pix]
    n_steps = int(jnp.max(jnp.ceil((te - ts) / h))) if is_concrete(ts) else rays.max_steps
    n_steps = max(1, n_steps)
    w, x, tau = march_dense(volume, o, d, ts, te, jnp.asarray(h, o.dtype), n_steps)
    fn = _with_sun(fn, sun_T)
    pts = x.reshape(-1, 3)
    M = pts.shape[0]
    pad = (-M) % field_chunk
    if pad:
        pts = jnp.concatenate([pts, jnp.broadcast_to(pts[:1], (pad, 3))])
    vals = jnp.concatenate([fn(pts[c0:c0 + field_chunk])
                            for c0 in range(0, pts.shape[0], field_chunk)])
    vals = vals[:M].reshape(w.shape + (-1,))  # (S, P, K[+1])
    K = light_sh.shape[0]
    if g != 0.0:
        lp = effective_light(FOUR_PI * phase_light(light_sh, g, int(round(math.sqrt(K)))),
                             d)  # (P, K, 3)
        rad = jnp.einsum("spk,pkc->spc", vals[..., :K], lp)
    else:
        rad = vals[..., :K] @ light_sh
    if sun is not None:
        ps = FOUR_PI * hg(d @ jnp.asarray(sun.direction, d.dtype), g)[:, None] \
            * jnp.asarray(sun.irradiance, d.dtype)
        rad = rad + vals[..., K:] * ps
    return jnp.sum(w[..., None] * rad, axis=0) / FOUR_PI, tau


# --------------------------------------------------------------------------------------
# Public API


def transfer_images(volume: Volume, field: TransferField, camera: Camera, *,
                    step: float | None = None, chunk: int = DEFAULT_RAY_CHUNK,
                    field_chunk: int = DEFAULT_FIELD_CHUNK,
                    occupancy: Occupancy | None = None,
                    fused: bool | None = None, sun: Sun | None = None,
                    sun_field=None) -> TransferImages:
    """Render a view once into per-pixel transfer images.

    Args:
        volume: the medium (concrete density).
        field: any `TransferField` (``eval (n, 3) -> (n, K)``).
        camera: the view.
        step: camera-ray step in world units (default `DEFAULT_STEP_VOXELS` voxels).
        chunk: camera rays per march chunk; field_chunk: samples per field evaluation
            (the two-pass path only).
        occupancy: empty-space skipping grid (default: `build_occupancy(volume)`).
        fused: ``True``: one pass, the field evaluated inside the march (needs a
            traceable ``field.eval``); ``False``: march, then shade the packed samples;
            ``None`` (default): fused whenever the field traces, except `Exact` (does
            not trace), `shfit.fields.poly.MLS` and `shfit.fields.poly.LocalPoly` (they trace, but
            cost more in-line).
        sun: a direct `shfit.transport.sun.Sun`: its transmittance ``T(x → sun)`` becomes one more
            channel (``has_sun``), relit by `relight` with the sun's irradiance;
            sun_field: its `shfit.transport.sun.SunTransmittance` (default `default_sun_field`).

    Returns:
        `TransferImages` with ``transfer (H, W, K)`` (``K + 1`` with a sun). The phase
        is not in them: `relight` applies it per pixel (``phase_g=``).
    """
    K = _check_field(field) ** 2
    sun_T = _check_sun(volume, field, sun, sun_field)
    if _use_fused(field, fused, volume.density.dtype):
        return _transfer_images_fused(volume, field, None, K, camera, step=step,
                                      chunk=chunk, occupancy=occupancy, sun=sun, sun_T=sun_T)
    return packed_transfer_images(volume, _with_sun(field_evaluator(field), sun_T),
                                  K + (sun is not None), camera, step=step, chunk=chunk,
                                  field_chunk=field_chunk, occupancy=occupancy,
                                  has_sun=sun is not None)


def render_image(volume: Volume, field: TransferField, light, camera: Camera, *,
                 background: Environment | str | None = "light", step: float | None = None,
                 chunk: int = DEFAULT_RAY_CHUNK, field_chunk: int = DEFAULT_FIELD_CHUNK,
                 occupancy: Occupancy | None = None,
                 differentiable: bool | None = None,
                 fused: bool | None = None, phase_g: float = 0.0, sun: Sun | None = None,
                 sun_field=None) -> Float[Array, "H W 3"]:
    """Single-scatter image of ``volume`` lit by ``light`` through a transfer field.

    Args:
        volume: the medium; ``volume.albedo`` (scalar or RGB) gives ``sigma_s``.
        field: any `TransferField` with ``field.bands`` bands.
        light: an `Environment` (projected on ``field.bands`` bands with
            `shfit.scene.lighting.project_sh`) or ``(K, 3)`` SH coefficients.
        camera: the view (``height x width`` pixels).
        background: see `relight`.
        step: camera-ray step in world units (default half the smallest voxel edge).
        chunk: camera rays per march chunk; field_chunk: samples per field evaluation
            (the image does not depend on either).
        occupancy: empty-space skipping grid; default `build_occupancy(volume)` when the
            density is concrete, else the whole box. Pass the same one to compare a
            differentiable render with finite differences.
        differentiable: march every sample with ``lax.scan`` and shade them all (slower;
            reverse-mode differentiable in ``volume.density``, ``light`` and the
            background). Default: True when the density is a tracer.
        fused: (not differentiable) ``True``: one jitted pass that evaluates the field at
            each sample inside the march and accumulates ``w_n t(x_n) · l`` straight
            into RGB (needs a traceable ``field.eval``); ``False``: the two-pass path
            (march and record, then shade the packed samples: the right one for a field
            as costly as `Exact`, which only runs where ``w_n > 0``). ``None``
            (default): fused whenever ``field.eval`` traces under jit, except for
            `shfit.fields.poly.MLS` and `shfit.fields.poly.LocalPoly` (they cost more in-line).
        phase_g: Henyey-Greenstein asymmetry in ``(-1, 1)`` (0: isotropic).
        sun: a direct `shfit.transport.sun.Sun` (the environment then holds the sky alone);
            sun_field: its transmittance (default `default_sun_field`).

    Returns:
        ``(H, W, 3)`` linear HDR radiance in the volume's dtype, the in-scattered part
        clamped at 0 per pixel (module docstring, positivity).
    """
    bands = _check_field(field)
    dt = volume.density.dtype
    l = light_coefficients(light, bands, dt)
    g = check_g(phase_g)
    sun_T = _check_sun(volume, field, sun, sun_field)
    lit = dict(phase_g=g, sun=sun, sun_T=sun_T)
    if differentiable is None:
        differentiable = not is_concrete(volume.density)
    if not differentiable:
        if isinstance(background, str) and background == "light" \
                and isinstance(light, Environment):
            background = light
        if _use_fused(field, fused, dt):
            ti = _transfer_images_fused(volume, field, l, bands * bands, camera, step=step,
                                        chunk=chunk, occupancy=occupancy, **lit)
            eye = jnp.eye(3, dtype=dt)  # the channels are RGB already
            return compose(ti, eye, resolve_background(background, light), l)
        ti = packed_transfer_images(volume, _with_sun(field_evaluator(field), sun_T),
                                    bands * bands + (sun is not None), camera, step=step,
                                    chunk=chunk, field_chunk=field_chunk,
                                    occupancy=occupancy, has_sun=sun is not None)
        return relight(ti, l, background=background, phase_g=g, sun=sun)
    chunk = check_chunk("chunk", chunk)
    field_chunk = check_chunk("field_chunk", field_chunk)
    h = default_step(volume, step)
    rays = setup_rays(volume, camera, h, occupancy, chunk)
    Ls, tau = _render_dense(volume, rays, h, field_evaluator(field), l, field_chunk, **lit)
    d = rays.d[: rays.n_pix]
    bg = background_radiance(resolve_background(background, light), l, d)
    Ls = jnp.maximum(Ls, 0.0)  # positivity (module docstring)
    img = volume.albedo_rgb * Ls + jnp.exp(-tau)[:, None] * bg
    return img.reshape(camera.height, camera.width, 3)


def render_exact_sh(volume: Volume, light, camera: Camera, bands: int, *,
                    directions: int = 256, transfer_step: float | None = None,
                    **kw) -> Float[Array, "H W 3"]:
    """`render_image` with `shfit.fields.base.Exact` (exact SH transfer at every sample):
    isolates SH truncation from spatial approximation (a sun, ``sun=``, is shaded with
    the exact shadow march)."""
    field = Exact(volume, int(bands), int(directions), transfer_step)
    return render_image(volume, field, light, camera, **kw)


def bare_march(volume: Volume, camera: Camera, *, step: float | None = None,
               chunk: int = DEFAULT_RAY_CHUNK, occupancy: Occupancy | None = None
               ) -> Float[Array, "H W"]:
    """Camera rays through the density only (no lighting): ``T_far (H, W)``.

    The timing floor every method pays: the fused march (`render_image`'s default for
    traceable fields) with no shader, so the same code, intervals, step and early
    termination, and only the field evaluation left out. The background image is
    ``T_far[..., None] * env.radiance(dirs)``.
    """
    chunk = check_chunk("chunk", chunk, camera.width * camera.height)
    h = default_step(volume, step)
    rays = setup_rays(volume, camera, h, occupancy, chunk)
    tau, _, _ = fused_march(volume, rays, h, chunk, None, 0)
    return jnp.exp(-tau).reshape(camera.height, camera.width)


def ms_image(volume: Volume, grid: Array, light_sh, camera, *, sun=None, **kw):
    """The image of a grid of bounce transfer alone (no background): `render_image` of
    `shfit.fields.multiscatter.ms_fields` (``kw``: its step, occupancy, ``phase_g`` ...).
    ``diffuse`` is rendered with the default isotropic phase, ``forward`` with
    ``phase_g=g`` (`shfit.fields.multiscatter`); add both to a single-scattering image (the
    reference's, exact SH's) for the ``N``-bounce image."""
    K = int(jnp.asarray(light_sh).shape[0])
    bands = int(round(K ** 0.5))
    sky, sun_T = ms_fields(volume, grid, bands, sun=sun)
    return render_image(volume, sky, light_sh, camera, background=None, sun=sun,
                        sun_field=sun_T, **kw)
