"""Memory of the local fit's occupancy marking, the probes' density draw and the
octree's occupancy table (issue 22, "Production scale"; the last two below).

`occupied_cells` marks the cells `fit_local(..., occupancy=volume)` creates. It used to
take the 8 corners of every occupied voxel and the 8 cells around each corner: 64
int64 triples (1.5 kB) per occupied voxel and a masked copy, 8 GB on the paper's
204x173x321 cloud. It now pools the bool occupancy onto the cell grid one axis at a
time and dilates the result by one cell. The invariants here: the marked cells are
exactly those of the corner expansion (a small reference copy of it below), and the
marking's peak numpy allocation (`tracemalloc`; the marking is plain numpy, nothing in
it runs in JAX) is linear in the grid at a small constant per voxel.
"""

from __future__ import annotations

import tracemalloc

import jax
import numpy as np
import pytest

from shfit.core.volume import Volume
from shfit.fields.octree import fit_octree
from shfit.fields.poly import fit_local
from shfit.fields.poly.local_fit import occupied_cells
from shfit.sampling import density_samples

_OFFS8 = np.stack(np.meshgrid(*[np.arange(2)] * 3, indexing="ij"), -1).reshape(8, 3)

#: Bytes per voxel of the occupancy grid the marking may hold at its peak when the
#: cells are coarser than the voxels: the bool occupancy (1 byte) and the pooled slabs
#: of the first axis, each at most the occupancy's size (cells at half the voxel
#: resolution measure 2.6-2.8 bytes per voxel, 12 cells 1.3-2.5).
PEAK_BYTES_PER_VOXEL = 3

#: Bytes per cell of the ``(gx+1, gy+1, gz+1)`` seed grid on top: the seeds, their
#: dilation and the last pooling's temporaries, a few bool copies of the cell grid.
PEAK_BYTES_PER_CELL = 4

#: What the corner expansion held per occupied voxel: 8 corners x 8 cells, an int64
#: triple each (24 bytes), before its masked copy and the float64 corners.
CORNER_EXPANSION_BYTES = 64 * 24


def _reference_cells(volume, dims):
    """The corner expansion as `fit_local` did it: the 8 cells around each of the 8
    corners of each voxel of positive density, those inside the grid."""
    dens = np.asarray(volume.density)
    lo = np.asarray(volume.bbox_min, np.float64)
    hi = np.asarray(volume.bbox_max, np.float64)
    dims = np.asarray(dims, int)
    vs, h = (hi - lo) / np.asarray(dens.shape), (hi - lo) / dims
    occ = np.argwhere(dens > 0)
    corners = ((occ[:, None, :] + _OFFS8[None]) * vs + lo).reshape(-1, 3)
    return _reference_mark(corners, lo, h, dims)


def _reference_mark(pos, lo, h, dims):
    g0 = np.floor((pos - lo) / h - 0.5).astype(np.int64)
    gi = (g0[:, None, :] + _OFFS8[None]).reshape(-1, 3)
    gi = gi[np.all((gi >= 0) & (gi < dims), -1)]
    mark = np.zeros(tuple(dims), bool)
    mark[gi[:, 0], gi[:, 1], gi[:, 2]] = True
    return mark


def _random_volume(rng, shape, fraction, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0)):
    dens = (rng.random(shape) < fraction) * rng.uniform(0.1, 1.0, shape)
    return Volume(dens.astype(np.float32), lo, hi)


def _edges(shape):
    """Density on the box's 12 edges only (every occupied voxel touches the box)."""
    dens = np.zeros(shape, np.float32)
    for ax in range(3):
        for a in (0, -1):
            for b in (0, -1):
                idx = [a, b]
                idx.insert(ax, slice(None))
                dens[tuple(idx)] = 1.0
    return dens


@pytest.mark.parametrize("shape, dims", [
    ((16, 16, 16), (5, 5, 5)),  # cubic, 5 cells not dividing 16 voxels
    ((7, 11, 5), (3, 4, 2)),  # non-cubic
    ((9, 6, 13), (1, 1, 1)),  # one cell
    ((4, 3, 5), (11, 7, 13)),  # cells finer than voxels: a voxel's seeds skip cells
    ((12, 12, 12), (12, 12, 12)),  # one cell per voxel
    ((1, 8, 3), (2, 3, 9)),  # a one-voxel axis
    ((20, 17, 31), (12, 10, 19)),  # the paper's proportions, small
])
def test_occupied_cells_equal_the_corner_expansion(shape, dims):
    rng = np.random.default_rng(sum(shape) * 7 + sum(dims))
    for fraction in (0.02, 0.17, 0.6):
        vol = _random_volume(rng, shape, fraction, lo=rng.uniform(-3, 1, 3),
                             hi=rng.uniform(1.5, 4, 3))
        ref = _reference_cells(vol, dims)
        got = occupied_cells(vol, dims)
        assert got.dtype == bool and got.shape == tuple(dims)
        np.testing.assert_array_equal(got, ref)
    edge = Volume(_edges(shape))  # every occupied voxel touches the box
    np.testing.assert_array_equal(occupied_cells(edge, dims), _reference_cells(edge, dims))
    empty = Volume(np.zeros(shape, np.float32))
    assert not occupied_cells(empty, dims).any()


def test_occupied_cells_equal_the_corner_expansion_on_random_grids():
    rng = np.random.default_rng(22)
    marked = 0
    for _ in range(60):
        shape, dims = rng.integers(1, 15, 3), rng.integers(1, 21, 3)
        lo = rng.uniform(-3, 1, 3)
        vol = _random_volume(rng, tuple(shape), rng.uniform(0, 0.3), lo=lo,
                             hi=lo + rng.uniform(0.1, 5, 3))
        ref = _reference_cells(vol, dims)
        np.testing.assert_array_equal(occupied_cells(vol, dims), ref)
        marked += ref.any()
    assert marked > 40  # most grids mark something: the comparison is not of empties


def test_fit_local_creates_the_occupied_cells():
    rng = np.random.default_rng(3)
    vol = _random_volume(rng, (13, 10, 19), 0.05, lo=(-1.3, -1.0, -1.9), hi=(1.3, 1.0, 1.9))
    p = rng.uniform(-1.0, 1.0, (400, 3)).astype(np.float32)
    v = np.stack([np.sin(p[:, 0]), p[:, 1] * p[:, 2]], -1).astype(np.float32)
    f = fit_local(p, v, cells=(7, 5, 9), degree=0, occupancy=vol)
    active = np.asarray(f.index) >= 0
    np.testing.assert_array_equal(active, _reference_cells(vol, (7, 5, 9)))
    np.testing.assert_array_equal(active, occupied_cells(vol, (7, 5, 9)))
    # without occupancy, the samples' box (padded by 1e-6 of its size) and its cells
    g = fit_local(p, v, cells=(7, 5, 9), degree=0)
    p64 = p.astype(np.float64)
    lo, hi = p64.min(0), p64.max(0)
    pad = 1e-6 * float((hi - lo).max())
    lo, hi = lo - pad, hi + pad
    dims = np.array([7, 5, 9])
    np.testing.assert_array_equal(np.asarray(g.index) >= 0,
                                  _reference_mark(p64, lo, (hi - lo) / dims, dims))


def _peak_bytes(fn, *args):
    fn(*args)  # warm: imports and caches stay out of the measure
    tracemalloc.start()
    try:
        fn(*args)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _cpu_volume(n, fraction):
    """An ``n^3`` occupancy at ``fraction``, its density on the CPU so that the
    marking's `np.asarray` is a view (a device copy would add 4 bytes per voxel)."""
    rng = np.random.default_rng(n)
    dens = (rng.random((n, n, n)) < fraction).astype(np.float32)
    return Volume(jax.device_put(dens, jax.devices("cpu")[0])), int((dens > 0).sum())


@pytest.mark.parametrize("cells", [12, "half"])
def test_occupied_cells_memory_is_linear_in_the_grid(cells):
    fraction, peaks, occupied = 0.17, [], []
    for n in (32, 64):
        vol, n_occ = _cpu_volume(n, fraction)
        dims = (n // 2,) * 3 if cells == "half" else (cells,) * 3
        peak = _peak_bytes(occupied_cells, vol, dims)
        bound = PEAK_BYTES_PER_VOXEL * n**3 + PEAK_BYTES_PER_CELL * (dims[0] + 1) ** 3
        assert n**3 <= peak <= bound, (n, dims, peak, bound)  # >=: the bool occupancy
        assert peak / n_occ < 0.02 * CORNER_EXPANSION_BYTES, (n, peak / n_occ)
        peaks.append(peak)
        occupied.append(n_occ)
    # twice the resolution: 8x the voxels, about 8x the peak (less: the fixed part)
    assert peaks[1] / peaks[0] <= 1.25 * occupied[1] / occupied[0], peaks


def test_the_corner_expansion_is_what_the_measure_sees():
    """The guard: the same measure sees the reference's 64 triples per voxel."""
    vol, n_occ = _cpu_volume(24, 0.17)
    assert _peak_bytes(_reference_cells, vol, (12, 12, 12)) >= CORNER_EXPANSION_BYTES * n_occ


# ------------------------------------------------- the probes' draw and the octree's table
#
# Two more per-voxel intermediates of a run's stages (issue 22's audit), measured the
# same way (`tracemalloc`: both are plain numpy) at two sizes:
#
# - `density_samples` (the probes, ``[sampling] strategy = "density"``) drew its voxels
#   through float64 copies of the whole grid: the density, its weights, the
#   probabilities and `Generator.choice`'s CDF, 32 bytes a voxel (4 GB on a 512^3
#   cloud). It now draws the same voxels from the occupied ones only: a bool mask of
#   the grid, then the occupied voxels' indices, weights and CDF.
# - `fit_octree(occupancy=volume)` keeps a summed-volume table of the occupancy; it was
#   built as three int64 cumulative sums, 33 bytes a voxel at its peak, and is now
#   summed in place in int32.

#: `density_samples`' peak, bytes per voxel of the grid: the bool occupancy mask (1).
DRAW_BYTES_PER_VOXEL = 1
#: ... plus bytes per occupied voxel: its flat index (int64, 8), its float64 weight (8),
#: the CDF summed in place over it and the index array's temporaries (measured 14.2 at
#: 64^3 and 96^3, 17% occupied).
DRAW_BYTES_PER_OCCUPIED = 24
#: What the float64 draw held per voxel of the grid.
OLD_DRAW_BYTES_PER_VOXEL = 32

#: `fit_octree(occupancy=...)`'s numpy peak per voxel: the int32 table (4) and the bool
#: occupancy (1), measured 5.2-5.3 at 64^3 and 96^3, plus `OCTREE_FIXED_BYTES` for the
#: fit's own arrays (its samples and cells, the same at every grid size).
OCTREE_BYTES_PER_VOXEL = 5.5
OCTREE_FIXED_BYTES = 200_000
#: What the int64 cumulative sums held per voxel.
OLD_OCTREE_BYTES_PER_VOXEL = 33


def _cpu_density(n, fraction):
    """`_cpu_volume` with densities in (0.1, 1): the draw's weights are not all equal."""
    rng = np.random.default_rng(n + 1)
    dens = ((rng.random((n, n, n)) < fraction) * rng.uniform(0.1, 1.0, (n, n, n)))
    dens = dens.astype(np.float32)
    return Volume(jax.device_put(dens, jax.devices("cpu")[0])), int((dens > 0).sum())


def test_density_samples_memory_is_linear_in_the_occupied_voxels():
    peaks = []
    for n in (48, 96):
        vol, n_occ = _cpu_density(n, 0.17)
        peak = _peak_bytes(lambda v: density_samples(v, 2000, seed=1), vol)
        bound = DRAW_BYTES_PER_VOXEL * n**3 + DRAW_BYTES_PER_OCCUPIED * n_occ
        assert n**3 <= peak <= bound, (n, peak, bound)  # >=: the bool mask
        assert peak < OLD_DRAW_BYTES_PER_VOXEL * n**3 / 4, (n, peak / n**3)
        peaks.append(peak)
    assert peaks[1] / peaks[0] <= 1.1 * 8, peaks  # 8x the voxels, at most ~8x the peak


def test_density_samples_draw_is_the_choice_over_the_grid():
    """The draw from the occupied voxels is `Generator.choice` over every voxel (its
    inverse CDF; zero-weight voxels add no step), point for point."""
    rng = np.random.default_rng(5)
    for shape, fraction, power in (((9, 5, 13), 0.05, 1.0), ((16, 16, 16), 0.6, 2.0),
                                   ((1, 7, 3), 0.5, 0.5)):
        dens = ((rng.random(shape) < fraction) * rng.uniform(0, 3, shape))
        dens[0, 0, 0] = 1.0  # never empty
        vol = Volume(dens.astype(np.float32))
        got = np.asarray(density_samples(vol, 500, seed=3, power=power))
        d = np.asarray(vol.density, np.float64)
        w = d.reshape(-1) ** power
        r = np.random.default_rng(3)
        flat = r.choice(w.size, size=500, p=w / w.sum())
        idx = np.stack(np.unravel_index(flat, d.shape), -1).astype(np.float64)
        lo, hi = np.asarray(vol.bbox_min, np.float64), np.asarray(vol.bbox_max, np.float64)
        ref = np.clip(lo + (idx + r.random((500, 3))) * (hi - lo) / d.shape, lo, hi)
        np.testing.assert_array_equal(got, ref.astype(np.float32))


def test_fit_octree_occupancy_memory_is_linear_in_the_grid():
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.9, 0.9, (300, 3)).astype(np.float32)
    v = np.stack([np.sin(p[:, 0]), p[:, 1] * p[:, 2]], -1).astype(np.float32)
    peaks = []
    for n in (48, 96):
        vol, _ = _cpu_density(n, 0.17)
        peak = _peak_bytes(lambda vol: fit_octree(p, v, occupancy=vol, base_cells=2,
                                                  max_depth=1, degree=1), vol)
        bound = OCTREE_BYTES_PER_VOXEL * n**3 + OCTREE_FIXED_BYTES
        assert 4 * n**3 <= peak <= bound, (n, peak, bound)  # >=: the int32 table
        assert peak < OLD_OCTREE_BYTES_PER_VOXEL * n**3 / 4, (n, peak / n**3)
        peaks.append(peak)
    assert peaks[1] / peaks[0] <= 1.1 * 8, peaks
