"""Camera, single-scatter environment renderer over any `TransferField`, its reference.

Physics (DESIGN.md): along a camera ray ``o + t d``,
``L = ∫ T(t) sigma_s(x)/(4π) Σ_k l_k t_k(x) dt + T_far L_env(d)``.

Quadrature. The ray is marched from ``t_start`` with a fixed step ``h`` (default half a
voxel). Sample ``n`` covers ``[t_start + n h, t_start + (n+1) h]`` (the last one is cut at
``t_end``), its density is read at the segment's midpoint, and it contributes the exact
integral of ``T sigma_t`` over a segment of constant extinction,
``w_n = T_n (1 - exp(-sigma_t seg))``, ``T_{n+1} = T_n exp(-sigma_t seg)``. The image is
``albedo/(4π) Σ_n w_n Σ_k l_k t_k(x_n) + T_far L_env(d)``: second order in ``h``, and with
albedo 1 and ``L_s = L_env = 1`` the weights and ``T_far`` sum to one exactly.

Where the time goes. Every march shares the ray set-up: an occupancy grid of
``BRICK^3``-voxel bricks (`Occupancy`, dilated by one brick, so it is conservative for
trilinear lookups and for the coarse march) gives each ray the interval
``[t_start, t_end]`` between its first and last occupied brick; outside it the density
is exactly zero, so skipping it changes nothing. The fine march is a ``lax.while_loop``
per fixed-size chunk of pixels (`DEFAULT_CHUNK`, padded) that stops when every ray in it
has left its interval or its transmittance fell below `T_CUTOFF` (early termination).
Then one of two paths shades the samples that matter (``w_n > 0``):

- *Fused, one pass* (the default for cheap fields whose ``eval`` traces: `DenseGrid`,
  `shfit.fit.GlobalPoly`; ``fused=True`` for any other traceable field). At each step
  with any ``w_n > 0`` in the chunk the field is evaluated at the chunk's sample points
  inside the loop and
  ``w_n t(x_n) · l`` is accumulated straight into RGB (or ``w_n t(x_n)`` into the
  transfer image when `transfer_images` asks). The light is folded into the field
  first where the field is linear in its values (a dense grid of ``K`` channels becomes
  one of 3; a polynomial's coefficients ``(m, K) @ (K, 3)``), and a global polynomial
  is restricted to each ray once per chunk (a degree-``D`` polynomial in ``t``, held as
  ``D + 1`` Chebyshev coefficients), so a step costs a Clenshaw sum of ``D`` terms.
  `bare_march` is this loop with no field (the floor every method pays).
- *Two passes* (`shfit.fields.Exact`, `shfit.fit.MLS`, `shfit.fit.LocalPoly`, the
  reference, or ``fused=False``). Pass 1 records each ray's samples with ``w_n > 0`` (step index and
  weight); pass 2 packs those of the whole image on the host and evaluates the field on
  them in fixed-size padded chunks (`DEFAULT_FIELD_CHUNK`), so an expensive field runs
  only where density is non-zero and light still reaches the eye.

Both give a per-pixel *transfer image* ``P_k = 1/(4π) Σ_n w_n t_k(x_n)``
(`TransferImages`), and the image is ``albedo * P @ l + T_far L_env(d)`` (`relight`):
relighting a fixed view is one matrix product. The fused RGB render and the two-pass
one agree to round-off (the tests check dense, global and local fields).

Early termination drops the rest of a ray once ``T < T_CUTOFF``: the image is then low by
at most ``T_CUTOFF`` times the largest in-scattered radiance, and ``T_far`` is the
transmittance at that point (at most ``T_CUTOFF``) rather than the true, smaller one.

Results do not depend on the chunk sizes (each ray's samples depend only on the ray and
the occupancy grid; the fused path to float32 round-off, as XLA vectorises each chunk
shape its own way). The *differentiable* path (`render_image(..., differentiable=True)`,
taken automatically when the density is a tracer) marches every ray over the same
samples with a ``lax.scan`` (reverse-mode differentiable) and shades them all; it agrees
with the packed path to round-off. Gradients flow to the density (through the camera
rays' weights and transmittance, the transfer field held fixed), to the lighting
coefficients and to the environment map (background).

`render_reference` replaces ``Σ_k l_k t_k(x)`` with a direct quadrature
``Σ_d w_d V(x, ω_d) L_d`` over many directions (`shfit.visibility.transmittance`,
`shfit.lighting.cell_radiance`): no SH truncation and no spatial approximation.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .fields import DenseGrid, Exact, TransferField
from .lighting import Environment, cell_radiance, project_sh, sh_radiance
from .sh import sphere_rule
from .volume import Volume, is_concrete, ray_box, sample_density

__all__ = [
    "Camera",
    "Occupancy",
    "TransferImages",
    "build_occupancy",
    "full_occupancy",
    "transfer_images",
    "relight",
    "render_image",
    "render_exact_sh",
    "render_reference",
    "render_reference_images",
    "bare_march",
    "BRICK",
    "T_CUTOFF",
    "DEFAULT_CHUNK",
    "DEFAULT_FIELD_CHUNK",
    "DEFAULT_STEP_VOXELS",
    "DEFAULT_REFERENCE_DIRECTIONS",
]

#: Early termination: a ray stops once its transmittance falls below this.
T_CUTOFF = 1e-4
#: Occupancy brick edge, in voxels.
BRICK = 8
#: Default camera-ray step, in voxels (of the smallest voxel edge).
DEFAULT_STEP_VOXELS = 0.5
#: Pixels per march chunk (contiguous rows, so a chunk's rays are coherent).
DEFAULT_CHUNK = 4096
#: Samples per transfer-field evaluation chunk.
DEFAULT_FIELD_CHUNK = 8192
#: Directions of the reference's quadrature (spherical Fibonacci).
DEFAULT_REFERENCE_DIRECTIONS = 1024

_FOUR_PI = 4.0 * math.pi


# --------------------------------------------------------------------------------------
# Camera


class Camera(eqx.Module):
    """A pinhole camera (DESIGN.md): at ``origin`` looking at ``target``, world up
    ``+z``, ``fov`` the horizontal field of view in degrees, one ray through each pixel
    centre, row 0 at the top of the image, column 0 at the left.

    Camera right is ``forward x up`` (so a camera looking along ``+y`` has ``+x`` on
    its right) and camera up is ``right x forward``.
    """

    origin: Float[Array, "3"]
    target: Float[Array, "3"]
    fov: float = eqx.field(static=True, default=40.0)
    width: int = eqx.field(static=True, default=64)
    height: int = eqx.field(static=True, default=64)

    def __init__(self, origin, target=(0.0, 0.0, 0.0), fov=40.0, width=64, height=64):
        self.origin = np.asarray(origin, np.float64)
        self.target = np.asarray(target, np.float64)
        self.fov = float(fov)
        self.width = int(width)
        self.height = int(height)

    def __check_init__(self):
        for name in ("origin", "target"):
            v = getattr(self, name)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"Camera({name}=...) must be a finite 3-vector; got {v}")
        if not 0 < self.fov < 180:
            raise ValueError(f"Camera(fov={self.fov}): expected degrees in (0, 180)")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"Camera(width={self.width}, height={self.height}): need >= 1")
        f = self.target - self.origin
        if np.linalg.norm(f) == 0:
            raise ValueError("Camera: origin and target coincide")
        f = f / np.linalg.norm(f)
        if np.linalg.norm(np.cross(f, [0.0, 0.0, 1.0])) < 1e-6:
            raise ValueError("Camera: the view direction is parallel to the world up +z")

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(forward, right, up)`` unit vectors (float64 numpy)."""
        f = self.target - self.origin
        f = f / np.linalg.norm(f)
        r = np.cross(f, [0.0, 0.0, 1.0])
        r = r / np.linalg.norm(r)
        u = np.cross(r, f)
        return f, r, u

    def rays(self, dtype=jnp.float32) -> tuple[Array, Array]:
        """``origins (H, W, 3)`` and unit ``dirs (H, W, 3)`` of the pixel-centre rays."""
        f, r, u = self.basis()
        tx = math.tan(math.radians(self.fov) / 2)
        ty = tx * self.height / self.width
        x = (2 * (np.arange(self.width) + 0.5) / self.width - 1) * tx
        y = (1 - 2 * (np.arange(self.height) + 0.5) / self.height) * ty
        d = f + x[None, :, None] * r + y[:, None, None] * u
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        o = np.broadcast_to(self.origin, d.shape)
        return jnp.asarray(o, dtype), jnp.asarray(d, dtype)


# --------------------------------------------------------------------------------------
# Occupancy (empty-space skipping)


class Occupancy(eqx.Module):
    """Coarse occupancy: ``mask[b]`` is True when brick ``b`` (``brick^3`` voxels) or one
    of its 26 neighbours holds a voxel with density > 0. Bricks tile the volume's box
    from ``bbox_min`` with edge ``brick * voxel_size`` (the last ones may overhang)."""

    mask: Any  # (bx, by, bz) bool
    bbox_min: Float[Array, "3"]
    brick_size: Float[Array, "3"]
    brick: int = eqx.field(static=True, default=BRICK)

    @property
    def occupied_fraction(self) -> float:
        return float(jnp.mean(self.mask))


def build_occupancy(volume: Volume, brick: int = BRICK) -> Occupancy:
    """`Occupancy` of a volume with concrete density (numpy; not differentiable)."""
    if not is_concrete(volume.density):
        raise ValueError("build_occupancy needs a concrete density (build it outside jit/grad"
                         " and pass occupancy=...)")
    if brick < 1:
        raise ValueError(f"build_occupancy(brick={brick}): expected >= 1")
    d = np.asarray(volume.density) > 0
    nb = [-(-s // brick) for s in d.shape]
    pad = np.zeros([n * brick for n in nb], bool)
    pad[: d.shape[0], : d.shape[1], : d.shape[2]] = d
    occ = pad.reshape(nb[0], brick, nb[1], brick, nb[2], brick).any(axis=(1, 3, 5))
    dil = np.zeros([n + 2 for n in nb], bool)
    for i in range(3):
        for j in range(3):
            for k in range(3):
                dil[i:i + nb[0], j:j + nb[1], k:k + nb[2]] |= occ
    mask = dil[1:-1, 1:-1, 1:-1]
    dt = volume.density.dtype
    return Occupancy(jnp.asarray(mask), jnp.asarray(volume.bbox_min, dt),
                     jnp.asarray(volume.voxel_size * brick, dt), int(brick))


def full_occupancy(volume: Volume) -> Occupancy:
    """One occupied brick covering the box: no empty-space skipping (the default for
    traced densities)."""
    dt = volume.density.dtype
    return Occupancy(jnp.ones((1, 1, 1), bool), jnp.asarray(volume.bbox_min, dt),
                     jnp.asarray(volume.extent, dt), max(volume.shape))


@functools.partial(jax.jit, static_argnames=("n_coarse", "n_real"))
def _ray_intervals(bbox_min, bbox_max, occ: Occupancy, o, d, h, n_coarse: int,
                   n_real: int | None = None):
    """Per-ray ``[t_start, t_end]`` between the first and last occupied brick.

    Coarse samples every half brick from the box entry to the box exit (both ends
    included). Because the mask is dilated by a brick, the coarse sample just before the
    first occupied point (and just after the last) is in the mask, so the interval
    contains every point of non-zero density; one more coarse step of margin on either
    side absorbs round-off. The ends are snapped outwards to the fine lattice of a march
    from the box entry (step ``h``). A ray that meets no occupied brick gets an empty
    interval.
    """
    t_near, t_far = ray_box(o, d, bbox_min, bbox_max)
    t_far = jnp.maximum(t_far, t_near)
    s = 0.5 * jnp.min(occ.brick_size)
    shape = jnp.asarray(occ.mask.shape)
    j = jnp.arange(n_coarse, dtype=o.dtype)
    tc = jnp.minimum(t_near[..., None] + j * s, t_far[..., None])  # (..., n_coarse)
    x = o[..., None, :] + tc[..., None] * d[..., None, :]
    b = jnp.floor((x - occ.bbox_min) / occ.brick_size).astype(jnp.int32)
    b = jnp.clip(b, 0, shape - 1)
    hit = occ.mask[b[..., 0], b[..., 1], b[..., 2]] & (t_far > t_near)[..., None]
    big = jnp.asarray(jnp.finfo(o.dtype).max, o.dtype)
    first = jnp.min(jnp.where(hit, tc, big), -1)
    last = jnp.max(jnp.where(hit, tc, -big), -1)
    any_hit = jnp.any(hit, -1)
    # Snap to the lattice of a march from the box entry, so that skipping only drops
    # samples of exactly zero density and the kept samples are the same as without it.
    k0 = jnp.floor(jnp.maximum(first - s - t_near, 0.0) / h)
    k1 = jnp.ceil(jnp.maximum(last + s - t_near, 0.0) / h)
    t_start = jnp.where(any_hit, t_near + k0 * h, t_near)
    t_end = jnp.where(any_hit, jnp.minimum(t_near + k1 * h, t_far), t_near)
    if n_real is not None:  # rays past n_real are padding: empty intervals
        real = jnp.arange(o.shape[0]) < n_real
        t_start = jnp.where(real, t_start, 0.0)
        t_end = jnp.where(real, t_end, 0.0)
    return t_start, t_end


def _sample(o, d, t_start, t_end, n, h):
    """Midpoint and length of segment ``n`` of a ray (``n`` broadcastable)."""
    t0 = t_start + n * h
    seg = jnp.clip(t_end - t0, 0.0, h)
    x = o + (t0 + 0.5 * seg)[..., None] * d
    return x, seg


# --------------------------------------------------------------------------------------
# Pass 1: march


def _default_step(volume: Volume, step):
    if step is None:
        return DEFAULT_STEP_VOXELS * float(np.min(np.asarray(volume.voxel_size)))
    step = float(step)
    if not (step > 0 and np.isfinite(step)):
        raise ValueError(f"step={step}: expected a positive, finite step in world units")
    return step


@functools.partial(jax.jit, static_argnames=("max_steps", "record"))
def _march_chunk(volume, o, d, t_start, t_end, h, max_steps, record):
    """Fine march of one chunk of rays ``(C, 3)``; a while_loop with early termination.

    Returns ``tau (C,)`` and, when ``record``, ``w (C, S)``, ``idx (C, S)`` (step
    index of each recorded sample, ``S = max_steps``) and ``count (C,)``.
    """
    C = o.shape[0]
    dt = o.dtype
    n_ray = jnp.ceil((t_end - t_start) / h).astype(jnp.int32)
    cut = jnp.asarray(-math.log(T_CUTOFF), dt)
    rows = jnp.arange(C)
    S = max_steps if record else 1

    def active(n, tau):
        return (n < n_ray) & (tau <= cut)

    def cond(state):
        n, tau = state[0], state[1]
        return (n < max_steps) & jnp.any(active(n, tau))

    def body(state):
        n, tau, w_buf, i_buf, count = state
        x, seg = _sample(o, d, t_start, t_end, n.astype(dt), h)
        sig = _sigma_at(volume, x)
        on = active(n, tau)
        od = jnp.where(on, sig * seg, 0.0)
        w = jnp.exp(-tau) * -jnp.expm1(-od)
        if record:
            keep = on & (w > 0)
            slot = jnp.where(keep, count, S)  # out of range -> dropped
            w_buf = w_buf.at[rows, slot].set(w, mode="drop")
            i_buf = i_buf.at[rows, slot].set(n, mode="drop")
            count = count + keep.astype(jnp.int32)
        return n + 1, tau + od, w_buf, i_buf, count

    state = (jnp.asarray(0, jnp.int32), jnp.zeros((C,), dt), jnp.zeros((C, S), dt),
             jnp.zeros((C, S), jnp.int32), jnp.zeros((C,), jnp.int32))
    _, tau, w_buf, i_buf, count = jax.lax.while_loop(cond, body, state)
    return tau, w_buf, i_buf, count


class _Rays(eqx.Module):
    o: Array  # (P, 3) padded
    d: Array
    t_start: Array
    t_end: Array
    n_pix: int = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)


def _setup_rays(volume, camera, h, occupancy, chunk):
    """Rays of the camera, padded to a multiple of ``chunk``, with their intervals."""
    dt = volume.density.dtype
    o, d = camera.rays(dt)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    n_pix = o.shape[0]
    if occupancy is None:
        occupancy = build_occupancy(volume) if is_concrete(volume.density) \
            else full_occupancy(volume)
    diag = float(np.linalg.norm(np.asarray(volume.extent)))
    n_coarse = int(math.ceil(diag / (0.5 * float(np.min(np.asarray(occupancy.brick_size)))))) + 2
    pad = (-n_pix) % chunk
    if pad:  # padded rays repeat ray 0 with an empty interval
        o = jnp.concatenate([o, jnp.broadcast_to(o[:1], (pad, 3))])
        d = jnp.concatenate([d, jnp.broadcast_to(d[:1], (pad, 3))])
    ts, te = _ray_intervals(volume.bbox_min, volume.bbox_max, occupancy, o, d,
                            jnp.asarray(h, dt), n_coarse, n_pix)
    ts, te = jax.lax.stop_gradient(ts), jax.lax.stop_gradient(te)
    max_steps = max(1, int(math.ceil(diag / h)) + 1)
    return _Rays(o, d, ts, te, n_pix, max_steps)


def _check_chunk(name, chunk, n=None):
    """Validate a chunk size; with ``n`` (the work size), clamp it to the next power of
    two >= ``n`` (at least 64), so small renders do not pad to a large chunk."""
    if not isinstance(chunk, int | np.integer) or chunk < 1:
        raise ValueError(f"{name}={chunk!r}: expected a positive integer")
    chunk = int(chunk)
    if n is not None:
        chunk = min(chunk, max(64, 1 << max(0, int(n) - 1).bit_length()))
    return chunk


def _march_all(volume, rays: _Rays, h, chunk, record):
    """Pass 1 over all chunks. Returns ``tau (n_pix,)`` and, when ``record``, the packed
    samples ``(pix (M,), step (M,), w (M,))`` as numpy arrays."""
    taus, pix, steps, ws = [], [], [], []
    h_arr = jnp.asarray(h, rays.o.dtype)
    n_chunks = rays.o.shape[0] // chunk
    shaped = [a.reshape((n_chunks, chunk) + a.shape[1:])
              for a in (rays.o, rays.d, rays.t_start, rays.t_end)]
    for c in range(n_chunks):
        tau, w_buf, i_buf, count = _march_chunk(
            volume, *(a[c] for a in shaped), h_arr, rays.max_steps, record)
        taus.append(tau)
        if record:
            w_np = np.asarray(w_buf)
            r, s = np.nonzero(np.arange(w_np.shape[1])[None, :] < np.asarray(count)[:, None])
            pix.append(r + c * chunk)
            steps.append(np.asarray(i_buf)[r, s])
            ws.append(w_np[r, s])
    tau = np.concatenate([np.asarray(t) for t in taus])[: rays.n_pix]
    if not record:
        return tau, None
    pix = np.concatenate(pix)
    keep = pix < rays.n_pix
    return tau, (pix[keep], np.concatenate(steps)[keep], np.concatenate(ws)[keep])


# --------------------------------------------------------------------------------------
# Fused one-pass march (cheap, traceable fields) and the bare march


def _lookup(grid, bbox_min, bbox_max, points):
    """`shfit.volume.trilinear` (cell-centred, clamped to the edge values inside the
    box, zero outside) of ``grid (nx, ny, nz, *R)`` at ``points (C, 3)``: ``(C, *R)``,
    with the same arithmetic in the same order, but the eight corners read by one gather
    from the flattened grid. Inside a ``while_loop`` body XLA:CPU fuses this gather into
    its consumer, where the eight 3-D gathers of `trilinear` become eight separate
    kernels as soon as the lookup has two consumers (measured 4-6x slower per step).
    """
    nx, ny, nz = grid.shape[:3]
    R = grid.shape[3:]
    shape = jnp.asarray(grid.shape[:3])
    vs = (bbox_max - bbox_min) / shape.astype(points.dtype)
    u = (points - bbox_min) / vs - 0.5
    u = jnp.clip(u, 0.0, (shape - 1).astype(u.dtype))
    i0f = jnp.floor(u)
    f = u - i0f
    i0 = i0f.astype(jnp.int32)
    stride = jnp.where(i0 < shape - 1, jnp.asarray([ny * nz, nz, 1], jnp.int32), 0)
    base = i0[:, 0] * (ny * nz) + i0[:, 1] * nz + i0[:, 2]
    sx, sy, sz = stride[:, 0], stride[:, 1], stride[:, 2]
    idx = jnp.stack([base, base + sx, base + sy, base + sx + sy,
                     base + sz, base + sx + sz, base + sy + sz, base + sx + sy + sz], -1)
    g = grid.reshape((nx * ny * nz,) + R)[idx]  # (C, 8, *R)

    def w(a):
        return a.reshape(a.shape + (1,) * len(R))

    fx, fy, fz = w(f[:, 0]), w(f[:, 1]), w(f[:, 2])
    c00 = g[:, 0] * (1 - fx) + g[:, 1] * fx
    c10 = g[:, 2] * (1 - fx) + g[:, 3] * fx
    c01 = g[:, 4] * (1 - fx) + g[:, 5] * fx
    c11 = g[:, 6] * (1 - fx) + g[:, 7] * fx
    val = (c00 * (1 - fy) + c10 * fy) * (1 - fz) + (c01 * (1 - fy) + c11 * fy) * fz
    inside = jnp.all((points >= bbox_min) & (points <= bbox_max), axis=-1)
    return jnp.where(w(inside), val, jnp.zeros((), val.dtype))


def _sigma_at(volume, x):
    """Extinction at the march's sample points ``x (C, 3)``, materialised once (the
    barrier keeps XLA from re-running the lookup inside each of its consumers)."""
    rho = _lookup(volume.density, volume.bbox_min, volume.bbox_max, x)
    return volume.sigma_scale * jax.lax.optimization_barrier(rho)


class _Shader(eqx.Module):
    """Per-sample values ``(C, R)`` of a transfer field inside the fused march.

    ``prepare(o, d, t_start, t_end)`` runs once per chunk of rays (``(C, 3)``, ``(C,)``)
    and returns a PyTree the loop carries unchanged; ``__call__(ctx, x, t)`` gives the
    values at the chunk's current sample midpoints ``x (C, 3)`` (ray parameter
    ``t (C,)``). ``R`` is 3 (the field already contracted with the light, RGB) or ``K``
    (transfer images).
    """

    def prepare(self, o, d, t_start, t_end):
        return None

    def __call__(self, ctx, x, t):
        raise NotImplementedError


class _EvalShader(_Shader):
    """Any traceable field: ``field.eval(x)``, then ``@ light`` when a light is given
    (``(C, K) @ (K, 3)``)."""

    field: Any
    light: Any  # (K, 3) or None

    def __call__(self, ctx, x, t):
        v = jnp.asarray(self.field.eval(x), x.dtype)
        return v if self.light is None else v @ self.light


class _GridShader(_Shader):
    """`DenseGrid` lookups (`_lookup`); in RGB mode the grid is contracted with the
    light beforehand (``(gx, gy, gz, 3)``, so each step reads 3 channels, not K)."""

    values: Array  # (gx, gy, gz, R)
    bbox_min: Array
    bbox_max: Array

    def __call__(self, ctx, x, t):
        return _lookup(self.values, self.bbox_min, self.bbox_max, x)


def _poly_eval(u, coeffs, degree, basis):
    """``(poly_basis(u.T, degree, basis) @ coeffs).T`` (`shfit.fit`) at ``u (3, P)``
    (points last), ``coeffs (m, R)``: ``(R, P)``, by nested contraction over the axes
    (one matmul over z, then unrolled sums over y and x) instead of the ``m`` gathered
    basis columns; equal to round-off (checked against `GlobalPoly.eval` in the
    tests)."""
    from .fit import poly_exponents

    D1 = degree + 1
    cols = [jnp.ones_like(u), u][:D1]
    for k in range(1, degree):  # the recurrence of `shfit.fit.poly_basis`
        if basis == "legendre":
            cols.append(((2 * k + 1) * u * cols[k] - k * cols[k - 1]) / (k + 1))
        else:
            cols.append(cols[k] * u)
    T = jnp.stack(cols, 1)  # (3, D1, P)
    if basis == "legendre":
        T = T * jnp.asarray(np.sqrt(2 * np.arange(D1) + 1.0), u.dtype)[:, None]
    ex = poly_exponents(degree)
    R = coeffs.shape[-1]
    cd = jnp.zeros((D1, D1, R, D1), coeffs.dtype).at[ex[:, 0], ex[:, 1], :, ex[:, 2]].set(
        coeffs)
    q = (cd.reshape(D1 * D1 * R, D1) @ T[2]).reshape(D1, D1, R, -1)  # sum over z
    # the sums over y and x unrolled (XLA:CPU's reduce over a middle axis is slow)
    q = sum(q[:, b] * T[1, b] for b in range(D1))  # (D1, R, P)
    return sum(q[a] * T[0, a] for a in range(D1))  # (R, P)


#: Per ray, a global polynomial of total degree D restricted to the ray's line is a
#: polynomial of degree D in t: it is interpolated exactly (up to round-off) at D + 1
#: Chebyshev nodes of the ray's interval once per chunk, and each step costs a Clenshaw
#: sum of D terms per channel instead of the m = C(D+3, 3) basis products.
class _LineShader(_Shader):
    coeffs: Array  # (m, R), the light already applied in RGB mode
    centre: Array
    half: Array
    degree: int = eqx.field(static=True)
    basis: str = eqx.field(static=True)

    def prepare(self, o, d, t_start, t_end):
        N = self.degree + 1
        j = np.arange(N) + 0.5
        nodes = np.cos(np.pi * j / N)  # (N,)
        cheb = (2.0 / N) * np.cos(np.pi * np.arange(N)[:, None] * j[None, :] / N)
        cheb[0] *= 0.5  # (N coefficients, N nodes)
        mid = 0.5 * (t_start + t_end)
        rad = 0.5 * (t_end - t_start)
        rad = jnp.where(rad > 0, rad, 1.0)  # empty intervals: never shaded
        tn = mid + rad * jnp.asarray(nodes, o.dtype)[:, None]  # (N, C), node-major
        x = o.T[:, None, :] + tn[None] * d.T[:, None, :]  # (3, N, C)
        u = ((x - self.centre[:, None, None]) / self.half[:, None, None]).reshape(3, -1)
        v = _poly_eval(u, self.coeffs, self.degree, self.basis)
        v = v.reshape(-1, N, o.shape[0])  # (R, N, C)
        a = jnp.stack([sum(float(cheb[k, j]) * v[:, j] for j in range(N))
                       for k in range(N)])  # (N, R, C)
        return mid, 1.0 / rad, a

    def __call__(self, ctx, x, t):
        mid, inv_rad, a = ctx
        s = jnp.clip((t - mid) * inv_rad, -1.0, 1.0)
        b1 = jnp.zeros_like(a[0])
        b2 = b1
        for k in range(a.shape[0] - 1, 0, -1):  # Clenshaw: b_k = a_k + 2 s b_{k+1} - b_{k+2}
            b1, b2 = a[k] + 2.0 * s * b1 - b2, b1
        return (a[0] + s * b1 - b2).T


#: What a field's ``eval`` raises when it needs concrete values under jit.
_TRACE_ERRORS = (jax.errors.ConcretizationTypeError, jax.errors.TracerBoolConversionError,
                 jax.errors.TracerIntegerConversionError,
                 jax.errors.TracerArrayConversionError)


def _two_pass_by_default(field) -> bool:
    """Fields that trace but cost more in-line than packed. The fused loop evaluates
    every lane of a chunk at every step with any ``w > 0``, not only the samples with
    ``w > 0``, which pays only when a lookup costs about as much as a march step:
    `shfit.fit.MLS` searches all its samples per query (measured 3x slower fused at
    64x64) and `shfit.fit.LocalPoly` blends 8 cells' polynomials (2x slower fused in
    experiments/bench_render.py --quick)."""
    from .fit import MLS, LocalPoly

    return isinstance(field, MLS | LocalPoly)


def _traceable(field, dtype) -> bool:
    """Whether ``field.eval`` traces under jit (so it can run inside the fused march)."""
    if isinstance(field, Exact):
        return False
    try:
        jax.eval_shape(field.eval, jax.ShapeDtypeStruct((8, 3), dtype))
    except _TRACE_ERRORS:
        return False
    return True


def _contract(field, light):
    """The same field with its values contracted with ``light (K, 3)`` (so it returns
    RGB ``t(x) @ l`` directly), for the fitted fields whose values enter linearly;
    ``None`` when the type is not one of them."""
    import dataclasses

    from . import fit

    def c(a):
        return jnp.einsum("...k,kc->...c", a, light.astype(a.dtype))

    K = light.shape[0]
    try:
        if isinstance(field, fit.MLS) and field.value_shape == (K,):
            return dataclasses.replace(field, values=c(field.values), value_shape=(3,))
        if isinstance(field, fit.LocalPoly) and field.value_shape == (K,):
            bg = field.background
            bg = dataclasses.replace(bg, coeffs=c(bg.coeffs), value_shape=(3,))
            return dataclasses.replace(field, coeffs=c(field.coeffs), background=bg,
                                       value_shape=(3,))
    except (TypeError, ValueError):  # fit.py's fields changed shape: use the generic path
        return None
    return None


def _make_shader(field, light) -> _Shader:
    """The fused march's shader for ``field``; ``light (K, 3)`` or ``None`` (transfer
    images, ``R = K``)."""
    from . import fit

    if isinstance(field, DenseGrid):
        v = field.values
        if light is not None:
            v = jnp.einsum("...k,kc->...c", v, light.astype(v.dtype))
        return _GridShader(v, field.bbox_min, field.bbox_max)
    if isinstance(field, fit.GlobalPoly) and field.value_shape == (field.bands ** 2,):
        co = field.coeffs if light is None else field.coeffs @ light.astype(field.coeffs.dtype)
        return _LineShader(co, field.centre, field.half, field.degree, field.basis)
    if light is not None:
        g = _contract(field, light)
        if g is not None:
            return _EvalShader(g, None)
    return _EvalShader(field, light)


@eqx.filter_jit
def _march_fused(volume, shader, o, d, t_start, t_end, h, max_steps, channels):
    """Fused march of one chunk of rays ``(C, 3)``: a while_loop with early termination
    (the loop of `_march_chunk`) that shades each sample as it goes.

    Returns ``tau (C,)``, ``acc (C, channels)`` ``= Σ_n w_n shader(x_n)`` (zeros when
    ``shader`` is None: the bare march) and ``count (C,)``, the samples with ``w_n > 0``.
    ``max_steps`` is traced (one compile serves every volume resolution).
    """
    C = o.shape[0]
    dt = o.dtype
    n_ray = jnp.ceil((t_end - t_start) / h).astype(jnp.int32)
    cut = jnp.asarray(-math.log(T_CUTOFF), dt)
    ctx = None if shader is None else shader.prepare(o, d, t_start, t_end)

    def active(n, tau):
        return (n < n_ray) & (tau <= cut)

    def cond(state):
        n, tau = state[0], state[1]
        return (n < max_steps) & jnp.any(active(n, tau))

    def body(state):
        n, tau, acc, count = state
        t0 = t_start + n.astype(dt) * h
        seg = jnp.clip(t_end - t0, 0.0, h)
        t = t0 + 0.5 * seg
        x = o + t[:, None] * d
        sig = _sigma_at(volume, x)
        od = jnp.where(active(n, tau), sig * seg, 0.0)
        if shader is not None:  # the bare march needs only tau
            w = jnp.exp(-tau) * -jnp.expm1(-od)
            keep = w > 0
            # steps where no ray of the chunk has a sample with w > 0 skip the field
            vals = jax.lax.cond(jnp.any(keep), lambda: shader(ctx, x, t).astype(dt),
                                lambda: jnp.zeros((C, channels), dt))
            acc = acc + jnp.where(keep[:, None], w[:, None] * vals, 0.0)
            count = count + keep.astype(jnp.int32)
        return n + 1, tau + od, acc, count

    state = (jnp.asarray(0, jnp.int32), jnp.zeros((C,), dt), jnp.zeros((C, channels), dt),
             jnp.zeros((C,), jnp.int32))
    _, tau, acc, count = jax.lax.while_loop(cond, body, state)
    return tau, acc, count


def _fused_all(volume, rays: _Rays, h, chunk, shader, channels):
    """The fused march over all chunks: ``tau (n_pix,)``, ``acc (n_pix, channels)``
    (device arrays) and the number of shaded samples."""
    dt = rays.o.dtype
    h_arr = jnp.asarray(h, dt)
    max_steps = jnp.asarray(rays.max_steps, jnp.int32)
    n_chunks = rays.o.shape[0] // chunk
    shaped = [a.reshape((n_chunks, chunk) + a.shape[1:])
              for a in (rays.o, rays.d, rays.t_start, rays.t_end)]
    outs = [_march_fused(volume, shader, *(a[c] for a in shaped), h_arr, max_steps, channels)
            for c in range(n_chunks)]
    tau = jnp.concatenate([t for t, _, _ in outs])[: rays.n_pix]
    acc = jnp.concatenate([a for _, a, _ in outs])[: rays.n_pix]
    count = sum(int(jnp.sum(c)) for _, _, c in outs)
    return tau, acc, count


# --------------------------------------------------------------------------------------
# Pass 2: shade packed samples


@eqx.filter_jit
def _eval_jit(field, points):
    return field.eval(points)


def _field_evaluator(field):
    """``points -> values``: jitted when the field traces, else eager (`Exact` marches
    with Python-level step counts and runs its own jitted kernel)."""
    if isinstance(field, Exact) or not hasattr(field, "eval"):
        return field.eval if hasattr(field, "eval") else field
    state = {"jit": True}

    def fn(p):
        if state["jit"]:
            try:
                return _eval_jit(field, p)
            except _TRACE_ERRORS:
                state["jit"] = False
        return field.eval(p)

    return fn


@jax.jit
def _accumulate(acc, pix, w, values):
    return acc.at[pix].add(w[:, None] * values)


@jax.jit
def _packed_points(o, d, t_start, t_end, h, pix, step):
    x, _ = _sample(o[pix], d[pix], t_start[pix], t_end[pix], step.astype(o.dtype), h)
    return x


def _shade_packed(rays: _Rays, h, samples, fn, channels, field_chunk, dtype):
    """``Σ_n w_n fn(x_n)`` per pixel over packed samples: ``(n_pix, channels)``."""
    pix, step, w = samples
    M = pix.shape[0]
    acc = jnp.zeros((rays.n_pix, channels), dtype)
    F = _check_chunk("field_chunk", field_chunk, M)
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


# --------------------------------------------------------------------------------------
# Dense (differentiable) path


@functools.partial(jax.jit, static_argnames=("n_steps",))
def _march_dense(volume, o, d, t_start, t_end, h, n_steps):
    """Every sample of every ray: ``w (n_steps, P)``, ``x (n_steps, P, 3)``, ``tau (P,)``."""
    n_ray = jnp.ceil((t_end - t_start) / h).astype(jnp.int32)
    cut = jnp.asarray(-math.log(T_CUTOFF), o.dtype)

    def body(tau, n):
        x, seg = _sample(o, d, t_start, t_end, n.astype(o.dtype), h)
        sig = volume.sigma_scale * sample_density(volume, x)
        on = (n < n_ray) & (jax.lax.stop_gradient(tau) <= cut)
        od = jnp.where(on, sig * seg, 0.0)
        w = jnp.exp(-tau) * -jnp.expm1(-od)
        return tau + od, (w, x)

    tau, (w, x) = jax.lax.scan(body, jnp.zeros(o.shape[:1], o.dtype),
                               jnp.arange(n_steps, dtype=jnp.int32))
    return w, x, tau


def _render_dense(volume, rays: _Rays, h, fn, light_sh, field_chunk):
    """In-scattered radiance per pixel ``(n_pix, 3)`` and ``tau``: every sample shaded,
    the light applied per sample (``w_n (t(x_n) @ l)``, an independent order of
    operations from `relight`'s ``(Σ w t) @ l``)."""
    n_pix = rays.n_pix
    o, d = rays.o[:n_pix], rays.d[:n_pix]
    ts, te = rays.t_start[:n_pix], rays.t_end[:n_pix]
    n_steps = int(jnp.max(jnp.ceil((te - ts) / h))) if is_concrete(ts) else rays.max_steps
    n_steps = max(1, n_steps)
    w, x, tau = _march_dense(volume, o, d, ts, te, jnp.asarray(h, o.dtype), n_steps)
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
    Ls = jnp.sum(w[..., None] * vals, axis=0) / _FOUR_PI
    return Ls, tau


# --------------------------------------------------------------------------------------
# Public API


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
    """

    transfer: Array
    t_far: Array
    dirs: Array
    albedo: Array
    samples: int = eqx.field(static=True, default=0)


def _light_sh(light, bands, dtype):
    if isinstance(light, Environment):
        return project_sh(light, bands).astype(dtype)
    l = jnp.asarray(light, dtype)
    if l.shape != (bands * bands, 3):
        raise ValueError(f"light must be an Environment or ({bands * bands}, 3) SH"
                         f" coefficients for a {bands}-band field; got shape {l.shape}")
    return l


def _resolve_background(background, light, light_sh):
    """``background`` argument -> an `Environment`, ``None`` (black) or ``"sh"``."""
    if isinstance(background, str):
        if background != "light":
            raise ValueError(f"background={background!r}: expected 'light', None or an"
                             " Environment")
        return light if isinstance(light, Environment) else "sh"
    if background is None or isinstance(background, Environment):
        return background
    raise ValueError(f"background={type(background).__name__}: expected 'light', None or"
                     " an Environment")


def _background_radiance(bg, light_sh, dirs):
    if bg is None:
        return jnp.zeros(dirs.shape, dirs.dtype)
    if isinstance(bg, str):
        return sh_radiance(light_sh, dirs).astype(dirs.dtype)
    return bg.radiance(dirs).astype(dirs.dtype)


def _background(background, light, light_sh, dirs):
    """Background radiance along ``dirs`` ``(..., 3)``."""
    return _background_radiance(_resolve_background(background, light, light_sh), light_sh,
                                dirs)


@eqx.filter_jit
def _compose(images, l, bg, light_sh=None):
    """``albedo * (transfer @ l) + T_far L_bg(d)``; ``light_sh`` is the SH light of a
    ``"sh"`` background (default ``l``)."""
    bgr = _background_radiance(bg, l if light_sh is None else light_sh, images.dirs)
    return images.albedo * (images.transfer @ l) + images.t_far[..., None] * bgr


def _check_field(field):
    if not hasattr(field, "eval") or not hasattr(field, "bands"):
        raise ValueError(f"field={type(field).__name__}: expected a TransferField"
                         " (with .eval(points) and .bands)")
    return int(field.bands)


def transfer_images(volume: Volume, field: TransferField, camera: Camera, *,
                    step: float | None = None, chunk: int = DEFAULT_CHUNK,
                    field_chunk: int = DEFAULT_FIELD_CHUNK,
                    occupancy: Occupancy | None = None,
                    fused: bool | None = None) -> TransferImages:
    """Render a view once into per-pixel transfer images.

    Args:
        volume: the medium (concrete density).
        field: any `TransferField` (``eval (n, 3) -> (n, K)``).
        camera: the view.
        step: camera-ray step in world units (default `DEFAULT_STEP_VOXELS` voxels).
        chunk: pixels per march chunk; field_chunk: samples per field evaluation (the
            two-pass path only).
        occupancy: empty-space skipping grid (default: `build_occupancy(volume)`).
        fused: ``True``: one pass, the field evaluated inside the march (needs a
            traceable ``field.eval``); ``False``: march, then shade the packed samples;
            ``None`` (default): fused whenever the field traces, except `Exact` (does
            not trace), `shfit.fit.MLS` and `shfit.fit.LocalPoly` (they trace, but
            cost more in-line).

    Returns:
        `TransferImages` with ``transfer (H, W, K)``.
    """
    K = _check_field(field) ** 2
    if _use_fused(field, fused, volume.density.dtype):
        return _transfer_images_fused(volume, field, None, K, camera, step=step,
                                      chunk=chunk, occupancy=occupancy)
    return _transfer_images(volume, _field_evaluator(field), K, camera, step=step,
                            chunk=chunk, field_chunk=field_chunk, occupancy=occupancy)


def _use_fused(field, fused, dtype) -> bool:
    if fused is None:
        return not _two_pass_by_default(field) and _traceable(field, dtype)
    if not isinstance(fused, bool | np.bool_):
        raise ValueError(f"fused={fused!r}: expected True, False or None (automatic)")
    if fused and not _traceable(field, dtype):
        raise ValueError(f"fused=True: field={type(field).__name__} does not trace under"
                         " jit (its eval needs concrete values); use fused=False")
    return bool(fused)


def _transfer_images_fused(volume, field, light, K, camera, *, step, chunk, occupancy):
    """One-pass `TransferImages` (``light is None``: ``transfer (H, W, K)``) or, with
    ``light (K, 3)``, the same structure holding RGB ``Σ w t·l / 4π`` (``(H, W, 3)``)."""
    if not is_concrete(volume.density):
        raise ValueError("transfer_images needs a concrete density; use"
                         " render_image(..., differentiable=True) under jit/grad")
    chunk = _check_chunk("chunk", chunk, camera.width * camera.height)
    h = _default_step(volume, step)
    rays = _setup_rays(volume, camera, h, occupancy, chunk)
    channels = K if light is None else 3
    tau, acc, count = _fused_all(volume, rays, h, chunk, _make_shader(field, light),
                                 channels)
    H, W = camera.height, camera.width
    return TransferImages((acc / _FOUR_PI).reshape(H, W, channels),
                          jnp.exp(-tau).reshape(H, W),
                          rays.d[: rays.n_pix].reshape(H, W, 3), volume.albedo_rgb, count)


def _transfer_images(volume, fn, channels, camera, *, step, chunk, field_chunk, occupancy):
    if not is_concrete(volume.density):
        raise ValueError("transfer_images needs a concrete density; use"
                         " render_image(..., differentiable=True) under jit/grad")
    chunk = _check_chunk("chunk", chunk, camera.width * camera.height)
    field_chunk = _check_chunk("field_chunk", field_chunk)
    h = _default_step(volume, step)
    dt = volume.density.dtype
    rays = _setup_rays(volume, camera, h, occupancy, chunk)
    tau, samples = _march_all(volume, rays, h, chunk, record=True)
    acc = _shade_packed(rays, h, samples, fn, channels, field_chunk, dt) / _FOUR_PI
    H, W = camera.height, camera.width
    return TransferImages(acc.reshape(H, W, channels), jnp.asarray(np.exp(-tau).reshape(H, W)),
                          rays.d[: rays.n_pix].reshape(H, W, 3), volume.albedo_rgb,
                          int(samples[0].shape[0]))


def relight(images: TransferImages, light_sh: Float[Array, "K 3"] | Environment, *,
            background: Environment | str | None = "light") -> Float[Array, "H W 3"]:
    """Image of a fixed view under new lighting: ``albedo * (P @ l) + T_far L_bg(d)``.

    Args:
        images: from `transfer_images`.
        light_sh: ``(K, 3)`` SH lighting (or an `Environment`, projected here).
        background: ``"light"`` (the environment itself, or the SH light's band-limited
            radiance when ``light_sh`` is an array), ``None`` (black) or an
            `Environment`.

    Returns:
        ``(H, W, 3)`` linear HDR radiance.
    """
    K = images.transfer.shape[-1]
    bands = int(round(math.sqrt(K)))
    l = _light_sh(light_sh, bands, images.transfer.dtype)
    return _compose(images, l, _resolve_background(background, light_sh, l))


def render_image(volume: Volume, field: TransferField, light, camera: Camera, *,
                 background: Environment | str | None = "light", step: float | None = None,
                 chunk: int = DEFAULT_CHUNK, field_chunk: int = DEFAULT_FIELD_CHUNK,
                 occupancy: Occupancy | None = None,
                 differentiable: bool | None = None,
                 fused: bool | None = None) -> Float[Array, "H W 3"]:
    """Single-scatter image of ``volume`` lit by ``light`` through a transfer field.

    Args:
        volume: the medium; ``volume.albedo`` (scalar or RGB) gives ``sigma_s``.
        field: any `TransferField` with ``field.bands`` bands.
        light: an `Environment` (projected on ``field.bands`` bands with
            `shfit.lighting.project_sh`) or ``(K, 3)`` SH coefficients.
        camera: the view (``height x width`` pixels).
        background: see `relight`.
        step: camera-ray step in world units (default half the smallest voxel edge).
        chunk: pixels per march chunk; field_chunk: samples per field evaluation (the
            image does not depend on either).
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
            `shfit.fit.MLS` and `shfit.fit.LocalPoly` (they cost more in-line).

    Returns:
        ``(H, W, 3)`` linear HDR radiance in the volume's dtype.
    """
    bands = _check_field(field)
    dt = volume.density.dtype
    l = _light_sh(light, bands, dt)
    if differentiable is None:
        differentiable = not is_concrete(volume.density)
    if not differentiable:
        if isinstance(background, str) and background == "light" \
                and isinstance(light, Environment):
            background = light
        if _use_fused(field, fused, dt):
            ti = _transfer_images_fused(volume, field, l, bands * bands, camera, step=step,
                                        chunk=chunk, occupancy=occupancy)
            eye = jnp.eye(3, dtype=dt)  # the channels are RGB already
            return _compose(ti, eye, _resolve_background(background, light, l), l)
        ti = _transfer_images(volume, _field_evaluator(field), bands * bands, camera,
                              step=step, chunk=chunk, field_chunk=field_chunk,
                              occupancy=occupancy)
        return relight(ti, l, background=background)
    chunk = _check_chunk("chunk", chunk)
    field_chunk = _check_chunk("field_chunk", field_chunk)
    h = _default_step(volume, step)
    rays = _setup_rays(volume, camera, h, occupancy, chunk)
    Ls, tau = _render_dense(volume, rays, h, _field_evaluator(field), l, field_chunk)
    d = rays.d[: rays.n_pix]
    bg = _background(background, light, l, d)
    img = volume.albedo_rgb * Ls + jnp.exp(-tau)[:, None] * bg
    return img.reshape(camera.height, camera.width, 3)


def render_exact_sh(volume: Volume, light, camera: Camera, bands: int, *,
                    directions: int = 256, transfer_step: float | None = None,
                    **kw) -> Float[Array, "H W 3"]:
    """`render_image` with `shfit.fields.Exact` (exact SH transfer at every sample):
    isolates SH truncation from spatial approximation."""
    field = Exact(volume, int(bands), int(directions), transfer_step)
    return render_image(volume, field, light, camera, **kw)


def bare_march(volume: Volume, camera: Camera, *, step: float | None = None,
               chunk: int = DEFAULT_CHUNK, occupancy: Occupancy | None = None
               ) -> Float[Array, "H W"]:
    """Camera rays through the density only (no lighting): ``T_far (H, W)``.

    The timing floor every method pays: the fused march (`render_image`'s default for
    traceable fields) with no shader, so the same code, intervals, step and early
    termination, and only the field evaluation left out. The background image is
    ``T_far[..., None] * env.radiance(dirs)``.
    """
    chunk = _check_chunk("chunk", chunk, camera.width * camera.height)
    h = _default_step(volume, step)
    rays = _setup_rays(volume, camera, h, occupancy, chunk)
    tau, _, _ = _fused_all(volume, rays, h, chunk, None, 0)
    return jnp.exp(-tau).reshape(camera.height, camera.width)


def render_reference_images(volume: Volume, env: Environment, camera: Camera, *,
                            directions: int = DEFAULT_REFERENCE_DIRECTIONS,
                            step: float | None = None, shadow_step: float | None = None,
                            rule: str = "fibonacci", light: str = "cell",
                            chunk: int = DEFAULT_CHUNK, field_chunk: int = 2048,
                            occupancy: Occupancy | None = None) -> TransferImages:
    """Reference shading as `TransferImages` with ``C = 3`` (RGB in-scattered light).

    At each camera sample ``x``: ``Σ_d w_d V(x, ω_d) L_d`` with ``V`` from
    `shfit.visibility.transmittance` (step ``shadow_step``, default half a voxel) and
    ``L_d`` the rule's per-direction radiance: ``light="cell"`` (`cell_radiance`: the
    map's power conserved, nothing missed between directions) or ``"point"``
    (``env.radiance(ω_d)``). Image: ``albedo * transfer + T_far L_env(d)``.
    """
    from .visibility import transmittance

    dirs, wts = sphere_rule(int(directions), rule, volume.density.dtype)
    if light == "cell":
        Ld = cell_radiance(env, dirs, wts)
    elif light == "point":
        Ld = env.radiance(dirs)
    else:
        raise ValueError(f"light={light!r}: expected 'cell' or 'point'")
    wL = (wts[:, None] * Ld).astype(volume.density.dtype)  # (D, 3)
    sstep = _default_step(volume, shadow_step)

    def fn(points):
        return transmittance(volume, points, dirs, step=sstep) @ wL

    return _transfer_images(volume, fn, 3, camera, step=step, chunk=chunk,
                            field_chunk=_check_chunk("field_chunk", field_chunk),
                            occupancy=occupancy)


def render_reference(volume: Volume, env: Environment, camera: Camera, *,
                     directions: int = DEFAULT_REFERENCE_DIRECTIONS,
                     step: float | None = None, shadow_step: float | None = None,
                     background: Environment | str | None = "light",
                     **kw) -> Float[Array, "H W 3"]:
    """The reference ("truth") image: direct quadrature of ``∫ L_env V dω`` at every
    camera-ray sample, no SH truncation and no spatial approximation.

    Args:
        volume, env, camera: the scene.
        directions: quadrature directions (spherical Fibonacci by default).
        step: camera-ray step; shadow_step: step of the shadow rays (world units).
        background: ``"light"`` (``env``), ``None`` or another `Environment`.
        **kw: see `render_reference_images` (``rule``, ``light``, ``chunk``, ...).

    Returns:
        ``(H, W, 3)`` linear HDR radiance.
    """
    ti = render_reference_images(volume, env, camera, directions=directions, step=step,
                                 shadow_step=shadow_step, **kw)
    if isinstance(background, str) and background == "light":
        background = env
    eye = jnp.eye(3, dtype=ti.transfer.dtype)  # the channels are RGB already
    return _compose(ti, eye, _resolve_background(background, env, None))
