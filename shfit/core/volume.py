"""Density volumes: the `Volume` PyTree, trilinear sampling and ray-box intersection.

Conventions (docs/design.md, stable):

- ``density`` has shape ``(nx, ny, nz)``; index ``[i, j, k]`` is x, y, z.
- Voxel centres sit at ``bbox_min + (index + 0.5) * voxel_size`` with
  ``voxel_size = (bbox_max - bbox_min) / shape``.
- Density is interpolated trilinearly between voxel centres, clamped to the edge
  value between the outermost centres and the bbox faces (Mitsuba's ``gridvolume``
  with ``wrap_mode="clamp"`` does the same), and is exactly zero outside the bbox.
- Extinction ``sigma_t(x) = sigma_scale * density(x)`` (inverse world units);
  ``albedo`` is a scalar or an RGB triple, ``sigma_s = albedo * sigma_t``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = [
    "Volume", "sample_density", "trilinear", "ray_box", "is_concrete", "y_up_to_z_up",
    "normalized_box", "resampled", "default_step", "DEFAULT_STEP_VOXELS",
]

#: Default march step, in voxels of the smallest voxel edge: half a voxel (the shadow
#: march's error at this step is negligible beside the directions', `shfit.transport.visibility`
#: and experiments/results/bench_visibility.json, ``convergence``; the camera march is second
#: order in it, `shfit.render.image`).
DEFAULT_STEP_VOXELS = 0.5


def is_concrete(x) -> bool:
    """True when ``x`` holds actual values (not a tracer inside jit/grad/vmap)."""
    return not isinstance(x, jax.core.Tracer)


class Volume(eqx.Module):
    """A density grid over an axis-aligned box.

    Attributes:
        density: ``(nx, ny, nz)`` non-negative, finite densities (x, y, z order).
        bbox_min, bbox_max: ``(3,)`` world-space corners, ``bbox_min < bbox_max``.
        sigma_scale: extinction per unit density, ``sigma_t = sigma_scale * density``.
        albedo: scalar or ``(3,)`` RGB single-scattering albedo in ``[0, 1]``.

    Construction checks shapes, finiteness, sign and bbox order whenever the values
    are concrete (they are skipped for tracers, so a `Volume` can be built inside
    ``jax.jit`` or differentiated with respect to its density).
    """

    density: Float[Array, "nx ny nz"]
    bbox_min: Float[Array, "3"]
    bbox_max: Float[Array, "3"]
    sigma_scale: Float[Array, ""]
    albedo: Float[Array, "..."]

    def __init__(self, density, bbox_min=(-1.0, -1.0, -1.0), bbox_max=(1.0, 1.0, 1.0),
                 sigma_scale=1.0, albedo=1.0):
        dens = density if isinstance(density, jax.Array) else jnp.asarray(density)
        if not jnp.issubdtype(dens.dtype, jnp.floating):
            dens = dens.astype(jnp.float32)
        dt = dens.dtype
        self.density = dens
        self.bbox_min = jnp.asarray(bbox_min, dtype=dt)
        self.bbox_max = jnp.asarray(bbox_max, dtype=dt)
        self.sigma_scale = jnp.asarray(sigma_scale, dtype=dt)
        self.albedo = jnp.asarray(albedo, dtype=dt)

    def __check_init__(self):
        if self.density.ndim != 3:
            raise ValueError(
                f"Volume(density=...) must have shape (nx, ny, nz); got shape {self.density.shape}"
            )
        if min(self.density.shape) < 1:
            raise ValueError(f"Volume(density=...) has an empty axis: shape {self.density.shape}")
        for name in ("bbox_min", "bbox_max"):
            v = getattr(self, name)
            if v.shape != (3,):
                raise ValueError(f"Volume({name}=...) must have shape (3,); got {v.shape}")
        if self.albedo.shape not in ((), (3,)):
            raise ValueError(
                "Volume(albedo=...) must be a scalar or an RGB triple;"
                f" got shape {self.albedo.shape}"
            )
        if self.sigma_scale.shape != ():
            raise ValueError("Volume(sigma_scale=...) must be a scalar")
        if is_concrete(self.density):
            d = np.asarray(self.density)
            if not np.all(np.isfinite(d)):
                raise ValueError(
                    f"Volume(density=...) holds {int(np.sum(~np.isfinite(d)))} NaN/Inf values;"
                    " expected finite densities"
                )
            if d.size and d.min() < 0:
                raise ValueError(
                    f"Volume(density=...) has negative values (min {float(d.min()):.4g});"
                    " expected density >= 0"
                )
        if is_concrete(self.bbox_min) and is_concrete(self.bbox_max):
            lo, hi = np.asarray(self.bbox_min), np.asarray(self.bbox_max)
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
                raise ValueError(
                    f"Volume bbox must be finite with bbox_min < bbox_max on every axis;"
                    f" got bbox_min={lo.tolist()}, bbox_max={hi.tolist()}"
                )
        if is_concrete(self.sigma_scale):
            s = float(self.sigma_scale)
            if not (np.isfinite(s) and s >= 0):
                raise ValueError(f"Volume(sigma_scale={s}) must be finite and >= 0")
        if is_concrete(self.albedo):
            a = np.asarray(self.albedo)
            if not (np.all(np.isfinite(a)) and np.all(a >= 0) and np.all(a <= 1)):
                raise ValueError(f"Volume(albedo={a.tolist()}) must lie in [0, 1]")

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.density.shape)

    @property
    def voxel_size(self) -> Float[Array, "3"]:
        return (self.bbox_max - self.bbox_min) / jnp.asarray(self.density.shape, self.density.dtype)

    @property
    def extent(self) -> Float[Array, "3"]:
        return self.bbox_max - self.bbox_min

    @property
    def albedo_rgb(self) -> Float[Array, "3"]:
        return jnp.broadcast_to(self.albedo, (3,))

    def occupied_fraction(self) -> float:
        return float(jnp.mean(self.density > 0))

    def replace(self, **kw) -> Volume:
        fields = dict(density=self.density, bbox_min=self.bbox_min, bbox_max=self.bbox_max,
                      sigma_scale=self.sigma_scale, albedo=self.albedo)
        fields.update(kw)
        return Volume(**fields)

    def sigma_t(self, points: Float[Array, "... 3"]) -> Float[Array, "..."]:
        """Extinction at ``points`` ``(..., 3)``."""
        return self.sigma_scale * sample_density(self, points)


def sample_density(volume: Volume, points: Float[Array, "... 3"]) -> Float[Array, "..."]:
    """Trilinear density at ``points`` ``(..., 3)``; zero outside the bbox.

    Differentiable in ``points`` (almost everywhere) and in ``volume.density``.
    """
    return trilinear(volume.density, volume.bbox_min, volume.bbox_max, points)


def ray_box(origins: Float[Array, "... 3"], dirs: Float[Array, "... 3"],
            bbox_min: Float[Array, "3"], bbox_max: Float[Array, "3"]):
    """Slab-method ray-box intersection.

    Args:
        origins, dirs: ``(..., 3)`` ray origins and directions (need not be unit).
        bbox_min, bbox_max: ``(3,)`` box corners.

    Returns:
        ``(t_near, t_far)``, each ``(...)``: the ray parameter range inside the box,
        with ``t_near`` clamped to ``>= 0``. A ray that misses has ``t_far <= t_near``.
    """
    tiny = jnp.asarray(1e-30 if dirs.dtype == jnp.float64 else 1e-20, dirs.dtype)
    safe = jnp.where(jnp.abs(dirs) < tiny, jnp.where(dirs < 0, -tiny, tiny), dirs)
    inv = 1.0 / safe
    t0 = (bbox_min - origins) * inv
    t1 = (bbox_max - origins) * inv
    tmin = jnp.minimum(t0, t1).max(axis=-1)
    tmax = jnp.maximum(t0, t1).min(axis=-1)
    return jnp.maximum(tmin, 0.0), tmax


def padded_flat(density):
    """Edge-padded copy ``(nx+1, ny+1, nz+1)``, flattened, so that the ``+1``
    neighbours of any clamped index are in bounds (and equal the clamped value): what
    `flat_lookup` reads."""
    return jnp.pad(density, ((0, 1), (0, 1), (0, 1)), mode="edge").reshape(-1)


def flat_lookup(flat, shape, start, dv, mid):
    """Trilinear density at ``start + mid * dv`` (voxel coordinates, ``(3, R)``) from
    the `padded_flat` copy of a ``shape`` grid: eight scalar gathers (module
    docstring). The shadow march's form of `trilinear`: the same
    interpolation, for one scalar grid in voxel coordinates along a ray (``start``,
    ``dv`` per ray, ``mid`` per step), pre-padded once per volume so the inner loop
    has no bounds arithmetic; the kernel of `shfit.transport.visibility`'s march,
    `shfit.fields.dense`'s
    sweep and `shfit.fields.multiscatter`."""
    _, ny, nz = shape
    sy, sx = nz + 1, (ny + 1) * (nz + 1)
    dt = mid.dtype
    u = [jnp.clip(start[a] + mid * dv[a], 0.0, jnp.asarray(shape[a] - 1, dt)) for a in range(3)]
    i = [x.astype(jnp.int32) for x in u]
    fx, fy, fz = (x - k.astype(dt) for x, k in zip(u, i, strict=True))
    base = i[0] * sx + i[1] * sy + i[2]
    c = [flat.at[base + o].get(mode="promise_in_bounds")
         for o in (0, 1, sy, sy + 1, sx, sx + 1, sx + sy, sx + sy + 1)]
    c00 = c[0] + (c[4] - c[0]) * fx
    c01 = c[1] + (c[5] - c[1]) * fx
    c10 = c[2] + (c[6] - c[2]) * fx
    c11 = c[3] + (c[7] - c[3]) * fx
    c0 = c00 + (c10 - c00) * fy
    c1 = c01 + (c11 - c01) * fy
    return c0 + (c1 - c0) * fz


def trilinear(grid: Array, bbox_min: Float[Array, "3"],
              bbox_max: Float[Array, "3"], points: Float[Array, "... 3"],
              *, outside_zero: bool = True, one_gather: bool = False) -> Array:
    """Trilinear interpolation of a cell-centred grid with trailing channels.

    The same convention as `sample_density` (centres at ``bbox_min + (i + 0.5) * h``,
    clamped to the edge values inside the box), generalised to ``grid`` of shape
    ``(nx, ny, nz, *C)``; outside the box the result is zero when ``outside_zero``,
    else the clamped edge value. Returns ``(..., *C)``.

    The project's one trilinear lookup (density, dense transfer grids, the camera march,
    the samplers; `flat_lookup` is its ray form for the shadow march and the sweeps):
    the eight corners are read from the flattened grid at flat indices (an upper
    neighbour past the last centre reads the clamped one: its stride is zero).
    ``one_gather`` (static) changes only how the corners are fetched, not the values:
    ``False`` (default) eight gathers of ``(P, *R)``, ``True`` one gather of
    ``(P, 8, *R)``. On XLA:CPU, outside loops the eight gathers are the faster (the one
    row gather lowers to a generic gather); inside the fused march's ``while_loop``
    (`shfit.transport.march`, `shfit.render.shading`) XLA:CPU fuses the one gather into its
    consumer and the eight are the slower, so the march passes ``one_gather=True`` (timed
    by hand; no committed result holds the comparison). The gradient in the density is a
    flat scatter-add.
    """
    grid, points = jnp.asarray(grid), jnp.asarray(points)
    nx, ny, nz = grid.shape[:3]
    R = grid.shape[3:]
    lead = points.shape[:-1]
    p = points.reshape(-1, 3)
    shape = jnp.asarray(grid.shape[:3])
    vs = (bbox_max - bbox_min) / shape.astype(p.dtype)
    u = (p - bbox_min) / vs - 0.5
    u = jnp.clip(u, 0.0, (shape - 1).astype(u.dtype))
    i0f = jnp.floor(u)
    f = u - i0f
    i0 = i0f.astype(jnp.int32)
    stride = jnp.where(i0 < shape - 1, jnp.asarray([ny * nz, nz, 1], jnp.int32), 0)
    base = i0[:, 0] * (ny * nz) + i0[:, 1] * nz + i0[:, 2]
    sx, sy, sz = stride[:, 0], stride[:, 1], stride[:, 2]
    flat = grid.reshape((nx * ny * nz,) + R)
    corners = (base, base + sx, base + sy, base + sx + sy,
               base + sz, base + sx + sz, base + sy + sz, base + sx + sy + sz)
    if one_gather:  # (P, 8, *R) in one gather
        g8 = flat[jnp.stack(corners, -1)]
        g = [g8[:, c] for c in range(8)]
    else:
        g = [flat[i] for i in corners]

    def w(a):
        return a.reshape(a.shape + (1,) * len(R))

    fx, fy, fz = w(f[:, 0]), w(f[:, 1]), w(f[:, 2])
    c00 = g[0] * (1 - fx) + g[1] * fx
    c10 = g[2] * (1 - fx) + g[3] * fx
    c01 = g[4] * (1 - fx) + g[5] * fx
    c11 = g[6] * (1 - fx) + g[7] * fx
    val = (c00 * (1 - fy) + c10 * fy) * (1 - fz) + (c01 * (1 - fy) + c11 * fy) * fz
    if outside_zero:
        inside = jnp.all((p >= bbox_min) & (p <= bbox_max), axis=-1)
        val = jnp.where(w(inside), val, jnp.zeros((), val.dtype))
    return val.reshape(lead + R)


def default_step(volume: Volume, step=None, *, who: str | None = None):
    """The march step in world units: ``step`` checked (positive, finite), or when it is
    ``None`` the default, `DEFAULT_STEP_VOXELS` of the smallest voxel edge (a float,
    computed in float64 from the box; a traced scalar when the box is traced). The one
    step rule of the camera march, the shadow march and the samplers; a refused step's
    error starts with ``who: `` when given (the function that took the step)."""
    if step is None:
        if not (is_concrete(volume.bbox_min) and is_concrete(volume.bbox_max)):
            return DEFAULT_STEP_VOXELS * jnp.min(volume.voxel_size)
        ext = np.asarray(volume.bbox_max, np.float64) - np.asarray(volume.bbox_min, np.float64)
        return DEFAULT_STEP_VOXELS * float(np.min(ext / np.asarray(volume.shape)))
    if not is_concrete(step):
        return step
    where = f"{who}: " if who else ""
    try:
        step = float(step)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}step={step!r}: expected a positive, finite step in world"
                         " units") from e
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"{where}step={step}: expected a positive, finite step in world"
                         " units")
    return step


def y_up_to_z_up(volume: Volume) -> Volume:
    """Turn a y-up volume (Houdini, Maya, OpenVDB files) so that its up axis is ``+z``.

    The proper rotation ``(x, y, z) -> (x, -z, y)`` (determinant +1, no mirror): old ``+y``
    becomes ``+z``, old ``+z`` becomes ``-y``. The density array is permuted and flipped
    to match, and the box follows.
    """
    d = jnp.flip(jnp.transpose(volume.density, (0, 2, 1)), axis=1)
    lo, hi = volume.bbox_min, volume.bbox_max
    new_lo = jnp.stack([lo[0], -hi[2], lo[1]])
    new_hi = jnp.stack([hi[0], -lo[2], hi[1]])
    return volume.replace(density=d, bbox_min=new_lo, bbox_max=new_hi)


def normalized_box(volume: Volume) -> Volume:
    """The same volume in a box centred at the origin whose longest axis spans [-1, 1].

    Extinction is per unit length, so ``sigma_scale`` is scaled by the same factor to
    keep every optical depth unchanged.
    """
    centre = 0.5 * (volume.bbox_min + volume.bbox_max)
    scale = 2.0 / jnp.max(volume.extent)
    return volume.replace(bbox_min=(volume.bbox_min - centre) * scale,
                          bbox_max=(volume.bbox_max - centre) * scale,
                          sigma_scale=volume.sigma_scale / scale)


def resampled(volume: Volume, longest: int) -> Volume:
    """The volume resampled (linear filter, area-preserving for downsampling) to
    ``longest`` voxels along its longest axis, keeping the voxels' aspect."""
    shape = np.asarray(volume.density.shape, float)
    new = tuple(max(2, int(round(s * longest / shape.max()))) for s in shape)
    if new == tuple(volume.density.shape):
        return volume
    d = jax.image.resize(volume.density, new, "linear", antialias=True)
    return volume.replace(density=jnp.maximum(d, 0.0))
