"""Where the SH samples go: placement strategies, error-driven adaptive placement, and
refinement of sample positions with optimistix.

Every placement strategy returns exactly ``count`` points ``(count, 3)`` in world
units, inside the volume's bbox (clipped), deterministically for a given ``seed``
(numpy's ``default_rng``). Placement is host-side preprocessing (marching cubes is
numpy code), so the strategies are plain numpy; the heavy work they feed
(`shfit.transfer_at`, the fits) is jitted.

Strategies (`STRATEGIES`, dispatched by `place_samples`):

- ``"isosurface"`` — the paper's scheme (`isosurface_samples`): marching cubes on a
  coarse, anti-aliased copy of the density, area-uniform points on its triangles; a
  fraction walked *inside* (up the density gradient, towards denser medium) and a
  fraction pushed *outside* (down the gradient, into thinner medium) "to suppress
  oscillations from the fitting polynomial".
- ``"primitives"`` — one sample at each sphere-primitive centre (`primitive_samples`),
  as the paper suggests for sphere-filled grids.
- ``"uniform"``, ``"density"``, ``"jittered_grid"`` — baselines for ablation.
- ``"adaptive"`` — error-driven (`adaptive_samples`): add samples where the current
  fit is worst on validation probes, refit, repeat to a target error or a budget.

`refine_samples` then moves a fixed set of samples to lower the fit error on the
probes, differentiating through `shfit.transfer_at` and the (ridge-regularised) normal
equations, with ``optx.least_squares`` (Levenberg-Marquardt, Gauss-Newton) or
``optx.minimise`` (BFGS).

A note on direction. "Inside" a cloud is where the density is higher, i.e. *up* the
density gradient ``+∇ρ``; the outward normal of an isosurface of ``ρ`` is
``-∇ρ / |∇ρ|``. `isosurface_samples` walks inside points along ``+∇ρ`` and pushes
outside points along ``-∇ρ``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .fields import TransferField
from .metrics import field_rel_rms  # re-exported: the one definition of the field error
from .visibility import transfer_at
from .volume import Volume

__all__ = [
    "STRATEGIES",
    "place_samples",
    "isosurface_samples",
    "primitive_samples",
    "uniform_samples",
    "density_samples",
    "jittered_grid_samples",
    "coarse_density",
    "AdaptiveResult",
    "adaptive_samples",
    "RefineResult",
    "refine_samples",
    "probe_residuals",
    "field_rel_rms",
    "poly_basis_size",
]

STRATEGIES = ("isosurface", "primitives", "uniform", "density", "jittered_grid", "adaptive")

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


# ----------------------------------------------------------------------------- helpers


def _check_count(count, name: str = "count") -> int:
    if isinstance(count, bool) or not isinstance(count, int | np.integer):
        raise ValueError(f"{name}={count!r}: expected a positive integer")
    if count <= 0:
        raise ValueError(f"{name}={count}: expected a positive number of samples")
    return int(count)


def _check_volume(volume) -> Volume:
    if not isinstance(volume, Volume):
        raise ValueError(f"volume: expected a shfit.Volume; got {type(volume).__name__}")
    return volume


def _box(volume: Volume) -> tuple[np.ndarray, np.ndarray]:
    return (np.asarray(volume.bbox_min, np.float64), np.asarray(volume.bbox_max, np.float64))


def _density_np(volume: Volume) -> np.ndarray:
    return np.asarray(volume.density, np.float64)


def _require_density(volume: Volume, who: str) -> np.ndarray:
    d = _density_np(volume)
    if not d.max() > 0:
        raise ValueError(
            f"{who}: the volume is empty (every density is zero); density-driven placement"
            " needs some occupied voxels (use 'uniform' or 'jittered_grid' instead)"
        )
    return d


def _finish(points: np.ndarray, volume: Volume) -> Float[Array, "n 3"]:
    """Clip to the bbox and return in the volume's dtype."""
    lo, hi = _box(volume)
    pts = np.clip(points, lo, hi)
    return jnp.asarray(pts, volume.density.dtype)


def _np_trilinear(grid: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of ``grid`` ``(nx, ny, nz, *C)`` at index coordinates
    ``u`` ``(n, 3)`` (voxel centre ``i`` at ``u = i``), clamped to the grid."""
    shape = np.asarray(grid.shape[:3])
    u = np.clip(u, 0.0, shape - 1.0)
    i0 = np.minimum(np.floor(u).astype(np.int64), shape - 1)
    i1 = np.minimum(i0 + 1, shape - 1)
    f = u - i0
    extra = (1,) * (grid.ndim - 3)
    out = 0.0
    for cx in (0, 1):
        wx = f[:, 0] if cx else 1 - f[:, 0]
        ix = i1[:, 0] if cx else i0[:, 0]
        for cy in (0, 1):
            wy = f[:, 1] if cy else 1 - f[:, 1]
            iy = i1[:, 1] if cy else i0[:, 1]
            for cz in (0, 1):
                wz = f[:, 2] if cz else 1 - f[:, 2]
                iz = i1[:, 2] if cz else i0[:, 2]
                w = (wx * wy * wz).reshape((-1,) + extra)
                out = out + w * grid[ix, iy, iz]
    return out


# ------------------------------------------------------------------ the paper's scheme


def coarse_density(volume: Volume, coarse: int | None = DEFAULT_COARSE) -> np.ndarray:
    """The density resampled (anti-aliased, cell-centred, same bbox) so that its longest
    axis has ``coarse`` cells: ``(cx, cy, cz)`` float64. ``coarse=None`` or a value at
    least the volume's longest axis returns the density itself."""
    d = _density_np(volume)
    if coarse is None or int(coarse) >= max(d.shape):
        return d
    coarse = int(coarse)
    if coarse < 2:
        raise ValueError(f"coarse={coarse}: expected at least 2 cells on the longest axis")
    scale = coarse / max(d.shape)
    shape = tuple(max(2, int(round(s * scale))) for s in d.shape)
    out = jax.image.resize(jnp.asarray(d, jnp.float32), shape, "linear", antialias=True)
    return np.maximum(np.asarray(out, np.float64), 0.0)


def _isosurface(volume: Volume, coarse, threshold):
    """Marching cubes on the zero-padded coarse grid.

    Returns ``(tri (T, 3, 3) world vertices, grad (cx+2, cy+2, cz+2, 3) world gradient
    of the padded grid, padded grid, voxel (3,), threshold)``.
    """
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
       centres are at ``bbox_min + (i + 0.5) * coarse_voxel`` (cell-centred, DESIGN.md).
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
    volume = _check_volume(volume)
    count = _check_count(count)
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
    _require_density(volume, "isosurface_samples")
    tri, grad, padded, vox, _ = _isosurface(volume, coarse, threshold)
    lo, _ = _box(volume)
    h = float(vox.min())
    gscale = _GRAD_EPS * max(float(padded.max()), 1e-30)

    def unit_grad(x):
        g = _np_trilinear(grad, (x - lo) / vox + 0.5)  # padded index coordinates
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
    return _finish(pts, volume)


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
        scene_or_centres: a `shfit.scenes.Scene` with ``centres`` (and ``radii``) or an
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
    count = _check_count(count)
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
    volume = _check_volume(volume)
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
        return _finish(c[order[:count]], volume)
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
    return _finish(np.concatenate([c, extra], 0), volume)


# ------------------------------------------------------------------------- baselines


def uniform_samples(volume: Volume, count: int, *, seed: int = 0) -> Float[Array, "count 3"]:
    """``count`` points uniform in the bbox: ``(count, 3)``."""
    volume = _check_volume(volume)
    count = _check_count(count)
    lo, hi = _box(volume)
    rng = np.random.default_rng(seed)
    return _finish(lo + rng.random((count, 3)) * (hi - lo), volume)


def density_samples(volume: Volume, count: int, *, seed: int = 0,
                    power: float = 1.0) -> Float[Array, "count 3"]:
    """``count`` points in occupied voxels, each voxel drawn with probability
    proportional to ``density**power`` (with replacement), the point uniform within
    the voxel: ``(count, 3)``. The probe distribution of the experiments."""
    volume = _check_volume(volume)
    count = _check_count(count)
    if not (np.isfinite(power) and power > 0):
        raise ValueError(f"power={power}: expected a positive exponent")
    d = _require_density(volume, "density_samples")
    w = d.reshape(-1) ** power
    rng = np.random.default_rng(seed)
    flat = rng.choice(w.size, size=count, p=w / w.sum())
    idx = np.stack(np.unravel_index(flat, d.shape), -1).astype(np.float64)
    lo, hi = _box(volume)
    vox = (hi - lo) / np.asarray(d.shape)
    return _finish(lo + (idx + rng.random((count, 3))) * vox, volume)


def jittered_grid_samples(volume: Volume, count: int, *, seed: int = 0
                          ) -> Float[Array, "count 3"]:
    """Stratified points: the bbox cut into ``gx * gy * gz >= count`` near-cubic cells
    (cells per axis proportional to the box's extent), ``count`` distinct cells picked
    at random (all of them when the product equals ``count``), one uniform point in
    each: ``(count, 3)``."""
    volume = _check_volume(volume)
    count = _check_count(count)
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
    return _finish(lo + (idx + rng.random((count, 3))) * (ext / g), volume)


# ------------------------------------------------------------------------ dispatcher


def place_samples(strategy: str, volume: Volume, count: int, *, seed: int = 0,
                  scene=None, **kw) -> Float[Array, "count 3"]:
    """Place ``count`` samples with a named strategy (one of `STRATEGIES`).

    Args:
        strategy: ``"isosurface"``, ``"primitives"`` (needs ``scene`` with centres, or
            ``centres=``/``radii=`` in ``kw``), ``"uniform"``, ``"density"``,
            ``"jittered_grid"`` or ``"adaptive"`` (needs ``bands=``; see
            `adaptive_samples`; the budget is spent in full, so exactly ``count``).
        volume: the medium.
        count: number of points (> 0).
        seed: random seed.
        scene: the `shfit.scenes.Scene` (for ``"primitives"``).
        **kw: passed to the strategy's function.

    Returns:
        ``(count, 3)`` world positions inside the bbox.
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy={strategy!r}: expected one of {STRATEGIES}")
    if strategy == "isosurface":
        return isosurface_samples(volume, count, seed=seed, **kw)
    if strategy == "primitives":
        centres = kw.pop("centres", None)
        src = centres if centres is not None else scene
        if src is None:
            raise ValueError("strategy='primitives' needs scene=... (with centres) or centres=...")
        return primitive_samples(src, count, volume=volume, seed=seed, **kw)
    if strategy == "uniform":
        return uniform_samples(volume, count, seed=seed, **kw)
    if strategy == "density":
        return density_samples(volume, count, seed=seed, **kw)
    if strategy == "jittered_grid":
        return jittered_grid_samples(volume, count, seed=seed, **kw)
    kw.pop("target_error", None)
    return adaptive_samples(volume, count, seed=seed, target_error=None, **kw).points


# ------------------------------------------------- a differentiable polynomial ridge fit


def poly_basis_size(degree: int) -> int:
    """Number of trivariate polynomials of total degree ``<= degree``: C(d+3, 3)."""
    return math.comb(int(degree) + 3, 3)


def _multi_indices(degree: int) -> np.ndarray:
    return np.asarray([(a, b, c) for t in range(degree + 1) for a in range(t, -1, -1)
                       for b in range(t - a, -1, -1) for c in (t - a - b,)], np.int32)


def _legendre_features(u: Array, degree: int) -> Array:
    """Tensor Legendre products of total degree ``<= degree`` at ``u`` ``(n, 3)`` in
    ``[-1, 1]``: ``(n, C(d+3, 3))``."""
    P = [jnp.ones_like(u), u]
    for k in range(1, degree):
        P.append(((2 * k + 1) * u * P[k] - k * P[k - 1]) / (k + 1))
    P = jnp.stack(P[: degree + 1], axis=-1)  # (n, 3, d+1)
    mi = _multi_indices(degree)
    return P[:, 0, mi[:, 0]] * P[:, 1, mi[:, 1]] * P[:, 2, mi[:, 2]]


class _RidgePoly(TransferField):
    """Global Legendre polynomial field over a fixed box (the refinement's stand-in for
    `shfit.fit.fit_polynomial`: the box does not move with the samples, so the fit is
    a smooth function of their positions)."""

    coeffs: Array  # (M, K)
    lo: Array
    hi: Array
    degree: int = eqx.field(static=True)

    def eval(self, points):
        points = jnp.asarray(points, self.coeffs.dtype)
        u = 2.0 * (points - self.lo) / (self.hi - self.lo) - 1.0
        return _legendre_features(u, self.degree) @ self.coeffs

    @property
    def storage_bytes(self) -> int:
        return int(self.coeffs.size * self.coeffs.dtype.itemsize)

    @property
    def bands(self) -> int:
        return int(round(math.sqrt(self.coeffs.shape[-1])))


def _ridge_poly_fit(points, values, degree, ridge, lo, hi) -> _RidgePoly:
    """Least squares ``min |P c - values|^2 + ridge * mean(diag G) |c|^2`` by LU of
    the Gram matrix ``G = P^T P`` (one factor for all K right-hand sides)."""
    points = jnp.asarray(points)
    dt = points.dtype
    lo, hi = jnp.asarray(lo, dt), jnp.asarray(hi, dt)
    P = _legendre_features(2.0 * (points - lo) / (hi - lo) - 1.0, degree)
    G = P.T @ P
    G = G + ridge * jnp.mean(jnp.diag(G)) * jnp.eye(G.shape[0], dtype=dt)
    c = jnp.linalg.solve(G, P.T @ jnp.asarray(values, dt))
    return _RidgePoly(c, lo, hi, degree)


# ---------------------------------------------------------- error-driven adaptive placement


@dataclasses.dataclass(frozen=True)
class AdaptiveResult:
    """What `adaptive_samples` found.

    Attributes:
        points: ``(n, 3)`` sample positions (``n`` = the budget, or fewer when the
            target error was reached first), in the order they were added.
        values: ``(n, K)`` exact SH transfer at ``points``.
        field: the final fitted `TransferField` (fitted on all ``n`` samples).
        trajectory: ``((n_samples, probe_rel_rms), ...)`` after each fit.
        test_trajectory: the same on held-out ``test_probes`` (empty when none given).
        probes, probe_values: ``(P, 3)``, ``(P, K)`` the validation probes that drove it.
        reached_target: whether ``target_error`` was met.
        transfer_s, fit_s: wall seconds spent in `transfer_at` and in fit + probe eval.
    """

    points: Array
    values: Array
    field: object
    trajectory: tuple
    test_trajectory: tuple
    probes: Array
    probe_values: Array
    reached_target: bool
    transfer_s: float
    fit_s: float


def _default_fit_fn(degree: int):
    def fit_fn(points, values):
        from .fit import fit_polynomial

        return fit_polynomial(points, values, degree)

    return fit_fn


def _sub_seeds(seed: int, n: int) -> list[int]:
    return [int(s) for s in np.random.default_rng(seed).integers(0, 2**31 - 1, size=n)]


def adaptive_samples(volume: Volume, count: int, *, bands: int,
                     fit_fn: Callable | None = None, degree: int = 3,
                     probes=2048, probe_values=None, initial=None, batch=None,
                     target_error: float | None = None, jitter: float = 1.0,
                     test_probes=None, test_values=None, seed: int = 0,
                     transfer_kw: dict | None = None) -> AdaptiveResult:
    """Error-driven placement: add samples where the fitted field is worst, refit, repeat.

    1. Validation probes (``probes`` points drawn by `density_samples`, or given) get
       their exact SH once, in one `transfer_at` call.
    2. An initial set (``initial`` points from `isosurface_samples`, or given) is
       computed and fitted with ``fit_fn``.
    3. Each round: the squared error ``e_i = |f(p_i) - t(p_i)|^2`` at every probe;
       ``batch`` probes are picked *without replacement with probability proportional
       to* ``e_i`` (Gumbel top-k, so the batch spreads over all bad regions instead of
       piling onto the single worst one); a new sample goes near each, jittered
       uniformly by up to ``jitter`` voxels per axis (clipped to the bbox); their exact
       SH comes from one batched `transfer_at` call; refit.
    4. Stop when the probe rel. RMS error is at most ``target_error`` or the budget
       ``count`` is spent (the last batch is trimmed, so ``n == count`` exactly).

    The probes that steer the placement are also the ones it is judged on, so its
    ``trajectory`` is optimistic; pass independent ``test_probes`` (and optionally
    ``test_values``) for an honest ``test_trajectory``.

    Args:
        volume: the medium (must have some density).
        count: sample budget (> 0, at least the basis size of the default fit).
        bands: SH bands ``L``; values are ``(n, L*L)``.
        fit_fn: ``fit_fn(points (n, 3), values (n, K)) -> TransferField``; default
            `shfit.fit.fit_polynomial` of ``degree``.
        degree: degree of the default fit (checks the budget against its basis).
        probes: number of validation probes, or an ``(P, 3)`` array.
        probe_values: ``(P, K)`` exact SH at given probes (computed when omitted).
        initial: number of initial samples (default ``max(2 * basis, count // 4)``,
            capped at ``count``) or an ``(n0, 3)`` array.
        batch: samples added per round (default ``max(1, (count - n0) // 8)``).
        target_error: stop once the probe rel. RMS is at or below this.
        jitter: jitter half-width in voxels of the volume.
        test_probes, test_values: held-out ``(Q, 3)`` probes (and ``(Q, K)`` values).
        seed: random seed.
        transfer_kw: keyword arguments of `transfer_at` (``directions``, ``step``).

    Returns:
        `AdaptiveResult`.
    """
    volume = _check_volume(volume)
    count = _check_count(count)
    _require_density(volume, "adaptive_samples")
    tkw = dict(transfer_kw or {})
    if fit_fn is None:
        need = poly_basis_size(degree)
        if count < need:
            raise ValueError(
                f"adaptive_samples(count={count}): the sample budget is smaller than the"
                f" {need} coefficients a degree-{degree} polynomial basis needs"
            )
        fit_fn = _default_fit_fn(degree)
        n_basis = need
    else:
        n_basis = 1
    if target_error is not None and not (np.isfinite(target_error) and target_error > 0):
        raise ValueError(f"target_error={target_error}: expected a positive error or None")
    if not (np.isfinite(jitter) and jitter >= 0):
        raise ValueError(f"jitter={jitter}: expected a finite number of voxels >= 0")
    s_probe, s_init, s_pick = _sub_seeds(seed, 3)
    lo, hi = _box(volume)
    vox = (hi - lo) / np.asarray(volume.shape)

    t_transfer = 0.0

    def exact(p):
        nonlocal t_transfer
        t0 = time.perf_counter()
        out = transfer_at(volume, jnp.asarray(p, volume.density.dtype), bands, **tkw)
        out = jax.block_until_ready(out)
        t_transfer += time.perf_counter() - t0
        return out

    if isinstance(probes, int | np.integer):
        probes = density_samples(volume, _check_count(probes, "probes"), seed=s_probe)
    probes = jnp.asarray(probes, volume.density.dtype)
    if probes.ndim != 2 or probes.shape[1] != 3 or probes.shape[0] == 0:
        raise ValueError(f"probes: expected an int or an (P, 3) array; got {probes.shape}")
    probe_values = exact(probes) if probe_values is None else jnp.asarray(probe_values)
    if probe_values.shape != (probes.shape[0], bands * bands):
        raise ValueError(f"probe_values: expected shape {(probes.shape[0], bands * bands)};"
                         f" got {probe_values.shape}")
    if test_probes is not None:
        test_probes = jnp.asarray(test_probes, volume.density.dtype)
        test_values = exact(test_probes) if test_values is None else jnp.asarray(test_values)

    if initial is None:
        initial = min(count, max(2 * n_basis, count // 4))
    if isinstance(initial, int | np.integer):
        initial = _check_count(initial, "initial")
        if initial > count:
            raise ValueError(f"initial={initial}: expected at most count={count}")
        points = isosurface_samples(volume, initial, seed=s_init)
    else:
        points = jnp.asarray(initial, volume.density.dtype)
        if points.ndim != 2 or points.shape[1] != 3 or not 0 < points.shape[0] <= count:
            raise ValueError(f"initial: expected an int or an (n0 <= count, 3) array;"
                             f" got shape {points.shape}")
    if batch is None:
        batch = max(1, (count - points.shape[0]) // 8)
    batch = _check_count(batch, "batch")
    values = exact(points)

    rng = np.random.default_rng(s_pick)
    pv = np.asarray(probe_values, np.float64)
    traj, test_traj = [], []
    t_fit = 0.0
    reached = False
    while True:
        t0 = time.perf_counter()
        field = fit_fn(points, values)
        pred = np.asarray(field.eval(probes), np.float64)
        t_fit += time.perf_counter() - t0
        err_i = np.sum((pred - pv) ** 2, axis=1)
        rel = float(np.sqrt(err_i.sum() / max(np.sum(pv**2), 1e-300)))
        n = int(points.shape[0])
        traj.append((n, rel))
        if test_probes is not None:
            test_traj.append((n, field_rel_rms(field.eval(test_probes), test_values)))
        if target_error is not None and rel <= target_error:
            reached = True
            break
        if n >= count:
            break
        m = min(batch, count - n)
        # Gumbel top-k: m distinct probes, drawn with probability ∝ e_i
        keys = np.log(np.maximum(err_i, 1e-300)) + rng.gumbel(size=err_i.shape)
        pick = np.argsort(-keys, kind="stable")[:m]
        new = np.asarray(probes, np.float64)[pick] + jitter * vox * rng.uniform(-1, 1, (m, 3))
        new = _finish(new, volume)
        points = jnp.concatenate([points, new], 0)
        values = jnp.concatenate([values, exact(new)], 0)
    return AdaptiveResult(points, values, field, tuple(traj), tuple(test_traj), probes,
                          probe_values, reached, t_transfer, t_fit)


# ------------------------------------------------------------ refinement with optimistix

REFINE_METHODS = ("lm", "gauss_newton", "bfgs")
#: Tikhonov weight of the refinement's fit, relative to the mean diagonal of the Gram
#: matrix: small enough not to bias a well-posed fit (the stand-in agrees with plain
#: least squares to ~1e-6 relative), large enough that the solve stays regular while
#: samples move.
REFINE_RIDGE = 1e-6
#: Fraction of the extent kept between the initial points and the bbox faces before
#: the logit reparametrisation (a point on a face would have an infinite logit).
_FACE_MARGIN = 1e-4


def _result_name(result) -> str:
    import optimistix as optx

    for name, item in getattr(optx.RESULTS, "_name_to_item", {}).items():
        if bool(result == item):
            return name
    return str(result)


def _to_unit(points, lo, hi):
    f = (np.asarray(points, np.float64) - lo) / (hi - lo)
    f = np.clip(f, _FACE_MARGIN, 1 - _FACE_MARGIN)
    return np.log(f) - np.log1p(-f)


class _RefineProblem(eqx.Module):
    """The refinement's residuals as a PyTree: arrays are leaves, every static quantity
    (march length, band count, degree, chunking) a static field. `transfer_at` reads
    the box with ``float``, which cannot run inside ``jit`` (optimistix traces the
    whole residual function, volume included); here the march length is fixed up
    front from the concrete volume and `shfit.visibility._transfer_jit` is called
    directly. Two problems of the same shapes and statics share one compilation."""

    volume: Volume
    probes: Array  # (P, 3)
    probe_values: Array  # (P, K)
    scale: Array  # 1 / |probe_values|
    dirs: Array  # (D, 3)
    weights: Array  # (D,)
    step: Array
    lo: Array
    hi: Array
    bands: int = eqx.field(static=True)
    degree: int = eqx.field(static=True)
    n_steps: int = eqx.field(static=True)
    ridge: float = eqx.field(static=True)
    march_kw: tuple = eqx.field(static=True)

    def transfer(self, points):
        from .visibility import _transfer_jit

        return _transfer_jit(self.volume, points, self.dirs, self.weights, self.step,
                             bands=self.bands, n_steps=self.n_steps, **dict(self.march_kw))

    def residuals(self, points):
        """``(P*K,)`` scaled residuals at sample positions ``points`` ``(n, 3)``."""
        values = self.transfer(points)
        field = _ridge_poly_fit(points, values, self.degree, self.ridge, self.lo, self.hi)
        return ((field.eval(self.probes) - self.probe_values) * self.scale).reshape(-1)

    def to_points(self, u):
        return self.lo + (self.hi - self.lo) * jax.nn.sigmoid(u)

    def __call__(self, u, args):
        """Residuals of the unconstrained parameters ``u`` ``(n, 3)``."""
        return self.residuals(self.to_points(u))


class _HalfSquared(eqx.Module):
    problem: _RefineProblem

    def __call__(self, u, args):
        return 0.5 * jnp.sum(self.problem(u, args) ** 2)


@eqx.filter_jit
def _eval_residuals(problem: _RefineProblem, points):
    return problem.residuals(points)


def _make_problem(volume: Volume, probes, probe_values, *, bands: int, degree: int,
                  ridge: float, transfer_kw: dict | None, dtype) -> _RefineProblem:
    import inspect

    from . import visibility as vis
    from .sh import sphere_rule

    tkw = dict(transfer_kw or {})
    unknown = set(tkw) - {"directions", "step", "rule", "chunk", "block"}
    if unknown:
        raise ValueError(f"transfer_kw: unknown keys {sorted(unknown)}; expected"
                         " directions, step, rule, chunk, block")
    lo, hi = _box(volume)
    shape = np.asarray(volume.shape, np.float64)
    step = tkw.get("step")
    step = vis.DEFAULT_STEP_VOXELS * float(np.min((hi - lo) / shape)) if step is None else step
    step = float(step)
    if not (np.isfinite(step) and step > 0):
        raise ValueError(f"transfer_kw['step']={step}: expected a positive step")
    n_steps = max(1, int(math.ceil(float(np.linalg.norm(hi - lo)) / step)))
    dirs, w = sphere_rule(int(tkw.get("directions", vis.DEFAULT_DIRECTIONS)),
                          tkw.get("rule", "fibonacci"), dtype)
    accepted = inspect.signature(vis._transfer_jit).parameters
    march_kw = tuple((k, int(tkw.get(k, getattr(vis, f"DEFAULT_{k.upper()}"))))
                     for k in ("chunk", "block") if k in accepted)
    pv = jnp.asarray(probe_values, dtype)
    norm = float(np.sqrt(np.sum(np.asarray(pv, np.float64) ** 2)))
    if not norm > 0:
        raise ValueError("probe_values are all zero; the relative error is undefined")
    return _RefineProblem(
        volume=volume, probes=jnp.asarray(probes, dtype), probe_values=pv,
        scale=jnp.asarray(1.0 / norm, dtype), dirs=dirs, weights=w,
        step=jnp.asarray(step, dtype), lo=jnp.asarray(lo, dtype), hi=jnp.asarray(hi, dtype),
        bands=int(bands), degree=int(degree), n_steps=n_steps, ridge=float(ridge),
        march_kw=march_kw)


def probe_residuals(points: Float[Array, "n 3"], volume: Volume,
                    probes: Float[Array, "P 3"], probe_values: Float[Array, "P K"], *,
                    bands: int, degree: int, ridge: float = REFINE_RIDGE,
                    transfer_kw: dict | None = None) -> Float[Array, " PK"]:
    """Residuals of the refinement problem, differentiable in ``points``.

    Exact SH at ``points`` (the march of `transfer_at`), a ridge-regularised global
    Legendre fit of ``degree`` over the volume's bbox (LU of the Gram matrix, one
    factor for all K columns), evaluated at the probes:
    ``(f(probes) - probe_values).ravel() / |probe_values|``, so that ``|r|`` is the
    probe field rel. RMS error.

    Args:
        points: ``(n, 3)`` sample positions.
        volume: the medium (concrete).
        probes: ``(P, 3)``; probe_values: ``(P, K)`` exact SH there, ``K = bands**2``.
        bands, degree: SH bands and polynomial degree (static).
        ridge: relative Tikhonov weight (`REFINE_RIDGE`).
        transfer_kw: `transfer_at` keywords (``directions``, ``step``, ``rule``).

    Returns:
        ``(P * K,)``.
    """
    points = jnp.asarray(points)
    problem = _make_problem(volume, probes, probe_values, bands=bands, degree=degree,
                            ridge=ridge, transfer_kw=transfer_kw, dtype=points.dtype)
    return problem.residuals(points)


@dataclasses.dataclass(frozen=True)
class RefineResult:
    """What `refine_samples` did.

    Attributes:
        points: ``(n, 3)`` refined positions (the initial ones when ``reverted``).
        initial_points: ``(n, 3)`` the positions it started from.
        error_before, error_after: probe field rel. RMS of the refinement's fit at the
            initial and returned points (``error_after <= error_before`` always).
        reverted: the solver's end point was not better, so the initial points came back.
        method: ``"lm"``, ``"gauss_newton"`` or ``"bfgs"``.
        result: the optimistix result name (``"successful"``,
            ``"nonlinear_max_steps_reached"``, ...).
        num_steps: solver steps taken.
        wall_s: wall seconds of the solve, compilation included.
        solver_error: rel. RMS at the solver's own end point (before the revert check).
    """

    points: Array
    initial_points: Array
    error_before: float
    error_after: float
    reverted: bool
    method: str
    result: str
    num_steps: int
    wall_s: float
    solver_error: float


def refine_samples(volume: Volume, points: Float[Array, "n 3"], probes: Float[Array, "P 3"],
                   probe_values: Float[Array, "P K"], *, bands: int, degree: int = 3,
                   method: str = "lm", max_steps: int = 20, rtol: float = 1e-4,
                   atol: float = 1e-6, ridge: float = REFINE_RIDGE,
                   transfer_kw: dict | None = None) -> RefineResult:
    """Move samples to lower the fit error on the probes (optimistix).

    Parameters are ``u`` ``(n, 3)`` with ``points = bbox_min + extent * sigmoid(u)``,
    so every iterate stays inside the bbox. The residuals are `probe_residuals`
    (gradients flow through `transfer_at` and the LU solve of the ridge-regularised
    normal equations). ``method="lm"`` runs ``optx.least_squares`` with
    ``optx.LevenbergMarquardt``, ``"gauss_newton"`` with ``optx.GaussNewton``,
    ``"bfgs"`` runs ``optx.minimise`` of ``0.5 |r|^2`` with ``optx.BFGS``; all with
    ``throw=False``. The Jacobian is ``(P*K) x (3n)`` and is formed by forward mode
    (``3n`` JVPs of `transfer_at`), so keep ``n``, ``directions`` and ``P`` small.

    Refinement never makes the error worse: when the solver's end point has a larger
    error than the start (or is not finite), the initial points are returned with
    ``reverted=True``.

    Args:
        volume: the medium.
        points: ``(n, 3)`` initial samples (``n >= C(degree+3, 3)``).
        probes: ``(P, 3)`` probes; probe_values: ``(P, bands**2)`` exact SH there.
        bands, degree: SH bands and global polynomial degree.
        method: one of `REFINE_METHODS`.
        max_steps: solver step limit (> 0).
        rtol, atol: solver tolerances.
        ridge: relative Tikhonov weight of the fit.
        transfer_kw: `transfer_at` keywords (``directions``, ``step``).

    Returns:
        `RefineResult`.
    """
    import lineax as lx
    import optimistix as optx

    volume = _check_volume(volume)
    if method not in REFINE_METHODS:
        raise ValueError(f"method={method!r}: expected one of {REFINE_METHODS}")
    max_steps = _check_count(max_steps, "max_steps")
    points = jnp.asarray(points)
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = points.astype(volume.density.dtype)
    dt = points.dtype
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape (n, 3); got {points.shape}")
    need = poly_basis_size(degree)
    if points.shape[0] < need:
        raise ValueError(
            f"refine_samples: {points.shape[0]} samples are fewer than the {need}"
            f" coefficients of a degree-{degree} polynomial basis"
        )
    probes = jnp.asarray(probes, dt)
    probe_values = jnp.asarray(probe_values, dt)
    if probes.ndim != 2 or probes.shape[1] != 3:
        raise ValueError(f"probes: expected shape (P, 3); got {probes.shape}")
    if probe_values.shape != (probes.shape[0], bands * bands):
        raise ValueError(f"probe_values: expected shape {(probes.shape[0], bands * bands)};"
                         f" got {probe_values.shape}")
    lo, hi = _box(volume)
    problem = _make_problem(volume, probes, probe_values, bands=bands, degree=degree,
                            ridge=ridge, transfer_kw=transfer_kw, dtype=dt)

    def err(x):
        r = np.asarray(_eval_residuals(problem, x), np.float64)
        return float(np.sqrt(np.sum(r**2)))

    e0 = err(points)
    u0 = jnp.asarray(_to_unit(points, lo, hi), dt)
    t0 = time.perf_counter()
    if method == "bfgs":
        solver = optx.BFGS(rtol=rtol, atol=atol)
        sol = optx.minimise(_HalfSquared(problem), solver, u0, max_steps=max_steps,
                            throw=False)
    else:
        solver = (optx.LevenbergMarquardt(rtol=rtol, atol=atol) if method == "lm"
                  else optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=lx.SVD()))
        sol = optx.least_squares(problem, solver, u0, max_steps=max_steps, throw=False)
    u = jax.block_until_ready(sol.value)
    wall = time.perf_counter() - t0
    x1 = problem.to_points(u)
    e1 = err(x1) if bool(jnp.all(jnp.isfinite(x1))) else float("inf")
    reverted = not (np.isfinite(e1) and e1 < e0)
    return RefineResult(
        points=points if reverted else x1,
        initial_points=points,
        error_before=e0,
        error_after=e0 if reverted else e1,
        reverted=reverted,
        method=method,
        result=_result_name(sol.result),
        num_steps=int(sol.stats["num_steps"]),
        wall_s=wall,
        solver_error=e1,
    )
