"""Export shfit scenes to Mitsuba 3 and compare our reference renderer with it.

`to_mitsuba_dict` turns a `Volume`, an `Environment` and a `Camera` into a Mitsuba 3
scene dictionary that renders the same image as `shfit.render.image.render_reference`
(single scattering, isotropic phase, environment light), and `render_mitsuba` renders
it. Mitsuba 3 is an optional extra (``pip install -e '.[mitsuba]'``); this module
imports it lazily, so ``import shfit.interop.mitsuba`` works without it.

Conventions (each pinned by a test in tests/interop/test_mitsuba.py):

- **Integrator.** ``volpath`` with ``max_depth=2``: depth 1 is the emitter seen
  directly (through the medium, attenuated), depth 2 one scattering event lit by the
  emitter (next-event estimation plus phase sampling, MIS-weighted), so ``max_depth=2``
  is exactly single scattering; ``max_depth=1`` is ``T_far L_env(d)`` alone. The null
  boundary does not count as a bounce (`test_max_depth_semantics`).
- **Medium.** ``heterogeneous`` inside a ``cube`` with a ``null`` BSDF whose
  ``to_world`` maps ``[-1, 1]^3`` onto the volume's box; ``sigma_t`` a ``gridvolume``
  (trilinear, ``wrap_mode="clamp"``) whose ``to_world`` maps the unit cube onto the box,
  the medium's ``scale`` is ``sigma_scale``; ``albedo`` a constant (RGB) volume;
  ``isotropic`` phase, or ``hg`` with ``g = phase_g`` (the same sign: ``g > 0``
  forward, `test_hg_agreement`). Mitsuba reads a numpy grid as ``(z, y, x, channels)`` (ours is
  ``(x, y, z)``), ignores a ``.vol`` file's own bbox (only ``to_world`` places the
  grid), and puts voxel centres at ``(index + 0.5) / n`` of the unit cube, like ours
  (`test_grid_convention`).
- **Environment.** Mitsuba's ``envmap`` looks up local direction ``v`` at
  ``u = atan2(v_x, -v_z) / 2π``, ``v = acos(v_y) / π`` (``+y`` up, ``u = 0`` towards
  ``-z``), bilinearly between texels whose *columns* are centred at ``(c + 0.5) / W``
  (3.6 and later; earlier versions at ``c / W``, detected at run time) and whose *rows*
  sit on ``θ = π r / (H - 1)`` (row 0 at the pole, not at a pixel centre). shfit's map
  has ``+z`` up, ``φ`` from ``+x`` towards ``+y`` (the opposite handedness) and rows at
  pixel centres ``θ = π (r + 0.5) / H``. We give the emitter the proper rotation
  `ENV_TO_WORLD` (``world = (-v_z, -v_x, v_y)``, so world ``φ = -u 2π``) and a bitmap
  with our columns reversed and ``2H + 1`` rows at ``θ = π r / (2H)`` (our row centres
  and the edges between them), filled with `shfit.scene.lighting.Environment.radiance`: since
  our lookup is linear in ``θ`` and ``φ`` between pixel centres (and constant from the
  first/last row to the poles), Mitsuba's bilinear lookup then reproduces ours exactly
  (to float32 round-off), in every direction (`test_background_matches_radiance`).
- **Direct sun.** A `shfit.transport.sun.Sun` becomes a ``directional`` emitter with
  ``direction = -sun_dir`` (Mitsuba's is the direction the light travels) and
  ``irradiance`` its RGB irradiance (`test_sun_agreement`).
- **Camera.** ``perspective`` with ``fov_axis="x"``, ``to_world = look_at(origin,
  target, up=+z)``: the same pinhole, image row 0 at the top, column 0 at the left
  (`test_background_matches_radiance`). The film is an ``hdrfilm`` with a ``box``
  reconstruction filter, so a pixel is the *average over its footprint*; our reference
  shoots one ray through the pixel centre. `pixel_average_reference` renders our
  reference on an ``s x s`` sub-pixel grid and box-filters it, which matches Mitsuba's
  pixel integral up to ``O(h^2 / (24 s^2)) ∇²I``.

Comparison (`agreement`): Mitsuba's per-pixel mean and standard error over independent
seeds against our image, with an explicit bias budget for our own quadrature; see
tests/interop/test_mitsuba.py's docstring for the invariant and its thresholds.
"""

from __future__ import annotations

import functools
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from shfit.core.camera import Camera
from shfit.core.metrics import flip, rel_mse
from shfit.core.volume import Volume
from shfit.io.images import write_exr
from shfit.io.vol import write_vol
from shfit.render.reference import render_reference
from shfit.scene.lighting import Environment
from shfit.scene.phase import check_g
from shfit.transport.sun import Sun

__all__ = [
    "ENV_TO_WORLD",
    "DEFAULT_VARIANT",
    "have_mitsuba",
    "have_variant",
    "set_variant",
    "to_mitsuba_dict",
    "load_scene",
    "render_mitsuba",
    "render_mitsuba_seeds",
    "envmap_bitmap",
    "envmap_texel_directions",
    "pixel_average_reference",
    "agreement",
]

#: The variant used unless told otherwise: works without LLVM.
DEFAULT_VARIANT = "scalar_rgb"

#: Rotation taking Mitsuba's envmap frame (``+y`` up, ``u = 0`` at ``-z``) to shfit's
#: world: ``world = (-v_z, -v_x, v_y)`` (determinant +1). With the bitmap's columns
#: reversed (see `envmap_bitmap`) world ``φ`` runs from ``+x`` towards ``+y``.
ENV_TO_WORLD = np.array([[0.0, 0.0, -1.0, 0.0],
                         [-1.0, 0.0, 0.0, 0.0],
                         [0.0, 1.0, 0.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0]])

#: Polar angle (radians) of the pole rows' texel directions (see
#: `envmap_texel_directions`); far inside any map's first row (``π / 2H``).
POLE_EPS = 1e-3


# --------------------------------------------------------------------------------------
# Mitsuba import and variants


def have_mitsuba() -> bool:
    """True when the ``mitsuba`` package imports."""
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        return False
    return True


def _mi():
    try:
        import mitsuba as mi
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("shfit.interop.mitsuba needs Mitsuba 3: pip install -e '.[mitsuba]'"
                          f" ({e})") from e
    return mi


def have_variant(variant: str) -> bool:
    """True when Mitsuba can switch to ``variant`` and render with it (``llvm_*``
    variants need a working LLVM, e.g. ``libllvm19``; this probes it in a subprocess
    so that a crashing LLVM cannot take this process down)."""
    if not have_mitsuba():
        return False
    return _probe_variant(variant)


@functools.cache
def _probe_variant(variant: str) -> bool:

    code = ("import mitsuba as mi, drjit as dr; mi.set_variant(" + repr(variant) + ");"
            "s = mi.load_dict({'type': 'scene', 'integrator': {'type': 'path'},"
            " 'sensor': {'type': 'perspective',"
            " 'film': {'type': 'hdrfilm', 'width': 4, 'height': 4}}});"
            "dr.eval(mi.render(s, spp=1))")
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def set_variant(variant: str | None = None):
    """Switch Mitsuba to ``variant`` (default: keep the current one, or
    `DEFAULT_VARIANT` when none is set) and return the ``mitsuba`` module."""
    mi = _mi()
    if variant is not None:
        if variant not in mi.variants():
            raise ValueError(f"variant={variant!r}: not one of Mitsuba's variants"
                             f" {mi.variants()}")
        if mi.variant() != variant:
            mi.set_variant(variant)
    elif mi.variant() is None:
        mi.set_variant(DEFAULT_VARIANT)
    return mi


# --------------------------------------------------------------------------------------
# Environment map


@functools.cache
def _half_texel_columns(variant: str) -> bool:
    """Whether this Mitsuba centres envmap columns at ``(c + 0.5) / W`` (3.6+) rather
    than at ``c / W``: probed on a 2-column map."""
    mi = set_variant(variant)
    a = np.zeros((3, 4, 3), np.float32)
    a[:, 1, :] = 1.0  # column 1 lit
    e = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(a)})
    si = mi.SurfaceInteraction3f()
    u = 1.5 / 4  # column 1's centre with the half-texel convention
    phi = 2 * math.pi * u
    d = mi.Vector3f(math.sin(phi), 0.0, -math.cos(phi))
    si.wi = -d
    val = float(np.asarray(e.eval(si)).reshape(-1)[0])
    return abs(val - 1.0) < 1e-3


def envmap_texel_directions(height: int, width: int, *, half_texel: bool = True
                            ) -> np.ndarray:
    """World directions (shfit's frame, via `ENV_TO_WORLD`) of the texels of a Mitsuba
    envmap bitmap of ``height x width``: ``(height, width, 3)`` float64.

    Row ``r`` sits at ``θ = π r / (height - 1)`` (the first and last `POLE_EPS` off the
    poles); column ``c`` at
    ``u = (c + 0.5) / width`` (``half_texel``) or ``c / width``.
    """
    theta = math.pi * np.arange(height) / (height - 1)
    # The pole rows: a hair off the pole, so that each texel keeps its azimuth (our
    # lookup is constant in θ between the pole and the first row's centre, but still
    # varies with φ there).
    theta[0], theta[-1] = POLE_EPS, math.pi - POLE_EPS
    u = (np.arange(width) + (0.5 if half_texel else 0.0)) / width
    phi = 2 * math.pi * u
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    v = np.stack([st * np.sin(phi)[None], np.broadcast_to(ct, (height, width)),
                  -st * np.cos(phi)[None]], -1)  # Mitsuba's local frame
    return v @ ENV_TO_WORLD[:3, :3].T


def envmap_bitmap(env: Environment, *, half_texel: bool = True) -> np.ndarray:
    """The ``(2H + 1, W', 3)`` float32 bitmap for Mitsuba's ``envmap`` (with
    ``to_world = ENV_TO_WORLD``) whose bilinear lookup equals ``env.radiance``.

    ``W' = W`` with Mitsuba's half-texel column convention, else ``2W`` (then the
    texels fall on our pixel centres and the midpoints between them, which linear
    interpolation reproduces exactly too).
    """
    if not isinstance(env, Environment):
        raise ValueError(f"env: expected a shfit.scene.lighting.Environment; got {type(env)}")
    H, W = env.height, env.width
    Wm = W if half_texel else 2 * W
    dirs = envmap_texel_directions(2 * H + 1, Wm, half_texel=half_texel)
    # A fresh, writable array: nanobind refuses read-only buffers (np.asarray of a jax
    # array is read-only).
    return np.array(env.radiance(np.asarray(dirs, np.float32)), np.float32, order="C")


# --------------------------------------------------------------------------------------
# Scene dictionary


def _transform(mi, matrix):
    return mi.ScalarTransform4f(np.asarray(matrix, np.float64).tolist())


def _box_matrix(lo, hi, unit_lo):
    """Affine 4x4 mapping the cube ``[unit_lo, 1]^3`` onto ``[lo, hi]``."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    scale = (hi - lo) / (1.0 - unit_lo)
    m = np.eye(4)
    m[:3, :3] = np.diag(scale)
    m[:3, 3] = lo - unit_lo * scale
    return m


def _look_at_matrix(camera: Camera) -> np.ndarray:
    """Mitsuba's ``look_at(origin, target, up=+z)`` as a 4x4 (camera ``+x`` is left,
    ``+y`` up, ``+z`` forward)."""
    f, r, u = camera.basis()
    m = np.eye(4)
    m[:3, 0] = -r  # Mitsuba's camera x points left
    m[:3, 1] = u
    m[:3, 2] = f
    m[:3, 3] = np.asarray(camera.origin, np.float64)
    return m


def _check_scene(volume, env, camera):
    if not isinstance(volume, Volume):
        raise ValueError(f"volume: expected a shfit.Volume; got {type(volume)}")
    if not isinstance(env, Environment):
        raise ValueError(f"env: expected a shfit.scene.lighting.Environment; got {type(env)}")
    if not isinstance(camera, Camera):
        raise ValueError(f"camera: expected a shfit.render.image.Camera; got {type(camera)}")
    lo, hi = np.asarray(volume.bbox_min, float), np.asarray(volume.bbox_max, float)
    o = np.asarray(camera.origin, float)
    if np.all(o >= lo) and np.all(o <= hi):
        raise ValueError(f"camera.origin={o.tolist()} lies inside the volume's box"
                         f" {lo.tolist()}..{hi.tolist()}; the exported scene needs the"
                         " camera outside the medium")


def to_mitsuba_dict(volume: Volume, env: Environment, camera: Camera, *, spp: int = 64,
                    max_depth: int = 2, variant_hint: str | None = None,
                    tmpdir: str | os.PathLike | None = None,
                    sampler: str = "independent", phase_g: float = 0.0,
                    sun: Sun | None = None) -> dict:
    """A Mitsuba 3 scene dictionary (for ``mi.load_dict``) of an shfit scene.

    Args:
        volume: the medium: ``density (nx, ny, nz)`` over ``[bbox_min, bbox_max]``,
            ``sigma_scale``, scalar or RGB ``albedo``.
        env: the environment light (and background).
        camera: the view (``height x width`` pixels; must sit outside the box).
        spp: samples per pixel of the sampler (``mi.render(spp=...)`` overrides it).
        max_depth: ``volpath``'s path depth; 2 is single scattering (module docstring),
            -1 unbounded (every bounce; ``volpath``'s Russian roulette from depth 5).
        variant_hint: the Mitsuba variant to build for (switched to here; default: the
            current one, or `DEFAULT_VARIANT` when none is set). Mitsuba objects in the
            dictionary belong to that variant.
        tmpdir: when given, the grid is written there as ``volume.vol``
            (`shfit.io.volumes.write_vol`) and the environment as ``envmap.exr``, and the
            dictionary refers to them by file name (a self-contained scene a person can
            load again); by default both are passed in memory.
        sampler: Mitsuba sampler plugin (``"independent"``, ``"stratified"``, ...).
        phase_g: Henyey-Greenstein asymmetry in ``(-1, 1)`` (``hg``; 0: ``isotropic``).
        sun: a direct `shfit.transport.sun.Sun` (a ``directional`` emitter, key ``sun``), or None.

    Returns:
        A ``dict`` with ``integrator``, ``sensor``, ``emitter`` and ``medium_box`` (and
        ``sun`` with a sun).
    """
    _check_scene(volume, env, camera)
    g = check_g(phase_g)
    if sun is not None and not isinstance(sun, Sun):
        raise ValueError(f"sun={type(sun).__name__}: expected a shfit.transport.sun.Sun or None")
    if not (isinstance(spp, int | np.integer) and spp >= 1):
        raise ValueError(f"spp={spp!r}: expected an integer >= 1")
    if not (isinstance(max_depth, int | np.integer) and (max_depth >= 1 or max_depth == -1)):
        raise ValueError(f"max_depth={max_depth!r}: expected an integer >= 1, or -1"
                         " (unbounded: every bounce, Russian roulette)")
    mi = set_variant(variant_hint)
    half = _half_texel_columns(mi.variant())
    bitmap = envmap_bitmap(env, half_texel=half)
    density = np.array(volume.density, np.float32)
    lo, hi = np.asarray(volume.bbox_min, np.float64), np.asarray(volume.bbox_max, np.float64)

    if tmpdir is not None:

        tmpdir = Path(tmpdir)
        tmpdir.mkdir(parents=True, exist_ok=True)
        vol_path, env_path = tmpdir / "volume.vol", tmpdir / "envmap.exr"
        write_vol(vol_path, density, lo, hi)
        write_exr(env_path, bitmap)
        grid = {"type": "gridvolume", "filename": str(vol_path)}
        emitter = {"type": "envmap", "filename": str(env_path)}
    else:
        zyx = np.ascontiguousarray(density.transpose(2, 1, 0)[..., None])
        grid = {"type": "gridvolume", "grid": mi.VolumeGrid(zyx)}
        emitter = {"type": "envmap", "bitmap": mi.Bitmap(bitmap)}
    grid.update(filter_type="trilinear", wrap_mode="clamp",
                to_world=_transform(mi, _box_matrix(lo, hi, 0.0)))
    emitter["to_world"] = _transform(mi, ENV_TO_WORLD)

    albedo = np.broadcast_to(np.asarray(volume.albedo, np.float64), (3,))
    medium = {
        "type": "heterogeneous",
        "sigma_t": grid,
        "albedo": {"type": "constvolume",
                   "value": {"type": "rgb", "value": albedo.tolist()}},
        "scale": float(volume.sigma_scale),
        "phase": {"type": "hg", "g": g} if g != 0.0 else {"type": "isotropic"},
    }
    scene = {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": int(max_depth)},
        "sensor": {
            "type": "perspective",
            "fov_axis": "x",
            "fov": float(camera.fov),
            "to_world": _transform(mi, _look_at_matrix(camera)),
            "film": {"type": "hdrfilm", "width": int(camera.width),
                     "height": int(camera.height), "pixel_format": "rgb",
                     "component_format": "float32", "rfilter": {"type": "box"}},
            "sampler": {"type": sampler, "sample_count": int(spp)},
        },
        "emitter": emitter,
        "medium_box": {
            "type": "cube",
            "to_world": _transform(mi, _box_matrix(lo, hi, -1.0)),
            "bsdf": {"type": "null"},
            "interior": medium,
        },
    }
    if sun is not None:
        scene["sun"] = {"type": "directional",
                        "direction": (-np.asarray(sun.direction, np.float64)).tolist(),
                        "irradiance": {"type": "rgb",
                                       "value": np.asarray(sun.irradiance, float).tolist()}}
    return scene


def load_scene(volume: Volume, env: Environment, camera: Camera, *, spp: int = 64,
               max_depth: int = 2, variant: str = DEFAULT_VARIANT, **kw):
    """``mi.load_dict(to_mitsuba_dict(...))`` in ``variant`` (switched to here)."""
    mi = set_variant(variant)
    return mi.load_dict(to_mitsuba_dict(volume, env, camera, spp=spp, max_depth=max_depth,
                                        variant_hint=variant, **kw))


def _render(mi, scene, spp, seed):
    img = mi.render(scene, spp=int(spp), seed=int(seed))
    return np.array(img, dtype=np.float32)[..., :3]


def render_mitsuba(volume: Volume, env: Environment, camera: Camera, *, spp: int,
                   seed: int = 0, variant: str = DEFAULT_VARIANT, max_depth: int = 2,
                   scene=None, **kw) -> np.ndarray:
    """Render the exported scene with Mitsuba: ``(H, W, 3)`` float32 linear radiance.

    ``scene`` (from `load_scene`, same variant) skips rebuilding it; ``kw`` go to
    `to_mitsuba_dict`. Switches Mitsuba to ``variant``.
    """
    mi = set_variant(variant)
    if scene is None:
        scene = load_scene(volume, env, camera, spp=spp, max_depth=max_depth,
                           variant=variant, **kw)
    return _render(mi, scene, spp, seed)


def render_mitsuba_seeds(volume: Volume, env: Environment, camera: Camera, *, spp: int,
                         seeds, variant: str = DEFAULT_VARIANT, max_depth: int = 2,
                         **kw) -> np.ndarray:
    """Independent Mitsuba renders, one per seed: ``(S, H, W, 3)`` float32."""
    seeds = [int(s) for s in seeds]
    if len(seeds) < 1 or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds={seeds}: expected distinct integers")
    mi = set_variant(variant)
    scene = load_scene(volume, env, camera, spp=spp, max_depth=max_depth, variant=variant,
                       **kw)
    return np.stack([_render(mi, scene, spp, s) for s in seeds])


# --------------------------------------------------------------------------------------
# Comparison


def pixel_average_reference(volume: Volume, env: Environment, camera: Camera, *,
                            supersample: int = 2, **kw) -> np.ndarray:
    """Our reference averaged over each pixel's footprint (Mitsuba's box filter):
    `shfit.render.reference.render_reference` on an ``s x s`` sub-pixel grid, box-filtered.

    Returns ``(H, W, 3)`` float32; ``kw`` go to `render_reference`.
    """
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample={supersample!r}: expected an integer >= 1")
    fine = Camera(camera.origin, camera.target, fov=camera.fov, width=camera.width * s,
                  height=camera.height * s)
    img = np.asarray(render_reference(volume, env, fine, **kw), np.float64)
    H, W = camera.height, camera.width
    return img.reshape(H, s, W, s, 3).mean(axis=(1, 3)).astype(np.float32)


def _local_max(a: np.ndarray, radius: int) -> np.ndarray:
    """Max over the ``(2 radius + 1)^2`` neighbourhood of each pixel of ``(H, W, C)``."""
    if radius <= 0:
        return a
    H, W = a.shape[:2]
    p = np.pad(a, ((radius, radius), (radius, radius), (0, 0)), mode="edge")
    out = a.copy()
    for di in range(2 * radius + 1):
        for dj in range(2 * radius + 1):
            np.maximum(out, p[di:di + H, dj:dj + W], out=out)
    return out


def agreement(ours, samples, *, bias=None, z_pass: float, min_pass_fraction: float,
              z_max: float, pool: int = 1) -> dict:
    """Per-pixel z-test of our image against Mitsuba's seeds, plus image metrics.

    Args:
        ours: ``(H, W, 3)`` our image (footprint-averaged to match Mitsuba's pixels).
        samples: ``(S, H, W, 3)`` independent Mitsuba renders (``S >= 2``).
        bias: ``(H, W, 3)`` or scalar: our own error budget (one standard deviation's
            worth of quadrature bias); default 0.
        z_pass: a pixel-channel passes when ``|z| <= z_pass``.
        min_pass_fraction: the test passes when at least this fraction pass ...
        z_max: ... and no ``|z|`` exceeds this (the Bonferroni bound).
        pool: the standard error of a pixel is at least the largest of its
            ``(2 pool + 1)^2`` neighbourhood's (0: off). Delta tracking is a counting
            estimator: in a faint pixel every seed may see no collision (or, in a dense
            one, every path may be stopped), and the sample variance is then exactly
            zero although the true one is not; the neighbours, which see the same
            medium, give the scale.

    ``z = (ours - mean) / sqrt(se^2 + bias^2)``, ``se = std(samples, ddof=1) / sqrt(S)``
    (pooled as above).

    Returns:
        A dict: ``rel_mse`` and ``flip`` (Mitsuba's mean against ours),
        ``rel_mse_noise`` (Mitsuba's expected noise contribution to ``rel_mse``:
        ``mean(se^2) / mean(ours^2)``, unpooled), ``flip_noise`` (FLIP between the means of the two
        halves of the seeds: the noise floor, at ``sqrt(2)`` times the full mean's
        noise), ``pass_fraction``, ``max_abs_z``, ``passed`` and the ``z`` map.
    """

    ours = np.asarray(ours, np.float64)
    s = np.asarray(samples, np.float64)
    if s.ndim != 4 or s.shape[1:] != ours.shape or s.shape[0] < 2:
        raise ValueError(f"agreement: samples must be (S >= 2, *ours.shape); got {s.shape}"
                         f" for ours {ours.shape}")
    S = s.shape[0]
    mean = s.mean(0)
    se_raw = s.std(0, ddof=1) / math.sqrt(S)
    se = _local_max(se_raw, int(pool))
    b = np.zeros_like(ours) if bias is None else np.broadcast_to(np.asarray(bias, float),
                                                                 ours.shape)
    den = np.sqrt(se**2 + b**2)
    diff = ours - mean
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(den > 0, diff / den, np.where(diff == 0, 0.0, np.inf))
    az = np.abs(z)
    frac = float(np.mean(az <= z_pass))
    half = S // 2
    out = {
        "rel_mse": rel_mse(mean, ours),
        "rel_mse_noise": float(np.mean(se_raw**2) / np.mean(ours**2)),
        "flip": flip(mean.astype(np.float32), ours.astype(np.float32))[0],
        "flip_noise": flip(s[:half].mean(0).astype(np.float32),
                           s[half:2 * half].mean(0).astype(np.float32))[0],
        "pass_fraction": frac,
        "max_abs_z": float(np.max(az)),
        "seeds": int(S),
        "passed": bool(frac >= min_pass_fraction and np.max(az) <= z_max),
        "z": z,
        "mean": mean,
        "se": se,
    }
    return out
