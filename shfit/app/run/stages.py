"""A run's stages: each takes the `RunSetup` and returns what it measured.

- `stage_reference`, `stage_exact_sh`, `stage_dense`: the baselines, each
  ``(info, image)``, read from the `shfit.app.cache.Cache` when an earlier run with the
  same keys did them;
- `stage_samples`: ``[sampling]``'s scattered samples and their exact transfer
  (`Samples`);
- `stage_fit`: one fitted model of the table (`shfit.app.models.fit_model`) on the
  samples, measured on the probes and rendered, ``(info, image)``.

Timing (`timed`, `shfit.app.run`'s module docstring): ``precompute_s`` is what building
the field took (the dense grid; or sampling + SH at the samples + fit), ``render_s`` a
second, compiled call for the cheap methods and the first call less its compile time for
the expensive ones (``reference``, ``exact_sh``), which are run once.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from shfit._internal.timing import timed
from shfit.app.cache import Cache, cache_key
from shfit.app.config import ConfigError
from shfit.app.models import MODELS, field_degree
from shfit.app.models import fit_model as fit_model
from shfit.app.models import fit_weights as fit_weights
from shfit.app.run.bounces import (
    _fit_separate_ms,
    _grid_with_ms,
    _plus_ms,
    _reference_for_viewer,
    _samples_with_ms,
    _separate_ms_image,
    _sun_bytes,
    _sun_info,
    _viewer_images_with_ms,
    _with_ms_grid,
    stage_sun,
)
from shfit.app.run.setup import RunSetup, dense_resolution
from shfit.app.viewer.orbit import ORBIT_KEY, orbit_terms
from shfit.core import metrics as metrics
from shfit.fields import tucker as tk
from shfit.fields.base import Exact, storage_dtype_for, store
from shfit.fields.dense import dense_field
from shfit.render import image as render
from shfit.sampling import place_samples
from shfit.sampling import refine as rf
from shfit.transport.sun import SunGrid
from shfit.transport.visibility import transfer_at

__all__ = ["Samples", "stage_reference", "stage_exact_sh", "stage_dense", "stage_samples",
           "stage_fit", "fit_model", "fit_weights"]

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


def _dense_stored(field, sun_T, storage_dtype: str):
    """The dense grid and its sun grid in ``[dense] storage_dtype`` (after the bounces
    2..N are added, which reads them in float32)."""
    field = field.with_storage(storage_dtype)
    if isinstance(sun_T, SunGrid):
        sun_T = SunGrid(store(sun_T.values, storage_dtype_for(storage_dtype,
                                                              sun_T.values.dtype)),
                        sun_T.bbox_min, sun_T.bbox_max)
    return field, sun_T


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
        sun_T, sun_s, sun_comp = stage_sun(setup, field)
        field, sun_T, ms = _with_ms_grid(setup, field, sun_T)
        field, sun_T = _dense_stored(field, sun_T, st)
        separate = setup.ms is not None and setup.ms.separate is not None
        if keep is not None:
            keep["dense"] = (field, sun_T) if not separate else _viewer_images_with_ms(
                setup, field, sun_T, None, None)
            keep.setdefault(ORBIT_KEY, {})["dense"] = orbit_terms(setup, field, sun_T)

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
                          grid=_grid_with_ms(setup, model)),
        repeat=False)
    err = setup.field_error(field, ms_included=setup.ms is not None)
    img_err = setup.field_image_error(field, ms_included=setup.ms is not None)
    sun_T, sun_s, sun_comp = stage_sun(setup, field, model, samples)
    # g != 0: the diffuse bounces, fitted on their own by the same model (isotropic)
    (ms_field, ms_sun), ms_fit_s, ms_comp = timed(
        lambda: _fit_separate_ms(setup, model, samples), repeat=False)
    if keep is not None:
        keep[model] = (field, sun_T) if ms_field is None else _viewer_images_with_ms(
            setup, field, sun_T, ms_field, ms_sun)
        keep.setdefault(ORBIT_KEY, {})[model] = orbit_terms(setup, field, sun_T, ms_field,
                                                            ms_sun)

    def draw():
        img = setup.render(field, sun_T)
        if ms_field is None:
            return img
        return img + _separate_ms_image(setup, ms_field, ms_sun)

    img, run_s, comp_s = timed(draw, repeat=True)
    cond = getattr(field, "cond", None)
    # a field fitted to the grid (Tucker) uses no samples: its precompute is its sweep and fit
    sampled = not MODELS[model].from_grid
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
        degree=field_degree(model, cfg), model=model, strategy=cfg.sampling.strategy,
        cond=_max_cond(cond),
        sampling_s=samples.seconds if sampled else 0.0, fit_s=fit_s,
        **(samples.refine_info if sampled else {}),
        weights=cfg.fit.weights, channel_weights=cfg.fit.channel_weights,
        storage_dtype=field.storage_dtype, **_tucker_info(field))
    return info, np.asarray(img)
