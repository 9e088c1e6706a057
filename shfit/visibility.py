"""SH transfer (visibility) vectors by ray marching.

``t_k(x) = ∫ V(x, ω) Y_k(ω) dω`` with ``V(x, ω) = exp(-∫_0^∞ sigma_t(x + s ω) ds)``.

The integral over directions uses a quadrature rule on the sphere
(`shfit.sh.sphere_rule`); the optical depth along each direction is a midpoint rule
with a fixed step from the point to the box exit (the last, partial step gets its
true length), so the error is second order in the step for smooth densities.

Chunking: points are padded to a multiple of ``chunk`` and processed chunk by chunk
(``lax.map``), so memory is bounded by ``chunk * directions`` whatever the number of
points, and the result does not depend on ``chunk``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .sh import sh_basis, sphere_rule
from .volume import Volume, ray_box, sample_density

__all__ = [
    "transfer_at",
    "transmittance",
    "default_step",
    "DEFAULT_DIRECTIONS",
]

#: Default number of directions for `transfer_at` (spherical Fibonacci). With 4 bands
#: the projection error of a visibility function with sharp edges is then below about
#: 1% of ``|t|`` (measured in tests/test_visibility.py).
DEFAULT_DIRECTIONS = 256
#: Default march step in voxels.
DEFAULT_STEP_VOXELS = 0.5
DEFAULT_CHUNK = 256


def default_step(volume: Volume) -> float:
    """Half the smallest voxel edge, in world units."""
    return DEFAULT_STEP_VOXELS * float(jnp.min(volume.voxel_size))


def _num_steps(volume: Volume, step: float) -> int:
    diag = float(jnp.linalg.norm(volume.extent))
    return max(1, int(math.ceil(diag / step)))


def _optical_depth(volume: Volume, origins, dirs, step, n_steps):
    """Midpoint-rule optical depth from ``origins`` along unit ``dirs`` to the box exit.

    ``origins`` ``(..., 3)``, ``dirs`` ``(..., 3)`` broadcastable; returns ``(...)``.
    """
    t_near, t_far = ray_box(origins, dirs, volume.bbox_min, volume.bbox_max)
    t_far = jnp.maximum(t_far, t_near)
    h = jnp.asarray(step, origins.dtype)

    def body(j, tau):
        s0 = t_near + j * h
        seg = jnp.clip(t_far - s0, 0.0, h)
        mid = s0 + 0.5 * seg
        x = origins + mid[..., None] * dirs
        return tau + seg * sample_density(volume, x)

    shape = jnp.broadcast_shapes(origins.shape[:-1], dirs.shape[:-1])
    tau = jax.lax.fori_loop(0, n_steps, body, jnp.zeros(shape, origins.dtype))
    return volume.sigma_scale * tau


def _chunked(fn, points, chunk):
    """Apply ``fn`` to ``points`` ``(n, 3)`` in padded chunks; concatenate results."""
    n = points.shape[0]
    n_chunks = max(1, -(-n // chunk))
    pad = n_chunks * chunk - n
    padded = jnp.concatenate([points, jnp.broadcast_to(points[:1], (pad, 3))], 0) if pad else points
    out = jax.lax.map(fn, padded.reshape(n_chunks, chunk, 3))
    return out.reshape((n_chunks * chunk,) + out.shape[2:])[:n]


@functools.partial(jax.jit, static_argnames=("n_steps", "chunk"))
def _transmittance_jit(volume, points, dirs, step, n_steps, chunk):
    def fn(p):
        return jnp.exp(-_optical_depth(volume, p[:, None, :], dirs[None, :, :], step, n_steps))
    return _chunked(fn, points, chunk)


def transmittance(volume: Volume, points: Float[Array, "n 3"], dirs: Float[Array, "D 3"],
                  *, step: float | None = None, chunk: int = DEFAULT_CHUNK
                  ) -> Float[Array, "n D"]:
    """``V(x_i, ω_j)`` for every point and direction: ``(n, D)``."""
    points = _check_points(points, volume)
    dirs = jnp.asarray(dirs, points.dtype)
    step = default_step(volume) if step is None else float(step)
    return _transmittance_jit(volume, points, dirs, step, _num_steps(volume, step), int(chunk))


@functools.partial(jax.jit, static_argnames=("bands", "n_steps", "chunk"))
def _transfer_jit(volume, points, dirs, weights, step, bands, n_steps, chunk):
    Yw = sh_basis(dirs, bands) * weights[:, None]  # (D, K)

    def fn(p):
        V = jnp.exp(-_optical_depth(volume, p[:, None, :], dirs[None, :, :], step, n_steps))
        return V @ Yw

    return _chunked(fn, points, chunk)


def _check_points(points, volume):
    points = jnp.asarray(points)
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = points.astype(volume.density.dtype)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3); got {points.shape}")
    if points.shape[0] == 0:
        raise ValueError("points is empty; expected at least one point")
    if not isinstance(points, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(points))):
        raise ValueError("points holds NaN or Inf; expected finite positions")
    return points


def transfer_at(volume: Volume, points: Float[Array, "n 3"], bands: int, *,
                directions: int = DEFAULT_DIRECTIONS, step: float | None = None,
                rule: str = "fibonacci", chunk: int = DEFAULT_CHUNK) -> Float[Array, "n K"]:
    """Exact SH transfer vectors ``t_k(x) = ∫ V(x, ω) Y_k(ω) dω`` at ``points``.

    Args:
        volume: the medium.
        points: ``(n, 3)`` world positions (inside or outside the box).
        bands: number of SH bands ``L`` (static); ``K = L*L``.
        directions: size of the quadrature rule on the sphere (default
            `DEFAULT_DIRECTIONS`).
        step: march step in world units (default: half the smallest voxel edge).
        rule: ``"fibonacci"`` or ``"gauss"`` (see `shfit.sh.sphere_rule`).
        chunk: points per chunk (static); memory ``~ chunk * directions`` floats.

    Returns:
        ``(n, K)`` in the dtype of ``points`` (float32 unless float64 was asked for).
        Differentiable in ``points`` and ``volume.density``.
    """
    points = _check_points(points, volume)
    dirs, w = sphere_rule(int(directions), rule, points.dtype)
    step = default_step(volume) if step is None else float(step)
    if not step > 0:
        raise ValueError(f"transfer_at(step={step}): expected a positive step")
    return _transfer_jit(volume, points, dirs, w, step, int(bands),
                         _num_steps(volume, step), int(chunk))


def grid_points(volume: Volume, resolution) -> Float[Array, "gx gy gz 3"]:
    """Cell-centred grid points of ``resolution`` over the volume's box (the dense SH
    grid's nodes, same convention as the density grid)."""
    res = tuple(int(r) for r in resolution)
    lo, hi = np.asarray(volume.bbox_min), np.asarray(volume.bbox_max)
    axes = [lo[a] + (np.arange(res[a]) + 0.5) * (hi[a] - lo[a]) / res[a] for a in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    return jnp.asarray(g, volume.density.dtype)


def dense_grid_naive(volume: Volume, resolution, bands: int, **kw) -> Float[Array, "gx gy gz K"]:
    """The paper's baseline: `transfer_at` at every node of a cell-centred grid."""
    g = grid_points(volume, resolution)
    t = transfer_at(volume, g.reshape(-1, 3), bands, **kw)
    return t.reshape(g.shape[:3] + (t.shape[-1],))
