"""The relighting page: one self-contained WebGL2 HTML file of a run's transfer images.

Relighting is what SH transfer buys: a fixed view is ``albedo * (P @ l) + T_far L_bg(d)``
(`shfit.render.image.relight`), one ``(H·W × K) @ (K × 3)`` product. `write_viewer` writes one
HTML file (no network, no server: it opens from a ``file://`` URL) holding a run's
transfer images as float16 and a fragment shader that computes that sum per pixel, with
controls for the light (`shfit.app.viewer.light`: what the page sums, its light and
background), filled into ``viewer_template.html`` beside this module. See
docs/design.md (command line and outputs); the run directory it reads is
`shfit.app.viewer.store`'s. A map larger than `ENV_MAX_HEIGHT` rows is box-filtered down
for the page.

Tone map (`tonemap`, the shader's is the same): ``x · 2^exposure``, clamped to [0, 1],
the sRGB transfer function (`shfit.io.images.srgb_oetf`), 8 bits rounded to nearest.
"""

from __future__ import annotations

import base64
import html
import json
import math
import sys
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np

from shfit.io.images import srgb_oetf
from shfit.io.volumes import atomic_write

from .light import light_basis
from .orbit import (
    ORBIT_KEY,
    load_orbit_method,
    load_orbit_volume,
    orbit_methods,
    orbit_payload,
    save_orbit,
)
from .store import (
    REFERENCE,
    TRANSFER_DIR,
    RunLight,
    ViewerError,
    _check_images,
    _check_sh,
    _read_metrics,
    best_method,
    load_light,
    load_transfer_images,
    run_methods,
    run_transfer_images,
    save_run_transfer,
)

__all__ = [
    "VIEWER_FILE",
    "ENV_MAX_HEIGHT",
    "tonemap",
    "viewer_html",
    "write_viewer",
    "write_run_viewer",
]

#: Default page name, beside ``gallery.png`` in ``RUN_DIR/images``.
VIEWER_FILE = "viewer.html"
#: Largest finite float16 value; larger data cannot be stored in the page.
_F16_MAX = 65504.0
#: Stored arrays are scaled by a power of two so their largest magnitude lands at or
#: below this (exact scaling; keeps small coefficients out of float16's subnormals).
_F16_TARGET = 16384.0

_PAYLOAD_FORMAT = "shfit-viewer/1"
_TEMPLATE = "viewer_template.html"
_DATA_MARK = "/*SHFIT_DATA*/"
_TITLE_MARK = "<!--SHFIT_TITLE-->"

#: Largest environment map the page holds (rows; columns twice that): larger maps are
#: box-filtered down by an integer factor (`_page_env_map`).
ENV_MAX_HEIGHT = 512


def tonemap(img, exposure: float = 0.0) -> np.ndarray:
    """Linear HDR ``(..., 3)`` to 8-bit sRGB: ``x · 2^exposure``, clamp to [0, 1], sRGB
    transfer function, ``round(255 v)``. The page's shader does exactly this."""
    x = np.clip(np.asarray(img, np.float64) * 2.0 ** float(exposure), 0.0, 1.0)
    return np.round(255.0 * srgb_oetf(x)).astype(np.uint8)


def _page_env_map(m: np.ndarray) -> np.ndarray:
    """``m`` box-filtered by the smallest integer factor that brings it to at most
    `ENV_MAX_HEIGHT` rows (rows and columns cropped to a multiple of it)."""
    H, W = m.shape[:2]
    f = -(-H // ENV_MAX_HEIGHT)
    if f <= 1:
        return m
    h, w = H // f, W // f
    return m[: h * f, : w * f].reshape(h, f, w, f, 3).mean(axis=(1, 3))


def _f16_b64(a: np.ndarray, where: str, *, scale: bool) -> tuple[str, float]:
    """float16 bytes (little-endian) as base64, with the power-of-two factor applied."""
    a = np.asarray(a, np.float64)
    if not np.all(np.isfinite(a)):
        raise ViewerError(f"{where}: holds NaN/Inf values")
    peak = float(np.max(np.abs(a))) if a.size else 0.0
    f = 1.0
    if scale and peak > 0:
        f = 2.0 ** math.floor(math.log2(_F16_TARGET / peak))
    if peak * f > _F16_MAX:
        raise ViewerError(f"{where}: values up to {peak:.4g} do not fit float16")
    b = (a * f).astype("<f2").tobytes()
    return base64.b64encode(b).decode("ascii"), f


def _pack_layers(t: np.ndarray) -> np.ndarray:
    """``(H, W, C)`` -> ``(ceil(C/4), H, W, 4)`` zero-padded (texture-array layers)."""
    H, W, C = t.shape
    n = -(-C // 4)
    p = np.zeros((H, W, 4 * n), t.dtype)
    p[..., :C] = t
    return p.reshape(H, W, n, 4).transpose(2, 0, 1, 3)


def _rgba(a: np.ndarray) -> np.ndarray:
    out = np.zeros(a.shape[:2] + (4,), np.float64)
    out[..., : a.shape[2]] = a
    return out


def _method_info(m: dict) -> dict:
    keep = {}
    for k in ("storage_bytes", "precompute_s", "render_s", "model", "degree", "samples"):
        if k in m:
            keep[k] = m[k]
    img = m.get("image") if isinstance(m.get("image"), dict) else {}
    for k in ("flip", "psnr_db", "rel_mse"):
        if k in img:
            keep[k] = img[k]
    return keep



def _method_entry(name: str, im, first: str, size: tuple, sh: np.ndarray, light: RunLight,
                  metrics: dict) -> dict:
    """One method's part of the page's payload: its light basis (or the reference's RGB)
    and ``T_far`` as float16 base64, its sun image, its figures from ``metrics``."""
    arrs = dict(transfer=np.asarray(im.transfer), t_far=np.asarray(im.t_far),
                dirs=np.asarray(im.dirs), albedo=np.asarray(im.albedo))
    _check_images(arrs, f"method {name!r}")
    has_sun = bool(getattr(im, "has_sun", False))
    C = arrs["transfer"].shape[2] - int(has_sun)
    if arrs["t_far"].shape != size:
        raise ViewerError(f"method {name!r}: image {arrs['t_far'].shape} differs from"
                          f" {first!r} {size}")
    sun_img = None
    if name == REFERENCE:
        if C != 3 or has_sun:
            raise ViewerError(f"method 'reference': expected RGB transfer (C = 3);"
                              f" got C = {arrs['transfer'].shape[2]}")
        basis = arrs["transfer"]
    elif C > sh.shape[0] or int(round(math.sqrt(C))) ** 2 != C:
        raise ViewerError(f"method {name!r}: {C} SH channels, but the light has"
                          f" {sh.shape[0]} coefficients")
    else:
        if has_sun and light.sun_dir is None:
            raise ViewerError(f"method {name!r} has a sun channel but the run's light"
                              " has no direct sun (sun_dir)")
        basis, sun_img = light_basis(im, phase_g=light.phase_g, sun_dir=light.sun_dir)
    tb64, tscale = _f16_b64(_pack_layers(basis), f"method {name!r} transfer", scale=True)
    fb64, _ = _f16_b64(_rgba(arrs["t_far"][..., None]), f"method {name!r} t_far",
                       scale=False)
    entry = dict(name=name, kind="rgb" if name == REFERENCE else "sh", channels=C,
                 layers=-(-C // 4), transfer=tb64, transfer_scale=tscale, t_far=fb64,
                 albedo=np.asarray(im.albedo, np.float64).tolist(), sun=None)
    if sun_img is not None:
        b64, f = _f16_b64(_rgba(sun_img), f"method {name!r} sun image", scale=True)
        entry["sun"] = dict(data=b64, scale=f)
    mi = metrics.get("methods", {}).get(name, {}) if isinstance(metrics, dict) else {}
    entry["info"] = _method_info(mi) if isinstance(mi, dict) else {}
    return entry


def _fill_template(title: str, payload: dict) -> str:
    """The page: the template with its title and JSON payload filled in."""
    data = json.dumps(payload, separators=(",", ":")).replace("</", "<\\/")
    template = resources.files("shfit.app.viewer").joinpath(_TEMPLATE).read_text(
        encoding="utf-8")
    if _DATA_MARK not in template or _TITLE_MARK not in template:
        raise RuntimeError(f"shfit/app/viewer/{_TEMPLATE} lacks its placeholders (broken"
                           " install)")
    return template.replace(_TITLE_MARK, html.escape(title)).replace(_DATA_MARK, data)


def viewer_html(images: dict, light, *, metrics: dict | None = None,
                initial: str | None = None, title: str = "shfit viewer",
                sun: dict | None = None, orbit: tuple | None = None,
                notes: list | None = None) -> str:
    """The page's HTML for in-memory transfer images.

    Args:
        images: ``{method name: TransferImages}`` of one view; SH methods have
            ``C = K`` channels (``K + 1`` with a sun channel; ``K <= light.sh.shape[0]``),
            ``"reference"`` ``C = 3``.
        light: the run's `RunLight` (or just its ``(K, 3)`` SH light: isotropic, no
            direct sun, no environment background).
        metrics: the run's ``metrics.json`` (figures shown beside the method switch).
        initial: the method shown first (default `best_method`).
        title: the page title.
        sun: initial controls of the page's added sun lobe (``azimuth_deg``,
            ``elevation_deg``, ``size_deg``).
        orbit: ``(OrbitVolume, [OrbitMethod, ...])`` for the page's orbit mode
            (`shfit.app.viewer.orbit`), or None (relighting of the one view only).
        notes: a list that receives the notices of packing the orbit data (grids
            downsampled to fit the page).

    Returns:
        One self-contained HTML document (float16 base64 data, no external resources).
    """
    if not isinstance(light, RunLight):
        light = RunLight(np.asarray(light, np.float64))
    sh = np.asarray(light.sh, np.float64)
    _check_sh(sh, "viewer_html(light=...)")
    if not images:
        raise ViewerError("viewer_html: no transfer images given")
    metrics = metrics or {}
    names = sorted(images, key=lambda n: (n == REFERENCE, n))
    first = images[names[0]]
    H, W = np.asarray(first.t_far).shape
    dirs = np.asarray(first.dirs)
    albedo = np.asarray(first.albedo, np.float64)
    methods = [_method_entry(name, images[name], names[0], (H, W), sh, light, metrics)
               for name in names]
    dirs_b64, _ = _f16_b64(_rgba(dirs), "dirs", scale=False)
    bg = None
    if light.env_map is not None:
        m = _page_env_map(np.asarray(light.env_map, np.float64))
        b64, f = _f16_b64(_rgba(m), "environment map", scale=True)
        bg = dict(data=b64, scale=f, height=int(m.shape[0]), width=int(m.shape[1]))
    if initial is None:
        initial = best_method(metrics, names)
    if initial not in names:
        raise ViewerError(f"initial method {initial!r} is not among {', '.join(names)}")
    s = {"azimuth_deg": 0.0, "elevation_deg": 45.0, "size_deg": 3.0}
    s.update(sun or {})
    direct = None
    if light.sun_dir is not None:
        direct = dict(dir=np.asarray(light.sun_dir, np.float64).tolist(),
                      irradiance=np.asarray(light.sun_irradiance, np.float64).tolist())
    payload = dict(format=_PAYLOAD_FORMAT, title=title, width=int(W), height=int(H),
                   light_sh=sh.tolist(), albedo=albedo.tolist(), dirs=dirs_b64,
                   env_map=bg, initial=initial, methods=methods, sun=s,
                   phase_g=float(light.phase_g), direct_sun=direct,
                   scene=(metrics.get("scene") if isinstance(metrics, dict) else None),
                   orbit=None)
    if orbit is not None:
        vol, oms = orbit
        payload["orbit"], raised = orbit_payload(vol, oms, light)
        if notes is not None:
            notes.extend(raised)
    return _fill_template(title, payload)


def _sun_from_config(run_dir: Path) -> dict | None:
    """Initial sun controls from the run's resolved ``config.toml`` ``[light]``."""
    path = run_dir / "config.toml"
    try:
        light = tomllib.loads(path.read_text()).get("light", {})
        d = np.asarray(light.get("sun_dir"), np.float64)
        if d.shape != (3,) or np.linalg.norm(d) == 0:
            return None
    except (OSError, ValueError, TypeError):
        return None
    d = d / np.linalg.norm(d)
    out = {"azimuth_deg": math.degrees(math.atan2(d[1], d[0])),
           "elevation_deg": math.degrees(math.asin(float(np.clip(d[2], -1, 1))))}
    size = light.get("sun_size_deg")
    if isinstance(size, int | float) and size > 0:
        out["size_deg"] = float(size)
    return out


def write_viewer(run_dir, out_html=None, method: str | None = None) -> Path:
    """Write the relighting page of a run directory.

    Args:
        run_dir: a run directory (``metrics.json`` and ``transfer/``, see the module
            docstring).
        out_html: the page to write (default ``RUN_DIR/images/viewer.html``).
        method: show only this SH method (and the reference); default: every method
            with transfer images, the best fitted one (`best_method`) first.

    Returns:
        The page's path (written atomically).

    Raises:
        ViewerError: not a run directory, no transfer images, an unknown ``method``, or
            a transfer file that does not read.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ViewerError(f"{run_dir}: not a directory")
    metrics = _read_metrics(run_dir)
    names = run_methods(run_dir)
    if not [n for n in names if n != REFERENCE]:
        raise ViewerError(f"{run_dir}: run has no transfer images ({TRANSFER_DIR}/<method>"
                          ".npz); rerun it with [output] viewer = true")
    if method is not None:
        if method == REFERENCE or method not in names:
            raise ViewerError(f"--method {method!r}: the run's relightable methods are"
                              f" {', '.join(n for n in names if n != REFERENCE)}")
        names = [n for n in names if n in (method, REFERENCE)]
    images = {n: load_transfer_images(run_dir, n) for n in names}
    light = load_light(run_dir)
    orbit = None
    in_orbit = [n for n in orbit_methods(run_dir) if n in names]
    if in_orbit:
        K = int(light.sh.shape[0])
        orbit = (load_orbit_volume(run_dir), [load_orbit_method(run_dir, n, K)
                                              for n in in_orbit])
    out = Path(out_html) if out_html is not None else run_dir / "images" / VIEWER_FILE
    scene = metrics.get("scene", {}) if isinstance(metrics.get("scene"), dict) else {}
    title = f"shfit viewer: {scene.get('name', run_dir.name)}"
    notes: list[str] = []
    page = viewer_html(images, light, metrics=metrics,
                       initial=method, title=title, sun=_sun_from_config(run_dir),
                       orbit=orbit, notes=notes)
    for line in notes:
        print(f"shfit view: {line}", file=sys.stderr)
    atomic_write(out, page)
    return out


def write_run_viewer(run_dir, setup, kept: dict) -> Path:
    """What ``shfit run`` does with ``[output] viewer = true``, after ``metrics.json``:
    the kept methods' transfer images (`run_transfer_images`) and the run's light saved
    under ``RUN_DIR/transfer/``, each kept method's orbit grids under ``RUN_DIR/orbit/``
    (``kept[ORBIT_KEY]``, `shfit.app.viewer.orbit.save_orbit`), then the page
    (`write_viewer`)."""
    kept = dict(kept)
    terms = kept.pop(ORBIT_KEY, None)
    if terms:
        save_orbit(run_dir, setup.volume, setup.camera, setup.render_step, terms)
    images = run_transfer_images(setup, kept)
    save_run_transfer(run_dir, images, setup.light_sh, setup.env, phase_g=setup.phase_g,
                      sun=setup.sun)
    return write_viewer(run_dir)
