"""A run's set-up: the scene, light, sun and camera of a `Config`, and the `RunSetup`
that every stage reads (`shfit.app.run`).

- `build_scene`, `build_light`, `build_sun`, `build_camera`: one ``[section]`` each.
- `RunSetup.from_config`: those, the SH light, the march steps, the occupancy and the
  probe points with their exact transfer (the field error's truth).
- `dense_resolution`: the ``[dense]`` grid's resolution for a volume.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from shfit.app.cache import Cache, cache_key
from shfit.app.config import Config, ConfigError
from shfit.core import metrics as metrics
from shfit.core.volume import normalized_box, resampled, y_up_to_z_up
from shfit.fields import weights as wts
from shfit.io.volumes import load_volume
from shfit.render import image as render
from shfit.sampling import density_samples
from shfit.scene import lighting as lighting
from shfit.scene.scenes import Scene, make_scene
from shfit.transport.sun import Sun
from shfit.transport.visibility import DEFAULT_STEP_VOXELS, default_step, transfer_at

if TYPE_CHECKING:
    from shfit.app.run.bounces import MultipleScattering

__all__ = ["ExperimentError", "RunSetup", "build_scene", "build_light", "build_sun",
           "build_camera", "dense_resolution", "grid_resolution", "ms_resolution",
           "ms_reference_resolution"]


class ExperimentError(ValueError):
    """Bad input found while running (an output folder in use, an unusable scene)."""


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
    if sc.kind in ("sphere_cloud", "cumulus", "noise_cloud"):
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


def grid_resolution(res, volume) -> tuple[int, int, int]:
    """A grid resolution key's nodes for ``volume``: ``[gx, gy, gz]`` as given, or one int
    along the longest axis scaled to the volume's shape (at least 2 nodes per axis)."""
    if isinstance(res, tuple):
        return res
    shape = np.asarray(volume.shape, float)
    return tuple(max(2, int(round(s * res / shape.max()))) for s in shape)


def dense_resolution(cfg: Config, volume) -> tuple[int, int, int]:
    """The ``[dense] resolution`` for ``volume`` (`grid_resolution`)."""
    return grid_resolution(cfg.dense.resolution, volume)


def ms_resolution(cfg: Config, volume) -> tuple[int, int, int]:
    """The methods' multiple-scattering grid, ``[render] ms_resolution``, for ``volume``
    (`grid_resolution`, at most the volume's own voxels); the reference's is
    `ms_reference_resolution`."""
    return tuple(min(int(v), r) for v, r in zip(
        volume.shape, grid_resolution(cfg.render.ms_resolution, volume), strict=True))


def ms_reference_resolution(cfg: Config, volume) -> tuple[int, int, int]:
    """The reference's multiple-scattering grid: twice the methods' along each axis, at
    most the volume's own voxels."""
    return tuple(min(int(v), 2 * r)
                 for v, r in zip(volume.shape, ms_resolution(cfg, volume), strict=True))
