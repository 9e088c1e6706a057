"""Camera-ray marching: empty-space skipping, ray set-up and the one quadrature step.

Quadrature (docs/design.md, physics). A ray ``o + t d`` is marched from ``t_start``
with a fixed step ``h`` (`shfit.core.volume.default_step`). Sample ``n`` covers
``[t_start + n h, t_start + (n+1) h]`` (the last one is cut at ``t_end``), its density
is read at the segment's midpoint (`segment`), and it contributes the exact integral of
``T sigma_t`` over a segment of constant extinction (`step_weights`):
``w_n = T_n (1 - exp(-sigma_t seg))``, ``T_{n+1} = T_n exp(-sigma_t seg)``, so the
weights and ``T_far`` sum to one exactly.

Every march shares the ray set-up (`setup_rays`): an occupancy grid of
``BRICK^3``-voxel bricks (`Occupancy`, dilated by one brick, so it is conservative for
trilinear lookups and for the coarse march) gives each ray the interval
``[t_start, t_end]`` between its first and last occupied brick; outside it the density
is exactly zero, so skipping it changes nothing. The rays are padded to a whole number
of fixed-size chunks (`DEFAULT_RAY_CHUNK`).

The three loops, all built from `segment` and `step_weights`:

- `march_record`: a ``lax.while_loop`` per chunk that records each ray's samples with
  ``w_n > 0`` (pass 1 of the two-pass path, `shfit.render.transfer`);
- `march_shaded`: the same loop shading each sample as it goes (the fused path and the
  bare march, `shfit.render.image`);
- `march_dense`: a ``lax.scan`` over every step (reverse-mode differentiable).

The while loops (`march_while`) stop when every ray of the chunk has left its interval
or its transmittance fell below `T_CUTOFF` (early termination: the image is then low by
at most ``T_CUTOFF`` times the largest in-scattered radiance).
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

from shfit._internal.checks import check_chunk as check_chunk  # re-exported
from shfit.core.volume import Volume, is_concrete, ray_box, sample_density, trilinear

__all__ = [
    "Occupancy",
    "Rays",
    "build_occupancy",
    "full_occupancy",
    "setup_rays",
    "check_chunk",
    "segment",
    "step_weights",
    "sigma_at",
    "march_while",
    "march_record",
    "march_shaded",
    "march_dense",
    "BRICK",
    "T_CUTOFF",
    "DEFAULT_RAY_CHUNK",
]

#: Early termination: a ray stops once its transmittance falls below this.
T_CUTOFF = 1e-4
#: Occupancy brick edge, in voxels.
BRICK = 8
#: Camera rays (pixels) per march chunk (contiguous rows, so a chunk's rays are
#: coherent).
DEFAULT_RAY_CHUNK = 4096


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


# --------------------------------------------------------------------------------------
# Ray set-up


class Rays(eqx.Module):
    """A camera's rays, padded to whole chunks (padded rays repeat ray 0 with an empty
    interval): ``o, d (P, 3)``, ``t_start, t_end (P,)``; ``n_pix`` real rays and the
    static trip bound ``max_steps`` (the box diagonal over the step, plus one)."""

    o: Array
    d: Array
    t_start: Array
    t_end: Array
    n_pix: int = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)


def setup_rays(volume: Volume, camera, h: float, occupancy: Occupancy | None,
               chunk: int) -> Rays:
    """Rays of ``camera`` (a `shfit.core.camera.Camera`), padded to a multiple of ``chunk``,
    with their intervals (``occupancy`` default: `build_occupancy` for a concrete
    density, else `full_occupancy`)."""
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
    return Rays(o, d, ts, te, n_pix, max_steps)


# --------------------------------------------------------------------------------------
# The quadrature step


def segment(o, d, t_start, t_end, n, h):
    """Segment ``n`` of a ray (``n`` broadcastable, in the rays' dtype): its midpoint
    ``x (..., 3)``, length ``seg`` and midpoint parameter ``t``."""
    t0 = t_start + n * h
    seg = jnp.clip(t_end - t0, 0.0, h)
    t = t0 + 0.5 * seg
    x = o + t[..., None] * d
    return x, seg, t


def step_weights(tau, sigma, seg, on=True):
    """One quadrature step: the weight ``w = exp(-tau) (1 - exp(-od))`` of a segment of
    constant extinction ``sigma`` and length ``seg`` (optical depth ``od = sigma seg``,
    zero where ``on`` is False) and the optical depth after it, ``tau + od``."""
    od = jnp.where(on, sigma * seg, 0.0)
    w = jnp.exp(-tau) * -jnp.expm1(-od)
    return w, tau + od


def sigma_at(volume: Volume, x):
    """Extinction at the march's sample points ``x (C, 3)``, materialised once (the
    barrier keeps XLA from re-running the lookup inside each of its consumers)."""
    rho = trilinear(volume.density, volume.bbox_min, volume.bbox_max, x, one_gather=True)
    return volume.sigma_scale * jax.lax.optimization_barrier(rho)


def _steps_and_cut(t_start, t_end, h):
    """Each ray's step count ``ceil((t_end - t_start) / h)`` and the optical depth of
    `T_CUTOFF`."""
    n_ray = jnp.ceil((t_end - t_start) / h).astype(jnp.int32)
    return n_ray, jnp.asarray(-math.log(T_CUTOFF), t_start.dtype)


# --------------------------------------------------------------------------------------
# The loops


def march_while(volume: Volume, o, d, t_start, t_end, h, max_steps, init, visit):
    """The fine march of one chunk of rays ``(C, 3)``: a ``lax.while_loop`` with early
    termination that stops when no ray of the chunk is active (inside its interval with
    ``T >= T_CUTOFF``) or after ``max_steps``.

    At each step ``visit(carry, n, x, t, w, on) -> carry`` sees the step index, the
    sample midpoints ``x (C, 3)`` and parameters ``t (C,)``, the weights ``w (C,)`` and
    the active mask; ``init`` is the initial carry. Returns ``tau (C,)`` and the carry.
    """
    dt = o.dtype
    n_ray, cut = _steps_and_cut(t_start, t_end, h)

    def active(n, tau):
        return (n < n_ray) & (tau <= cut)

    def cond(state):
        n, tau = state[0], state[1]
        return (n < max_steps) & jnp.any(active(n, tau))

    def body(state):
        n, tau, carry = state
        x, seg, t = segment(o, d, t_start, t_end, n.astype(dt), h)
        sig = sigma_at(volume, x)
        on = active(n, tau)
        w, tau_next = step_weights(tau, sig, seg, on)
        return n + 1, tau_next, visit(carry, n, x, t, w, on)

    state = (jnp.asarray(0, jnp.int32), jnp.zeros(o.shape[:1], dt), init)
    _, tau, carry = jax.lax.while_loop(cond, body, state)
    return tau, carry


@functools.partial(jax.jit, static_argnames=("max_steps",))
def march_record(volume: Volume, o, d, t_start, t_end, h, max_steps: int):
    """`march_while` over one chunk, recording each ray's samples with ``w_n > 0``.

    Returns ``tau (C,)``, ``w (C, S)``, ``idx (C, S)`` (step index of each recorded
    sample, ``S = max_steps``) and ``count (C,)``.
    """
    C = o.shape[0]
    dt = o.dtype
    rows = jnp.arange(C)
    S = max_steps

    def visit(carry, n, x, t, w, on):
        w_buf, i_buf, count = carry
        keep = on & (w > 0)
        slot = jnp.where(keep, count, S)  # out of range -> dropped
        w_buf = w_buf.at[rows, slot].set(w, mode="drop")
        i_buf = i_buf.at[rows, slot].set(n, mode="drop")
        return w_buf, i_buf, count + keep.astype(jnp.int32)

    init = (jnp.zeros((C, S), dt), jnp.zeros((C, S), jnp.int32), jnp.zeros((C,), jnp.int32))
    tau, (w_buf, i_buf, count) = march_while(volume, o, d, t_start, t_end, h, max_steps,
                                             init, visit)
    return tau, w_buf, i_buf, count


@eqx.filter_jit
def march_shaded(volume: Volume, shader, o, d, t_start, t_end, h, max_steps, channels):
    """`march_while` over one chunk, shading each sample as it goes.

    ``shader`` (`shfit.render.shading.Shader` or None) gives per-sample values ``(C, channels)``;
    ``shader.prepare(o, d, t_start, t_end)`` runs once per chunk. Returns ``tau (C,)``,
    ``acc (C, channels)`` ``= Σ_n w_n shader(x_n)`` (zeros when ``shader`` is None: the
    bare march) and ``count (C,)``, the samples with ``w_n > 0``. ``max_steps`` is
    traced (one compile serves every volume resolution).
    """
    C = o.shape[0]
    dt = o.dtype
    ctx = None if shader is None else shader.prepare(o, d, t_start, t_end)

    def visit(carry, n, x, t, w, on):
        if shader is None:  # the bare march needs only tau
            return carry
        acc, count = carry
        keep = w > 0
        # steps where no ray of the chunk has a sample with w > 0 skip the field
        vals = jax.lax.cond(jnp.any(keep), lambda: shader(ctx, x, t).astype(dt),
                            lambda: jnp.zeros((C, channels), dt))
        acc = acc + jnp.where(keep[:, None], w[:, None] * vals, 0.0)
        return acc, count + keep.astype(jnp.int32)

    init = (jnp.zeros((C, channels), dt), jnp.zeros((C,), jnp.int32))
    tau, (acc, count) = march_while(volume, o, d, t_start, t_end, h, max_steps, init, visit)
    return tau, acc, count


@functools.partial(jax.jit, static_argnames=("n_steps",))
def march_dense(volume: Volume, o, d, t_start, t_end, h, n_steps: int):
    """Every sample of every ray by a ``lax.scan`` (reverse-mode differentiable in the
    density): ``w (n_steps, P)``, ``x (n_steps, P, 3)``, ``tau (P,)``."""
    n_ray, cut = _steps_and_cut(t_start, t_end, h)

    def body(tau, n):
        x, seg, _ = segment(o, d, t_start, t_end, n.astype(o.dtype), h)
        sig = volume.sigma_scale * sample_density(volume, x)
        on = (n < n_ray) & (jax.lax.stop_gradient(tau) <= cut)
        w, tau = step_weights(tau, sig, seg, on)
        return tau, (w, x)

    tau, (w, x) = jax.lax.scan(body, jnp.zeros(o.shape[:1], o.dtype),
                               jnp.arange(n_steps, dtype=jnp.int32))
    return w, x, tau
