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
- `noise_cloud`: the sphere heap displaced by fractal value noise defined in world
  units, with octaves down to `NOISE_FINEST_VOXELS` voxels at every resolution: the same
  cloud at every resolution (the coarse octaves do not change), its detail growing with
  the resolution (the number of octaves grows with log2 of it). Built slab by slab in
  float32 (a 512^3 cloud takes its own 512 MB plus slabs).
- `upsample_detail`: a volume upsampled by an integer factor (trilinear) with value-noise
  detail at the new voxels' scale, rescaled per original voxel so that its box
  downsample by the factor is the original (for the Disney cloud at x2, x4).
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
    "noise_cloud",
    "noise_octaves",
    "upsample_detail",
    "block_mean",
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
    return _spheres_on(*_centres(res, lo, hi), centres, radii)


def _spheres_on(xs, ys, zs, centres, radii):
    """`_accumulate_spheres` on the grid of the 1-D coordinates ``xs``, ``ys``, ``zs``
    (ascending; their dtype is the arithmetic's: float32 axes keep every temporary
    float32)."""
    acc = np.zeros((len(xs), len(ys), len(zs)), np.float32)
    for c, r in zip(centres, radii, strict=True):
        sl = []
        for a, ax in enumerate((xs, ys, zs)):
            i0 = int(np.searchsorted(ax, c[a] - r))
            i1 = int(np.searchsorted(ax, c[a] + r))
            sl.append(slice(i0, i1))
        if any(s.stop <= s.start for s in sl):
            continue
        gx, gy, gz = xs[sl[0]], ys[sl[1]], zs[sl[2]]
        c = np.asarray(c, gx.dtype)
        q = ((gx - c[0])[:, None, None] ** 2 + (gy - c[1])[None, :, None] ** 2
             + (gz - c[2])[None, None, :] ** 2) / gx.dtype.type(r**2)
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


# --------------------------------------------------------------------------------------
# Detail that grows with the resolution: value noise in world units, built slab by slab

#: Finest noise octave of `noise_cloud` and `upsample_detail`: its lattice spacing in
#: voxels (2: the finest a voxel grid resolves, its Nyquist wavelength being 2 voxels).
NOISE_FINEST_VOXELS = 2
#: Voxels along x built at once (a slab): every temporary of the builds is a slab's.
SLAB_VOXELS = 16


def _fade(t):
    """Perlin's quintic fade ``6t^5 - 15t^4 + 10t^3`` (C2 value noise)."""
    return t * t * t * (t * (t * 6 - 15) + 10)


def _lattice_weights(coord, lo, spacing, n_lattice):
    """Value-noise interpolation along one axis: for world coordinates ``coord`` the
    lower lattice index and the fade weight of the upper one (float32)."""
    u = ((np.asarray(coord, np.float32) - np.float32(lo)) / np.float32(spacing))
    i0 = np.clip(np.floor(u).astype(np.int64), 0, n_lattice - 2)
    return i0, _fade(np.clip(u - i0, 0, 1)).astype(np.float32)


def _lerp_axis(a, axis, i0, w):
    """``a`` interpolated along ``axis`` at lattice indices ``i0`` with weights ``w``."""
    shape = [1] * a.ndim
    shape[axis] = len(w)
    w = w.reshape(shape)
    return (np.take(a, i0, axis=axis) * (1 - w) + np.take(a, i0 + 1, axis=axis) * w)


class _Octave:
    """One octave of value noise over the box ``[lo, hi]``: a lattice of uniform values in
    [-1, 1] of spacing ``spacing`` (world units), drawn from ``(seed, tag, index)`` alone,
    so that the same octave is the same function at every resolution."""

    def __init__(self, lo, hi, spacing, seed, tag, index):
        self.lo, self.spacing = np.asarray(lo, float), float(spacing)
        n = tuple(int(math.ceil((h - low) / spacing - 1e-9)) + 2 for low, h in zip(lo, hi,
                                                                                 strict=True))
        rng = np.random.default_rng([int(seed), int(tag), int(index)])
        self.lattice = rng.uniform(-1, 1, size=n).astype(np.float32)

    def on(self, xs, ys, zs):
        """The octave on the grid of 1-D coordinates ``xs``, ``ys``, ``zs`` (float32)."""
        out = self.lattice
        for axis, coord in enumerate((xs, ys, zs)):
            i0, w = _lattice_weights(coord, self.lo[axis], self.spacing,
                                     self.lattice.shape[axis])
            out = _lerp_axis(out, axis, i0, w)
        return out


def noise_octaves(resolution, base_cells: int = 4) -> int:
    """`noise_cloud`'s octave count at ``resolution``: octave ``o`` has ``base_cells * 2^o``
    lattice cells along the box's longest axis, and the finest kept has a spacing of at
    least `NOISE_FINEST_VOXELS` voxels (``1 + floor(log2(n / (2 base_cells)))``, at least
    one)."""
    n = max(_check_resolution(resolution))
    return max(1, 1 + int(math.floor(math.log2(n / (NOISE_FINEST_VOXELS * base_cells))
                                     + 1e-9)))


#: `noise_cloud`'s amplitude ratio between successive octaves: ``2^(-1/3)``, Kolmogorov's
#: law for turbulent clouds (density fluctuations of scale ``l`` grow as ``l^(1/3)``), so
#: that the fine octaves carry real detail (at 512^3 the finest has a quarter of the
#: coarsest's amplitude).
NOISE_GAIN = 2.0 ** (-1.0 / 3.0)


def noise_cloud(resolution=64, *, n_spheres=40, sigma_scale=12.0, albedo=0.9,
                displacement=0.6, texture=0.6, gain=NOISE_GAIN, base_cells=4,
                octaves=None, seed=0) -> Scene:
    """A cloud whose detail grows with its resolution (the scale series' cloud).

    The sphere heap of `sphere_cloud` (``n_spheres`` primitives), its surface displaced
    and its inside textured by fractal value noise: ``clip(2.5 acc - 0.35 + displacement
    * noise, 0, 1)^1.5 * max(1 + texture * noise, 0)`` with a flat base (the surface term
    is `cumulus`'s; the texture reaches the saturated core, where a displacement alone is
    clipped away). The noise is a function of world position alone (each octave's
    lattice drawn from ``seed`` and its index), octave ``o`` of ``base_cells * 2^o``
    cells on the long axis and amplitude ``gain^o sqrt(1 - gain^2)`` (the infinite sum's
    variance is one octave's), so the coarse octaves weigh the same at every resolution;
    ``octaves`` (default `noise_octaves`: down to `NOISE_FINEST_VOXELS` voxels) sets how
    many are summed. Two resolutions of one seed are thus the same cloud, the finer with
    more octaves of detail.

    Built in slabs of `SLAB_VOXELS` along x, float32 throughout: the peak is the density
    plus one slab's temporaries and the lattices (the finest, at 512^3, 131^3 floats).
    """
    res = _check_resolution(resolution)
    if not 0 < gain < 1:
        raise ValueError(f"noise_cloud(gain={gain}): expected 0 < gain < 1")
    if base_cells < 1:
        raise ValueError(f"noise_cloud(base_cells={base_cells}): expected >= 1")
    n_oct = noise_octaves(res, base_cells) if octaves is None else int(octaves)
    if n_oct < 0:
        raise ValueError(f"noise_cloud(octaves={octaves}): expected >= 0 or None")
    lo, hi = box_for_resolution(res)
    centres, radii = _heap_of_spheres(np.random.default_rng(seed), lo, hi, n_spheres)
    span = float(np.max(hi - lo))
    octs = [_Octave(lo, hi, span / (base_cells * 2**o), seed, 1, o) for o in range(n_oct)]
    amps = [np.float32(gain**o * math.sqrt(1 - gain**2)) for o in range(n_oct)]
    xs, ys, zs = (a.astype(np.float32) for a in _centres(res, lo, hi))
    floor = _flat_base(res, lo, hi, lo[2] + 0.3 * (hi[2] - lo[2]) / 2)[None, None, :]
    dens = np.empty(res, np.float32)
    for i in range(0, res[0], SLAB_VOXELS):
        sx = xs[i:i + SLAB_VOXELS]
        noise = np.zeros((len(sx), len(ys), len(zs)), np.float32)
        for amp, o in zip(amps, octs, strict=True):
            noise += amp * o.on(sx, ys, zs)
        field = (np.float32(2.5) * _spheres_on(sx, ys, zs, centres, radii)
                 - np.float32(0.35) + np.float32(displacement) * noise)
        dens[i:i + SLAB_VOXELS] = (np.clip(field, 0, 1) ** 1.5 * floor
                                   * np.maximum(1 + np.float32(texture) * noise, 0))
    vol = Volume(dens, lo, hi, sigma_scale, albedo)
    return Scene("noise_cloud", vol, centres=centres, radii=radii,
                 params=dict(n_spheres=n_spheres, sigma_scale=sigma_scale,
                             displacement=displacement, texture=texture, gain=gain,
                             base_cells=base_cells,
                             octaves=n_oct, seed=seed))


def block_mean(density, factor: int) -> np.ndarray:
    """The mean of each ``factor^3`` block of ``density`` (shape divisible by ``factor``),
    float32: the box downsample that `upsample_detail` preserves."""
    d = np.asarray(density)
    f = int(factor)
    if f < 1 or any(n % f for n in d.shape):
        raise ValueError(f"block_mean(factor={factor}): expected a positive factor that"
                         f" divides the shape {d.shape}")
    nx, ny, nz = (n // f for n in d.shape)
    return d.reshape(nx, f, ny, f, nz, f).mean(axis=(1, 3, 5), dtype=np.float32)


def _upsample_matrix(n: int, factor: int) -> np.ndarray:
    """``(n factor, n)`` linear interpolation at the fine voxel centres of one axis
    (voxel-centre aligned, edges clamped), float32."""
    u = (np.arange(n * factor) + 0.5) / factor - 0.5
    i0 = np.clip(np.floor(u).astype(np.int64), 0, max(n - 2, 0))
    t = np.clip(u - i0, 0, 1) if n > 1 else np.zeros_like(u)
    m = np.zeros((n * factor, n), np.float32)
    rows = np.arange(n * factor)
    m[rows, i0] += (1 - t).astype(np.float32)
    m[rows, np.minimum(i0 + 1, n - 1)] += t.astype(np.float32)
    return m


def upsample_detail(volume: Volume, factor: int, *, amplitude: float = 0.5,
                    gain: float = 0.6, seed: int = 0) -> Volume:
    """``volume`` upsampled by the integer ``factor`` (2, 4, ...) with procedural detail
    at the new voxels' scale, whose box downsample by ``factor`` (`block_mean`) is the
    original density (to float32 round-off).

    The density is interpolated trilinearly at the fine voxel centres, multiplied by
    ``1 + amplitude * noise`` (value noise of `noise_cloud`'s kind in world units, octaves
    of spacing ``factor / 2, factor / 4, ...`` original voxels down to
    `NOISE_FINEST_VOXELS` fine voxels, amplitudes ``gain^o`` summing to one; ``amplitude``
    in [0, 1) keeps it positive), then every ``factor^3`` block is rescaled so its mean
    is the original voxel's (zero stays zero). Built in slabs of original voxels along x,
    float32: the peak is the output plus one slab's temporaries. The box,
    ``sigma_scale`` and ``albedo`` are kept."""
    f = int(factor)
    if f != factor or f < 1:
        raise ValueError(f"upsample_detail(factor={factor!r}): expected an integer >= 1")
    if not 0 <= amplitude < 1:
        raise ValueError(f"upsample_detail(amplitude={amplitude}): expected 0 <= amplitude"
                         " < 1 (the detail multiplies the density by 1 + amplitude * noise)")
    if not 0 < gain < 1:
        raise ValueError(f"upsample_detail(gain={gain}): expected 0 < gain < 1")
    d = np.asarray(volume.density, np.float32)
    shape = d.shape
    fine = tuple(n * f for n in shape)
    lo, hi = np.asarray(volume.bbox_min, float), np.asarray(volume.bbox_max, float)
    voxel = (hi - lo) / np.asarray(fine)  # the fine voxel (world units)
    n_oct = (int(math.floor(math.log2(f / NOISE_FINEST_VOXELS) + 1e-9)) + 1
             if f >= NOISE_FINEST_VOXELS else 0)
    # octave o: spacing f / 2^o fine voxels (wavelengths below the original grid's
    # Nyquist, 2 original voxels), down to NOISE_FINEST_VOXELS fine voxels
    octs = [_Octave(lo, hi, float(voxel.max()) * f / 2**o, seed, 2, o)
            for o in range(n_oct)]
    amps = np.asarray([gain**o for o in range(n_oct)], np.float32)
    amps = amps / amps.sum() if n_oct else amps
    my, mz = _upsample_matrix(shape[1], f), _upsample_matrix(shape[2], f)
    mx = _upsample_matrix(shape[0], f)
    ys, zs = (lo[a] + (np.arange(fine[a]) + 0.5) * voxel[a] for a in (1, 2))
    ys, zs = ys.astype(np.float32), zs.astype(np.float32)
    out = np.empty(fine, np.float32)
    step = max(1, SLAB_VOXELS // f)  # original voxels per slab
    for i in range(0, shape[0], step):
        rows = slice(i * f, min(shape[0], i + step) * f)
        slab = np.tensordot(mx[rows], d, axes=(1, 0))
        slab = np.tensordot(slab, my, axes=(1, 1)).transpose(0, 2, 1)
        slab = np.tensordot(slab, mz, axes=(2, 1))
        xs = (lo[0] + (np.arange(rows.start, rows.stop) + 0.5) * voxel[0]).astype(np.float32)
        noise = np.zeros(slab.shape, np.float32)
        for a, o in zip(amps, octs, strict=True):
            noise += a * o.on(xs, ys, zs)
        slab = np.maximum(slab, 0) * (1 + np.float32(amplitude) * noise)
        coarse = d[i:i + step]
        mean = block_mean(slab, f)
        scale = np.where(mean > 0, coarse / np.where(mean > 0, mean, 1), 0).astype(np.float32)
        out[rows] = slab * np.repeat(np.repeat(np.repeat(scale, f, 0), f, 1), f, 2)
    return volume.replace(density=jnp.asarray(out))


SCENE_KINDS = {
    "gaussian_blob": gaussian_blob,
    "homogeneous_ball": homogeneous_ball,
    "sphere_cloud": sphere_cloud,
    "cumulus": cumulus,
    "noise_cloud": noise_cloud,
    "empty": empty_scene,
}


def make_scene(kind: str, resolution=64, **kw) -> Scene:
    """Build a procedural scene by name (one of `SCENE_KINDS`)."""
    if kind not in SCENE_KINDS:
        raise ValueError(f"scene kind {kind!r} is not one of {sorted(SCENE_KINDS)}")
    return SCENE_KINDS[kind](resolution, **kw)
