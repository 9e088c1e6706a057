"""SH transfer (visibility) vectors by ray marching.

``t_k(x) = ∫ V(x, ω) Y_k(ω) dω`` with ``V(x, ω) = exp(-∫_0^∞ sigma_t(x + s ω) ds)``.

**Scheme.** The integral over directions uses a quadrature rule on the sphere
(`shfit.core.sh.sphere_rule`). The optical depth along each direction is a midpoint rule
with a fixed step ``h`` from the point to the box exit; the last, partial step gets
its true length, so for a density that is smooth along the ray the error is
``O(h^2)`` (measured order in tests/transport/test_visibility.py). Trilinear density follows
`shfit.core.volume.sample_density` (clamped to the edge values inside the box; the march
never leaves the box, so the outside-zero rule is implicit).

**Fast march** (`transmittance`, `transfer_at`). Each chunk of points makes
``chunk * D`` rays, a work queue (`_queue`):

- *Empty-space skipping.* Each ray keeps only the steps of the plain march's lattice
  (from its box entry) whose segments can meet `occupied_box`, the box outside which
  the trilinear density is exactly zero (non-zero voxels' index range, one voxel of
  trilinear support and half a voxel of margin). The kept steps are the plain
  march's own, so results change by round-off only; a ray that misses the occupied
  box is never marched and has ``V = 1`` exactly.
- *Early termination.* A ray stops once its optical depth reaches ``tau_cutoff``
  (default `TAU_CUTOFF`: ``-log`` of the dtype's unit round-off, 16.6 in float32,
  36.7 in float64) and then counts as ``V = 0``: ``0 <= V_true - V < exp(-cutoff)``,
  so each transfer coefficient moves by at most ``4π exp(-cutoff) max|Y_k|``
  (the quadrature weights sum to 4π).
- *Lane pool.* The queue, longest rays first, is marched on ``block`` lanes in a
  ``while_loop`` of ``_UNROLL`` steps per iteration; once ``_REFILL_AT`` of the lanes
  are done (finished or terminated), their results are written and they take the
  next rays (a ``cond``), so the work follows each ray's actual, terminated length
  rather than a block's longest ray. The done test falls on each ray's own step
  count, and steps past a ray's end add exactly zero, so results are bitwise
  independent of ``chunk`` and ``block``.

Density comes from an edge-padded flat copy of the grid with int32 offsets (eight
scalar gathers per lookup: on XLA:CPU a corner-packed ``(N, 8)`` row gather lowers to a
slow generic gather, as `shfit.core.volume.trilinear` says). The cutoff and the skip flag
are traced (changing them does not recompile); the box is read with ``float`` only for
the default step and the plain march's trip count, so both entry points run inside
``jax.jit`` with a traced volume (differentiating there needs a static ``max_steps``).

**Differentiation.** The fast march is wrapped in a ``jax.custom_jvp`` whose tangent
is the JVP of a plain fixed-trip ``fori_loop`` march of the same scheme over the
whole box (`plain_transmittance`, trip count `num_steps`; the padded array is built
from ``volume.density`` inside the traced function), so forward and reverse mode work
in the points and in the density. Where the fast march terminated, ``tau = inf`` and
``dV = -V dtau = 0``: the derivative of the terminated primal (the true one is
``-V dtau`` with ``V < exp(-cutoff)``). Reverse mode stores the fixed march's
residuals: keep the point count modest when you take gradients.

**Defaults** (experiments/results/bench_visibility.json, ``convergence``, written by
`experiments/bench_visibility.py`: ``sphere_cloud`` 64^3, 4 bands, 128 points uniform in
the box, relative RMS of ``t``; ``by_directions`` against 4096 directions at the default
step, ``by_step`` against a 1/8-voxel step at 256 directions). The error of a Fibonacci
rule falls about as ``1/n`` in its directions, that of the step at second order, so
``directions=256`` and ``step`` = half a voxel (its error negligible beside the
directions') are the defaults: `DEFAULT_DIRECTIONS`, `DEFAULT_STEP_VOXELS`.

**Lookup count** (the benchmark's unit): one trilinear density lookup per marched
midpoint: ``Σ_rays ceil(len_inside_box / h)`` for the plain march (`count_lookups`),
the steps actually needed inside the occupied box up to the cutoff for the fast one
(`march_lookups`); idle lane steps are not counted.

**Dense grids** (the paper's baseline, built on this march or by a sweep) live in
`shfit.fields.dense`.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from shfit._internal.checks import check_int
from shfit._internal.chunks import bucket, chunked_map, pad_rows
from shfit.core.sh import sh_basis, sphere_rule
from shfit.core.volume import (  # the step rule and the march's lookup kernel are the volume's
    DEFAULT_STEP_VOXELS,
    Volume,
    default_step,
    flat_lookup,
    is_concrete,
    padded_flat,
    ray_box,
    sample_density,
)

__all__ = [
    "transfer_at",
    "transfer_forward",
    "transmittance",
    "plain_transmittance",
    "num_steps",
    "default_step",
    "count_lookups",
    "march_lookups",
    "occupied_box",
    "padded_flat",
    "flat_lookup",
    "DEFAULT_DIRECTIONS",
    "DEFAULT_STEP_VOXELS",
    "TAU_CUTOFF",
]

#: Default number of directions for `transfer_at` (spherical Fibonacci); see the
#: module docstring for where its error is recorded.
DEFAULT_DIRECTIONS = 256
#: Points per chunk (static): a chunk makes ``chunk * directions`` rays, the work queue
#: of the lanes.
DEFAULT_CHUNK = 64
#: Lanes of the march (static): rays in flight at once, the vector width.
DEFAULT_BLOCK = 4096
#: Early termination, per dtype: a shadow ray stops once its optical depth reaches
#: ``-log(u)``, ``u`` the unit round-off (2^-24 in float32, 2^-53 in float64), and then
#: counts as ``V = 0``. The dropped ``V`` is below ``u``, so each transfer coefficient
#: moves by at most ``4π u max|Y_k|`` (the weights sum to 4π): round-off next to an
#: unshadowed point. Override with ``tau_cutoff=`` (``math.inf``: no termination).
TAU_CUTOFF = {"float32": 24 * math.log(2.0), "float64": 53 * math.log(2.0)}
#: Queue order: rays are sorted by their step count in buckets of this many steps.
_LENGTH_BUCKET = 4
#: Number of length buckets (longer rays share the last one: order only, not results).
_N_BUCKETS = 512
#: Steps per while-loop iteration (manual unroll); also the granularity of the
#: done / terminated test.
_UNROLL = 4
#: A lane pool refills once this fraction of its lanes is done (and the queue is not
#: empty): refills are rare, a lane idles ~half of that between them.
_REFILL_AT = 0.125


def _default_cutoff(dtype) -> float:
    name = jnp.dtype(dtype).name
    if name in TAU_CUTOFF:
        return TAU_CUTOFF[name]
    return -math.log(float(jnp.finfo(dtype).eps) / 2)


def _concrete_box(volume) -> bool:
    return is_concrete(volume.bbox_min) and is_concrete(volume.bbox_max)


def _extent(volume) -> np.ndarray:
    """The concrete box's extent in numpy float64 (numpy: no tracer inside ``jit``)."""
    return np.asarray(volume.bbox_max, np.float64) - np.asarray(volume.bbox_min, np.float64)


def num_steps(volume: Volume, step: float) -> int:
    """The plain march's trip count over ``volume``'s box, ``ceil(box diagonal / step)``
    (at least 1): the least ``max_steps`` `transmittance` and `transfer_at` accept, the
    one to pass when differentiating them inside ``jax.jit``. Needs a concrete box."""
    diag = float(np.linalg.norm(_extent(volume)))
    return max(1, int(math.ceil(diag / step)))


def _check_cutoff(tau_cutoff, who):
    if tau_cutoff is None:
        return None
    try:
        c = float(tau_cutoff)
    except TypeError as e:
        raise ValueError(f"{who}(tau_cutoff={tau_cutoff!r}): expected a positive number"
                         " or None") from e
    if not c > 0:  # inf is allowed (no termination); NaN is not
        raise ValueError(f"{who}(tau_cutoff={tau_cutoff!r}): expected > 0 (math.inf: no"
                         " early termination)")
    return c


def _resolve_steps(volume, step, max_steps, who):
    """The plain march's static trip count: ``ceil(diag / step)`` for a concrete box and
    step (``max_steps``, if given, must be at least that), else ``max_steps`` (``None``
    is allowed: only differentiation needs it)."""
    if max_steps is not None:
        max_steps = check_int(max_steps, "max_steps", who)
    if _concrete_box(volume) and is_concrete(step):
        need = num_steps(volume, step)
        if max_steps is not None and max_steps < need:
            raise ValueError(f"{who}(max_steps={max_steps}): the box diagonal needs at least"
                             f" {need} steps of {step:.4g}")
        return need if max_steps is None else max_steps
    return max_steps


# --------------------------------------------------------------------------------------
# The plain march (reference for the tangents, and the scheme's definition).


def _optical_depth(volume: Volume, origins, dirs, step, n_steps):
    """Midpoint-rule optical depth from ``origins`` along unit ``dirs`` to the box exit.

    ``origins`` ``(..., 3)``, ``dirs`` ``(..., 3)`` broadcastable; returns ``(...)``.
    A fixed ``n_steps`` trip count (steps past the exit have zero length).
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


def _tau_plain(volume, points, dirs, step, n_steps, chunk):
    def fn(p):
        return _optical_depth(volume, p[:, None, :], dirs[None, :, :], step, n_steps)
    return chunked_map(fn, points, chunk)


# --------------------------------------------------------------------------------------
# The fast march.


def occupied_box(volume: Volume):
    """World-space box ``(lo (3,), hi (3,), any)`` outside which the trilinear density is
    exactly zero, and whether any voxel is non-zero.

    Voxels with density > 0 span indices ``[i0, i1]`` per axis; a trilinear lookup reads
    the eight centres around it, so the density can be non-zero only strictly within one
    voxel of those centres, ``(i0 - 0.5, i1 + 1.5)`` voxels from ``bbox_min``. Half a
    voxel more on each side absorbs round-off; the result is clipped to the box (the
    edge clamp carries the outermost voxels out to the faces). Traceable (argmax over
    ``any`` reductions), not differentiable (a step function of the density)."""
    occ = jax.lax.stop_gradient(volume.density) > 0
    lo_i, hi_i = [], []
    for a in range(3):
        m = jnp.any(occ, axis=tuple(b for b in range(3) if b != a))
        n = m.shape[0]
        lo_i.append(jnp.argmax(m) - 1.0)
        hi_i.append(n - jnp.argmax(m[::-1]) + 1.0)  # (last index) + 2
    dt = volume.density.dtype
    shape = jnp.asarray(volume.shape, dt)
    lo_i = jnp.clip(jnp.stack(lo_i).astype(dt), 0.0, shape)
    hi_i = jnp.clip(jnp.stack(hi_i).astype(dt), 0.0, shape)
    vs = volume.voxel_size
    return volume.bbox_min + lo_i * vs, volume.bbox_min + hi_i * vs, jnp.any(occ)


def _queue(volume, box, p, dirs, h):
    """The rays from points ``p`` ``(P, 3)`` along ``dirs`` ``(D, 3)`` as a work queue,
    longest first.

    Ray ``r`` (direction-major, ``r = d * P + i``) is marched on the lattice of the
    plain march from its box entry, ``s_j = j h``, for ``j`` in ``[j0, k1)``: the steps
    whose segment can meet the occupied box ``box`` (`occupied_box`; steps wholly outside
    it read exactly zero and are skipped). Returns, in queue order: ray index ``(R,)``,
    start at the box entry in voxel coordinates ``(3, R)``, voxel-space direction
    ``(3, R)``, ``j0``, ``k1`` ``(R,)`` int32, in-box length ``(R,)``.

    The order is by descending ``k1 - j0`` in buckets of ``_LENGTH_BUCKET`` steps
    (long rays first, so that the lanes' tail is made of short rays); within a bucket
    the direction-major order, so that neighbouring lanes march parallel rays from
    nearby points (the points are Morton-sorted). One int32 sort of
    ``(bucket, ray)`` keys; ``lax.sort_key_val`` when that could overflow.
    """
    P, D = p.shape[0], dirs.shape[0]
    R = P * D
    occ_lo, occ_hi, any_occ = box
    o, d = p[None, :, :], dirs[:, None, :]
    t_near, t_far = ray_box(o, d, volume.bbox_min, volume.bbox_max)
    length = jnp.maximum(t_far - t_near, 0.0)
    ta, tb = ray_box(o, d, occ_lo, occ_hi)
    a = jnp.maximum(ta - t_near, 0.0)
    b = jnp.minimum(tb - t_near, length)
    j0 = jnp.floor(a / h).astype(jnp.int32)
    k1 = jnp.ceil(b / h).astype(jnp.int32)
    k1 = jnp.where(any_occ & (b > a), jnp.maximum(k1, j0), j0).reshape(-1)
    j0 = j0.reshape(-1)
    work = k1 - j0
    ray = jnp.arange(R, dtype=jnp.int32)
    if _N_BUCKETS * R < 2**31:
        q = jnp.clip(work // _LENGTH_BUCKET, 0, _N_BUCKETS - 1)
        idx = jnp.sort((_N_BUCKETS - 1 - q) * R + ray) % R
    else:
        _, idx = jax.lax.sort_key_val(-work, ray)
    pt, dd = p[idx % P], dirs[idx // P]
    tn = t_near.reshape(-1)[idx]
    vs = volume.voxel_size
    start = (pt + tn[:, None] * dd - volume.bbox_min) / vs - 0.5
    return idx, start.T, (dd / vs).T, j0[idx], k1[idx], length.reshape(-1)[idx]


def _morton_order(volume, points):
    """Permutation ``(n,)`` that sorts ``points`` along a Z-order curve over the box
    (10 bits per axis), so that a chunk holds nearby points."""
    u = (points - volume.bbox_min) / (volume.bbox_max - volume.bbox_min)
    q = jnp.clip(u * 1024, 0, 1023).astype(jnp.int32)

    def spread(x):  # 10 bits -> every third bit of 30
        x = (x | (x << 16)) & 0x030000FF
        x = (x | (x << 8)) & 0x0300F00F
        x = (x | (x << 4)) & 0x030C30C3
        return (x | (x << 2)) & 0x09249249

    code = spread(q[:, 0]) << 2 | spread(q[:, 1]) << 1 | spread(q[:, 2])
    return jnp.argsort(code)


def _march_pool(flat, shape, queue, h, cut, lanes):
    """March a queue of rays on ``lanes`` lanes, refilling each lane from the queue as
    soon as its ray is done (a ``while_loop`` that runs while any lane or queue entry is
    left, so the work follows the rays' actual lengths).

    ``queue``: start, dv ``(3, R)``, j0, k1 ``(R,)`` int32, in-box length ``(R,)``
    (`_queue`). A ray is done after the ``_UNROLL``-step iteration in which its step
    index reaches ``k1`` or its (unscaled) optical depth reaches ``cut``; the test falls
    on the ray's own step count (``j0 + n * _UNROLL``), so each ray's arithmetic does not
    depend on the lane, the block or the chunk. Steps past ``k1`` add exactly zero.

    Returns the unscaled optical depth ``(R,)`` in queue order, ``inf`` for rays that
    reached ``cut``, and the final step index of each ray ``(R,)`` int32 (for
    `march_lookups`).
    """
    start, dv, j0, k1, length = queue
    R = length.shape[0]
    B = lanes
    dt = length.dtype
    n_live = jnp.sum(k1 > j0).astype(jnp.int32)  # zero-work rays sort last; never marched
    inf = jnp.asarray(jnp.inf, dt)

    def step_at(j, tau, st, dvl, ln):
        s0 = j.astype(dt) * h
        seg = jnp.clip(ln - s0, 0.0, h)
        return tau + seg * flat_lookup(flat, shape, st, dvl, s0 + 0.5 * seg)

    def refill(state):
        ptr, q, j, jd, k, tau, st, dvl, ln, out, jout, done = state
        # Record the done lanes' rays (a terminated ray's further steps keep tau >= cut;
        # a finished ray's add exactly zero), then refill every free lane, in lane order.
        slot = jnp.where(done, q, R)  # R: dropped
        out = out.at[slot].set(jnp.where(tau >= cut, inf, tau), mode="drop")
        jout = jout.at[slot].set(jd, mode="drop")
        free = done | (q >= R)
        new = ptr + jnp.cumsum(free.astype(jnp.int32)) - 1
        take = free & (new < n_live)
        src = jnp.where(take, new, 0)
        q = jnp.where(take, new, jnp.where(free, R, q))
        j = jnp.where(take, j0[src], j)
        k = jnp.where(take, k1[src], k)
        ln = jnp.where(take, length[src], ln)
        st = jnp.where(take, start[:, src], st)
        dvl = jnp.where(take, dv[:, src], dvl)
        tau = jnp.where(take, 0.0, tau)
        ptr = ptr + jnp.sum(take).astype(jnp.int32)
        return ptr, q, j, jd, k, tau, st, dvl, ln, out, jout, done & ~free

    def body(state):
        ptr, q, j, jd, k, tau, st, dvl, ln, out, jout, done = state
        for _ in range(_UNROLL):
            tau = step_at(j, tau, st, dvl, ln)
            j = j + 1
        newly = ~done & (q < R) & ((j >= k) | (tau >= cut))
        jd = jnp.where(newly, j, jd)  # the step count when it was done (march_lookups)
        done = done | newly
        state = ptr, q, j, jd, k, tau, st, dvl, ln, out, jout, done
        n_done = jnp.sum(done)
        go = (n_done >= _REFILL_AT * B) & (ptr < n_live)
        return jax.lax.cond(go, refill, lambda s: s, state)

    def cond(state):
        ptr, q, done = state[0], state[1], state[-1]
        return (ptr < n_live) | jnp.any((q < R) & ~done)

    zi = jnp.zeros(B, jnp.int32)
    init = (jnp.int32(0), jnp.full(B, R, jnp.int32), zi, zi, zi, jnp.zeros(B, dt),
            jnp.zeros((3, B), dt), jnp.zeros((3, B), dt), jnp.zeros(B, dt),
            jnp.zeros(R, dt), j0, jnp.zeros(B, bool))
    state = refill(jax.lax.while_loop(cond, body, refill(init)))
    return state[9], state[10]


def _cut_unscaled(volume, cut):
    """The optical-depth cutoff in units of the density integral (``cut / sigma_scale``;
    ``inf`` for a transparent medium or no cutoff)."""
    s = volume.sigma_scale
    c = jnp.asarray(cut, s.dtype)
    return jnp.where(s > 0, c / jnp.where(s > 0, s, 1.0), jnp.inf)


def _tau_fast_impl(volume, points, dirs, step, chunk, block, cut, skip_empty,
                   steps_out=False):
    flat = padded_flat(volume.density)
    dt = points.dtype
    h = jnp.asarray(step, dt)
    occ_lo, occ_hi, any_occ = occupied_box(volume)
    skip = jnp.asarray(skip_empty, bool)
    box = (jnp.where(skip, occ_lo, volume.bbox_min), jnp.where(skip, occ_hi, volume.bbox_max),
           any_occ | ~skip)
    cut_u = _cut_unscaled(volume, cut).astype(dt)
    D = dirs.shape[0]
    R = chunk * D
    B = min(block, R)

    def fn(p):
        idx, st, dvs, j0, k1, ln = _queue(volume, box, p, dirs, h)
        tau_q, jf = _march_pool(flat, volume.shape, (st, dvs, j0, k1, ln), h, cut_u, B)
        tau = jnp.zeros(R, dt).at[idx].set(tau_q, unique_indices=True)
        if steps_out:  # lookups that mattered: steps in [j0, min(j_final, k1))
            n = jnp.zeros(R, jnp.int32).at[idx].set(jnp.minimum(jf, k1) - j0,
                                                    unique_indices=True)
            return tau.reshape(D, chunk).T, n.reshape(D, chunk).T
        return tau.reshape(D, chunk).T

    order = _morton_order(volume, points)
    out = chunked_map(fn, points[order], chunk)
    if steps_out:
        tau, n = out
        return (jnp.zeros_like(tau).at[order].set(tau, unique_indices=True),
                jnp.zeros_like(n).at[order].set(n, unique_indices=True))
    tau = jnp.zeros_like(out).at[order].set(out, unique_indices=True)
    return volume.sigma_scale * tau


@functools.partial(jax.custom_jvp, nondiff_argnums=(6, 7, 8))
def _tau(volume, points, dirs, step, cut, skip_empty, n_steps, chunk, block):
    """Optical depth ``(n, D)`` by the fast march (``inf`` where it reached ``cut``);
    JVP by the plain march."""
    return _tau_fast_impl(volume, points, dirs, step, chunk, block, cut, skip_empty)


@_tau.defjvp
def _tau_jvp(n_steps, chunk, block, primals, tangents):
    """Tangent of the plain fixed-trip march over the whole box. Where the fast march
    stopped (``tau = inf``, ``V = 0``), ``dV = -V dtau = 0``: the derivative of the
    terminated primal; the true one is ``-V dtau`` with ``V < exp(-cut)``."""
    if n_steps is None:
        raise ValueError(
            "differentiating transfer_at/transmittance with a traced volume or step needs"
            " max_steps=... (static: the trip count of the differentiable march, at least"
            " ceil(box diagonal / step))")
    volume, points, dirs, step, cut, skip_empty = primals
    out = _tau_fast_impl(volume, points, dirs, step, chunk, block, cut, skip_empty)
    _, t_out = jax.jvp(lambda v, p, d, s: _tau_plain(v, p, d, s, n_steps, chunk),
                       primals[:4], tangents[:4])
    return out, t_out


def _march_args(points, tau_cutoff, skip_empty):
    """Traced march options (no recompilation when they change): the cutoff (dtype
    default for ``None``) and the skip flag."""
    cut = _default_cutoff(points.dtype) if tau_cutoff is None else tau_cutoff
    return jnp.asarray(cut, points.dtype), jnp.asarray(skip_empty, bool)


@functools.partial(jax.jit, static_argnames=("n_steps", "chunk", "block"))
def _transmittance_jit(volume, points, dirs, step, n_steps, chunk, block, tau_cutoff=None,
                       skip_empty=True):
    cut, skip = _march_args(points, tau_cutoff, skip_empty)
    return jnp.exp(-_tau(volume, points, dirs, step, cut, skip, n_steps, chunk, block))


@functools.partial(jax.jit, static_argnames=("bands", "n_steps", "chunk", "block"))
def _transfer_jit(volume, points, dirs, weights, step, bands, n_steps, chunk, block,
                  tau_cutoff=None, skip_empty=True):
    cut, skip = _march_args(points, tau_cutoff, skip_empty)
    Yw = sh_basis(dirs, bands) * weights[:, None]  # (D, K)
    V = jnp.exp(-_tau(volume, points, dirs, step, cut, skip, n_steps, chunk, block))
    return V @ Yw


def _check_points(points, volume, who="transfer_at"):
    if not isinstance(points, jax.Array | np.ndarray):
        points = np.asarray(points)
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = jnp.asarray(points, volume.density.dtype)
    points = jnp.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{who}(points=...): expected shape (n, 3); got {points.shape}")
    if points.shape[0] == 0:
        raise ValueError(f"{who}(points=...) is empty; expected at least one point")
    if is_concrete(points) and not np.all(np.isfinite(np.asarray(points))):
        raise ValueError(f"{who}(points=...) holds NaN or Inf; expected finite positions")
    return points


def _check_dirs(dirs, dtype):
    dirs = jnp.asarray(dirs, dtype)
    if dirs.ndim != 2 or dirs.shape[1] != 3 or dirs.shape[0] == 0:
        raise ValueError(f"transmittance(dirs=...): expected shape (D, 3); got {dirs.shape}")
    if not isinstance(dirs, jax.core.Tracer):
        nrm = np.linalg.norm(np.asarray(dirs, np.float64), axis=-1)
        if not np.all(np.abs(nrm - 1) < 1e-3):
            raise ValueError("transmittance(dirs=...): expected unit vectors")
    return dirs


def _check_march(volume, dtype, step, tau_cutoff, skip_empty, max_steps, chunk, block, who):
    step = default_step(volume, step, who=who)
    cut = _check_cutoff(tau_cutoff, who)
    return dict(step=step, n_steps=_resolve_steps(volume, step, max_steps, who),
                chunk=check_int(chunk, "chunk", who), block=check_int(block, "block", who),
                tau_cutoff=_default_cutoff(dtype) if cut is None else cut,
                skip_empty=bool(skip_empty))


def transmittance(volume: Volume, points: Float[Array, "n 3"], dirs: Float[Array, "D 3"],
                  *, step: float | None = None, tau_cutoff: float | None = None,
                  skip_empty: bool = True, max_steps: int | None = None,
                  chunk: int = DEFAULT_CHUNK, block: int = DEFAULT_BLOCK
                  ) -> Float[Array, "n D"]:
    """``V(x_i, ω_j) = exp(-∫ sigma_t)`` for every point and direction.

    Args:
        volume: the medium (concrete, or traced inside ``jax.jit``).
        points: ``(n, 3)`` world positions.
        dirs: ``(D, 3)`` unit directions.
        step: march step in world units (default `default_step`).
        tau_cutoff: early termination: a ray stops once its optical depth reaches this
            and then has ``V = 0`` (default `TAU_CUTOFF` of the dtype; ``math.inf``
            marches every ray to its end). Error: ``0 <= V_true - V < exp(-tau_cutoff)``.
        skip_empty: march only the part of each ray inside `occupied_box` (exact: the
            density is zero outside it; results change by round-off only).
        max_steps: static trip count of the differentiable (plain) march, at least
            ``ceil(box diagonal / step)``; needed only to differentiate with a traced
            volume or step (inside ``jax.jit``); computed when both are concrete.
        chunk: points per chunk (static). block: lanes, rays in flight (static).

    Returns:
        ``(n, D)`` in the dtype of ``points``. Differentiable in ``points`` and
        ``volume.density`` (forward and reverse mode).
    """
    points = _check_points(points, volume, "transmittance")
    dirs = _check_dirs(dirs, points.dtype)
    kw = _check_march(volume, points.dtype, step, tau_cutoff, skip_empty, max_steps, chunk, block,
                      "transmittance")
    n = points.shape[0]  # one compile serves nearby counts (each point marches alone)
    out = _transmittance_jit(volume, pad_rows(points, bucket(n, kw["chunk"])), dirs, **kw)
    return out if out.shape[0] == n else out[:n]


@functools.partial(jax.jit, static_argnames=("n_steps", "chunk"))
def _plain_jit(volume, points, dirs, step, n_steps, chunk):
    return jnp.exp(-_tau_plain(volume, points, dirs, step, n_steps, chunk))


def plain_transmittance(volume: Volume, points: Float[Array, "n 3"],
                        dirs: Float[Array, "D 3"], *, step: float | None = None,
                        max_steps: int | None = None, chunk: int = DEFAULT_CHUNK
                        ) -> Float[Array, "n D"]:
    """`transmittance` by the plain march, the scheme's definition: every ray marched
    over the whole box with a fixed trip count (``max_steps``, default `num_steps`), no
    empty-space skipping and no early termination. The reference the fast march is
    checked against, and the march its derivatives are taken of. ``(n, D)`` in the
    dtype of ``points``; ``chunk``: points per chunk (static)."""
    who = "plain_transmittance"
    points = _check_points(points, volume, who)
    dirs = _check_dirs(dirs, points.dtype)
    step = default_step(volume, step, who=who)
    n_steps = _resolve_steps(volume, step, max_steps, who)
    if n_steps is None:
        raise ValueError(f"{who}: a traced volume or step needs max_steps=... (static: at"
                         " least ceil(box diagonal / step))")
    return _plain_jit(volume, points, dirs, step, n_steps, check_int(chunk, "chunk", who))


def transfer_at(volume: Volume, points: Float[Array, "n 3"], bands: int, *,
                directions: int = DEFAULT_DIRECTIONS, step: float | None = None,
                rule: str = "fibonacci", tau_cutoff: float | None = None,
                skip_empty: bool = True, max_steps: int | None = None,
                chunk: int = DEFAULT_CHUNK, block: int = DEFAULT_BLOCK
                ) -> Float[Array, "n K"]:
    """Exact SH transfer vectors ``t_k(x) = ∫ V(x, ω) Y_k(ω) dω`` at ``points``.

    Args:
        volume: the medium (concrete, or traced inside ``jax.jit``).
        points: ``(n, 3)`` world positions (inside or outside the box).
        bands: number of SH bands ``L`` (static); ``K = L*L``.
        directions: size of the quadrature rule on the sphere (default
            `DEFAULT_DIRECTIONS`).
        step: march step in world units (default: half the smallest voxel edge).
        rule: ``"fibonacci"`` or ``"gauss"`` (see `shfit.core.sh.sphere_rule`).
        tau_cutoff: early termination (see `transmittance`); each coefficient then
            moves by at most ``4π exp(-tau_cutoff) max|Y_k|``.
        skip_empty: march only inside `occupied_box` (exact up to round-off).
        max_steps: static trip count of the differentiable march (see `transmittance`);
            needed only to differentiate inside ``jax.jit`` with a traced volume.
        chunk: points per chunk (static); memory ``~ chunk * directions`` floats.
        block: lanes, rays in flight (static).

    Returns:
        ``(n, K)`` in the dtype of ``points`` (float32 unless float64 was asked for).
        Differentiable in ``points`` and ``volume.density``.
    """
    points = _check_points(points, volume)
    bands = check_int(bands, "bands", "transfer_at")
    directions = check_int(directions, "directions", "transfer_at")
    dirs, w = sphere_rule(directions, rule, points.dtype)
    kw = _check_march(volume, points.dtype, step, tau_cutoff, skip_empty, max_steps, chunk, block,
                      "transfer_at")
    n = points.shape[0]  # one compile serves nearby counts (each point marches alone)
    out = _transfer_jit(volume, pad_rows(points, bucket(n, kw["chunk"])), dirs, w, bands=bands,
                        **kw)
    return out if out.shape[0] == n else out[:n]


def transfer_forward(volume: Volume, points: Float[Array, "n 3"], bands: int, *,
                     directions: int = DEFAULT_DIRECTIONS, step: float | None = None,
                     rule: str = "fibonacci", chunk: int = DEFAULT_CHUNK,
                     block: int = DEFAULT_BLOCK) -> Float[Array, "n K"]:
    """`transfer_at`'s values by the fast march *without* its custom JVP: ``jax.jvp``
    then differentiates the lane pool itself (forward mode through its ``while_loop``,
    early termination and empty-space skipping kept), several times cheaper than the
    plain full-box march `transfer_at` differentiates by, and equal to it but where a
    ray was terminated (``V < exp(-cutoff)`` there: the plain march's ``-V dτ``
    against 0). Forward mode only (``jax.grad`` of it fails on the ``while_loop``):
    what `shfit.sampling.refine.pointwise` takes its tangents from."""
    points = _check_points(points, volume, "transfer_forward")
    bands = check_int(bands, "bands", "transfer_forward")
    dirs, w = sphere_rule(check_int(directions, "directions", "transfer_forward"), rule,
                          points.dtype)
    h = default_step(volume, step, who="transfer_forward")
    cut, skip = _march_args(points, None, True)
    Yw = sh_basis(dirs, bands) * w[:, None]
    tau = _tau_fast_impl(volume, points, dirs, h, int(chunk), int(block), cut, skip)
    return jnp.exp(-tau) @ Yw


def count_lookups(volume: Volume, points, dirs, *, step: float | None = None) -> int:
    """The plain march's trilinear lookups, ``Σ_rays ceil(len_inside_box / step)``,
    computed in numpy float64: the work with neither early termination nor empty-space
    skipping (`march_lookups` counts what the fast march does)."""
    step = default_step(volume, step, who="count_lookups")
    p = np.asarray(points, np.float64)
    d = np.asarray(dirs, np.float64)
    lo, hi = np.asarray(volume.bbox_min, np.float64), np.asarray(volume.bbox_max, np.float64)
    total = 0
    for i in range(0, p.shape[0], 1024):
        tn, tf = ray_box(jnp.asarray(p[i:i + 1024, None], jnp.float32),
                         jnp.asarray(d[None], jnp.float32), lo.astype(np.float32),
                         hi.astype(np.float32))
        length = np.maximum(np.asarray(tf, np.float64) - np.asarray(tn, np.float64), 0)
        total += int(np.ceil(length / step).sum())
    return total


@functools.partial(jax.jit, static_argnames=("chunk", "block"))
def _steps_jit(volume, points, dirs, step, chunk, block, tau_cutoff, skip_empty):
    cut, skip_empty = _march_args(points, tau_cutoff, skip_empty)
    return _tau_fast_impl(volume, points, dirs, step, chunk, block, cut, skip_empty,
                          steps_out=True)[1]


def march_lookups(volume: Volume, points, dirs, *, step: float | None = None,
                  tau_cutoff: float | None = None, skip_empty: bool = True,
                  chunk: int = DEFAULT_CHUNK, block: int = DEFAULT_BLOCK) -> int:
    """Trilinear lookups the fast march needs for these rays (`transmittance`'s
    arguments): per ray, its steps inside `occupied_box`, up to the end of the
    ``_UNROLL``-step iteration in which it reached ``tau_cutoff``. Idle lane steps (a
    lane whose ray ended mid-iteration, or that waits for the others at the end) are
    not counted."""
    points = _check_points(points, volume, "march_lookups")
    dirs = _check_dirs(dirs, points.dtype)
    kw = _check_march(volume, points.dtype, step, tau_cutoff, skip_empty, None, chunk, block,
                      "march_lookups")
    kw.pop("n_steps")
    n = _steps_jit(volume, points, dirs, **kw)
    return int(np.asarray(n, np.int64).sum())
