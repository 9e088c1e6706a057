"""Procedural scenes, deterministic by seed.

Every generator returns a `Scene`: a `Volume` plus what the generator knows about it
(primitive centres and radii for sphere-primitive clouds, analytic parameters for
the test scenes). World units: the longest axis of the box spans ``[-1, 1]``, the
others keep the resolution's aspect ratio (so voxels are cubes).

- `gaussian_blob`: ``rho(x) = peak * exp(-|x - c|^2 / (2 s^2))``; its optical depth
  along any ray has a closed form (`gaussian_optical_depth`).
- `homogeneous_ball`: density 1 inside radius ``R``, 0 outside (voxels cut by the
  surface get their covered volume fraction, estimated by supersampling);
  transmittance from the centre is ``exp(-sigma_scale R)`` in every direction.
- `sphere_cloud`: the paper's modelling case, a union of soft sphere primitives
  (a flat-bottomed heap, bigger spheres low and central); exposes ``centres`` and
  ``radii``.
- `cumulus`: the sphere heap again, its surface displaced by fractal noise, a denser
  core and wispy edges: the hard, realistic procedural case.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from shfit.core.volume import Volume

__all__ = [
    "Scene",
    "make_scene",
    "SCENE_KINDS",
    "gaussian_blob",
    "homogeneous_ball",
    "sphere_cloud",
    "cumulus",
    "empty_scene",
    "gaussian_optical_depth",
    "box_for_resolution",
]

PAPER_RESOLUTION = (204, 173, 321)


@dataclasses.dataclass(frozen=True)
class Scene:
    """A volume and what its generator knows about it.

    Attributes:
        name: scene kind, e.g. ``"sphere_cloud"``.
        volume: the `Volume`.
        centres: ``(n, 3)`` primitive centres (world units) or ``None``.
        radii: ``(n,)`` primitive radii or ``None``.
        params: generator parameters (for the record and for analytic checks).
    """

    name: str
    volume: Volume
    centres: np.ndarray | None = None
    radii: np.ndarray | None = None
    params: dict = dataclasses.field(default_factory=dict)


def _check_resolution(resolution) -> tuple[int, int, int]:
    if isinstance(resolution, int | np.integer):
        resolution = (int(resolution),) * 3
    res = tuple(int(r) for r in resolution)
    if len(res) != 3 or min(res) < 2 or max(res) > 1024:
        raise ValueError(
            f"resolution={resolution!r}: expected an int or three ints in 2..1024"
        )
    return res


def box_for_resolution(resolution) -> tuple[np.ndarray, np.ndarray]:
    """Box whose longest axis spans [-1, 1], with cubic voxels for ``resolution``."""
    res = np.asarray(_check_resolution(resolution), float)
    half = res / res.max()
    return -half, half


def _centres(resolution, lo, hi):
    """1-D voxel-centre coordinates per axis."""
    vs = (hi - lo) / np.asarray(resolution)
    return [lo[a] + (np.arange(resolution[a]) + 0.5) * vs[a] for a in range(3)]


def empty_scene(resolution=16, *, sigma_scale=1.0, albedo=1.0, seed=0) -> Scene:
    """All-zero density (renders exactly the background; visibility is 1)."""
    res = _check_resolution(resolution)
    lo, hi = box_for_resolution(res)
    return Scene("empty", Volume(np.zeros(res, np.float32), lo, hi, sigma_scale, albedo))


def gaussian_blob(resolution=32, *, width=0.25, peak=1.0, centre=(0.0, 0.0, 0.0),
                  sigma_scale=4.0, albedo=1.0, seed=0) -> Scene:
    """An isotropic Gaussian density ``peak * exp(-|x-c|^2 / (2 width^2))``.

    ``width`` must be small enough (``<= 0.3`` of the half-box) that the truncation
    at the box is negligible (``exp(-(1/0.3)^2/2) ~ 4e-3`` of the peak). ``seed`` is
    accepted for a uniform interface and unused.
    """
    res = _check_resolution(resolution)
    lo, hi = box_for_resolution(res)
    xs, ys, zs = _centres(res, lo, hi)
    c = np.asarray(centre, float)
    r2 = ((xs - c[0])[:, None, None] ** 2 + (ys - c[1])[None, :, None] ** 2
          + (zs - c[2])[None, None, :] ** 2)
    dens = (peak * np.exp(-r2 / (2 * width**2))).astype(np.float32)
    vol = Volume(dens, lo, hi, sigma_scale, albedo)
    return Scene("gaussian_blob", vol, centres=c[None], radii=np.array([width]),
                 params=dict(width=width, peak=peak, centre=c.tolist(),
                             sigma_scale=sigma_scale))


#: ``math.erf`` over numpy arrays, float64 (``erf(±inf) = ±1``).
_erf = np.vectorize(math.erf, otypes=[np.float64])


def gaussian_optical_depth(origins, dirs, t_max, *, width, peak, centre, sigma_scale):
    """Closed-form ``∫_0^{t_max} sigma_scale * peak * exp(-|o + t d - c|^2 / (2 w^2)) dt``.

    ``origins``, ``dirs`` ``(..., 3)`` with unit ``dirs``; ``t_max`` broadcastable
    (``np.inf`` allowed). numpy float64 (``math.erf`` elementwise: the closed form is a
    test reference, so exactness beats speed, and scipy is only a test extra).
    """
    o = np.asarray(origins, float) - np.asarray(centre, float)
    d = np.asarray(dirs, float)
    t0 = -np.sum(o * d, axis=-1)  # closest approach
    b2 = np.sum(o * o, axis=-1) - t0**2
    s = width * math.sqrt(2.0)
    a = _erf((np.asarray(t_max) - t0) / s) - _erf((0.0 - t0) / s)
    return sigma_scale * peak * np.exp(-b2 / (2 * width**2)) * width * math.sqrt(math.pi / 2) * a


def homogeneous_ball(resolution=32, *, radius=0.6, density=1.0, sigma_scale=2.0,
                     albedo=1.0, supersample=4, seed=0) -> Scene:
    """A ball of constant density; surface voxels get their covered fraction."""
    res = _check_resolution(resolution)
    lo, hi = box_for_resolution(res)
    vs = (hi - lo) / np.asarray(res)
    frac = np.zeros(res, np.float64)
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    xs, ys, zs = _centres(res, lo, hi)
    for ox in offs:
        for oy in offs:
            for oz in offs:
                r2 = ((xs + ox * vs[0])[:, None, None] ** 2
                      + (ys + oy * vs[1])[None, :, None] ** 2
                      + (zs + oz * vs[2])[None, None, :] ** 2)
                frac += r2 <= radius**2
    dens = (density * frac / supersample**3).astype(np.float32)
    vol = Volume(dens, lo, hi, sigma_scale, albedo)
    return Scene("homogeneous_ball", vol, centres=np.zeros((1, 3)), radii=np.array([radius]),
                 params=dict(radius=radius, density=density, sigma_scale=sigma_scale))


def _heap_of_spheres(rng, lo, hi, n):
    """Centres and radii of a flat-bottomed cumulus heap inside the box ``[lo, hi]``."""
    half = (hi - lo) / 2
    mid = (hi + lo) / 2
    centres, radii = [], []
    base_z = lo[2] + 0.3 * half[2]
    for i in range(n):
        # Height fraction: more spheres low down, fewer towers.
        h = rng.beta(1.3, 2.2)
        spread = 1.0 - 0.55 * h
        x = mid[0] + rng.uniform(-0.62, 0.62) * half[0] * spread
        y = mid[1] + rng.uniform(-0.62, 0.62) * half[1] * spread
        r = (0.18 + 0.22 * rng.random()) * min(half) * (1.15 - 0.6 * h)
        z = base_z + r * 0.6 + h * (hi[2] - base_z - 1.6 * r)
        if i == 0:  # one big central body so the heap is connected
            x, y, r = mid[0], mid[1], 0.42 * min(half)
            z = base_z + 0.75 * r
        centres.append((x, y, z))
        radii.append(r)
    return np.asarray(centres), np.asarray(radii)


def _accumulate_spheres(res, lo, hi, centres, radii):
    """``sum_i (1 - |x - c_i|^2 / R_i^2)_+^2`` on the voxel centres; the work for each
    sphere is limited to its own sub-box."""
    xs, ys, zs = _centres(res, lo, hi)
    acc = np.zeros(res, np.float32)
    for c, r in zip(centres, radii, strict=True):
        sl = []
        for a, ax in enumerate((xs, ys, zs)):
            i0 = int(np.searchsorted(ax, c[a] - r))
            i1 = int(np.searchsorted(ax, c[a] + r))
            sl.append(slice(i0, i1))
        if any(s.stop <= s.start for s in sl):
            continue
        gx, gy, gz = xs[sl[0]], ys[sl[1]], zs[sl[2]]
        q = ((gx - c[0])[:, None, None] ** 2 + (gy - c[1])[None, :, None] ** 2
             + (gz - c[2])[None, None, :] ** 2) / r**2
        acc[sl[0], sl[1], sl[2]] += np.clip(1 - q, 0, None).astype(np.float32) ** 2
    return acc


def _flat_base(res, lo, hi, bottom_z):
    """A soft floor: 0 below ``bottom_z``, ramping to 1 over three voxels, ``(nz,)``."""
    zs = _centres(res, lo, hi)[2]
    vs = zs[1] - zs[0]
    return np.clip((zs - bottom_z) / (3 * vs), 0, 1).astype(np.float32)


def sphere_cloud(resolution=64, *, n_spheres=40, sigma_scale=12.0, albedo=0.9,
                 seed=0) -> Scene:
    """The paper's modelling case: a heap of soft sphere primitives filling a grid.

    Density ``clip(2.5 * sum_i (1 - |x - c_i|^2 / R_i^2)_+^2, 0, 1)`` with a flat base.
    ``centres``/``radii`` are exposed so sampling can place SH samples at the primitive
    centres, as the paper suggests.
    """
    res = _check_resolution(resolution)
    if n_spheres < 1:
        raise ValueError(f"sphere_cloud(n_spheres={n_spheres}): expected >= 1")
    lo, hi = box_for_resolution(res)
    rng = np.random.default_rng(seed)
    centres, radii = _heap_of_spheres(rng, lo, hi, n_spheres)
    base = lo[2] + 0.3 * (hi[2] - lo[2]) / 2
    acc = _accumulate_spheres(res, lo, hi, centres, radii)
    dens = np.clip(2.5 * acc, 0, 1) * _flat_base(res, lo, hi, base)[None, None, :]
    vol = Volume(dens, lo, hi, sigma_scale, albedo)
    return Scene("sphere_cloud", vol, centres=centres, radii=radii,
                 params=dict(n_spheres=n_spheres, sigma_scale=sigma_scale, seed=seed))


def _fractal_noise(rng, res, octaves=4, base_cells=4):
    """Band-limited value noise in [-1, 1]: random lattices upsampled with a cubic
    kernel (``jax.image.resize``, separable), summed over octaves."""
    out = np.zeros(res, np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = tuple(max(2, int(round(base_cells * 2**o * r / max(res)))) for r in res)
        lattice = rng.uniform(-1, 1, size=cells).astype(np.float32)
        out += amp * np.asarray(jax.image.resize(jnp.asarray(lattice), res, "cubic"))
        total += amp
        amp *= 0.5
    return out / total


def cumulus(resolution=64, *, n_spheres=24, sigma_scale=12.0, albedo=0.9,
            displacement=0.5, seed=0) -> Scene:
    """A noise-displaced cumulus: the sphere heap's density field pushed in and out by
    fractal noise (``displacement`` in units of the density ramp), with a dense core
    and wispy, low-density edges."""
    res = _check_resolution(resolution)
    lo, hi = box_for_resolution(res)
    rng = np.random.default_rng(seed)
    centres, radii = _heap_of_spheres(rng, lo, hi, n_spheres)
    base = lo[2] + 0.3 * (hi[2] - lo[2]) / 2
    acc = _accumulate_spheres(res, lo, hi, centres, radii)
    noise = _fractal_noise(rng, res)
    field = 2.5 * acc - 0.35 + displacement * noise
    dens = np.clip(field, 0, 1) ** 1.5 * _flat_base(res, lo, hi, base)[None, None, :]
    vol = Volume(dens.astype(np.float32), lo, hi, sigma_scale, albedo)
    return Scene("cumulus", vol, centres=centres, radii=radii,
                 params=dict(n_spheres=n_spheres, sigma_scale=sigma_scale,
                             displacement=displacement, seed=seed))


SCENE_KINDS = {
    "gaussian_blob": gaussian_blob,
    "homogeneous_ball": homogeneous_ball,
    "sphere_cloud": sphere_cloud,
    "cumulus": cumulus,
    "empty": empty_scene,
}


def make_scene(kind: str, resolution=64, **kw) -> Scene:
    """Build a procedural scene by name (one of `SCENE_KINDS`)."""
    if kind not in SCENE_KINDS:
        raise ValueError(f"scene kind {kind!r} is not one of {sorted(SCENE_KINDS)}")
    return SCENE_KINDS[kind](resolution, **kw)
