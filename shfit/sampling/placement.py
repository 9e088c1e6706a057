"""Where the SH samples go: placement strategies.

Every placement strategy returns exactly ``count`` points ``(count, 3)`` in world
units, inside the volume's bbox (clipped), deterministically for a given ``seed``
(numpy's ``default_rng``). Placement is host-side preprocessing (marching cubes is
numpy code), so the strategies are plain numpy; the heavy work they feed
(`shfit.transfer_at`, the fits) is jitted.

Strategies (named in `shfit.sampling.STRATEGIES`, dispatched by
`shfit.sampling.place_samples`, which also reaches ``"adaptive"``):

- ``"isosurface"`` — the paper's scheme (`isosurface_samples`): marching cubes on a
  coarse, anti-aliased copy of the density, area-uniform points on its triangles; a
  fraction walked *inside* (up the density gradient, towards denser medium) and a
  fraction pushed *outside* (down the gradient, into thinner medium) "to suppress
  oscillations from the fitting polynomial".
- ``"primitives"`` — one sample at each sphere-primitive centre (`primitive_samples`),
  as the paper suggests for sphere-filled grids.
- ``"uniform"``, ``"density"``, ``"jittered_grid"`` — baselines for ablation.
- ``"adaptive"`` — error-driven (`shfit.sampling.adaptive.adaptive_samples`): add samples where
  the current fit is worst on validation probes, refit, repeat to a target error or a
  budget.

`shfit.sampling.refine.refine_samples` then moves a fixed set of samples to lower the fit
error on the probes.

A note on direction. "Inside" a cloud is where the density is higher, i.e. *up* the
density gradient ``+∇ρ``; the outward normal of an isosurface of ``ρ`` is
``-∇ρ / |∇ρ|``. `isosurface_samples` walks inside points along ``+∇ρ`` and pushes
outside points along ``-∇ρ``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from shfit.core.volume import Volume, trilinear

__all__ = [
    "isosurface_samples",
    "primitive_samples",
    "uniform_samples",
    "density_samples",
    "jittered_grid_samples",
    "coarse_density",
    "check_count",
    "check_volume",
    "require_density",
    "clip_to_box",
]

#: Default coarse resolution (longest axis, in cells) of the grid marching cubes runs on.
DEFAULT_COARSE = 32
#: Default isosurface level as a fraction of the coarse grid's maximum density. Low
#: enough that the surface wraps the wispy edges a renderer still sees.
DEFAULT_THRESHOLD_FRACTION = 0.2
#: Default fractions of the isosurface points walked inside / pushed outside.
DEFAULT_INSIDE_FRACTION = 0.4
DEFAULT_OUTSIDE_FRACTION = 0.15
#: Default outward push, in coarse voxels (the smallest coarse voxel edge).
DEFAULT_OFFSET = 1.0
#: Default maximum depth of the inward walk, in coarse voxels; each inside point walks
#: a depth drawn uniformly from ``(0, depth]``.
DEFAULT_DEPTH = 4.0
#: Sub-steps of the inward gradient walk (the gradient is re-read after each).
_WALK_SUBSTEPS = 4
#: A density gradient smaller than this (per world unit, relative to the coarse
#: maximum density) is treated as zero: the point does not move.
_GRAD_EPS = 1e-6



def _box(volume: Volume) -> tuple[np.ndarray, np.ndarray]:
    return (np.asarray(volume.bbox_min, np.float64), np.asarray(volume.bbox_max, np.float64))


# ---------------------------------------------- checks shared with adaptive / refine


def check_count(count, name: str = "count") -> int:
    """``count`` as a positive int, or a ValueError naming ``name``."""
    if isinstance(count, bool) or not isinstance(count, int | np.integer):
        raise ValueError(f"{name}={count!r}: expected a positive integer")
    if count <= 0:
        raise ValueError(f"{name}={count}: expected a positive number of samples")
    return int(count)


def check_volume(volume) -> Volume:
    """``volume`` if it is a `Volume`, else a ValueError."""
    if not isinstance(volume, Volume):
        raise ValueError(f"volume: expected a shfit.Volume; got {type(volume).__name__}")
    return volume


def _density_np(volume: Volume) -> np.ndarray:
    return np.asarray(volume.density, np.float64)


def require_density(volume: Volume, who: str) -> np.ndarray:
    """The density as numpy in its own dtype (a view of a CPU array: no float64 copy of
    the grid), or a ValueError (naming ``who``) when it is all zero."""
    d = np.asarray(volume.density)
    if not d.max() > 0:
        raise ValueError(
            f"{who}: the volume is empty (every density is zero); density-driven placement"
            " needs some occupied voxels (use 'uniform' or 'jittered_grid' instead)"
        )
    return d


def clip_to_box(points: np.ndarray, volume: Volume) -> Float[Array, "n 3"]:
    """``points`` clipped to the volume's bbox, in the volume's dtype."""
    lo, hi = _box(volume)
    pts = np.clip(points, lo, hi)
    return jnp.asarray(pts, volume.density.dtype)


# ------------------------------------------------------------------ the paper's scheme


def coarse_density(volume: Volume, coarse: int | None = DEFAULT_COARSE) -> np.ndarray:
    """The density resampled (anti-aliased, cell-centred, same bbox) so that its longest
    axis has ``coarse`` cells: ``(cx, cy, cz)`` float64. ``coarse=None`` or a value at
    least the volume's longest axis returns the density itself."""
    if coarse is None or int(coarse) >= max(volume.shape):
        return _density_np(volume)
    # resized from the density's own float32 (the float64 copy it once took rounded
    # back to the same float32): no copy of the grid beyond the resize's own
    d = volume.density
    coarse = int(coarse)
    if coarse < 2:
        raise ValueError(f"coarse={coarse}: expected at least 2 cells on the longest axis")
    scale = coarse / max(d.shape)
    shape = tuple(max(2, int(round(s * scale))) for s in d.shape)
    out = jax.image.resize(jnp.asarray(d).astype(jnp.float32), shape, "linear",
                           antialias=True)
    return np.maximum(np.asarray(out, np.float64), 0.0)


def _isosurface(volume: Volume, coarse, threshold):
    """Marching cubes on the zero-padded coarse grid.

    Returns ``(tri (T, 3, 3) world vertices, grad (cx+2, cy+2, cz+2, 3) world gradient
    of the padded grid, padded grid, voxel (3,), threshold)``.
    """
    # scikit-image takes about a second to import and only this strategy needs it:
    # imported on first use, so `import shfit` stays fast.
    from skimage.measure import marching_cubes

    g = coarse_density(volume, coarse)
    gmax = float(g.max())
    if threshold is None:
        threshold = DEFAULT_THRESHOLD_FRACTION * gmax
    threshold = float(threshold)
    if not (np.isfinite(threshold) and 0.0 < threshold < gmax):
        raise ValueError(
            f"threshold={threshold:.6g} gives no isosurface: the coarse density"
            f" (longest axis {max(g.shape)} cells) spans [0, {gmax:.6g}]; expected"
            " 0 < threshold < its maximum"
        )
    lo, hi = _box(volume)
    vox = (hi - lo) / np.asarray(g.shape)
    padded = np.pad(g, 1)  # zero outside the bbox closes the surface at the box faces
    verts, faces, _, _ = marching_cubes(padded, level=threshold)
    # padded index q sits at world lo + (q - 1 + 0.5) * vox
    world = lo + (verts - 0.5) * vox
    tri = world[faces]
    grad = np.stack(np.gradient(padded, *vox), axis=-1)
    return tri, grad, padded, vox, threshold


def _sample_triangles(rng, tri: np.ndarray, n: int) -> np.ndarray:
    """``n`` area-uniform points on the triangles ``(T, 3, 3)``."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1)
    total = area.sum()
    if not total > 0:
        raise ValueError("the isosurface has zero area; try a lower threshold or finer coarse")
    idx = rng.choice(len(tri), size=n, p=area / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    return w0[:, None] * a[idx] + w1[:, None] * b[idx] + w2[:, None] * c[idx]


def isosurface_samples(volume: Volume, count: int, *, threshold: float | None = None,
                       coarse: int | None = DEFAULT_COARSE,
                       inside_fraction: float = DEFAULT_INSIDE_FRACTION,
                       outside_fraction: float = DEFAULT_OUTSIDE_FRACTION,
                       offset: float = DEFAULT_OFFSET, depth: float = DEFAULT_DEPTH,
                       seed: int = 0) -> Float[Array, "count 3"]:
    """The paper's scheme: points on a coarse isosurface, some driven inside, some out.

    1. The density is resampled to a coarse grid (`coarse_density`, longest axis
       ``coarse`` cells, anti-aliased) and padded with one zero cell on each side, so
       the surface closes where the medium touches the box.
    2. ``skimage.measure.marching_cubes`` at level ``threshold`` gives triangles; voxel
       centres are at ``bbox_min + (i + 0.5) * coarse_voxel`` (cell-centred, docs/design.md).
    3. Points are drawn area-uniformly on the triangles.
    4. ``round(count * inside_fraction)`` of them walk inside, *up* the density
       gradient (towards denser medium), a depth drawn uniformly from ``(0, depth]``
       coarse voxels in `_WALK_SUBSTEPS` sub-steps (the gradient is re-read each
       sub-step, so the walk follows the field into concavities);
       ``round(count * outside_fraction)`` are pushed ``offset`` coarse voxels
       outside, *down* the gradient; the rest stay on the surface.
    5. Everything is clipped to the bbox.

    Args:
        volume: the medium; must have some density.
        count: number of points (> 0).
        threshold: isosurface level (absolute density); default
            `DEFAULT_THRESHOLD_FRACTION` times the coarse grid's maximum.
        coarse: longest axis of the coarse grid in cells (``None``: full resolution).
        inside_fraction, outside_fraction: in ``[0, 1]``, sum at most 1.
        offset: outward push in coarse voxels (>= 0).
        depth: maximum inward walk in coarse voxels (>= 0).
        seed: random seed.

    Returns:
        ``(count, 3)`` world positions in the volume's dtype.
    """
    volume = check_volume(volume)
    count = check_count(count)
    for name, f in (("inside_fraction", inside_fraction), ("outside_fraction", outside_fraction)):
        if not (0.0 <= f <= 1.0):
            raise ValueError(f"{name}={f}: expected a fraction in [0, 1]")
    if inside_fraction + outside_fraction > 1.0 + 1e-12:
        raise ValueError(
            f"inside_fraction + outside_fraction = {inside_fraction + outside_fraction}:"
            " expected at most 1"
        )
    for name, v in (("offset", offset), ("depth", depth)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name}={v}: expected a finite distance >= 0 (coarse voxels)")
    require_density(volume, "isosurface_samples")
    tri, grad, padded, vox, _ = _isosurface(volume, coarse, threshold)
    lo, _ = _box(volume)
    h = float(vox.min())
    gscale = _GRAD_EPS * max(float(padded.max()), 1e-30)

    def unit_grad(x):
        # padded index coordinates: centre i at u = i, i.e. a box [-0.5, n - 0.5]
        u = (x - lo) / vox + 0.5
        g = np.asarray(trilinear(grad, -0.5 * np.ones(3), np.asarray(grad.shape[:3]) - 0.5,
                                 u, outside_zero=False), np.float64)
        n = np.linalg.norm(g, axis=-1, keepdims=True)
        return np.where(n > gscale, g / np.maximum(n, gscale), 0.0)

    rng = np.random.default_rng(seed)
    n_in = int(round(count * inside_fraction))
    n_out = min(int(round(count * outside_fraction)), count - n_in)
    pts = _sample_triangles(rng, tri, count)
    d_in = (1.0 - rng.random(n_in)) * depth * h  # uniform in (0, depth]
    x = pts[:n_in]
    for _ in range(_WALK_SUBSTEPS):
        x = x + (d_in / _WALK_SUBSTEPS)[:, None] * unit_grad(x)
    pts[:n_in] = x
    y = pts[n_in:n_in + n_out]
    pts[n_in:n_in + n_out] = y - offset * h * unit_grad(y)
    return clip_to_box(pts, volume)


# ------------------------------------------------------------------ primitive centres


def primitive_samples(scene_or_centres, count: int, *, radii=None,
                      volume: Volume | None = None, seed: int = 0
                      ) -> Float[Array, "count 3"]:
    """Samples at sphere-primitive centres (the paper's suggestion for sphere clouds).

    - ``count <= n`` primitives: the centres of the ``count`` largest spheres (ties and
      radius-less centres in the given order).
    - ``count > n``: every centre, plus ``count - n`` extra points, each in a sphere
      picked with probability proportional to its volume (``r**3``) and placed
      uniformly inside that ball (radius ``r * U**(1/3)``, uniform direction); so the
      extras are uniform over the union of the balls, overlaps counted once per ball.

    Args:
        scene_or_centres: a `shfit.scene.scenes.Scene` with ``centres`` (and ``radii``) or an
            ``(n, 3)`` array of centres.
        count: number of points (> 0).
        radii: ``(n,)`` radii when centres are given as an array (needed when
            ``count > n``); taken from the scene otherwise.
        volume: the `Volume` whose bbox clips the points (taken from the scene when
            omitted).
        seed: random seed (only the extras are random).

    Returns:
        ``(count, 3)`` world positions, clipped to the bbox.
    """
    count = check_count(count)
    if hasattr(scene_or_centres, "volume"):
        scene = scene_or_centres
        if scene.centres is None:
            raise ValueError(
                f"primitive_samples: scene {getattr(scene, 'name', '?')!r} has no primitive"
                " centres; use another strategy (e.g. 'isosurface')"
            )
        centres = scene.centres
        radii = scene.radii if radii is None else radii
        volume = scene.volume if volume is None else volume
    else:
        centres = scene_or_centres
    if volume is None:
        raise ValueError("primitive_samples: pass volume=... (its bbox clips the points)")
    volume = check_volume(volume)
    c = np.asarray(centres, np.float64)
    if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] == 0:
        raise ValueError(f"primitive centres: expected shape (n >= 1, 3); got {c.shape}")
    n = c.shape[0]
    r = None
    if radii is not None:
        r = np.asarray(radii, np.float64).reshape(-1)
        if r.shape != (n,) or not np.all(np.isfinite(r) & (r > 0)):
            raise ValueError(f"radii: expected ({n},) positive radii; got shape {r.shape}")
    if count <= n:
        order = np.arange(n) if r is None else np.argsort(-r, kind="stable")
        return clip_to_box(c[order[:count]], volume)
    if r is None:
        raise ValueError(
            f"primitive_samples(count={count}) asks for more points than the {n} centres;"
            " pass radii=... so the extras can be placed inside the spheres"
        )
    rng = np.random.default_rng(seed)
    m = count - n
    w = r**3
    idx = rng.choice(n, size=m, p=w / w.sum())
    d = rng.normal(size=(m, 3))
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)
    rad = r[idx] * rng.random(m) ** (1.0 / 3.0)
    extra = c[idx] + rad[:, None] * d
    return clip_to_box(np.concatenate([c, extra], 0), volume)


# ------------------------------------------------------------------------- baselines


def uniform_samples(volume: Volume, count: int, *, seed: int = 0) -> Float[Array, "count 3"]:
    """``count`` points uniform in the bbox: ``(count, 3)``."""
    volume = check_volume(volume)
    count = check_count(count)
    lo, hi = _box(volume)
    rng = np.random.default_rng(seed)
    return clip_to_box(lo + rng.random((count, 3)) * (hi - lo), volume)


def _draw_voxels(d: np.ndarray, count: int, power: float, rng) -> np.ndarray:
    """``count`` flat voxel indices drawn with probability ``∝ d**power`` (float64): the
    draw of ``rng.choice(d.size, count, p=w / w.sum())`` (the inverse CDF of a
    ``rng.random(count)``, searched to the right), over the occupied voxels only.

    A zero-weight voxel adds nothing to the CDF, so dropping them leaves the draw as it
    was; memory is one bool per voxel and 24 bytes per occupied voxel (its index, its
    weight, then the CDF in place), not the 32 bytes per voxel of float64 copies. The one
    difference is the weights' sum taken over the occupied voxels (a different rounding
    of the same sum, a relative change of ~1e-16 that `Generator.choice` renormalises
    away; a draw moves only if it falls within that of a CDF step)."""
    nz = np.flatnonzero(d.reshape(-1) > 0)
    w = d.reshape(-1)[nz].astype(np.float64)
    if power != 1:
        w **= power
    w /= w.sum()
    cdf = np.cumsum(w, out=w)
    cdf /= cdf[-1]
    return nz[np.searchsorted(cdf, rng.random(count), side="right")]


def density_samples(volume: Volume, count: int, *, seed: int = 0,
                    power: float = 1.0) -> Float[Array, "count 3"]:
    """``count`` points in occupied voxels, each voxel drawn with probability
    proportional to ``density**power`` (with replacement), the point uniform within
    the voxel: ``(count, 3)``. The probe distribution of the experiments."""
    volume = check_volume(volume)
    count = check_count(count)
    if not (np.isfinite(power) and power > 0):
        raise ValueError(f"power={power}: expected a positive exponent")
    d = require_density(volume, "density_samples")
    rng = np.random.default_rng(seed)
    flat = _draw_voxels(d, count, power, rng)
    idx = np.stack(np.unravel_index(flat, d.shape), -1).astype(np.float64)
    lo, hi = _box(volume)
    vox = (hi - lo) / np.asarray(d.shape)
    return clip_to_box(lo + (idx + rng.random((count, 3))) * vox, volume)


def jittered_grid_samples(volume: Volume, count: int, *, seed: int = 0
                          ) -> Float[Array, "count 3"]:
    """Stratified points: the bbox cut into ``gx * gy * gz >= count`` near-cubic cells
    (cells per axis proportional to the box's extent), ``count`` distinct cells picked
    at random (all of them when the product equals ``count``), one uniform point in
    each: ``(count, 3)``."""
    volume = check_volume(volume)
    count = check_count(count)
    lo, hi = _box(volume)
    ext = hi - lo
    side = (np.prod(ext) / count) ** (1.0 / 3.0)
    g = np.maximum(1, np.round(ext / side)).astype(np.int64)
    while np.prod(g) < count:  # grow the axis with the largest cells (a few steps)
        g[np.argmax(ext / g)] += 1
    rng = np.random.default_rng(seed)
    total = int(np.prod(g))
    flat = rng.choice(total, size=count, replace=False) if total > count else np.arange(total)
    idx = np.stack(np.unravel_index(flat, tuple(g)), -1).astype(np.float64)
    return clip_to_box(lo + (idx + rng.random((count, 3))) * (ext / g), volume)
