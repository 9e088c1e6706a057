"""A run's output folder: its check, the images, ``metrics.json`` and the summary.

- `stage_write`: each method's image error against the reference, its EXR / PNG (and
  FLIP map), the gallery, and ``metrics.json`` last and atomically (the schema in
  docs/design.md), so a folder with one is a finished run;
- `summary_table`: the Markdown table ``shfit run`` prints;
- `scene_note`: one line on what was done to a file volume (normalised, resampled);
- `loaded_note`: what a file scene loaded (shape, voxel size, occupancy) and the run's
  estimate (`shfit.app.estimate`).
"""

from __future__ import annotations

import os
import platform
from io import BytesIO
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from shfit.app.cache import format_bytes, to_json
from shfit.app.plots import gallery
from shfit.app.run.setup import ExperimentError, RunSetup
from shfit.core import metrics as metrics
from shfit.io.images import write_exr, write_png
from shfit.io.volumes import atomic_write
from shfit.scene.scenes import Scene

__all__ = ["stage_write", "summary_table", "scene_note", "loaded_note"]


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
        N = setup.cfg.render.bounces
        s += ("; every bounce (converged: (I - K) u = K t solved to the relative residual"
              f" {setup.cfg.render.ms_tol:g} by {setup.cfg.render.ms_solver})"
              if N == "all" else f"; bounces 2..{N}")
        s += (f" from the dense multiple-scattering grid at {r} (twice the methods' grid,"
              " at most the volume's voxels; shfit.fields.multiscatter)")
        if setup.phase_g > 0:
            s += (f", by the similarity relation (bounces 2..N in the reduced medium"
                  f" sigma_t - g sigma_s, (1 - g) sigma_s with g = {setup.phase_g} and the"
                  " isotropic phase, its forward-scattered direct light shaded with HG)")
        elif setup.phase_g < 0:
            s += ", bounces 2..N with the isotropic phase (g < 0: no similarity scaling)"
    return s


def _solve_record(solves: dict | None) -> dict:
    """For ``bounces = "all"``: each grid's solve (`shfit.fields.msolve.SolveInfo`), and
    the reference's ``iterations`` and ``residual`` at the top (docs/design.md,
    metrics.json)."""
    if not solves:
        return {}
    ref = solves["reference"]
    return dict(iterations=ref["iterations"], residual=ref["residual"], solve=solves)


def _ms_approximation(g: float) -> str:
    """How bounces 2..N treat the phase (metrics.json ``multiple_scattering``)."""
    if g == 0:
        return "exact (isotropic phase)"
    if g > 0:
        return ("similarity relation (delta-Eddington): reduced medium, isotropic diffuse"
                " bounces, forward part shaded with HG")
    return "isotropic phase for bounces 2..N (g < 0: no similarity scaling)"


def bare_march_floor(setup: RunSetup) -> dict:
    """``metrics.json``'s ``render``: the floor every method's render pays, the bare
    march (`shfit.render.image.bare_march`: the same rays, step, occupancy and early
    termination with no field) at the run's camera, timed as the cheap methods'
    ``render_s`` are (a first call, then one compiled call): ``bare_march_s`` and
    ``bare_march_compile_s``."""
    from shfit._internal.timing import timed
    from shfit.render import image as render

    _, run_s, comp_s = timed(lambda: render.bare_march(setup.volume, setup.camera,
                                                       **setup.render_kw), repeat=True)
    return dict(bare_march_s=run_s, bare_march_compile_s=comp_s)


def stage_write(out: Path, setup: RunSetup, results: dict, images: dict,
                wall_s: float, extra=None) -> dict:
    """Image errors, images, gallery and ``metrics.json`` (last); returns the metrics.

    ``extra``: a callable returning keys added to the record just before it is written
    (`shfit.app.run.run_experiment`'s ``stages``, ``peak_rss_bytes`` and ``estimate``,
    measured up to that moment)."""
    floor = bare_march_floor(setup)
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
                          approximation=_ms_approximation(setup.phase_g),
                          **_solve_record(setup.ms.solves)),
                      sun=None if setup.sun is None else dict(
                          direction=np.asarray(setup.sun.direction).tolist(),
                          irradiance=np.asarray(setup.sun.irradiance).tolist())),
        image=dict(width=setup.camera.width, height=setup.camera.height),
        render=floor,
        probes=int(setup.probes.shape[0]),
        methods=results,
        machine=_machine(),
        wall_s=wall_s,
    )
    if extra is not None:
        record.update(extra())
    atomic_write(out / "metrics.json", to_json(record))
    return record


def scene_note(scene: Scene) -> str | None:
    """One line on what was done to a file volume (`shfit.app.run.setup.build_scene`:
    turned y-up to z-up, box normalised, resampled), naming the file, its voxels and box
    before and after; None for a procedural scene or a file used as it is.
    `shfit.app.run.run_experiment` prints it (with ``echo`` or ``progress``)."""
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


def loaded_note(scene: Scene, estimate=None) -> str | None:
    """Two lines on a file scene (None for a procedural one): its shape as rendered, the
    voxel size in world units of the (normalised) box and the file's own, the occupied
    voxels (fraction and count), and ``estimate``'s peak memory and stage times
    (`shfit.app.estimate.Estimate.summary`). `shfit.app.run.run_experiment` prints it
    after the scene stage (with ``echo`` or ``progress``)."""
    p = scene.params
    if "original_shape" not in p:
        return None
    vol = scene.volume

    def vec(v):
        v = np.asarray(v, np.float64)
        return f"{v[0]:.4g}" if np.allclose(v, v[0]) else " x ".join(f"{x:.4g}" for x in v)

    own = ((np.asarray(p["original_bbox_max"], np.float64)
            - np.asarray(p["original_bbox_min"], np.float64))
           / np.maximum(np.asarray(p["original_shape"], np.float64), 1))
    n = int(np.prod(vol.shape))
    occupied = (estimate.occupied_voxels if estimate is not None
                and estimate.occupied_voxels is not None
                else int(np.count_nonzero(np.asarray(vol.density) > 0)))
    kept = "its own voxels" if not (isinstance(p.get("resampled"), int)
                                    and p["resampled"] > 0) else "resampled"
    line = (f"loaded {Path(p['path']).name}: {'x'.join(map(str, vol.shape))} voxels ({kept}),"
            f" voxel {vec(vol.voxel_size)} world units (the file's {vec(own)}),"
            f" occupied {100 * occupied / max(n, 1):.3g}% ({occupied:,} voxels)")
    return line if estimate is None else line + "\n" + estimate.summary()


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def summary_table(metrics: dict) -> str:
    """A Markdown table: method, storage, precompute, render (and as a multiple of the
    bare march, ``render.bare_march_s``), compile, field error, PSNR, FLIP."""
    bare = (metrics.get("render") or {}).get("bare_march_s")
    rows = ["| method | storage | precompute s | render s | x bare march | compile s |"
            " field rel RMS | PSNR dB | FLIP |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, m in metrics["methods"].items():
        im = m.get("image", {})
        r = m.get("render_s")
        times = None if r is None or not bare else r / bare
        rows.append(
            f"| {name} | {format_bytes(m.get('storage_bytes'))}"
            f" | {_fmt(m.get('precompute_s'), '.2f')} | {_fmt(r, '.3f')}"
            f" | {_fmt(times, '.2f')} | {_fmt(m.get('compile_s'), '.2f')}"
            f" | {_fmt(m.get('field_rel_rms'), '.4f')} | {_fmt(im.get('psnr_db'), '.2f')}"
            f" | {_fmt(im.get('flip'), '.4f')} |")
    return "\n".join(rows)
