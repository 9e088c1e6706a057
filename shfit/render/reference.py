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

__all__ = ["render_reference", "render_reference_images", "DEFAULT_REFERENCE_DIRECTIONS"]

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
    dirs, wts = sphere_rule(int(directions), rule, volume.density.dtype)
    if light == "cell":
        Ld = cell_radiance(env, dirs, wts)
    elif light == "point":
        Ld = env.radiance(dirs)
    else:
        raise ValueError(f"light={light!r}: expected 'cell' or 'point'")
    wL = (wts[:, None] * Ld).astype(volume.density.dtype)  # (D, 3)
    sstep = default_step(volume, shadow_step)

    if g == 0.0 and sun is None:
        def fn(points):
            return transmittance(volume, points, dirs, step=sstep) @ wL

        return packed_transfer_images(volume, fn, 3, camera, step=step, chunk=chunk,
                                      field_chunk=field_chunk, occupancy=occupancy)

    sun_T = None if sun is None else SunExact(volume, sun.direction, sstep)

    def fn_dirs(points):
        V = transmittance(volume, points, dirs, step=sstep)  # (F, D)
        if sun_T is None:
            return V
        return jnp.concatenate([V, sun_T.eval(points)[:, None]], axis=1)

    D = dirs.shape[0]
    ti = packed_transfer_images(volume, fn_dirs, D + (sun is not None), camera, step=step,
                                chunk=chunk, field_chunk=field_chunk, occupancy=occupancy)
    sun_arrays = None if sun is None else (jnp.asarray(sun.direction, wL.dtype),
                                           jnp.asarray(sun.irradiance, wL.dtype))
    rgb = _contract_phase(ti.transfer, ti.dirs, dirs, wL, g, sun_arrays)
    return TransferImages(rgb, ti.t_far, ti.dirs, ti.albedo, ti.samples)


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
