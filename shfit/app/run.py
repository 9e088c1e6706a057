"""One experiment: a config's scene rendered by every method and measured.

`run_experiment(cfg, out_dir)` builds a `RunSetup` from a `Config` (the scene, light,
camera, SH light, march steps, occupancy and the probe points with their exact
transfer), then for each method renders an image and measures it:

- ``reference``: direct quadrature of ``∫ L_env V dω`` at every camera sample (truth);
- ``exact_sh``: exact SH transfer at every camera sample (the SH truncation floor);
- ``dense``: the paper's baseline, an SH grid with trilinear lookups;
- each fitted model of ``[fit] model`` (``global``, ``mls``, ``local``): SH computed at
  scattered samples (``[sampling]``), fitted by least squares (`fit_model`).

It writes ``metrics.json`` (the schema in ``docs/design.md``), the resolved
``config.toml`` and ``images/<method>.exr``/``.png`` (plus ``<method>_flip.png``, FLIP
error maps) into the run folder. ``metrics.json`` is written last and atomically, so a
folder with one is a finished run and a folder without one is not. Image errors are
`shfit.core.metrics.image_error`.

Timing (`timed`): ``compile_s`` sums JAX's own compile events (tracing, lowering,
backend compile) during the method's first call (`jax.monitoring`); ``render_s`` is a
second, compiled call for the cheap methods and the first call less its compile time
for the expensive ones (``reference``, ``exact_sh``), which are run once.
``precompute_s`` is what building the field took (dense grid; or sampling + SH at the
samples + fit).

The stages (`stage_reference`, `stage_exact_sh`, `stage_dense`, `stage_samples`,
`stage_fit`, `stage_write`) each take the `RunSetup` and return what they measured;
`run_experiment` runs them in order under a progress bar.

With a ``cache_dir`` (`shfit.app.cache.Cache`), the work that does not depend on the
sampling and fit keys (reference, exact SH, dense grid, probes) is read back when an
earlier run did it; `shfit.app.ablation` gives all its runs one cache.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import platform
import sys
import time
import warnings
from io import BytesIO
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image
from tqdm.auto import tqdm

from shfit.app.cache import Cache, cache_key, format_bytes, to_json
from shfit.app.config import FIT_MODELS, Config, ConfigError, config_to_toml
from shfit.app.plots import gallery
from shfit.app.viewer import write_run_viewer
from shfit.core import metrics as metrics
from shfit.core.volume import normalized_box, resampled, trilinear, y_up_to_z_up
from shfit.fields import octree as oc
from shfit.fields import poly as fit
from shfit.fields import tucker as tk
from shfit.fields import weights as wts
from shfit.fields.base import STORAGE_DTYPES, DenseGrid, Exact, storage_dtype_for, store
from shfit.fields.dense import dense_field, dense_grid_sweep, grid_points
from shfit.fields.multiscatter import SunFittedBounces, bounces_transfer, ms_fields
from shfit.io.images import write_exr, write_png
from shfit.io.volumes import atomic_write, load_volume
from shfit.render import image as render
from shfit.sampling import density_samples, place_samples
from shfit.sampling import refine as rf
from shfit.scene import lighting as lighting
from shfit.scene.phase import effective_light, hg, phase_light
from shfit.scene.scenes import Scene, make_scene
from shfit.transport.sun import (
    Sun,
    SunFitted,
    SunGrid,
    sun_transmittance_at,
    sun_transmittance_grid,
)
from shfit.transport.visibility import DEFAULT_STEP_VOXELS, default_step, transfer_at

__all__ = [
    "ExperimentError",
    "RunSetup",
    "build_scene",
    "build_light",
    "build_camera",
    "build_sun",
    "MultipleScattering",
    "stage_multiple_scattering",
    "fit_model",
    "timed",
    "run_experiment",
    "summary_table",
    "Samples",
    "stage_reference",
    "stage_exact_sh",
    "stage_dense",
    "stage_samples",
    "stage_fit",
    "stage_write",
    "FITTED",
]

#: Fitted-model names (the ``[fit] model`` values) are also their method names.
FITTED = FIT_MODELS


class ExperimentError(ValueError):
    """Bad input found while running (an output folder in use, an unusable scene)."""


# --------------------------------------------------------------------------------------
# Scene, light, camera


def build_scene(cfg: Config) -> Scene:
    """The `shfit.scene.scenes.Scene` a config describes (procedural, or a file on disk)."""
    sc = cfg.scene
    if sc.kind == "file":
        path = cfg.resolve_path(sc.path)
        if not path.is_file():
            raise ExperimentError(f"{cfg.source}: [scene] path {sc.path!r}: no such file"
                                  f" ({path})")
        vol = load_volume(path, sc.grid)
        original = dict(original_shape=list(vol.shape),
                        original_bbox_min=np.asarray(vol.bbox_min).tolist(),
                        original_bbox_max=np.asarray(vol.bbox_max).tolist())
        if sc.up == "y":
            vol = y_up_to_z_up(vol)
        if sc.normalize:
            vol = normalized_box(vol)
        res = sc.resolution
        if isinstance(res, int) and res > 0:
            vol = resampled(vol, res)
        elif isinstance(res, tuple):
            raise ConfigError(f"{cfg.source}: [scene] resolution for a file must be one"
                              " int (voxels along the longest axis) or 0 (keep)")
        # sigma_scale is per unit of the (normalised) scene; a file's density units are
        # its own, so sigma_scale multiplies them directly.
        vol = vol.replace(sigma_scale=sc.sigma_scale, albedo=sc.albedo)
        return Scene(Path(sc.path).stem, vol,
                     params=dict(path=str(path), **original, up=sc.up,
                                 normalized=bool(sc.normalize), resampled=res))
    kw = dict(sigma_scale=sc.sigma_scale, albedo=sc.albedo, seed=sc.seed)
    if sc.kind in ("sphere_cloud", "cumulus"):
        kw["n_spheres"] = sc.n_spheres
    res = sc.resolution
    if isinstance(res, int) and res < 2:
        raise ConfigError(f"{cfg.source}: [scene] resolution must be >= 2 for a"
                          f" procedural scene; got {res}")
    return make_scene(sc.kind, res, **kw)


def build_light(cfg: Config) -> lighting.Environment:
    """The `shfit.scene.lighting.Environment` of ``[light]``."""
    lc = cfg.light
    if lc.kind == "constant":
        return lighting.constant(np.asarray(lc.color) * lc.intensity)
    if lc.kind == "envmap":
        path = cfg.resolve_path(lc.path)
        if not path.is_file():
            raise ExperimentError(f"{cfg.source}: [light] path {lc.path!r}: no such file"
                                  f" ({path})")
        env = lighting.from_exr(path)
    else:
        sun = {}
        if lc.sun_mode == "map" and lc.sun_size_deg > 0 and lc.sun_strength > 0:
            sun = dict(sun_dir=lc.sun_dir, sun_size_deg=lc.sun_size_deg,
                       sun_strength=lc.sun_strength)
        env = lighting.sky(lc.zenith, lc.horizon, lc.ground, height=lc.map_height,
                           width=2 * lc.map_height, **sun)
    if lc.intensity != 1.0:
        env = lighting.Environment(env.map * lc.intensity)
    return env


def build_sun(cfg: Config) -> Sun | None:
    """The direct sun of ``[light] sun_mode = "direct"`` (a `shfit.transport.sun.Sun` of
    irradiance ``sun_strength * intensity`` from ``sun_dir``), else None (the sun, if
    any, is a lobe of the environment map)."""
    lc = cfg.light
    if lc.sun_mode != "direct":
        return None
    return Sun(lc.sun_dir, lc.sun_strength * lc.intensity)


def build_camera(cfg: Config) -> render.Camera:
    """The `shfit.render.image.Camera` of ``[camera]``."""
    c = cfg.camera
    return render.Camera(c.origin, c.target, fov=c.fov, width=c.width, height=c.height)


def _step(volume, voxels: float) -> float:
    """``voxels`` voxels of the volume's smallest edge, in world units."""
    return voxels * default_step(volume) / DEFAULT_STEP_VOXELS


@dataclasses.dataclass(frozen=True)
class RunSetup:
    """What every method of a run needs, built once from a `Config` (`from_config`).

    ``vis_step`` and ``render_step`` are the ``[visibility] step`` and ``[render] step``
    in world units; ``probes`` are ``[probes] count`` points drawn in proportion to
    density and ``probe_values`` their exact SH transfer (the field error's truth);
    ``sun`` the direct sun (`build_sun`) and ``phase_g`` the ``[scene]`` phase.
    """

    cfg: Config
    scene: Scene
    env: lighting.Environment
    camera: render.Camera
    light_sh: jax.Array
    vis_step: float
    render_step: float
    occupancy: render.Occupancy
    probes: jax.Array | None = None
    probe_values: jax.Array | None = None
    probe_weights: jax.Array | None = None
    sun: Sun | None = None
    phase_g: float = 0.0
    ms: MultipleScattering | None = None

    @classmethod
    def from_config(cls, cfg: Config, *, cache: Cache | None = None,
                    probes: bool = True) -> RunSetup:
        """Build the scene, light and camera (and, with ``probes``, the probes, read
        from ``cache`` when an earlier run with the same keys drew them)."""
        scene = build_scene(cfg)
        env = build_light(cfg)
        setup = cls(cfg=cfg, scene=scene, env=env, camera=build_camera(cfg),
                    light_sh=lighting.project_sh(env, cfg.sh.bands),
                    vis_step=_step(scene.volume, cfg.visibility.step),
                    render_step=_step(scene.volume, cfg.render.step),
                    occupancy=render.build_occupancy(scene.volume),
                    sun=build_sun(cfg), phase_g=cfg.scene.phase_g)
        return setup.with_probes(cache) if probes else setup

    @property
    def volume(self):
        return self.scene.volume

    @property
    def bands(self) -> int:
        return self.cfg.sh.bands

    @property
    def transfer_kw(self) -> dict:
        """Keywords of `shfit.transport.visibility.transfer_at` and the dense builders."""
        return dict(directions=self.cfg.visibility.directions, step=self.vis_step)

    @property
    def render_kw(self) -> dict:
        """Keywords of `shfit.render.image.render_image` and `render_reference`."""
        return dict(step=self.render_step, occupancy=self.occupancy)

    def with_probes(self, cache: Cache | None = None) -> RunSetup:
        """This setup with its probe points and their exact transfer."""
        cache = cache or Cache(None)
        cfg, volume = self.cfg, self.volume
        key = cache_key(cfg, {"scene": None, "probes": None, "sh": None, "visibility": None})
        hit = cache.get("probes", key)
        if hit:
            points, values = hit[1]["points"], hit[1]["values"]
        else:
            points = density_samples(volume, cfg.probes.count, seed=cfg.probes.seed)
            values = np.asarray(transfer_at(volume, points, self.bands, **self.transfer_kw))
            cache.put("probes", key, {}, {"points": points, "values": values})
        probes = jnp.asarray(points, volume.density.dtype)
        # the image-weighted field error's importance: sigma_t T averaged over 12 cameras
        # around the volume (shfit.fields.weights, "views"), whatever the fit's weights
        pw = wts.point_weights(volume, probes, "views", camera=self.camera,
                               views=wts.DEFAULT_VIEWS)
        return dataclasses.replace(self, probes=probes, probe_values=jnp.asarray(values),
                                   probe_weights=pw)

    def field_error(self, field, ms_included: bool = False) -> float:
        """`shfit.core.metrics.field_rel_rms` of ``field`` on the probes (``ms_included``: the
        field holds the bounces 2..N too, so the truth is the probes' exact transfer
        plus the methods' multiple-scattering grid there)."""
        truth = self.probe_values
        if ms_included:
            truth = truth + self.ms.methods_sky_at(self.probes)
        return float(metrics.field_rel_rms(field.eval(self.probes), truth))

    def field_image_error(self, field, ms_included: bool = False) -> float:
        """`shfit.fields.weights.field_image_rms` of ``field`` on the probes: importance
        ``probe_weights`` (sigma_t T averaged over views) and the light's band energies
        as channel weights (`shfit.fields.weights.channel_weights`, ``"light"``)."""
        truth = self.probe_values
        if ms_included:
            truth = truth + self.ms.methods_sky_at(self.probes)
        cw = wts.channel_weights("light", self.light_sh)
        return wts.field_image_rms(field.eval(self.probes), truth, self.probe_weights, cw)

    @property
    def lit_kw(self) -> dict:
        """The phase and direct sun, keywords of every renderer."""
        return dict(phase_g=self.phase_g, sun=self.sun)

    def sun_field(self, field):
        """The direct sun's transmittance field for ``field``'s render
        (`shfit.render.image.default_sun_field`), or None without a direct sun."""
        if self.sun is None:
            return None
        return render.default_sun_field(self.volume, field, self.sun)

    def render(self, field, sun_field=None) -> jax.Array:
        """``field`` rendered under the run's light, sun and camera (``sun_field``:
        the sun's transmittance, default `sun_field`)."""
        if self.sun is not None and sun_field is None:
            sun_field = self.sun_field(field)
        return render.render_image(self.volume, field, self.light_sh, self.camera,
                                   background=self.env, sun_field=sun_field,
                                   **self.lit_kw, **self.render_kw)


# --------------------------------------------------------------------------------------
# Timing


class _CompileClock:
    """Sums JAX's compile-event durations while active."""

    def __init__(self):
        self.total = 0.0
        self.active = False
        jax.monitoring.register_event_duration_secs_listener(self._on_event)

    def _on_event(self, name, duration, **_):
        if self.active and name.startswith("/jax/core/compile/"):
            self.total += duration

    @contextlib.contextmanager
    def measure(self):
        self.total, self.active = 0.0, True
        try:
            yield self
        finally:
            self.active = False


_CLOCK: _CompileClock | None = None


def _clock() -> _CompileClock:
    global _CLOCK
    if _CLOCK is None:  # one listener per process (jax.monitoring cannot remove one)
        _CLOCK = _CompileClock()
    return _CLOCK


def _block(x):
    return jax.tree_util.tree_map(
        lambda a: a.block_until_ready() if isinstance(a, jax.Array) else a, x)


def timed(fn, *, repeat: bool):
    """Run ``fn()``; return ``(result, run_s, compile_s)``.

    ``compile_s`` is JAX's compile events during the first call. With ``repeat``,
    ``run_s`` is a second (compiled) call; without, the first call less ``compile_s``.
    """
    clock = _clock()
    with clock.measure():
        t0 = time.perf_counter()
        out = _block(fn())
        first = time.perf_counter() - t0
    compile_s = min(clock.total, first)
    if repeat:
        t0 = time.perf_counter()
        out = _block(fn())
        return out, time.perf_counter() - t0, compile_s
    return out, max(first - compile_s, 0.0), compile_s


# --------------------------------------------------------------------------------------
# Fitting


def fit_weights(cfg: Config, volume, points, camera=None):
    """``[fit] weights`` at ``points`` ``(n, 3)`` (`shfit.fields.weights.point_weights`, mean 1),
    or None for ``"none"``."""
    kind = cfg.fit.weights
    if kind == "none":
        return None
    try:
        return wts.point_weights(volume, points, kind, camera=camera,
                                 views=cfg.fit.weight_views)
    except ValueError as e:
        raise ConfigError(f"[fit] weights: {e}") from None


def _fit_channel_weights(cfg: Config, light_sh, K: int):
    """``[fit] channel_weights`` for ``K`` SH coefficients, or None (uniform, or a
    one-channel fit such as the sun's transmittance)."""
    if cfg.fit.channel_weights == "uniform" or K == 1:
        return None
    if light_sh is None:
        raise ConfigError("[fit] channel_weights = 'light' needs the run's light")
    return wts.channel_weights("light", light_sh)


def _tucker_rank(cfg: Config, shape) -> tuple[int, int, int, int]:
    """``[fit] rank`` checked against the grid ``shape`` ``(g_x, g_y, g_z, K)``
    (``r_sh`` capped at ``K``: a one-channel grid, the sun's ``T``, has rank 1 there)."""
    r = list(cfg.fit.rank)
    if shape[3] == 1:
        r[3] = 1
    try:
        return tk.check_rank(r, shape)
    except ValueError as e:
        raise ConfigError(f"[fit] rank: {e}") from None


def fit_model(model: str, cfg: Config, points, values, volume, *, camera=None,
              light_sh=None, grid=None, storage_dtype: str | None = None):
    """Fit the ``[fit]`` model ``model`` (one of `FITTED`) to the transfer ``values``
    ``(n, K)`` at ``points`` ``(n, 3)``; ``volume`` is the local model's occupancy and
    the weights' medium; ``camera`` and ``light_sh`` feed ``[fit] weights`` and
    ``channel_weights``. ``"tucker"`` factorises ``grid`` ``(g_x, g_y, g_z, C)`` (default:
    the SH grid swept at ``[fit] grid_resolution``) and ignores the samples. The field
    is stored in ``storage_dtype`` (default ``[fit] storage_dtype``; `shfit.fields.base`)."""
    fc = cfg.fit
    st = fc.storage_dtype if storage_dtype is None else storage_dtype
    if st not in STORAGE_DTYPES:
        raise ConfigError(f"[fit] storage_dtype: {st!r}: expected one of {STORAGE_DTYPES}")
    ridge = fc.ridge if fc.ridge > 0 else None
    box = (volume.bbox_min, volume.bbox_max)
    if model == "tucker":
        if grid is None:
            res = tk.grid_shape(*box, fc.grid_resolution)
            grid = dense_grid_sweep(volume, res, cfg.sh.bands,
                                    directions=cfg.visibility.directions,
                                    step=_step(volume, cfg.visibility.step))
        rank = _tucker_rank(cfg, grid.shape)
        w = None if fc.weights == "none" else wts.node_weights(
            volume, grid.shape[:3], fc.weights, camera=camera, views=fc.weight_views)
        return tk.tucker_from_grid(grid, box, rank, weights=w,
                                   channel_weights=_fit_channel_weights(cfg, light_sh,
                                                                        grid.shape[3]),
                                   storage_dtype=st)
    w = fit_weights(cfg, volume, points, camera)
    if model == "global":
        return fit.fit_polynomial(points, values, fc.degree, basis=fc.basis, ridge=ridge,
                                  weights=w, storage_dtype=st)
    if model == "mls":
        kw = dict(degree=fc.mls_degree, neighbors=fc.neighbors, weights=w, storage_dtype=st)
        if ridge is not None:
            kw["ridge"] = ridge
        return fit.fit_mls(points, values, **kw)
    if model == "local":
        degree = (fc.local_degree if fc.local_degree_high < 0
                  else (fc.local_degree, fc.local_degree_high))  # per band group
        kw = dict(cells=fc.cells, degree=degree, basis=fc.basis, occupancy=volume,
                  weights=w, storage_dtype=st)
        if ridge is not None:
            kw["ridge"] = ridge
        return fit.fit_local(points, values, **kw)
    if model == "octree":
        degree = (fc.local_degree if fc.local_degree_high < 0
                  else (fc.local_degree, fc.local_degree_high))  # per band group
        kw = dict(base_cells=fc.octree_cells, max_depth=fc.octree_max_depth,
                  max_cells=fc.octree_max_cells, margin=fc.octree_margin, degree=degree,
                  basis=fc.basis, occupancy=volume, weights=w,
                  channel_weights=_fit_channel_weights(cfg, light_sh,
                                                       int(np.shape(values)[1])),
                  storage_dtype=st)
        if ridge is not None:
            kw["ridge"] = ridge
        try:
            return oc.fit_octree(points, values, **kw)
        except ValueError as e:
            raise ConfigError(f"[fit] model = 'octree': {e}") from None
    if model == "tucker_samples":
        K = int(np.shape(values)[1])
        shape = tk.grid_shape(*box, fc.grid_resolution) + (K,)
        return tk.tucker_from_samples(points, values, _tucker_rank(cfg, shape),
                                      fc.grid_resolution, box, weights=w,
                                      channel_weights=_fit_channel_weights(cfg, light_sh, K),
                                      storage_dtype=st)
    raise ConfigError(f"[fit] model {model!r} is not one of {', '.join(FITTED)}")


def _field_degree(model: str, cfg: Config) -> int | None:
    return {"global": cfg.fit.degree, "mls": cfg.fit.mls_degree,
            "local": cfg.fit.local_degree, "octree": cfg.fit.local_degree}.get(model)


def dense_resolution(cfg: Config, volume) -> tuple[int, int, int]:
    res = cfg.dense.resolution
    if isinstance(res, tuple):
        return res
    shape = np.asarray(volume.shape, float)
    return tuple(max(2, int(round(s * res / shape.max()))) for s in shape)


# --------------------------------------------------------------------------------------
# Stages: each returns ``(info, image)`` of one method


#: Config keys every rendered image depends on (a cached image is keyed by these too).
_IMAGE_KEYS = {"scene": None, "light": None, "camera": None,
               "render": ("step", "bounces")}


def _cached(cache: Cache, setup: RunSetup, name: str, sections: dict, compute):
    """``compute()``'s ``(info, image)``, or the cached pair (with ``cached: true``)."""
    key = cache_key(setup.cfg, {**_IMAGE_KEYS, **sections})
    hit = cache.get(name, key)
    if hit:
        info, arrays = hit
        return dict(info, cached=True), arrays["image"]
    info, img = compute()
    cache.put(name, key, info, {"image": img})
    return info, img


def _sun_field(setup: RunSetup, field, model: str | None = None, samples=None):
    """The direct sun's transmittance for ``field``, timed: ``(field, s, compile_s)``
    (``(None, 0, 0)`` without a direct sun). Moving the sun costs this: one sweep
    (`RunSetup.sun_field`), or for a fitted ``model`` the exact ``T`` at its own
    ``samples`` fitted by the same model (`shfit.transport.sun.SunFitted`)."""
    if setup.sun is None:
        return None, 0.0, 0.0
    if model is None:
        return timed(lambda: setup.sun_field(field), repeat=False)
    if model == "tucker":
        def fit_sun_grid():
            vol = setup.volume
            res = tk.grid_shape(vol.bbox_min, vol.bbox_max, setup.cfg.fit.grid_resolution)
            T = sun_transmittance_grid(vol, res, setup.sun.direction, step=setup.vis_step)
            if setup.ms is not None:
                T = T + setup.ms.methods_sun_at(grid_points(vol, res).reshape(-1, 3)
                                                ).reshape(T.shape)
            return _sun_fitted(setup)(fit_model("tucker", setup.cfg, None, None, vol,
                                                camera=setup.camera, grid=T[..., None]))

        return timed(fit_sun_grid, repeat=False)

    def fit_sun():
        T = sun_transmittance_at(setup.volume, samples.points, setup.sun.direction,
                                 step=setup.vis_step)
        if setup.ms is not None:
            T = T + setup.ms.methods_sun_at(samples.points)
        return _sun_fitted(setup)(fit_model(model, setup.cfg, samples.points, T[:, None],
                                            setup.volume, camera=setup.camera))

    return timed(fit_sun, repeat=False)


def _sun_fitted(setup: RunSetup):
    """The fitted sun field's class: `shfit.transport.sun.SunFitted` (``T``, clamped to [0, 1]),
    or with bounces folded in `shfit.fields.multiscatter.SunFittedBounces` (clamped at 0:
    the scattered sunlight's fluence may exceed 1)."""
    if setup.ms is not None and setup.ms.folded is not None:
        return SunFittedBounces
    return SunFitted


def _sun_bytes(sun_T) -> int:
    return 0 if sun_T is None else int(sun_T.storage_bytes)


def _sun_info(sun_T, seconds) -> dict:
    if sun_T is None:
        return {}
    shape = getattr(getattr(sun_T, "values", None), "shape", None)
    return dict(sun_field=type(sun_T).__name__, sun_precompute_s=seconds,
                sun_resolution=None if shape is None else list(shape))


@dataclasses.dataclass(frozen=True)
class MultipleScattering:
    """The bounces 2..N of ``[render] bounces = N`` (`shfit.fields.multiscatter`): ``reference``
    the grid at twice the ``[dense]`` resolution (at most the volume's own), seeded by
    its own dense transfer (what the reference and exact SH add to their exact single
    scattering), ``methods`` the grid at the ``[dense]`` resolution (what the dense grid
    and the fitted models carry); each the *diffuse* part (`shfit.fields.multiscatter.Bounces`,
    shaded with the isotropic phase) ``(gx, gy, gz, K[+1])``, the last channel the direct
    sun's bounces. With ``phase_g > 0`` also the *forward* parts ``reference_forward``
    and ``methods_forward`` (shaded with the HG phase; None otherwise).

    What a method's single-scattering field holds (`folded`): at ``g = 0`` the diffuse
    grid (its phase is the field's), at ``g > 0`` the forward grid (the diffuse one is
    rendered on its own, `separate`), at ``g < 0`` nothing (the diffuse one on its
    own)."""

    reference: jax.Array
    methods: jax.Array
    reference_s: float
    methods_s: float
    bounce_means: list
    _K: int = 0
    _box: tuple = ()
    phase_g: float = 0.0
    reference_forward: jax.Array | None = None
    methods_forward: jax.Array | None = None

    @property
    def folded(self) -> jax.Array | None:
        """The methods' grid added to their single-scattering field (class docstring)."""
        return self.methods if self.phase_g == 0.0 else self.methods_forward

    @property
    def separate(self) -> jax.Array | None:
        """The methods' grid rendered on its own with the isotropic phase, or None."""
        return None if self.phase_g == 0.0 else self.methods

    def _at(self, grid, points, channels):
        if grid is None:
            n = jnp.asarray(points).shape[0]
            return jnp.zeros((n,) if isinstance(channels, int) else (n, self._K),
                             self.methods.dtype)
        g = grid[..., channels]
        lo, hi = self._box
        return trilinear(g, lo, hi, jnp.asarray(points, g.dtype))

    def methods_sky_at(self, points):
        """The `folded` grid's SH channels at ``points`` (zeros when nothing is)."""
        return self._at(self.folded, points, slice(0, self._K))

    def methods_sun_at(self, points):
        """The `folded` grid's sun channel at ``points``."""
        return self._at(self.folded, points, self._K)

    def separate_sky_at(self, points):
        return self._at(self.separate, points, slice(0, self._K))

    def separate_sun_at(self, points):
        return self._at(self.separate, points, self._K)


def stage_multiple_scattering(setup: RunSetup) -> RunSetup:
    """The two multiple-scattering grids of a run with ``[render] bounces > 1`` (timed),
    on the setup; the setup itself with ``bounces = 1``."""

    N = setup.cfg.render.bounces
    if N <= 1:
        return setup
    vol, cfg = setup.volume, setup.cfg
    kw = setup.transfer_kw
    sun_dir = None if setup.sun is None else setup.sun.direction

    def grid(res):
        return bounces_transfer(vol, res, setup.bands, N, phase_g=setup.phase_g,
                                sun_dir=sun_dir, **kw)

    res = dense_resolution(cfg, vol)
    # the reference's grid: twice the methods' along each axis, at most the volume's
    ref_res = tuple(min(int(v), 2 * r) for v, r in zip(vol.shape, res, strict=True))
    ref, ref_s, _ = timed(lambda: grid(ref_res), repeat=False)
    meth, meth_s, _ = timed(lambda: grid(res), repeat=False)
    ms = MultipleScattering(ref.diffuse, meth.diffuse, ref_s, meth_s,
                            [float(jnp.mean(p[..., 0])) for p in ref.per_bounce],
                            setup.bands ** 2, (vol.bbox_min, vol.bbox_max),
                            phase_g=float(setup.phase_g), reference_forward=ref.forward,
                            methods_forward=meth.forward)
    return dataclasses.replace(setup, ms=ms)


def _plus_ms(setup: RunSetup, img, which: str):
    """``img`` plus the image of bounces 2..N from the ``which`` grid (the diffuse part
    with the isotropic phase, the forward part with the run's), and its info."""
    if setup.ms is None:
        return img, {}

    grid, fwd = setup.ms.reference, setup.ms.reference_forward

    def extra():
        out = render.ms_image(setup.volume, grid, setup.light_sh, setup.camera, sun=setup.sun,
                       **setup.render_kw)
        if fwd is not None:
            out = out + render.ms_image(setup.volume, fwd, setup.light_sh, setup.camera,
                                 sun=setup.sun, phase_g=setup.phase_g, **setup.render_kw)
        return out

    extra, run_s, _ = timed(extra, repeat=False)
    return np.asarray(img) + np.asarray(extra), dict(
        ms_grid=list(grid.shape[:3]), ms_s=setup.ms.reference_s, ms_render_s=run_s)


def _with_ms_grid(setup: RunSetup, field, sun_T):
    """The dense grid (and its sun grid) with the methods' `MultipleScattering.folded`
    bounces added."""
    if setup.ms is None:
        return field, sun_T, {}

    g = setup.ms.folded
    info = dict(ms_grid=list(setup.ms.methods.shape[:3]), ms_s=setup.ms.methods_s)
    if g is None:
        return field, sun_T, info
    K = setup.bands ** 2
    if tuple(g.shape[:3]) != tuple(field.values.shape[:3]):
        raise ExperimentError("the multiple-scattering grid and the dense grid differ in"
                              " resolution")
    field = DenseGrid(field.values + g[..., :K], field.bbox_min, field.bbox_max)
    if sun_T is not None:
        sun_T = SunGrid(sun_T.values + g[..., K], sun_T.bbox_min, sun_T.bbox_max)
    return field, sun_T, info


def _dense_stored(field, sun_T, storage_dtype: str):
    """The dense grid and its sun grid in ``[dense] storage_dtype`` (after the bounces
    2..N are added, which reads them in float32)."""
    field = field.with_storage(storage_dtype)
    if isinstance(sun_T, SunGrid):
        sun_T = SunGrid(store(sun_T.values, storage_dtype_for(storage_dtype,
                                                              sun_T.values.dtype)),
                        sun_T.bbox_min, sun_T.bbox_max)
    return field, sun_T


def _samples_with_ms(setup: RunSetup, samples):
    """The samples' transfer plus the methods' `MultipleScattering.folded` bounces at
    them (what a fitted model fits with ``bounces > 1``)."""
    if setup.ms is None:
        return samples, {}
    vals = samples.values + setup.ms.methods_sky_at(samples.points)
    return dataclasses.replace(samples, values=vals), dict(
        ms_grid=list(setup.ms.methods.shape[:3]), ms_s=setup.ms.methods_s)


def _separate_ms_image(setup: RunSetup, field=None, sun_field=None):
    """The image of the methods' `MultipleScattering.separate` bounces (isotropic phase,
    no background): the dense grid's own (``field`` None) or the given fitted ``field``
    and ``sun_field``; None when the bounces are folded into the field."""
    if setup.ms is None or setup.ms.separate is None:
        return None
    if field is None:
        return render.ms_image(setup.volume, setup.ms.separate, setup.light_sh, setup.camera,
                        sun=setup.sun, **setup.render_kw)
    return render.render_image(setup.volume, field, setup.light_sh, setup.camera,
                               background=None, sun=setup.sun, sun_field=sun_field,
                               **setup.render_kw)


def _viewer_images_with_ms(setup: RunSetup, field, sun_T, ms_field, ms_sun):
    """A method's `shfit.render.image.TransferImages` for the viewer when its diffuse bounces
    are rendered on their own (``phase_g != 0``): the single-scattering field's transfer
    images plus, per pixel, the channels ``ΔP`` that the page's HG basis turns into the
    diffuse bounces' isotropic image. With ``E(d)`` the effective-light matrix of the
    pixel's ray (``E_{ki} = 4π Σ_j G_{kij} g^{l_j} Y_j(d)``, symmetric and positive
    definite: the HG lobe is positive), ``ΔP = E(d)^{-1} P_ms`` makes ``ΔP · l'(d) =
    P_ms · l`` for every light; the sun's ``ΔP_sun = P_ms,sun / (4π p(s·d))``. Exact
    for relighting (the diffuse part stays linear in the light); the page clamps the
    sum at zero where the run clamped each part."""
    kw = dict(sun=setup.sun, **setup.render_kw)
    single = render.transfer_images(setup.volume, field, setup.camera, sun_field=sun_T, **kw)
    if ms_field is None:  # the dense grid's own
        ms_field, ms_sun = ms_fields(setup.volume, setup.ms.separate, setup.bands,
                                     sun=setup.sun)
    ms_ti = render.transfer_images(setup.volume, ms_field, setup.camera, sun_field=ms_sun,
                                   **kw)
    P, Pm = single.transfer, ms_ti.transfer
    K = setup.bands ** 2
    dt = P.dtype
    M = 4 * np.pi * phase_light(jnp.eye(K, dtype=dt), setup.phase_g, setup.bands)
    E = effective_light(M, single.dirs)  # (H, W, K, K): rows k, light i
    dP = jnp.linalg.solve(E, Pm[..., :K, None])[..., 0]
    if setup.sun is not None:
        s = jnp.asarray(setup.sun.direction, dt)
        p = hg(single.dirs @ s, setup.phase_g)
        dP = jnp.concatenate([dP, Pm[..., K:] / (4 * np.pi * p)[..., None]], axis=-1)
    return dataclasses.replace(single, transfer=P + dP.astype(dt))


def _tucker_grid_with_ms(setup: RunSetup, model: str):
    """For ``model = "tucker"`` with bounces folded into the field: the SH grid swept at
    ``[fit] grid_resolution`` plus the methods' `MultipleScattering.folded` bounces at
    its nodes (what the Tucker model factorises); None otherwise (`fit_model`'s own
    sweep)."""
    if model != "tucker" or setup.ms is None or setup.ms.folded is None:
        return None
    vol, cfg = setup.volume, setup.cfg
    res = tk.grid_shape(vol.bbox_min, vol.bbox_max, cfg.fit.grid_resolution)
    grid = dense_grid_sweep(vol, res, setup.bands, **setup.transfer_kw)
    pts = grid_points(vol, res).reshape(-1, 3)
    return grid + setup.ms.methods_sky_at(pts).reshape(grid.shape)


def _fit_separate_ms(setup: RunSetup, model: str, samples):
    """A fitted ``model``'s own fit of the `MultipleScattering.separate` bounces (the
    same model and samples as its single-scattering field; Tucker: of the grid at
    ``[fit] grid_resolution``), with its sun channel (`shfit.transport.sun.SunFitted`):
    ``(field, sun_field | None)``, or ``(None, None)`` when nothing is separate."""
    if setup.ms is None or setup.ms.separate is None:
        return None, None
    cfg, vol = setup.cfg, setup.volume
    if model == "tucker":
        res = tk.grid_shape(vol.bbox_min, vol.bbox_max, cfg.fit.grid_resolution)
        pts = grid_points(vol, res).reshape(-1, 3)
        sky = setup.ms.separate_sky_at(pts).reshape(tuple(res) + (-1,))
        field = fit_model("tucker", cfg, None, None, vol, camera=setup.camera,
                          light_sh=setup.light_sh, grid=sky)
        sun = None if setup.sun is None else SunFittedBounces(fit_model(
            "tucker", cfg, None, None, vol, camera=setup.camera,
            grid=setup.ms.separate_sun_at(pts).reshape(tuple(res) + (1,))))
        return field, sun
    pts = samples.points
    field = fit_model(model, cfg, pts, setup.ms.separate_sky_at(pts), vol,
                      camera=setup.camera, light_sh=setup.light_sh)
    sun = None if setup.sun is None else SunFittedBounces(fit_model(
        model, cfg, pts, setup.ms.separate_sun_at(pts)[:, None], vol, camera=setup.camera))
    return field, sun


def _reference_for_viewer(ti, img, setup: RunSetup):
    """The reference's `TransferImages` as the viewer shows it: its RGB transfer, with
    the bounces 2..N (an added image under the run's light) folded in, so that
    ``albedo * transfer + T_far L_env`` is the reference image."""
    if setup.ms is None:
        return ti
    alb = np.asarray(ti.albedo)
    single = np.asarray(render.compose(ti, jnp.eye(3, dtype=ti.transfer.dtype), setup.env))
    extra = (np.asarray(img) - single) / np.where(alb > 0, alb, 1.0)
    return dataclasses.replace(ti, transfer=ti.transfer + jnp.asarray(extra, ti.transfer.dtype))


def _density_bytes(volume) -> int:
    return int(volume.density.size * volume.density.dtype.itemsize)


def stage_reference(setup: RunSetup, cache: Cache, keep: dict | None = None
                    ) -> tuple[dict, np.ndarray]:
    """The reference render (quadrature of the environment against visibility); with
    ``keep``, its RGB transfer images too (``keep["reference"]``, for the viewer)."""
    cfg, volume = setup.cfg, setup.volume

    def compute():
        ti, run_s, comp_s = timed(lambda: render.render_reference_images(
            volume, setup.env, setup.camera, directions=cfg.render.reference_directions,
            shadow_step=setup.vis_step, **setup.lit_kw, **setup.render_kw), repeat=False)
        single = render.compose(ti, jnp.eye(3, dtype=ti.transfer.dtype), setup.env)
        img, ms = _plus_ms(setup, single, "reference")
        if setup.ms is not None:
            # the reference's single scattering scored against itself with bounces 2..N:
            # the image error of leaving multiple scattering out
            ms["single_scattering_image"] = metrics.image_error(np.asarray(single), img)[0]
        if keep is not None:
            keep["reference"] = _reference_for_viewer(ti, img, setup)
        return dict(storage_bytes=_density_bytes(volume), precompute_s=ms.get("ms_s", 0.0),
                    render_s=run_s + ms.get("ms_render_s", 0.0),
                    compile_s=comp_s, field_rel_rms=None, field_image_rms=None,
                    directions=cfg.render.reference_directions, **ms), np.asarray(img)

    return _cached(cache, setup, "reference",
                   {"render": ("step", "reference_directions"), "visibility": ("step",)},
                   compute)


def stage_exact_sh(setup: RunSetup, cache: Cache, keep: dict | None = None
                   ) -> tuple[dict, np.ndarray]:
    """Exact SH transfer at every camera sample (the SH truncation floor); with ``keep``,
    its field for the viewer (not with bounces > 1: its bounces are an added image)."""
    cfg, volume = setup.cfg, setup.volume

    def compute():
        field = Exact(volume, setup.bands, cfg.visibility.directions, setup.vis_step)
        if keep is not None and setup.ms is None:
            keep["exact_sh"] = (field, setup.sun_field(field))
        img, run_s, comp_s = timed(lambda: setup.render(field), repeat=False)
        img, ms = _plus_ms(setup, img, "reference")
        return dict(storage_bytes=_density_bytes(volume), precompute_s=ms.get("ms_s", 0.0),
                    render_s=run_s + ms.get("ms_render_s", 0.0),
                    compile_s=comp_s, field_rel_rms=0.0, field_image_rms=0.0,
                    directions=cfg.visibility.directions, **ms), np.asarray(img)

    return _cached(cache, setup, "exact_sh", {"sh": None, "visibility": None}, compute)


def stage_dense(setup: RunSetup, cache: Cache, keep: dict | None = None
                ) -> tuple[dict, np.ndarray]:
    """The dense SH grid (the paper's baseline): build, measure on the probes, render;
    with ``keep``, its field (and sun field) for the viewer."""
    cfg, volume = setup.cfg, setup.volume

    def compute():
        res = dense_resolution(cfg, volume)
        st = cfg.dense.storage_dtype
        field, pre_s, pre_comp = timed(lambda: dense_field(
            volume, res, setup.bands, method=cfg.dense.method, storage_dtype=st,
            **setup.transfer_kw), repeat=False)
        err = setup.field_error(field)
        img_err = setup.field_image_error(field)
        sun_T, sun_s, sun_comp = _sun_field(setup, field)
        field, sun_T, ms = _with_ms_grid(setup, field, sun_T)
        field, sun_T = _dense_stored(field, sun_T, st)
        separate = setup.ms is not None and setup.ms.separate is not None
        if keep is not None:
            keep["dense"] = (field, sun_T) if not separate else _viewer_images_with_ms(
                setup, field, sun_T, None, None)

        def draw():
            img = setup.render(field, sun_T)
            extra = _separate_ms_image(setup)  # g != 0: the diffuse bounces, isotropic
            return img if extra is None else img + extra

        img, run_s, comp_s = timed(draw, repeat=True)
        ms_bytes = 0 if not separate else int(setup.ms.separate.size
                                              * setup.ms.separate.dtype.itemsize)
        return dict(storage_bytes=int(field.storage_bytes) + _sun_bytes(sun_T) + ms_bytes,
                    **ms,
                    precompute_s=pre_s + sun_s + ms.get("ms_s", 0.0), render_s=run_s,
                    compile_s=comp_s + pre_comp + sun_comp, field_rel_rms=err,
                    field_image_rms=img_err,
                    precompute_compile_s=pre_comp, resolution=list(res),
                    method=cfg.dense.method, storage_dtype=field.storage_dtype,
                    **_sun_info(sun_T, sun_s)), np.asarray(img)

    return _cached(cache, setup, "dense",
                   {"sh": None, "visibility": None, "dense": None, "probes": None}, compute)


@dataclasses.dataclass(frozen=True)
class Samples:
    """The scattered samples of ``[sampling]`` and their exact transfer, with timing."""

    points: jax.Array
    values: jax.Array
    seconds: float
    compile_s: float
    refine_info: dict = dataclasses.field(default_factory=dict)


def _refine_stage(setup: RunSetup, points) -> tuple[Any, dict]:
    """``[sampling] refine``: move ``points`` with `shfit.sampling.refine.refine_samples` (a
    global polynomial of ``[fit] degree``) against the run's probes or, with
    ``refine_objective = "image"``, the in-scattered image at the run's camera and
    light (each pixel's effective light when ``phase_g != 0``; the direct sun is not
    part of it)."""

    sc, volume = setup.cfg.sampling, setup.volume
    degree = setup.cfg.fit.degree
    t0 = time.perf_counter()
    image = None
    if sc.refine_objective == "image":
        image = rf.image_target(volume, setup.camera, setup.light_sh, bands=setup.bands,
                                degree=degree, step=setup.render_step,
                                phase_g=setup.phase_g, transfer_kw=setup.transfer_kw)
    elif setup.probes is None:
        raise ConfigError("[sampling] refine_objective = 'probes' needs the run's probes")
    res = rf.refine_samples(volume, points, setup.probes, setup.probe_values,
                            bands=setup.bands, degree=degree, method=sc.refine,
                            max_steps=sc.refine_steps, transfer_kw=setup.transfer_kw,
                            objective=sc.refine_objective, image=image)
    info = dict(refine=sc.refine, refine_objective=sc.refine_objective,
                refine_s=time.perf_counter() - t0, refine_before=res.error_before,
                refine_after=res.error_after, refine_reverted=res.reverted,
                refine_num_steps=res.num_steps)
    return res.points, info


def stage_samples(setup: RunSetup) -> Samples:
    """Place ``[sampling]``'s samples (refined by ``[sampling] refine`` unless
    ``"none"``) and compute their exact SH transfer."""
    sc, volume = setup.cfg.sampling, setup.volume
    skw = {}
    if sc.strategy == "isosurface":
        skw = dict(threshold=sc.threshold, inside_fraction=sc.inside_fraction,
                   outside_fraction=sc.outside_fraction)
    if sc.strategy == "adaptive":
        skw = dict(bands=setup.bands, transfer_kw=setup.transfer_kw)

    def sample_and_integrate():
        pts = place_samples(sc.strategy, volume, sc.count, seed=sc.seed, scene=setup.scene,
                            **skw)
        pts = getattr(pts, "points", pts)  # adaptive returns a result object
        return pts, transfer_at(volume, pts, setup.bands, **setup.transfer_kw)

    (points, values), seconds, comp = timed(sample_and_integrate, repeat=False)
    if sc.refine == "none":
        return Samples(points, values, seconds, comp)
    points, info = _refine_stage(setup, points)
    t0 = time.perf_counter()
    values = jax.block_until_ready(transfer_at(volume, points, setup.bands,
                                               **setup.transfer_kw))
    # precompute_s (stage_fit) includes refine_s through ``seconds``
    return Samples(points, values, seconds + info["refine_s"] + time.perf_counter() - t0,
                   comp, info)


def _max_cond(cond) -> float | None:
    """The largest finite condition number reported (None when none was estimated)."""
    c = None if cond is None else np.asarray(cond, np.float64)
    return None if c is None or not np.any(np.isfinite(c)) else float(np.nanmax(c))


def _tucker_info(field) -> dict:
    if not isinstance(field, tk.TuckerField):
        return {}
    return dict(rank=list(field.rank), grid_resolution=list(field.grid_shape))


def stage_fit(setup: RunSetup, model: str, samples: Samples, keep: dict | None = None
              ) -> tuple[dict, np.ndarray]:
    """Fit ``model`` to the samples, measure it on the probes, render it; with ``keep``,
    its field (and sun field) for the viewer."""
    cfg = setup.cfg
    samples, ms = _samples_with_ms(setup, samples)
    field, fit_s, fit_comp = timed(
        lambda: fit_model(model, cfg, samples.points, samples.values, setup.volume,
                          camera=setup.camera, light_sh=setup.light_sh,
                          grid=_tucker_grid_with_ms(setup, model)),
        repeat=False)
    err = setup.field_error(field, ms_included=setup.ms is not None)
    img_err = setup.field_image_error(field, ms_included=setup.ms is not None)
    sun_T, sun_s, sun_comp = _sun_field(setup, field, model, samples)
    # g != 0: the diffuse bounces, fitted on their own by the same model (isotropic)
    (ms_field, ms_sun), ms_fit_s, ms_comp = timed(
        lambda: _fit_separate_ms(setup, model, samples), repeat=False)
    if keep is not None:
        keep[model] = (field, sun_T) if ms_field is None else _viewer_images_with_ms(
            setup, field, sun_T, ms_field, ms_sun)

    def draw():
        img = setup.render(field, sun_T)
        if ms_field is None:
            return img
        return img + _separate_ms_image(setup, ms_field, ms_sun)

    img, run_s, comp_s = timed(draw, repeat=True)
    cond = getattr(field, "cond", None)
    # a Tucker field from the grid uses no samples: its precompute is its sweep and fit
    sampled = model != "tucker"
    ms_bytes = 0 if ms_field is None else int(ms_field.storage_bytes) + _sun_bytes(ms_sun)
    if ms_field is not None:
        ms = dict(ms, ms_fit_s=ms_fit_s, ms_storage_bytes=ms_bytes)
    info = dict(
        storage_bytes=int(field.storage_bytes) + _sun_bytes(sun_T) + ms_bytes, **ms,
        precompute_s=(samples.seconds if sampled else 0.0) + fit_s + sun_s
        + ms.get("ms_s", 0.0) + (ms_fit_s if ms_field is not None else 0.0),
        render_s=run_s, compile_s=comp_s + fit_comp + samples.compile_s + sun_comp,
        **_sun_info(sun_T, sun_s),
        field_rel_rms=err, field_image_rms=img_err,
        samples=int(samples.points.shape[0]) if sampled else 0,
        degree=_field_degree(model, cfg), model=model, strategy=cfg.sampling.strategy,
        cond=_max_cond(cond),
        sampling_s=samples.seconds if sampled else 0.0, fit_s=fit_s,
        **(samples.refine_info if sampled else {}),
        weights=cfg.fit.weights, channel_weights=cfg.fit.channel_weights,
        storage_dtype=field.storage_dtype, **_tucker_info(field))
    return info, np.asarray(img)


# --------------------------------------------------------------------------------------
# Output folder and files


def _check_out_dir(out: Path, toml_text: str):
    """Refuse a folder that holds another experiment (or anything else)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ExperimentError(f"--out {out}: exists and is not a folder")
    existing = out / "config.toml"
    if existing.is_file():
        def strip(t):
            return "\n".join(ln for ln in t.splitlines() if not ln.startswith("# resolved"))

        if strip(existing.read_text()) != strip(toml_text):
            raise ExperimentError(
                f"--out {out}: holds another experiment (its config.toml differs);"
                " choose another folder or remove it")
        return
    if any(p for p in out.iterdir() if not p.name.startswith(".")):
        raise ExperimentError(f"--out {out}: folder is not empty and holds no shfit run;"
                              " choose another folder")


class _Stages:
    """A progress bar over the run's stages (tqdm, on stderr). While it runs, warnings
    and `note` lines are printed above it with ``tqdm.write`` (never through the bar)."""

    def __init__(self, names, enabled):
        self.bar = tqdm(total=len(names), disable=not enabled, file=sys.stderr,
                        bar_format="{desc:<32} {bar:20} {n_fmt}/{total_fmt} [{elapsed}]",
                        leave=False)
        self._showwarning = None
        if enabled:
            self._showwarning = warnings.showwarning

            def show(message, category, filename, lineno, file=None, line=None):
                self.note(warnings.formatwarning(message, category, filename, lineno,
                                                 line).rstrip("\n"))

            warnings.showwarning = show

    def note(self, text: str):
        """A line for the terminal: above the bar while it runs, else on stderr."""
        if self.bar.disable:
            print(text, file=sys.stderr)
        else:
            tqdm.write(text, file=sys.stderr)

    @contextlib.contextmanager
    def stage(self, name):
        self.bar.set_description_str(name)
        try:
            yield
        finally:
            self.bar.update(1)

    def close(self):
        self.bar.close()
        if self._showwarning is not None:
            warnings.showwarning = self._showwarning
            self._showwarning = None


def _write_flip_png(path: Path, flip_map: np.ndarray):
    # matplotlib is slow to import (a second or more); only its colour map is needed here.
    from matplotlib import colormaps

    rgb = colormaps["magma"](np.clip(np.asarray(flip_map), 0, 1))[..., :3]
    buf = BytesIO()
    Image.fromarray((rgb * 255 + 0.5).astype(np.uint8)).save(buf, format="PNG")
    atomic_write(path, buf.getvalue())


def _write_images(images_dir: Path, name: str, img: np.ndarray, flip_map=None):
    write_exr(images_dir / f"{name}.exr", img)
    write_png(images_dir / f"{name}.png", img)
    if flip_map is not None:
        _write_flip_png(images_dir / f"{name}_flip.png", flip_map)


def _machine() -> dict:
    return dict(platform=platform.platform(), processor=platform.machine(),
                cpus=os.cpu_count(), jax=jax.__version__,
                backend=jax.default_backend(), dtype=str(jnp.zeros(()).dtype))


def _reference_kind(setup: RunSetup) -> str:
    """What the ``reference`` method is, in words (for metrics.json)."""
    s = ("single scattering by direct quadrature of L_env V p over"
         f" {setup.cfg.render.reference_directions} directions at every camera sample")
    if setup.sun is not None:
        s += ", plus the direct sun with the exact shadow march"
    if setup.ms is not None:
        r = "x".join(str(v) for v in setup.ms.reference.shape[:3])
        s += (f"; bounces 2..{setup.cfg.render.bounces} from the dense multiple-scattering"
              f" grid at {r} (twice the methods' grid, at most the volume's voxels;"
              " shfit.fields.multiscatter), independent of the methods' grid")
        if setup.phase_g > 0:
            s += (f", by the similarity relation (bounces 2..N in the reduced medium"
                  f" sigma_t - g sigma_s, (1 - g) sigma_s with g = {setup.phase_g} and the"
                  " isotropic phase, its forward-scattered direct light shaded with HG)")
        elif setup.phase_g < 0:
            s += ", bounces 2..N with the isotropic phase (g < 0: no similarity scaling)"
    return s


def _ms_approximation(g: float) -> str:
    """How bounces 2..N treat the phase (metrics.json ``multiple_scattering``)."""
    if g == 0:
        return "exact (isotropic phase)"
    if g > 0:
        return ("similarity relation (delta-Eddington): reduced medium, isotropic diffuse"
                " bounces, forward part shaded with HG")
    return "isotropic phase for bounces 2..N (g < 0: no similarity scaling)"


def stage_write(out: Path, setup: RunSetup, results: dict, images: dict,
                wall_s: float) -> dict:
    """Image errors, images, gallery and ``metrics.json`` (last); returns the metrics."""
    for name, img in images.items():
        err, fmap = metrics.image_error(img, images["reference"])
        results[name]["image"] = err
        _write_images(out / "images", name, img, None if name == "reference" else fmap)
    scene, volume = setup.scene, setup.volume
    gallery(out / "images", out / "images" / "gallery.png",
            title=f"{scene.name}: renders and FLIP error against the reference",
            methods=results)
    record = dict(
        scene=dict(name=scene.name, shape=list(volume.shape),
                   occupied_fraction=volume.occupied_fraction(),
                   bbox_min=np.asarray(volume.bbox_min).tolist(),
                   bbox_max=np.asarray(volume.bbox_max).tolist(),
                   sigma_scale=float(volume.sigma_scale),
                   **{k: v for k, v in scene.params.items()
                      if k.startswith("original_") or k in ("path", "normalized",
                                                             "resampled", "up")}),
        sh_bands=setup.bands,
        lighting=dict(phase_g=setup.phase_g, sun_mode=setup.cfg.light.sun_mode,
                      bounces=setup.cfg.render.bounces, reference=_reference_kind(setup),
                      multiple_scattering=None if setup.ms is None else dict(
                          reference_grid=list(setup.ms.reference.shape[:3]),
                          methods_grid=list(setup.ms.methods.shape[:3]),
                          reference_s=setup.ms.reference_s, methods_s=setup.ms.methods_s,
                          mean_sky_dc_per_bounce=setup.ms.bounce_means,
                          approximation=_ms_approximation(setup.phase_g)),
                      sun=None if setup.sun is None else dict(
                          direction=np.asarray(setup.sun.direction).tolist(),
                          irradiance=np.asarray(setup.sun.irradiance).tolist())),
        image=dict(width=setup.camera.width, height=setup.camera.height),
        probes=int(setup.probes.shape[0]),
        methods=results,
        machine=_machine(),
        wall_s=wall_s,
    )
    atomic_write(out / "metrics.json", to_json(record))
    return record


# --------------------------------------------------------------------------------------
# One experiment


#: The baseline methods' stages, in the order they run (``reference`` always runs).
_BASELINE_STAGES = {"reference": stage_reference, "exact_sh": stage_exact_sh,
                    "dense": stage_dense}


def _methods(cfg: Config) -> tuple[list[str], list[str]]:
    """The run's baseline methods (reference first) and its fitted models."""
    methods = [m for m in _BASELINE_STAGES if m == "reference" or m in cfg.render.methods]
    fitted = list(cfg.fit.models) if "fitted" in cfg.render.methods else []
    if not cfg.dense.enabled and "dense" in methods:
        methods.remove("dense")
    return methods, fitted


def _scene_note(scene: Scene) -> str | None:
    """One line on what was done to a file volume (normalised box, resampled voxels)."""
    p = scene.params
    if "original_shape" not in p:
        return None

    def box(lo, hi):
        return ("(" + ", ".join(f"{v:.4g}" for v in lo) + ") .. ("
                + ", ".join(f"{v:.4g}" for v in hi) + ")")

    vol = scene.volume
    done = []
    if p.get("up") == "y":
        done.append("turned y-up to z-up ([scene] up)")
    if p.get("normalized"):
        done.append("box normalised to [-1, 1] on its longest axis ([scene] normalize)")
    if isinstance(p.get("resampled"), int) and p["resampled"] > 0:
        done.append(f"resampled to {p['resampled']} voxels on its longest axis"
                    " ([scene] resolution)")
    if not done:
        return None
    shape = "x".join(map(str, vol.shape))
    return (f"scene: {Path(p['path']).name}: {'x'.join(map(str, p['original_shape']))}"
            f" voxels, box {box(p['original_bbox_min'], p['original_bbox_max'])};"
            f" {'; '.join(done)}: now {shape} voxels, box"
            f" {box(np.asarray(vol.bbox_min), np.asarray(vol.bbox_max))}")


def run_experiment(cfg: Config, out_dir, *, progress: bool = False, echo: bool = False,
                   cache_dir=None, viewer: bool | None = None) -> dict:
    """Run one experiment into ``out_dir``; returns the metrics dict (see module doc).

    ``viewer`` (default ``[output] viewer``): also save each method's transfer images
    and write the relighting page ``images/viewer.html`` (`shfit.app.viewer`)."""
    viewer = cfg.output.viewer if viewer is None else bool(viewer)
    out = Path(out_dir)
    toml_text = config_to_toml(cfg)
    _check_out_dir(out, toml_text)
    cache = Cache(cache_dir)
    methods, fitted = _methods(cfg)
    stages = _Stages(["scene", "probes"]
                     + (["multiple scattering"] if cfg.render.bounces > 1 else [])
                     + methods + [f"fit {m}" for m in fitted] + ["write"]
                     + (["viewer"] if viewer else []), progress)
    kept: dict | None = {} if viewer else None
    t_start = time.perf_counter()
    results: dict[str, dict[str, Any]] = {}
    images: dict[str, np.ndarray] = {}
    try:
        with stages.stage("scene"):
            setup = RunSetup.from_config(cfg, probes=False)
        note = _scene_note(setup.scene)
        if note and (echo or progress):
            stages.note(note)
        (out / "images").mkdir(parents=True, exist_ok=True)
        atomic_write(out / "config.toml", toml_text)
        with stages.stage("probes"):
            setup = setup.with_probes(cache)
        if cfg.render.bounces > 1:
            with stages.stage("multiple scattering"):
                setup = stage_multiple_scattering(setup)
        for name in methods:
            with stages.stage(name):
                results[name], images[name] = _BASELINE_STAGES[name](setup, cache, kept)
        samples = stage_samples(setup) if fitted else None
        for model in fitted:
            with stages.stage(f"fit {model}"):
                results[model], images[model] = stage_fit(setup, model, samples, kept)
        with stages.stage("write"):
            record = stage_write(out, setup, results, images, time.perf_counter() - t_start)
        page = None
        if viewer and any(name != "reference" for name in kept):
            with stages.stage("viewer"):

                page = write_run_viewer(out, setup, kept)
        elif viewer and (echo or progress):
            stages.note("viewer: not written (every SH method was read from the cache)")
    finally:
        stages.close()
    if echo:
        print(summary_table(record))
        print(f"\nwrote {out}/metrics.json, config.toml, images/ in {record['wall_s']:.1f} s")
        if page is not None:
            print(f"relight it in a browser: {page}")
    return json.loads(to_json(record))




def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def summary_table(metrics: dict) -> str:
    """A Markdown table: method, storage, precompute, render, field error, PSNR, FLIP."""
    rows = ["| method | storage | precompute s | render s | compile s | field rel RMS |"
            " PSNR dB | FLIP |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, m in metrics["methods"].items():
        im = m.get("image", {})
        rows.append(
            f"| {name} | {format_bytes(m.get('storage_bytes'))}"
            f" | {_fmt(m.get('precompute_s'), '.2f')} | {_fmt(m.get('render_s'), '.3f')}"
            f" | {_fmt(m.get('compile_s'), '.2f')}"
            f" | {_fmt(m.get('field_rel_rms'), '.4f')} | {_fmt(im.get('psnr_db'), '.2f')}"
            f" | {_fmt(im.get('flip'), '.4f')} |")
    return "\n".join(rows)
