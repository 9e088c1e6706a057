"""The one-direction optical-depth sweep over a cell-centred node grid, and the SH and
transmittance grids built from it (the dense baseline's machinery, docs/design.md).

`dense_grid_sweep` builds, for each direction, the optical depth at all nodes by sweeping
node slices along the direction's dominant axis, starting at the exit side:
``tau(x) = ∫_0^Δ sigma_t(x + s ω) ds + tau(x + Δ ω)``, with ``x + Δ ω`` on the next
slice's plane and ``tau`` there bilinear in that slice (clamped to edge values,
zero once the ray has left the box). One segment (``substeps`` lookups) and one
bilinear lookup per node per direction, instead of a full march. Each slice adds an
``O(h^2)`` interpolation error; over the ``O(1/h)`` slices that is ``O(h)`` globally
(numerical diffusion across the direction), so the sweep agrees with the naive grid
to a tolerance that shrinks with the grid spacing (tests/fields/test_dense.py).
`transmittance_grid_sweep` is the same sweep for one direction (the sun's shadow grid).

Lookups: `sweep_lookups` counts the sweep's trilinear density lookups (the
benchmark's unit, as `shfit.transport.visibility.march_lookups` for the march). The sweep
reads the density through the march's own lookup kernel (`shfit.core.volume.flat_lookup`
on `shfit.core.volume.padded_flat`).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from shfit._internal.checks import check_int
from shfit._internal.parallel import pad_to_shards, sharded, shards
from shfit.core.sh import sh_basis, sphere_rule
from shfit.core.volume import Volume, default_step, flat_lookup, padded_flat, ray_box
from shfit.transport.visibility import DEFAULT_DIRECTIONS

__all__ = [
    "grid_points",
    "check_resolution",
    "dense_grid_sweep",
    "transmittance_grid_sweep",
    "sweep_lookups",
]


def grid_points(volume: Volume, resolution) -> Float[Array, "gx gy gz 3"]:
    """Cell-centred grid points of ``resolution`` over the volume's box (the dense SH
    grid's nodes, same convention as the density grid)."""
    res = check_resolution(resolution)
    lo, hi = volume.bbox_min, volume.bbox_max
    dt = lo.dtype
    axes = [lo[a] + (jnp.arange(res[a], dtype=dt) + 0.5) * ((hi[a] - lo[a]) / res[a])
            for a in range(3)]
    return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), -1)


def check_resolution(resolution) -> tuple[int, int, int]:
    """A grid resolution as three ints >= 2 (an int means the same on every axis)."""
    if isinstance(resolution, int | np.integer):
        resolution = (int(resolution),) * 3
    res = tuple(resolution)
    if len(res) != 3 or any(isinstance(r, bool) or int(r) != r or int(r) < 2 for r in res):
        raise ValueError(f"resolution={resolution!r}: expected an int or three ints >= 2")
    return tuple(int(r) for r in res)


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
            return acc_s + hs * flat_lookup(flat, volume.shape, st, dvs, (j + 0.5) * hs)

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


@functools.partial(jax.jit, static_argnames=("res", "bands", "groups"))
def _sweep_jit(volume, dirs, weights, step, res, bands, groups):
    flat = padded_flat(volume.density)
    Yw = sh_basis(dirs, bands) * weights[:, None]
    axes = [axis for axis, _ in groups]
    parts = [(dirs[np.asarray(idx)], Yw[np.asarray(idx)]) for _, idx in groups]

    def total(parts):
        out = jnp.zeros(res + (bands * bands,), dirs.dtype)
        for axis, (d, yw) in zip(axes, parts, strict=True):
            out = out + _sweep_axis(volume, flat, res, axis, d, jnp.sign(d[:, axis]), yw,
                                    jnp.asarray(step, dirs.dtype))
        return out

    if shards() == 1 or dirs.shape[0] < shards():
        return total(parts)
    # Under a mesh: each device sweeps its share of every axis group's directions
    # (padded with zero-weight copies) and one psum adds the devices' grids.
    return sharded(total, "summed",
                   [(pad_to_shards(d), pad_to_shards(yw, 0.0)) for d, yw in parts])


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
        ``(gx, gy, gz, bands**2)`` in the volume's dtype, for `shfit.fields.base.DenseGrid`.
    """
    res = check_resolution(resolution)
    bands = check_int(bands, "bands", "dense_grid_sweep")
    directions = check_int(directions, "directions", "dense_grid_sweep")
    step = default_step(volume, step, who="dense_grid_sweep")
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


def transmittance_grid_sweep(volume: Volume, resolution, direction, *,
                             step: float | None = None) -> Float[Array, "gx gy gz"]:
    """Transmittance ``T(x -> direction)`` at every node of a cell-centred grid, by one
    optical-depth sweep along ``direction`` (the same sweep `dense_grid_sweep` runs once
    per quadrature direction; with one direction and the constant SH weight
    ``sqrt(4π)`` its band-0 value is ``T`` itself).

    Args:
        volume: the medium.
        resolution: an int or ``(gx, gy, gz)``.
        direction: ``(3,)`` unit vector the light arrives *from* (towards the light).
        step: the sweep's longest substep in world units (default `default_step`).

    Returns:
        ``(gx, gy, gz)`` in the volume's dtype.
    """
    res = check_resolution(resolution)
    step = default_step(volume, step, who="transmittance_grid_sweep")
    s = np.asarray(direction, np.float64)
    dt = volume.density.dtype
    cell = (np.asarray(volume.bbox_max, np.float64) - np.asarray(volume.bbox_min, np.float64)) \
        / np.asarray(res)
    axis = int(np.argmax(np.abs(s) / cell))  # dominant axis in cell units, as the sweep
    dirs = jnp.asarray(s[None], dt)
    w = jnp.asarray([math.sqrt(4 * math.pi)], dt)
    return _sweep_jit(volume, dirs, w, step, res, 1, ((axis, (0,)),))[..., 0]


def sweep_lookups(volume: Volume, resolution, *, directions: int = DEFAULT_DIRECTIONS,
                  step: float | None = None, rule: str = "fibonacci") -> int:
    """Trilinear lookups `dense_grid_sweep` makes: nodes x Σ_dirs ceil(Δ_d / step),
    with ``Δ_d`` the slice-to-slice ray length of direction ``d``."""
    res = check_resolution(resolution)
    step = default_step(volume, step, who="sweep_lookups")
    d = np.abs(np.asarray(sphere_rule(int(directions), rule, jnp.float32)[0], np.float64))
    cell = (np.asarray(volume.bbox_max, np.float64) - np.asarray(volume.bbox_min, np.float64)) \
        / np.asarray(res)
    dom = np.argmax(d / cell, axis=1)
    delta = cell[dom] / d[np.arange(len(d)), dom]
    return int(np.prod(res)) * int(np.ceil(delta / step).sum())
