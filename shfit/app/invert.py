"""``shfit invert CONFIG``: recover the light or the density of a configured scene from
target images (`shfit.inverse.light`, `shfit.inverse.density`), with its outputs and checkpoints.

The config's ``[inverse]`` section (`shfit.app.config`) names the ``target`` EXR images
(relative to the config's folder) and ``what`` to recover; the rest of the config is
what is known: ``[scene]`` (the medium for ``"light"``; the box, ``sigma_scale`` and
``albedo`` for ``"density"``), ``[light]`` (the known light for ``"density"``; for
``"light"`` only the "before" render's guess), ``[camera]`` (its size, field of view and
target; ``[inverse] origins`` gives one origin per target, else ``[camera] origin``),
``[sh] bands``, ``[visibility] directions``.

Outputs in ``DIR``:

- ``what = "light"``: ``light_sh.json`` (``{"bands": B, "sh": [[r, g, b], ...]}`` in
  `shfit.core.sh.sh_basis` order, plus ``cond``, ``ridge``, ``residual``), ``light.exr`` (the
  recovered SH radiance as a lat-long map of ``[light] map_height`` rows). Pixel weights
  (``[inverse] pixel_weights``): ``"all"`` (default) weighs every pixel alike, exact
  when the sky is band-limited; ``"coverage"`` weighs each pixel by ``(1 - T_far)^2``,
  so a real sky, whose full-frequency radiance a few SH bands cannot fit, counts
  little: it generalises better to other views (experiments/bench_inverse.py, a
  held-out view relit: ``light.rows`` of experiments/results/bench_inverse.json), at the
  price of a worse fit of the sky in the target's own view. With a direct sun
  (``[light] sun_mode = "direct"``) its strength is fitted too
  (``sun_strength``, RGB), at ``[light] sun_dir``, or with ``[inverse] fit_sun_dir =
  true`` at the direction recovered from the image (`shfit.inverse.light.fit_light`,
  ``sun_init = "scan"`` or ``"config"`` for the guess); ``light_sh.json`` then also
  holds ``"sun": {"dir": [x, y, z], "strength": [r, g, b]}`` and ``invert.json`` a
  ``sun_fit`` record (the solve, and the angle to ``[light] sun_dir``). The light is
  fitted under the config's physics (`_light_model`): the HG phase ``[scene] phase_g``,
  the direct sun, and for ``[render] bounces`` > 1 or ``"all"`` the bounce light of the
  reference's multiple-scattering grid (`shfit.app.run.setup.ms_reference_resolution`)
  as further transfer images of the view; ``invert.json`` ``model`` records which
  (``phase_g``, ``bounces``, ``sun``, and ``ms``: the grid, its time and solve).
- ``what = "density"``: ``density.npz`` and ``density.vol`` (`shfit.io.volumes.save_volume`),
  ``loss.png`` (image loss per iteration), ``checkpoint.npz`` (the optimiser's state,
  written atomically every ``checkpoint_every`` iterations; a rerun after a kill resumes
  from it, a finished run's checkpoint is kept so a rerun only rewrites the outputs);
- both: ``images/target.png``, ``images/before.png``, ``images/after.png`` (and
  ``.exr``) at the first target's camera, ``invert.json`` (what was run, errors of the
  before and after renders against the target, for the light also over the pixels the
  cloud covers, timings), ``config.toml`` (resolved).

Every file is written atomically. Bad input (no target, a missing or unreadable target,
a target whose size is not the camera's, a count of ``origins`` that is not the count of
targets, ``fit_sun_dir`` without a direct sun, with ``what = "density"`` or with
bounces) is a
`shfit.app.config.ConfigError` naming the key or file: exit status 2.
"""

from __future__ import annotations

import hashlib
import io
import math
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from shfit.app.cache import to_json
from shfit.app.config import Config, ConfigError, config_to_toml
from shfit.app.run import build_camera, build_light, build_scene
from shfit.app.run.setup import RunSetup, ms_reference_resolution
from shfit.core.metrics import image_metrics
from shfit.core.volume import Volume
from shfit.fields.base import Exact
from shfit.fields.multiscatter import bounces_transfer
from shfit.inverse import (
    DEFAULT_TRANSFER_RESOLUTION,
    DensityState,
    bounce_images,
    fit_density,
    fit_light,
    forward_image,
    sun_channel_image,
    transfer_grid,
    with_sun_channel,
)
from shfit.io.images import read_exr, write_exr, write_png
from shfit.io.volumes import atomic_write, save_volume
from shfit.render.image import Camera, render_image, transfer_images
from shfit.scene.lighting import pixel_directions, project_sh, sh_radiance
from shfit.transport.sun import Sun

__all__ = ["run_invert", "load_targets", "CHECKPOINT"]

#: The density run's checkpoint file (in the output folder).
CHECKPOINT = "checkpoint.npz"
#: A pixel "shows the cloud" when its ray's transmittance is below this: the light
#: run's ``cloud_rel_mse_*`` are over those pixels (the in-scattered light, where the
#: background a few SH bands cannot match counts for less than half).
CLOUD_T_FAR = 0.5


def load_targets(cfg: Config) -> tuple[list[Camera], list[np.ndarray], list[Path]]:
    """The ``[inverse]`` targets with their cameras; `ConfigError` on bad input."""
    ic = cfg.inverse
    src = cfg.source
    names = (ic.target,) if isinstance(ic.target, str) else tuple(ic.target)
    if not names or not all(names):
        raise ConfigError(f"{src}: [inverse] target: required (one EXR path, or a list)")
    for key in ("learning_rate", "init_density"):
        if not getattr(ic, key) > 0:
            raise ConfigError(f"{src}: [inverse] {key}: must be > 0; got"
                              f" {getattr(ic, key)!r}")
    if ic.fit_sun_dir and ic.what != "light":
        raise ConfigError(f"{src}: [inverse] fit_sun_dir: only with what = 'light'; got"
                          f" what = {ic.what!r}")
    if ic.fit_sun_dir and cfg.light.sun_mode != "direct":
        raise ConfigError(f"{src}: [inverse] fit_sun_dir: needs [light] sun_mode = 'direct'"
                          f" (a directional sun to recover); got {cfg.light.sun_mode!r}")
    if ic.fit_sun_dir and cfg.render.scatters:
        raise ConfigError(f"{src}: [inverse] fit_sun_dir: not with [render] bounces ="
                          f" {cfg.render.bounces!r} (the bounce light's sun channel is of"
                          " one direction); recover the direction with bounces = 1, then"
                          " fit the light at [light] sun_dir with the bounces")
    paths = [cfg.resolve_path(p) for p in names]
    if ic.what == "light" and len(paths) != 1:
        raise ConfigError(f"{src}: [inverse] target: what = 'light' takes one image;"
                          f" got {len(paths)}")
    base = build_camera(cfg)
    if ic.origins:
        if len(ic.origins) != len(paths):
            raise ConfigError(f"{src}: [inverse] origins: {len(ic.origins)} origins for"
                              f" {len(paths)} targets (one camera origin per target)")
        try:
            cams = [Camera(o, base.target, fov=base.fov, width=base.width,
                           height=base.height) for o in ic.origins]
        except ValueError as e:
            raise ConfigError(f"{src}: [inverse] origins: {e}") from None
    elif len(paths) == 1:
        cams = [base]
    else:
        raise ConfigError(f"{src}: [inverse] origins: required for {len(paths)} targets"
                          " (one camera origin per target)")
    images = []
    for p, cam in zip(paths, cams, strict=True):
        if not p.is_file():
            raise ConfigError(f"{src}: [inverse] target {p}: no such file")
        img = read_exr(p)
        if img.shape[:2] != (cam.height, cam.width):
            raise ConfigError(f"{src}: [inverse] target {p}: image is {img.shape[1]}x"
                              f"{img.shape[0]} but [camera] width x height is"
                              f" {cam.width}x{cam.height}")
        if not np.all(np.isfinite(img[..., :3])):
            raise ConfigError(f"{src}: [inverse] target {p}: contains NaN or infinite"
                              " values")
        images.append(np.asarray(img[..., :3], np.float32))
    return cams, images, paths


def _write_npz(path: Path, arrays: dict) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write(path, buf.getvalue())


def _write_image(images_dir: Path, name: str, img) -> None:
    write_exr(images_dir / f"{name}.exr", np.asarray(img, np.float32))
    write_png(images_dir / f"{name}.png", np.asarray(img, np.float32))


def _loss_plot(path: Path, loss, schedule) -> None:
    import matplotlib  # slow to import: only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # (with matplotlib above)

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    ax.semilogy(np.arange(1, len(loss) + 1), loss, lw=1.5)
    start = 0
    for res, n in schedule:
        ax.axvline(start + 0.5, color="0.8", lw=0.8)
        ax.text(start + 1, max(loss), f"{res}\u00b3", fontsize=7, va="top")
        start += n
    ax.set_xlabel("iteration")
    ax.set_ylabel("image loss (MSE)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write(path, buf.getvalue())


def _masked_rel_mse(img, ref, mask) -> float:
    """``sum |img - ref|^2 / sum |ref|^2`` over the pixels of ``mask`` (NaN if none)."""
    if not np.any(mask):
        return math.nan
    d = np.asarray(img, np.float64)[mask] - np.asarray(ref, np.float64)[mask]
    r = np.asarray(ref, np.float64)[mask]
    return float(np.sum(d * d) / max(np.sum(r * r), np.finfo(np.float64).tiny))


def _config_hash(toml_text: str) -> str:
    body = "\n".join(ln for ln in toml_text.splitlines() if not ln.startswith("# "))
    return hashlib.sha256(body.encode()).hexdigest()[:16]


def run_invert(cfg: Config, out, *, echo: bool = True) -> dict:
    """Run ``cfg``'s ``[inverse]`` section into the folder ``out`` (module docstring).

    Returns the ``invert.json`` record.
    """
    out = Path(out)
    cams, images, paths = load_targets(cfg)  # bad input first, before any work
    toml_text = config_to_toml(cfg)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "config.toml", toml_text)
    (out / "images").mkdir(exist_ok=True)
    _write_image(out / "images", "target", images[0])
    if cfg.inverse.what == "light":
        record = _invert_light(cfg, out, cams[0], images[0], echo)
    else:
        record = _invert_density(cfg, out, cams, images, _config_hash(toml_text), echo)
    record.update(what=cfg.inverse.what, targets=[str(p) for p in paths])
    atomic_write(out / "invert.json", to_json(record) + "\n")
    if echo:
        print(f"shfit invert: wrote {out}")
    return record


def _light_model(cfg: Config, cam: Camera, echo) -> dict:
    """The forward model of the light fit, the config's physics: the exact-SH transfer
    images of the view (with the direct sun's channel), the phase ``[scene] phase_g``
    and, for ``[render] bounces`` > 1 or ``"all"``, the bounce light's transfer images
    (`shfit.inverse.bounce_images` of the reference's grid, as `shfit run` renders its
    reference: `shfit.app.run.bounces.stage_multiple_scattering`)."""
    setup = RunSetup.from_config(cfg, probes=False)
    vol, sun, bands = setup.volume, setup.sun, cfg.sh.bands
    t0 = time.perf_counter()
    field = Exact(vol, bands, cfg.visibility.directions)
    ti = transfer_images(vol, field, cam, sun=sun)
    model = dict(vol=vol, sun=sun, field=field, ti=ti, extra=(), phase_g=setup.phase_g,
                 transfer_images_s=time.perf_counter() - t0, bounces=cfg.render.bounces)
    rc = cfg.render
    if rc.scatters:
        t0 = time.perf_counter()
        res = ms_reference_resolution(cfg, vol)
        b = bounces_transfer(vol, res, bands, rc.bounces, phase_g=setup.phase_g,
                             sun_dir=None if sun is None else sun.direction,
                             solver=rc.ms_solver, tol=rc.ms_tol, max_iter=rc.ms_max_iter,
                             **setup.transfer_kw)
        if b.solve is not None and not b.solve.converged:
            print(f"shfit invert: warning: the bounces' solve stopped at residual"
                  f" {b.solve.residual:.3g} > [render] ms_tol {rc.ms_tol:g} after"
                  f" {b.solve.sweeps} sweeps ([render] ms_max_iter)")
        model["extra"] = bounce_images(vol, b, cam, phase_g=setup.phase_g, sun=sun)
        model["ms"] = dict(grid=list(res), seconds=time.perf_counter() - t0,
                           solve=None if b.solve is None else b.solve.as_dict())
        if echo:
            print(f"light: bounces {rc.bounces!r} on a {res[0]}x{res[1]}x{res[2]} grid in"
                  f" {model['ms']['seconds']:.1f} s")
    return model


def _invert_light(cfg: Config, out: Path, cam: Camera, target, echo) -> dict:
    bands = cfg.sh.bands
    m = _light_model(cfg, cam, echo)
    vol, sun, field, ti, extra, g = (m["vol"], m["sun"], m["field"], m["ti"], m["extra"],
                                     m["phase_g"])
    t_ti = m["transfer_images_s"]
    t0 = time.perf_counter()
    weights = None
    if cfg.inverse.pixel_weights == "coverage":
        weights = (1.0 - np.asarray(ti.t_far, np.float64)) ** 2
        if not np.any(weights > 0):
            raise ConfigError(f"{cfg.source}: [inverse] pixel_weights = 'coverage': the"
                              " cloud covers no pixel of the camera; use 'all'")
    fit_dir = cfg.inverse.fit_sun_dir
    if fit_dir:  # the guess: the scan's best direction, or the config's sun
        sun_guess = sun.direction if cfg.inverse.sun_init == "config" else None
    else:
        sun_guess = None if sun is None else sun.direction
    fit = fit_light(target, vol, ti, cam, bands=bands, weights=weights, sun_dir=sun_guess,
                    phase_g=g, fit_sun_dir=fit_dir,
                    sun_step=field.step if fit_dir else None, extra_images=extra)
    t_fit = time.perf_counter() - t0
    sh = np.asarray(fit.light_sh, np.float64)
    doc = dict(bands=bands, sh=sh.tolist(), cond=fit.cond, ridge=fit.ridge,
               residual=fit.residual)
    if fit.sun_strength is not None:
        doc["sun_strength"] = np.asarray(fit.sun_strength, np.float64).tolist()
        # the sun as fitted: its direction (towards the sun; recovered with
        # fit_sun_dir, else the config's) and its RGB irradiance
        doc["sun"] = dict(dir=np.asarray(fit.sun_dir, np.float64).tolist(),
                          strength=doc["sun_strength"])
    atomic_write(out / "light_sh.json", to_json(doc) + "\n")
    H = cfg.light.map_height
    dirs = jnp.asarray(pixel_directions(H, 2 * H), jnp.float32)
    write_exr(out / "light.exr", np.asarray(sh_radiance(jnp.asarray(sh, jnp.float32), dirs)))
    guess = project_sh(build_light(cfg), bands)
    before = forward_image(ti, guess, phase_g=g, sun=sun, extra_images=extra)
    ti_after = ti
    if fit_dir:  # the sun's channel at the recovered direction
        ti_after = with_sun_channel(ti, sun_channel_image(vol, cam, np.asarray(fit.sun_dir),
                                                          step=field.step))
    after = forward_image(ti_after, fit.light_sh, phase_g=g, extra_images=extra,
                          sun=None if sun is None else Sun(
                              np.asarray(fit.sun_dir, np.float64),
                              np.maximum(fit.sun_strength, 0.0)))
    _write_image(out / "images", "before", before)
    _write_image(out / "images", "after", after)
    cloud = np.asarray(ti.t_far) < CLOUD_T_FAR  # pixels the cloud covers
    # the forward model the fit used: the config's physics (never a silent other one)
    model = dict(phase_g=g, bounces=m["bounces"], sun=None if sun is None else "direct",
                 transfer="exact_sh", directions=cfg.visibility.directions)
    if "ms" in m:
        model["ms"] = m["ms"]
    rec = dict(bands=bands, pixel_weights=cfg.inverse.pixel_weights, cond=fit.cond,
               model=model,
               ridge=fit.ridge, residual=fit.residual,
               before=image_metrics(before, target), after=image_metrics(after, target),
               cloud_pixels=int(cloud.sum()),
               cloud_rel_mse_before=_masked_rel_mse(before, target, cloud),
               cloud_rel_mse_after=_masked_rel_mse(after, target, cloud),
               transfer_images_s=t_ti, fit_s=t_fit)
    if fit.sun_fit is not None:
        sf = fit.sun_fit
        sd = np.asarray(fit.sun_dir, np.float64)
        rec["sun_fit"] = dict(dir=sd.tolist(), strength=doc["sun_strength"],
                              init_dir=list(sf.init_dir), init_rule=sf.init_rule,
                              num_steps=sf.num_steps, result=sf.result,
                              residual_init=sf.residual_init, residual=sf.residual,
                              moved_deg=sf.moved_deg, sigma_min=sf.sigma_min,
                              wall_s=sf.wall_s,
                              angle_to_config_deg=_angle_deg(sd, sun.direction))
    if echo:
        print(f"light: {bands} bands, phase g = {g:g}, bounces {m['bounces']!r},"
              f" cond {fit.cond:.3g}, residual {fit.residual:.3g};"
              f" against the target: FLIP {rec['before']['flip']:.4f} (before) ->"
              f" {rec['after']['flip']:.4f} (after), rel. MSE on the cloud's"
              f" {rec['cloud_pixels']} pixels {rec['cloud_rel_mse_before']:.3g} ->"
              f" {rec['cloud_rel_mse_after']:.3g}")
        if fit.sun_fit is not None:
            f = rec["sun_fit"]
            print(f"sun: direction {np.round(f['dir'], 4).tolist()} ({f['init_rule']} guess,"
                  f" moved {f['moved_deg']:.2f} deg in {f['num_steps']} steps, {f['result']});"
                  f" {f['angle_to_config_deg']:.3f} deg from [light] sun_dir; strength"
                  f" {np.round(f['strength'], 4).tolist()}")
    return rec


def _angle_deg(a, b) -> float:
    """Angle between two directions in degrees (float64, atan2: exact near 0)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def _invert_density(cfg: Config, out: Path, cams, images, chash: str, echo) -> dict:
    ic = cfg.inverse
    scene = build_scene(cfg).volume
    env = build_light(cfg)
    bands = cfg.sh.bands
    ckpt = out / CHECKPOINT
    state = None
    if ckpt.is_file():
        with np.load(ckpt) as a:
            if str(a["config_hash"]) == chash:
                state = DensityState.from_arrays(a)
        if state is None and echo:
            print(f"density: {ckpt} is of another config; starting afresh")
        elif echo:
            print(f"density: resuming from {ckpt} ({len(state.loss)} iterations done)")

    every = ic.checkpoint_every

    def on_iteration(st: DensityState):
        n = len(st.loss)
        if n % every == 0 or n == ic.iterations:
            _write_npz(ckpt, dict(st.to_arrays(), config_hash=np.array(chash)))
        if echo and (n % 10 == 0 or n == ic.iterations):
            print(f"density: iteration {n}/{ic.iterations} loss {st.loss[-1]:.4g}")

    albedo = cfg.scene.albedo if isinstance(cfg.scene.albedo, float) \
        else tuple(cfg.scene.albedo)
    fit = fit_density(list(zip(cams, images, strict=True)), env,
                      bbox=(scene.bbox_min, scene.bbox_max), resolution=ic.resolution,
                      iterations=ic.iterations, learning_rate=ic.learning_rate,
                      sigma_scale=cfg.scene.sigma_scale, albedo=albedo, bands=bands,
                      init_density=ic.init_density,
                      transfer_directions=cfg.visibility.directions,
                      state=state, on_iteration=on_iteration)
    vol = fit.volume
    save_volume(out / "density.npz", vol)
    save_volume(out / "density.vol", vol)
    _loss_plot(out / "loss.png", fit.loss, fit.schedule)
    start = Volume(np.full(vol.shape, ic.init_density, np.float32), vol.bbox_min,
                   vol.bbox_max, vol.sigma_scale, vol.albedo)

    def view(v):  # the fit's own forward model (its transfer grid, the first camera)
        res = min(v.shape[0], DEFAULT_TRANSFER_RESOLUTION)
        field = transfer_grid(v, res, bands, directions=cfg.visibility.directions)
        return render_image(v, field, env, cams[0])

    before, after = view(start), view(vol)
    _write_image(out / "images", "before", before)
    _write_image(out / "images", "after", after)
    rec = dict(resolution=ic.resolution, iterations=ic.iterations,
               learning_rate=ic.learning_rate, schedule=fit.schedule,
               loss=fit.loss.tolist(), seconds=fit.seconds.tolist(),
               time_per_iteration_s=fit.time_per_iteration, final_loss=fit.final_loss,
               before=image_metrics(before, images[0]), after=image_metrics(after, images[0]))
    if scene.shape == vol.shape:  # the configured scene may be the one that made the targets
        d, t = np.asarray(vol.density, np.float64), np.asarray(scene.density, np.float64)
        rec["density_rel_l2_vs_scene"] = float(np.linalg.norm(d - t) / np.linalg.norm(t)) \
            if np.any(t) else math.nan
    if echo:
        print(f"density: loss {fit.loss[0]:.4g} -> {fit.final_loss:.4g},"
              f" {fit.time_per_iteration:.3f} s/iteration")
    return rec
