"""The reference ("truth") renderer: direct quadrature of the in-scattered light.

`render_reference` replaces the SH transfer ``Σ_k l_k t_k(x)`` with a direct quadrature
``Σ_d w_d V(x, ω_d) L_d`` over many directions at every camera-ray sample
(`shfit.transport.visibility.transmittance`, `shfit.scene.lighting.cell_radiance`): no SH
truncation and
no spatial approximation. It runs on the packed two-pass path
(`shfit.render.transfer.packed_transfer_images`), so the quadrature runs only where
``w_n > 0``.

**Phase and direct sun** (docs/design.md, physics). With a Henyey-Greenstein phase
(``phase_g != 0``) the quadrature integrates the phase directly:
``Σ_d w_d V(x, ω_d) L_d p(ω_d·d)`` for a camera ray of direction ``d``
(`shfit.scene.phase.hg`). Since ``p`` depends on the ray and not on the sample, the packed
pass accumulates the per-direction visibility ``(1/4π) Σ_n w_n V(x_n, ω_d)`` per pixel
(``D`` channels) and each pixel then contracts it with ``4π p(ω_d·d) w_d L_d``; at
``g = 0`` that is ``w_d L_d``, today's sum. A direct sun (`shfit.transport.sun.Sun`) adds one
channel, ``(1/4π) Σ_n w_n T(x_n → sun)`` with the exact shadow march
(`shfit.transport.sun.SunExact`), contracted with ``4π E p(s·d)``. With ``phase_g = 0`` and no
sun the original ``C = 3`` path runs unchanged.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from shfit.core.camera import Camera
from shfit.core.sh import sphere_rule
from shfit.core.volume import Volume, default_step
from shfit.render.transfer import (
    TransferImages,
    compose,
    packed_transfer_images,
    resolve_background,
)
from shfit.scene.lighting import Environment, cell_radiance
from shfit.scene.phase import check_g, hg
from shfit.transport.march import DEFAULT_RAY_CHUNK, Occupancy
from shfit.transport.sun import Sun, SunExact
from shfit.transport.visibility import transmittance

__all__ = ["render_reference", "render_reference_images", "reference_visibility_images",
           "shade_reference", "DEFAULT_REFERENCE_DIRECTIONS"]

#: Directions of the reference's quadrature (spherical Fibonacci).
DEFAULT_REFERENCE_DIRECTIONS = 1024


def render_reference_images(volume: Volume, env: Environment, camera: Camera, *,
                            directions: int = DEFAULT_REFERENCE_DIRECTIONS,
                            step: float | None = None, shadow_step: float | None = None,
                            rule: str = "fibonacci", light: str = "cell",
                            chunk: int = DEFAULT_RAY_CHUNK, field_chunk: int = 2048,
                            occupancy: Occupancy | None = None, phase_g: float = 0.0,
                            sun: Sun | None = None) -> TransferImages:
    """Reference shading as `TransferImages` with ``C = 3`` (RGB in-scattered light).

    At each camera sample ``x``: ``Σ_d w_d V(x, ω_d) L_d`` with ``V`` from
    `shfit.transport.visibility.transmittance` (step ``shadow_step``, default half a voxel) and
    ``L_d`` the rule's per-direction radiance: ``light="cell"`` (`cell_radiance`: the
    map's power conserved, nothing missed between directions) or ``"point"``
    (``env.radiance(ω_d)``). Image: ``albedo * transfer + T_far L_env(d)``.

    ``phase_g`` (in ``(-1, 1)``): the HG phase, integrated directly (times
    ``4π p(ω_d·d)``); ``sun``: a direct `shfit.transport.sun.Sun`, shaded with the exact
    transmittance towards it (module docstring).
    """
    g = check_g(phase_g)
    if sun is not None and not isinstance(sun, Sun):
        raise ValueError(f"sun={type(sun).__name__}: expected a shfit.transport.sun.Sun or None")
    if light not in ("cell", "point"):
        raise ValueError(f"light={light!r}: expected 'cell' or 'point'")
    if g == 0.0 and sun is None:
        dirs, wts = sphere_rule(int(directions), rule, volume.density.dtype)
        wL = (wts[:, None] * _radiance(env, dirs, wts, light)).astype(volume.density.dtype)
        sstep = default_step(volume, shadow_step)

        def fn(points):
            return transmittance(volume, points, dirs, step=sstep) @ wL

        return packed_transfer_images(volume, fn, 3, camera, step=step, chunk=chunk,
                                      field_chunk=field_chunk, occupancy=occupancy)

    vis = reference_visibility_images(
        volume, camera, directions=directions, step=step, shadow_step=shadow_step, rule=rule,
        chunk=chunk, field_chunk=field_chunk, occupancy=occupancy,
        sun_dir=None if sun is None else sun.direction)
    return shade_reference(vis, env, directions=directions, rule=rule, light=light,
                           phase_g=g, sun=sun)


def _radiance(env: Environment, dirs, wts, light: str):
    """The rule's per-direction radiance: ``"cell"`` (`cell_radiance`) or ``"point"``."""
    if light == "cell":
        return cell_radiance(env, dirs, wts)
    if light == "point":
        return env.radiance(dirs)
    raise ValueError(f"light={light!r}: expected 'cell' or 'point'")


def reference_visibility_images(volume: Volume, camera: Camera, *,
                                directions: int = DEFAULT_REFERENCE_DIRECTIONS,
                                step: float | None = None, shadow_step: float | None = None,
                                rule: str = "fibonacci", chunk: int = DEFAULT_RAY_CHUNK,
                                field_chunk: int = 2048, occupancy: Occupancy | None = None,
                                sun_dir=None) -> TransferImages:
    """The reference's per-direction visibility images (module docstring): ``C = D``
    channels ``(1/4π) Σ_n w_n V(x_n, ω_d)`` per pixel for the sphere rule's ``D``
    directions (``rule``, ``directions``), plus, with ``sun_dir``, the exact shadow
    march's ``(1/4π) Σ_n w_n T(x_n → sun)`` as a sun channel (``has_sun``). What they
    hold is the medium's and the view's alone: `shade_reference` turns them into the
    image under any light, phase, albedo and a sun of that direction, which is what
    `render_reference_images` does with a phase or a sun."""
    dirs, _ = sphere_rule(int(directions), rule, volume.density.dtype)
    sstep = default_step(volume, shadow_step)
    sun_T = None if sun_dir is None else SunExact(volume, sun_dir, sstep)

    def fn_dirs(points):
        V = transmittance(volume, points, dirs, step=sstep)  # (F, D)
        if sun_T is None:
            return V
        return jnp.concatenate([V, sun_T.eval(points)[:, None]], axis=1)

    D = dirs.shape[0]
    return packed_transfer_images(volume, fn_dirs, D + (sun_T is not None), camera,
                                  step=step, chunk=chunk, field_chunk=field_chunk,
                                  occupancy=occupancy, has_sun=sun_T is not None)


def shade_reference(vis: TransferImages, env: Environment, *,
                    directions: int = DEFAULT_REFERENCE_DIRECTIONS, rule: str = "fibonacci",
                    light: str = "cell", phase_g: float = 0.0, sun: Sun | None = None,
                    albedo=None) -> TransferImages:
    """`reference_visibility_images` shaded: each pixel's per-direction visibility
    contracted with ``4π p(ω_d·d) w_d L_d`` (the sphere rule ``directions``/``rule`` the
    images were made with; ``light`` as `render_reference_images`), plus the sun
    channel's ``4π E p(s·d)`` when ``sun`` is given (its direction must be the
    channel's; a sun channel is ignored without ``sun``). ``albedo``: RGB in place of
    the images' (the visibility does not depend on it). ``C = 3`` `TransferImages`."""
    g = check_g(phase_g)
    dt = vis.transfer.dtype
    dirs, wts = sphere_rule(int(directions), rule, dt)
    D = dirs.shape[0]
    if vis.transfer.shape[-1] != D + vis.has_sun:
        raise ValueError(f"shade_reference: images of {vis.transfer.shape[-1]} channels"
                         f" (sun channel: {vis.has_sun}); expected {D} directions of"
                         f" rule {rule!r}" + (" + the sun's" if vis.has_sun else ""))
    if sun is not None and not vis.has_sun:
        raise ValueError("shade_reference: sun given but the images have no sun channel"
                         " (reference_visibility_images(..., sun_dir=sun.direction))")
    wL = (wts[:, None] * _radiance(env, dirs, wts, light)).astype(dt)  # (D, 3)
    V = vis.transfer if sun is not None or not vis.has_sun else vis.transfer[..., :D]
    sun_arrays = None if sun is None else (jnp.asarray(sun.direction, dt),
                                           jnp.asarray(sun.irradiance, dt))
    rgb = _contract_phase(V, vis.dirs, dirs, wL, g, sun_arrays)
    a = vis.albedo if albedo is None else jnp.broadcast_to(jnp.asarray(albedo, dt), (3,))
    return TransferImages(rgb, vis.t_far, vis.dirs, a, vis.samples)


@jax.jit
def _rows_phase(Vrow, drow, dirs, wL, g, sun):
    """One image row: ``Σ_d V_d 4π p(ω_d·d) w_d L_d`` (+ the sun channel's
    ``T 4π E p(s·d)``) for ``Vrow (W, D[+1])``, ``drow (W, 3)``."""
    D = dirs.shape[0]
    P = 4 * math.pi * hg(drow @ dirs.T, g)  # (W, D)
    out = (Vrow[:, :D] * P) @ wL
    if sun is not None:
        s, E = sun
        out = out + Vrow[:, D:D + 1] * (4 * math.pi * hg(drow @ s, g))[:, None] * E
    return out


def _contract_phase(V, pix_dirs, dirs, wL, g, sun):
    """Per-pixel contraction of the per-direction visibility images ``V (H, W, D[+1])``
    with the phase (row by row: memory ``W x D``): ``(H, W, 3)``."""
    gg = jnp.asarray(g, wL.dtype)
    return jax.lax.map(lambda a: _rows_phase(a[0], a[1], dirs, wL, gg, sun),
                       (V, pix_dirs))


def render_reference(volume: Volume, env: Environment, camera: Camera, *,
                     directions: int = DEFAULT_REFERENCE_DIRECTIONS,
                     step: float | None = None, shadow_step: float | None = None,
                     background: Environment | str | None = "light",
                     **kw) -> Float[Array, "H W 3"]:
    """The reference ("truth") image: direct quadrature of ``∫ L_env V p dω`` at every
    camera-ray sample (plus the exact direct sun, when given), no SH truncation and no
    spatial approximation.

    Args:
        volume, env, camera: the scene.
        directions: quadrature directions (spherical Fibonacci by default).
        step: camera-ray step; shadow_step: step of the shadow rays (world units).
        background: ``"light"`` (``env``), ``None`` or another `Environment`.
        **kw: see `render_reference_images` (``rule``, ``light``, ``chunk``,
            ``phase_g``, ``sun``, ...).

    Returns:
        ``(H, W, 3)`` linear HDR radiance.
    """
    ti = render_reference_images(volume, env, camera, directions=directions, step=step,
                                 shadow_step=shadow_step, **kw)
    eye = jnp.eye(3, dtype=ti.transfer.dtype)  # the channels are RGB already
    return compose(ti, eye, resolve_background(background, env))
