"""SH transfer (visibility) vectors by ray marching, and the dense SH grid baseline.

``t_k(x) = ∫ V(x, ω) Y_k(ω) dω`` with ``V(x, ω) = exp(-∫_0^∞ sigma_t(x + s ω) ds)``.

**Scheme.** The integral over directions uses a quadrature rule on the sphere
(`shfit.sh.sphere_rule`). The optical depth along each direction is a midpoint rule
with a fixed step ``h`` from the point to the box exit; the last, partial step gets
its true length, so for a density that is smooth along the ray the error is
``O(h^2)`` (measured order in tests/test_visibility.py). Trilinear density follows
`shfit.volume.sample_density` (clamped to the edge values inside the box; the march
never leaves the box, so the outside-zero rule is implicit).

**Fast march** (`transmittance`, `transfer_at`). Each chunk of points makes
``chunk * D`` rays; the rays are sorted by their length inside the box and marched in
blocks of ``block`` rays, each block only as far as its own longest ray (a
``while_loop``), so the work is ``~ Σ_rays ceil(len / h)`` rather than
``rays * diag / h``. Density comes from an edge-padded flat copy of the grid with
int32 offsets (eight scalar gathers per lookup: on XLA:CPU this beats a corner-packed
``(N, 8)`` row gather, which lowers to a slow generic gather; measured in
experiments/bench_visibility.py). Extra steps past a ray's exit add exactly zero, so
results do not depend on ``chunk`` or ``block``.

**Differentiation.** The fast march is wrapped in a ``jax.custom_jvp`` whose tangent
is the JVP of a plain fixed-trip ``fori_loop`` march of the same scheme (the padded
array is built from ``volume.density`` inside the traced function), so forward and
reverse mode work in the points and in the density. Reverse mode stores that fixed
march's residuals: keep the point count modest when you take gradients.

**Defaults** (measured by `experiments/bench_visibility.py`, ``convergence``:
``sphere_cloud`` 64^3, 4 bands, 128 points uniform in the box, relative RMS of ``t``).
Against 4096 directions at the default step, Fibonacci rules of 64 / 128 / 256 / 512 /
1024 directions err by 4.9% / 2.2% / 1.0% / 0.49% / 0.17% (about ``1/n``); against a
1/8-voxel step at 256 directions, steps of 2 / 1 / 0.5 / 0.25 voxels err by
0.28% / 0.063% / 0.016% / 0.003% (second order). So ``directions=256`` (1%) and
``step`` = half a voxel (0.02%, negligible beside the directions) are the defaults:
`DEFAULT_DIRECTIONS`, `DEFAULT_STEP_VOXELS`.

**Lookup count** (the benchmark's unit): one trilinear density lookup per marched
midpoint, ``Σ_rays ceil(len_inside_box / h)`` (`count_lookups`); block padding is not
counted.

**Dense grid.** `dense_grid_naive` marches from every node. `dense_grid_sweep` builds,
for each direction, the optical depth at all nodes by sweeping node slices along the
direction's dominant axis, starting at the exit side:
``tau(x) = ∫_0^Δ sigma_t(x + s ω) ds + tau(x + Δ ω)``, with ``x + Δ ω`` on the next
slice's plane and ``tau`` there bilinear in that slice (clamped to edge values,
zero once the ray has left the box). One segment (``substeps`` lookups) and one
bilinear lookup per node per direction, instead of a full march. Each slice adds an
``O(h^2)`` interpolation error; over the ``O(1/h)`` slices that is ``O(h)`` globally
(numerical diffusion across the direction), so the sweep agrees with the naive grid
to a tolerance that shrinks with the grid spacing (tests/test_visibility.py).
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
    "count_lookups",
    "grid_points",
    "dense_grid_naive",
    "dense_grid_sweep",
    "dense_field",
    "sweep_lookups",
    "DEFAULT_DIRECTIONS",
    "DEFAULT_STEP_VOXELS",
]

#: Default number of directions for `transfer_at` (spherical Fibonacci); see the
#: module docstring for the measured error.
DEFAULT_DIRECTIONS = 256
#: Default march step in voxels (of the smallest voxel edge).
DEFAULT_STEP_VOXELS = 0.5
#: Points per chunk (static): a chunk makes ``chunk * directions`` rays.
DEFAULT_CHUNK = 64
#: Rays per marched block (static): the vector width of the march.
DEFAULT_BLOCK = 4096
#: Rays are sorted by length in buckets of this many steps (see `_sorted_rays`).
_LENGTH_BUCKET = 4
#: Steps per while-loop iteration (manual unroll).
_UNROLL = 4


def default_step(volume: Volume) -> float:
    """Half the smallest voxel edge, in world units."""
    return DEFAULT_STEP_VOXELS * float(jnp.min(volume.voxel_size))


def _num_steps(volume: Volume, step: float) -> int:
    diag = float(jnp.linalg.norm(volume.extent))
    return max(1, int(math.ceil(diag / step)))


def _check_step(step, volume, who):
    step = default_step(volume) if step is None else step
    try:
        step = float(step)
    except TypeError as e:
        raise ValueError(f"{who}(step={step!r}): expected a positive number") from e
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"{who}(step={step}): expected a finite, positive step")
    return step


def _check_int(value, name, who, lo=1):
    if isinstance(value, bool) or int(value) != value or int(value) < lo:
        raise ValueError(f"{who}({name}={value!r}): expected an integer >= {lo}")
    return int(value)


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


def _chunked(fn, points, chunk):
    """Apply ``fn`` to ``points`` ``(n, 3)`` in padded chunks; concatenate results."""
    n = points.shape[0]
    n_chunks = max(1, -(-n // chunk))
    pad = n_chunks * chunk - n
    padded = jnp.concatenate([points, jnp.broadcast_to(points[:1], (pad, 3))], 0) if pad else points
    out = jax.lax.map(fn, padded.reshape(n_chunks, chunk, 3))
    return out.reshape((n_chunks * chunk,) + out.shape[2:])[:n]


def _tau_plain(volume, points, dirs, step, n_steps, chunk):
    def fn(p):
        return _optical_depth(volume, p[:, None, :], dirs[None, :, :], step, n_steps)
    return _chunked(fn, points, chunk)


# --------------------------------------------------------------------------------------
# The fast march.


def _padded_flat(density):
    """Edge-padded copy ``(nx+1, ny+1, nz+1)``, flattened, so that the ``+1``
    neighbours of any clamped index are in bounds (and equal the clamped value)."""
    return jnp.pad(density, ((0, 1), (0, 1), (0, 1)), mode="edge").reshape(-1)


def _sorted_rays(volume, p, dirs, h, n_steps):
    """Rays from points ``p`` ``(P, 3)`` along ``dirs`` ``(D, 3)``, sorted by their
    length inside the box: ray index ``(R,)`` into the direction-major ``(D, P)``
    order, start in voxel coordinates ``(3, R)``, voxel-space direction ``(3, R)``,
    length ``(R,)``.

    The sort key is ``ceil(len / (G h)) * R + ray`` in int32 (a one-array sort, the
    fastest on XLA:CPU): lengths are bucketed by ``G = _LENGTH_BUCKET`` steps and,
    within a bucket, rays keep the direction-major order, so neighbouring lanes of a
    block are parallel rays from nearby points (the points are Morton-sorted) and
    share cache lines. ``lax.sort_key_val`` when the key could overflow.
    """
    P, D = p.shape[0], dirs.shape[0]
    R = P * D
    t_near, t_far = ray_box(p[None, :, :], dirs[:, None, :], volume.bbox_min, volume.bbox_max)
    length = jnp.maximum(t_far - t_near, 0.0).reshape(-1)
    ray = jnp.arange(R, dtype=jnp.int32)
    n_q = n_steps // _LENGTH_BUCKET + 2
    if n_q * R < 2**31:
        q = jnp.clip(jnp.ceil(length / (h * _LENGTH_BUCKET)), 0, n_q - 1).astype(jnp.int32)
        idx = jnp.sort(q * R + ray) % R
    else:
        _, idx = jax.lax.sort_key_val(length, ray)
    pt, d = p[idx % P], dirs[idx // P]
    tn, ln = t_near.reshape(-1)[idx], length[idx]
    vs = volume.voxel_size
    start = (pt + tn[:, None] * d - volume.bbox_min) / vs - 0.5
    return idx, start.T, (d / vs).T, ln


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


def _march_block(flat, shape, start, dv, length, h):
    """March one block of rays: ``start``, ``dv`` ``(3, B)``, ``length`` ``(B,)``;
    returns the (unscaled) optical depth ``(B,)``. Runs to the block's longest ray."""
    dt = length.dtype
    n_iter = (jnp.ceil(jnp.max(length) / h).astype(jnp.int32) + _UNROLL - 1) // _UNROLL

    def step_at(j, tau):
        s0 = j.astype(dt) * h
        seg = jnp.clip(length - s0, 0.0, h)
        return tau + seg * _lookup(flat, shape, start, dv, s0 + 0.5 * seg)

    def body(state):
        it, tau = state
        for k in range(_UNROLL):
            tau = step_at(it * _UNROLL + k, tau)
        return it + 1, tau

    _, tau = jax.lax.while_loop(lambda s: s[0] < n_iter, body,
                                (jnp.int32(0), jnp.zeros_like(length)))
    return tau


def _tau_fast_impl(volume, points, dirs, step, n_steps, chunk, block):
    flat = _padded_flat(volume.density)
    h = jnp.asarray(step, points.dtype)
    D = dirs.shape[0]
    R = chunk * D
    nb = -(-R // block)
    padR = nb * block - R

    def fn(p):
        idx, st, dvs, ln = _sorted_rays(volume, p, dirs, h, n_steps)
        if padR:
            st = jnp.pad(st, ((0, 0), (0, padR)))
            dvs = jnp.pad(dvs, ((0, 0), (0, padR)))
            ln = jnp.pad(ln, (0, padR))
        st = st.reshape(3, nb, block).transpose(1, 0, 2)
        dvs = dvs.reshape(3, nb, block).transpose(1, 0, 2)
        ln = ln.reshape(nb, block)
        tau_s = jax.lax.map(
            lambda a: _march_block(flat, volume.shape, a[0], a[1], a[2], h), (st, dvs, ln))
        tau = jnp.zeros(R, points.dtype).at[idx].set(tau_s.reshape(-1)[:R],
                                                     unique_indices=True)
        return tau.reshape(D, chunk).T

    order = _morton_order(volume, points)
    tau = _chunked(fn, points[order], chunk)
    tau = jnp.zeros_like(tau).at[order].set(tau, unique_indices=True)
    return volume.sigma_scale * tau


@functools.partial(jax.custom_jvp, nondiff_argnums=(4, 5, 6))
def _tau(volume, points, dirs, step, n_steps, chunk, block):
    """Optical depth ``(n, D)`` by the fast march; JVP by the plain march."""
    return _tau_fast_impl(volume, points, dirs, step, n_steps, chunk, block)


@_tau.defjvp
def _tau_jvp(n_steps, chunk, block, primals, tangents):
    volume, points, dirs, step = primals
    out = _tau_fast_impl(volume, points, dirs, step, n_steps, chunk, block)
    _, t_out = jax.jvp(lambda v, p, d, s: _tau_plain(v, p, d, s, n_steps, chunk),
                       primals, tangents)
    return out, t_out


@functools.partial(jax.jit, static_argnames=("n_steps", "chunk", "block"))
def _transmittance_jit(volume, points, dirs, step, n_steps, chunk, block):
    return jnp.exp(-_tau(volume, points, dirs, step, n_steps, chunk, block))


@functools.partial(jax.jit, static_argnames=("bands", "n_steps", "chunk", "block"))
def _transfer_jit(volume, points, dirs, weights, step, bands, n_steps, chunk, block):
    Yw = sh_basis(dirs, bands) * weights[:, None]  # (D, K)
    V = jnp.exp(-_tau(volume, points, dirs, step, n_steps, chunk, block))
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
    if not isinstance(points, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(points))):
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


def transmittance(volume: Volume, points: Float[Array, "n 3"], dirs: Float[Array, "D 3"],
                  *, step: float | None = None, chunk: int = DEFAULT_CHUNK,
                  block: int = DEFAULT_BLOCK) -> Float[Array, "n D"]:
    """``V(x_i, ω_j) = exp(-∫ sigma_t)`` for every point and direction.

    Args:
        volume: the medium.
        points: ``(n, 3)`` world positions.
        dirs: ``(D, 3)`` unit directions.
        step: march step in world units (default `default_step`).
        chunk: points per chunk (static). block: rays per marched block (static).

    Returns:
        ``(n, D)`` in the dtype of ``points``. Differentiable in ``points`` and
        ``volume.density`` (forward and reverse mode).
    """
    points = _check_points(points, volume, "transmittance")
    dirs = _check_dirs(dirs, points.dtype)
    step = _check_step(step, volume, "transmittance")
    chunk = _check_int(chunk, "chunk", "transmittance")
    block = _check_int(block, "block", "transmittance")
    return _transmittance_jit(volume, points, dirs, step, _num_steps(volume, step),
                              chunk, block)


def transfer_at(volume: Volume, points: Float[Array, "n 3"], bands: int, *,
                directions: int = DEFAULT_DIRECTIONS, step: float | None = None,
                rule: str = "fibonacci", chunk: int = DEFAULT_CHUNK,
                block: int = DEFAULT_BLOCK) -> Float[Array, "n K"]:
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
        block: rays per marched block (static).

    Returns:
        ``(n, K)`` in the dtype of ``points`` (float32 unless float64 was asked for).
        Differentiable in ``points`` and ``volume.density``.
    """
    points = _check_points(points, volume)
    bands = _check_int(bands, "bands", "transfer_at")
    directions = _check_int(directions, "directions", "transfer_at")
    dirs, w = sphere_rule(directions, rule, points.dtype)
    step = _check_step(step, volume, "transfer_at")
    chunk = _check_int(chunk, "chunk", "transfer_at")
    block = _check_int(block, "block", "transfer_at")
    return _transfer_jit(volume, points, dirs, w, step, bands,
                         _num_steps(volume, step), chunk, block)


def count_lookups(volume: Volume, points, dirs, *, step: float | None = None) -> int:
    """The march's trilinear lookups, ``Σ_rays ceil(len_inside_box / step)``, computed
    in numpy float64 (the benchmark's honest work count)."""
    step = _check_step(step, volume, "count_lookups")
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


# --------------------------------------------------------------------------------------
# Dense SH grids.


def grid_points(volume: Volume, resolution) -> Float[Array, "gx gy gz 3"]:
    """Cell-centred grid points of ``resolution`` over the volume's box (the dense SH
    grid's nodes, same convention as the density grid)."""
    res = _check_resolution(resolution)
    lo, hi = volume.bbox_min, volume.bbox_max
    dt = lo.dtype
    axes = [lo[a] + (jnp.arange(res[a], dtype=dt) + 0.5) * ((hi[a] - lo[a]) / res[a])
            for a in range(3)]
    return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), -1)


def _check_resolution(resolution):
    if isinstance(resolution, int | np.integer):
        resolution = (int(resolution),) * 3
    res = tuple(resolution)
    if len(res) != 3 or any(isinstance(r, bool) or int(r) != r or int(r) < 2 for r in res):
        raise ValueError(f"resolution={resolution!r}: expected an int or three ints >= 2")
    return tuple(int(r) for r in res)


def dense_grid_naive(volume: Volume, resolution, bands: int, **kw) -> Float[Array, "gx gy gz K"]:
    """The paper's baseline: `transfer_at` at every node of a cell-centred grid.

    ``resolution``: an int or ``(gx, gy, gz)``; ``kw`` go to `transfer_at`.
    Returns ``(gx, gy, gz, bands**2)`` values for `shfit.fields.DenseGrid`.
    """
    g = grid_points(volume, resolution)
    t = transfer_at(volume, g.reshape(-1, 3), bands, **kw)
    return t.reshape(g.shape[:3] + (t.shape[-1],))


def _sweep_axis(volume, flat, res, axis, dirs, signs, Yw, step):
    """Optical-depth sweeps for the directions ``dirs`` ``(G, 3)`` whose dominant axis
    (in cell units) is ``axis``; ``signs`` ``(G,)`` is the sign of that component.
    Returns ``Σ_d w_d V_d Y_d`` on the grid, ``(gx, gy, gz, K)``."""
    dt = dirs.dtype
    lo, hi = volume.bbox_min, volume.bbox_max
    cell = (hi - lo) / jnp.asarray(res, dt)
    perm = (axis,) + tuple(a for a in range(3) if a != axis)  # sweep axis first
    inv = tuple(int(i) for i in np.argsort(perm))
    ra, rb, rc = (res[a] for a in perm)
    g = grid_points(volume, res).astype(dt).transpose(perm + (3,))  # (ra, rb, rc, 3)
    st = ((g - lo) / volume.voxel_size - 0.5).reshape(-1, 3).T  # voxel coordinates
    b_ax, c_ax = perm[1], perm[2]
    K = Yw.shape[-1]
    pad = 2  # |offset| <= 1 cell (dominant axis in cell units), so two cells do

    def one_dir(acc, xs):
        d, sign, yw = xs
        delta = cell[axis] / jnp.abs(d[axis])  # ray length from one slice to the next
        # Segment integrals at every node: midpoint rule, up to the box exit.
        _, tf = ray_box(g, d, lo, hi)
        seg_len = jnp.clip(jnp.minimum(tf, delta), 0.0, None).reshape(-1)
        n_sub = jnp.ceil(delta / step).astype(jnp.int32)  # this direction's substeps
        hs = seg_len / n_sub.astype(dt)
        dvs = jnp.broadcast_to((d / volume.voxel_size)[:, None], st.shape)

        def sub(j, acc_s):
            return acc_s + hs * _lookup(flat, volume.shape, st, dvs, (j + 0.5) * hs)

        seg = jax.lax.fori_loop(0, n_sub, sub, jnp.zeros(ra * rb * rc, dt))
        seg = seg.reshape(ra, rb, rc)
        alive = (tf > delta).astype(dt)  # the landing point is still inside the box
        # Sweep from the exit side: reverse the slice order when the ray goes up.
        up = sign > 0
        seg = jnp.where(up, seg[::-1], seg)
        alive = jnp.where(up, alive[::-1], alive)
        # Landing point's offset in cells of the next slice (the same for every node).
        ob = delta * d[b_ax] / cell[b_ax]
        oc = delta * d[c_ax] / cell[c_ax]
        ib, ic = jnp.floor(ob), jnp.floor(oc)
        fb, fc = ob - ib, oc - ic
        ib, ic = ib.astype(jnp.int32) + pad, ic.astype(jnp.int32) + pad

        def slice_step(prev, xs):
            s, al = xs
            P = jnp.pad(prev, ((pad, pad + 1), (pad, pad + 1)), mode="edge")

            def sh(db, dc):
                return jax.lax.dynamic_slice(P, (ib + db, ic + dc), (rb, rc))

            tail = ((1 - fb) * ((1 - fc) * sh(0, 0) + fc * sh(0, 1))
                    + fb * ((1 - fc) * sh(1, 0) + fc * sh(1, 1)))
            tau = s + al * tail
            return tau, tau

        _, tau = jax.lax.scan(slice_step, jnp.zeros((rb, rc), dt), (seg, alive))
        tau = jnp.where(up, tau[::-1], tau)
        V = jnp.exp(-volume.sigma_scale * tau)  # (ra, rb, rc)
        return acc + V[..., None] * yw, None

    acc, _ = jax.lax.scan(one_dir, jnp.zeros((ra, rb, rc, K), dt), (dirs, signs, Yw))
    return acc.transpose(inv + (3,))


def _lookup(flat, shape, start, dv, mid):
    """Trilinear density at ``start + mid * dv`` (voxel coordinates, ``(3, R)``)."""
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


@functools.partial(jax.jit, static_argnames=("res", "bands", "groups"))
def _sweep_jit(volume, dirs, weights, step, res, bands, groups):
    flat = _padded_flat(volume.density)
    Yw = sh_basis(dirs, bands) * weights[:, None]
    out = jnp.zeros(res + (bands * bands,), dirs.dtype)
    for axis, idx in groups:
        idx = np.asarray(idx)
        d = dirs[idx]
        out = out + _sweep_axis(volume, flat, res, axis, d, jnp.sign(d[:, axis]), Yw[idx],
                                jnp.asarray(step, dirs.dtype))
    return out


def dense_grid_sweep(volume: Volume, resolution, bands: int, *,
                     directions: int = DEFAULT_DIRECTIONS, step: float | None = None,
                     rule: str = "fibonacci") -> Float[Array, "gx gy gz K"]:
    """Dense SH grid by one swept optical-depth volume per direction (module docstring).

    Args:
        volume: the medium.
        resolution: an int or ``(gx, gy, gz)`` (cell-centred nodes over the box).
        bands: SH bands (static).
        directions, rule: the sphere quadrature, as in `transfer_at`.
        step: the longest midpoint substep of each slice-to-slice segment, in world
            units (default `default_step`); direction ``d`` takes
            ``ceil(Δ_d / step)`` substeps (`sweep_lookups`).

    Returns:
        ``(gx, gy, gz, bands**2)`` in the volume's dtype, for `shfit.fields.DenseGrid`.
    """
    res = _check_resolution(resolution)
    bands = _check_int(bands, "bands", "dense_grid_sweep")
    directions = _check_int(directions, "directions", "dense_grid_sweep")
    step = _check_step(step, volume, "dense_grid_sweep")
    dt = volume.density.dtype
    dirs, w = sphere_rule(directions, rule, dt)
    d = np.asarray(dirs, np.float64)
    cell = (np.asarray(volume.bbox_max, np.float64) - np.asarray(volume.bbox_min, np.float64)) \
        / np.asarray(res)
    # Dominant axis in cell units (so the transverse offset is at most one cell).
    dom = np.argmax(np.abs(d) / cell, axis=1)
    groups = []
    for axis in range(3):
        idx = np.nonzero(dom == axis)[0]
        if idx.size:
            groups.append((axis, tuple(int(i) for i in idx)))
    return _sweep_jit(volume, dirs, w, step, res, bands, tuple(groups))


def sweep_lookups(volume: Volume, resolution, *, directions: int = DEFAULT_DIRECTIONS,
                  step: float | None = None, rule: str = "fibonacci") -> int:
    """Trilinear lookups `dense_grid_sweep` makes: nodes x Σ_dirs ceil(Δ_d / step),
    with ``Δ_d`` the slice-to-slice ray length of direction ``d``."""
    res = _check_resolution(resolution)
    step = _check_step(step, volume, "sweep_lookups")
    d = np.abs(np.asarray(sphere_rule(int(directions), rule, jnp.float32)[0], np.float64))
    cell = (np.asarray(volume.bbox_max, np.float64) - np.asarray(volume.bbox_min, np.float64)) \
        / np.asarray(res)
    dom = np.argmax(d / cell, axis=1)
    delta = cell[dom] / d[np.arange(len(d)), dom]
    return int(np.prod(res)) * int(np.ceil(delta / step).sum())


def dense_field(volume: Volume, resolution, bands: int, *, method: str = "sweep", **kw):
    """A `shfit.fields.DenseGrid` over the volume's box, built by ``method``
    (``"sweep"``: `dense_grid_sweep`; ``"naive"``: `dense_grid_naive`)."""
    from .fields import DenseGrid

    if method == "sweep":
        values = dense_grid_sweep(volume, resolution, bands, **kw)
    elif method == "naive":
        values = dense_grid_naive(volume, resolution, bands, **kw)
    else:
        raise ValueError(f"dense_field(method={method!r}): expected 'sweep' or 'naive'")
    return DenseGrid(values, volume.bbox_min, volume.bbox_max)
