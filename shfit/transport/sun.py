"""The direct sun: a directional light shaded with its own transmittance, never through
SH (docs/design.md, physics: ``sun_mode = "direct"``).

**Physics.** A directional light of irradiance ``E`` (RGB, at normal incidence) from
``sun_dir = s`` (a unit vector pointing *towards* the sun; Mitsuba's ``directional``
emitter's ``direction`` is ``-s``). At a sample ``x`` on a camera ray of direction
``d`` it adds the in-scattered radiance

    L_sun(x) = σ_s(x) E p(s·d) T(x → sun),    T(x → sun) = exp(-∫_0^∞ σ_t(x + u s) du)

(`shfit.scene.phase`: ``μ = s·d``, the cosine between the sunlight's propagation ``-s`` and
the scattered light's ``-d``). The phase is exact and constant along a camera ray, so
with the march's weights ``w_n`` (``Σ_n w_n ≈ ∫ T σ_t dt``) the sun's image is
``E p(s·d) · albedo Σ_n w_n T(x_n → sun)``: one scalar lookup per shading sample.

**Transmittance fields** (`SunTransmittance`, ``eval(points (n, 3)) -> (n,)``):

- `SunGrid`: a cell-centred grid of ``T`` over the box, built by *one* optical-depth
  sweep along ``s`` (`sun_transmittance_grid`: the dense SH grid's sweep,
  `shfit.fields.dense`, with the single direction ``s``), trilinear at render time. Moving
  the sun costs one sweep. Its error is the sweep's numerical diffusion
  (``O(h)`` in the grid spacing, tests/fields/test_dense.py) plus trilinear interpolation.
- `SunExact`: `shfit.transport.visibility.transmittance` at every query (the exact and the
  reference renderers).
- `SunFitted`: a fitted model of ``T`` (any `shfit.fields.poly` field of one value, fitted
  to the exact ``T`` at a method's own scattered samples, `sun_transmittance_at`, with
  the method's solver), clamped to ``[0, 1]``: the fitted methods' sun, as small as
  their transfer.
"""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from shfit.core.volume import Volume, trilinear
from shfit.scene.phase import check_g, hg
from shfit.transport.sweep import transmittance_grid_sweep
from shfit.transport.visibility import transmittance

__all__ = [
    "Sun",
    "SunTransmittance",
    "SunGrid",
    "SunExact",
    "SunFitted",
    "sun_transmittance_at",
    "sun_transmittance_grid",
    "sun_grid",
    "sun_phase",
    "sun_inscatter",
]


def _unit(v, who):
    a = np.asarray(v, np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) == 0:
        raise ValueError(f"{who}={v!r}: expected a finite, non-zero 3-vector (towards the sun)")
    return a / np.linalg.norm(a)


class Sun(eqx.Module):
    """A directional light: ``direction`` ``(3,)`` unit vector *towards* the sun,
    ``irradiance`` ``(3,)`` RGB at normal incidence (``sun_strength * sun_rgb``)."""

    direction: Float[Array, "3"]
    irradiance: Float[Array, "3"]

    def __init__(self, direction, irradiance):
        self.direction = _unit(direction, "Sun(direction)")
        e = np.broadcast_to(np.asarray(irradiance, np.float64), (3,)).copy()
        if not (np.all(np.isfinite(e)) and np.all(e >= 0)):
            raise ValueError(f"Sun(irradiance={irradiance!r}): expected finite values >= 0")
        self.irradiance = e


def sun_phase(sun_dir: Float[Array, "3"], ray_dirs: Float[Array, "... 3"], g
              ) -> Float[Array, "..."]:
    """HG phase ``p(s·d)`` of the sunlight scattered into camera rays of direction
    ``ray_dirs (..., 3)`` (unit, from the camera into the scene): ``(...)``."""
    ray_dirs = jnp.asarray(ray_dirs)
    s = jnp.asarray(sun_dir, ray_dirs.dtype)
    return hg(ray_dirs @ s, g)


class SunTransmittance(eqx.Module):
    """``T(x → sun)`` as a function of position: ``eval(points (n, 3)) -> (n,)``."""

    @abc.abstractmethod
    def eval(self, points: Float[Array, "n 3"]) -> Float[Array, " n"]:
        """Transmittance towards the sun at ``points``."""

    @property
    @abc.abstractmethod
    def storage_bytes(self) -> int:
        """Bytes read at render time."""


class SunGrid(SunTransmittance):
    """A cell-centred grid ``values (gx, gy, gz)`` of ``T(x → sun)`` over a box,
    trilinear between the nodes (`shfit.core.volume.trilinear`; zero outside the box, where
    no sample is shaded: the density is zero there)."""

    values: Float[Array, "gx gy gz"]
    bbox_min: Float[Array, "3"]
    bbox_max: Float[Array, "3"]

    def __check_init__(self):
        if self.values.ndim != 3:
            raise ValueError(f"SunGrid(values=...) must be (gx, gy, gz); got {self.values.shape}")

    def eval(self, points, *, one_gather: bool = False):
        """``T`` at ``points``; ``one_gather`` (static) as `shfit.core.volume.trilinear`'s: the
        same values, fetched by one gather (faster inside the march's loop,
        `shfit.render.shading.LitShader`)."""
        # float16 storage: corners gathered as stored, weighted in float32 (cast on read)
        points = jnp.asarray(points, jnp.promote_types(self.values.dtype, jnp.float32))
        return trilinear(self.values[..., None], self.bbox_min.astype(points.dtype),
                         self.bbox_max.astype(points.dtype), points,
                         one_gather=one_gather)[..., 0]

    @property
    def storage_bytes(self) -> int:
        return int(self.values.size * self.values.dtype.itemsize)


class SunExact(SunTransmittance):
    """Exact ``T(x → sun)`` at every query: `shfit.transport.visibility.transmittance` of the
    one direction (its step and early termination; ``step=None`` is its default)."""

    volume: Volume
    direction: Float[Array, "3"]
    step: float | None = eqx.field(static=True, default=None)

    def eval(self, points):

        points = jnp.asarray(points, self.volume.density.dtype)
        d = jnp.asarray(self.direction, points.dtype)[None]
        return transmittance(self.volume, points, d, step=self.step)[:, 0]

    @property
    def storage_bytes(self) -> int:
        d = self.volume.density
        return int(d.size * d.dtype.itemsize)


class SunFitted(SunTransmittance):
    """A fitted field ``field`` with ``eval(points) -> (n, 1)`` (e.g.
    `shfit.fields.poly.fit_polynomial` of ``T`` at scattered samples), read as ``T(x → sun)``
    clamped to ``[0, 1]`` (a least-squares fit may overshoot; ``T`` cannot)."""

    field: Any

    def eval(self, points):
        v = self.field.eval(points)
        return jnp.clip(jnp.reshape(v, v.shape[:1]), 0.0, 1.0)

    @property
    def storage_bytes(self) -> int:
        return int(self.field.storage_bytes)


def sun_transmittance_at(volume: Volume, points: Float[Array, "n 3"], sun_dir, *,
                         step: float | None = None) -> Float[Array, " n"]:
    """Exact ``T(x → sun)`` at ``points`` (one direction of
    `shfit.transport.visibility.transmittance`): the values a fitted sun field is fitted to."""

    s = _unit(sun_dir, "sun_transmittance_at(sun_dir)")
    points = jnp.asarray(points)
    return transmittance(volume, points, jnp.asarray(s[None], points.dtype), step=step)[:, 0]


def sun_transmittance_grid(volume: Volume, resolution, sun_dir, *,
                           step: float | None = None) -> Float[Array, "gx gy gz"]:
    """``T(x → sun)`` at the cell-centred nodes of ``resolution`` over the volume's box,
    by one optical-depth sweep along ``sun_dir`` (the dense grid's sweep,
    `shfit.fields.dense.dense_grid_sweep`, with the one direction: weight ``sqrt(4π)`` on
    ``Y_00 = 1/sqrt(4π)`` makes its single coefficient ``V`` itself).

    Args:
        volume: the medium.
        resolution: an int or ``(gx, gy, gz)``.
        sun_dir: ``(3,)`` towards the sun (normalised here).
        step: the sweep's longest substep in world units (default: the dense grid's).

    Returns:
        ``(gx, gy, gz)`` in the volume's dtype.
    """
    s = _unit(sun_dir, "sun_transmittance_grid(sun_dir)")
    try:
        return transmittance_grid_sweep(volume, resolution, s, step=step)
    except ValueError as e:
        raise ValueError(f"sun_transmittance_grid: {e}") from None


def sun_grid(volume: Volume, resolution, sun_dir, *, step: float | None = None) -> SunGrid:
    """`SunGrid` over the volume's box from `sun_transmittance_grid`."""
    v = sun_transmittance_grid(volume, resolution, sun_dir, step=step)
    return SunGrid(v, jnp.asarray(volume.bbox_min, v.dtype), jnp.asarray(volume.bbox_max, v.dtype))


def sun_inscatter(volume: Volume, points: Float[Array, "n 3"], ray_dirs: Float[Array, "n 3"],
                  sun: Sun, g, transmittance: Float[Array, " n"]) -> Float[Array, "n 3"]:
    """Per-sample in-scattered sun radiance ``σ_s(x) E p(s·d) T(x → sun)``: ``(n, 3)``.

    Args:
        volume: the medium (``σ_s = albedo σ_t``).
        points: ``(n, 3)`` sample positions; ray_dirs: ``(n, 3)`` their camera rays'
            unit directions.
        sun: the `Sun`; g: HG asymmetry in ``(-1, 1)``.
        transmittance: ``(n,)`` ``T(x → sun)`` at ``points`` (a `SunTransmittance`'s
            ``eval``).
    """
    check_g(g, "sun_inscatter(g)")
    points = jnp.asarray(points)
    dt = points.dtype
    sig_s = volume.sigma_t(points)[:, None] * jnp.asarray(volume.albedo_rgb, dt)
    p = sun_phase(sun.direction, jnp.asarray(ray_dirs, dt), g)
    E = jnp.asarray(sun.irradiance, dt)
    return sig_s * (p * jnp.asarray(transmittance, dt))[:, None] * E
