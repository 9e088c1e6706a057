"""A run's transfer images on disk, and a self-contained WebGL2 page that relights them.

Relighting is what SH transfer buys: a fixed view is ``albedo * (P @ l) + T_far L_bg(d)``
(`shfit.render.image.relight`), one ``(H·W × K) @ (K × 3)`` product. `write_viewer` writes one
HTML file (no network, no server: it opens from a ``file://`` URL) holding a run's
transfer images as float16 and a fragment shader that computes that sum per pixel, with
controls for the light. See docs/design.md (command line and outputs).

Run directory layout (written by the experiment, read here)::

    RUN_DIR/metrics.json              methods.<name>.image.flip etc. (docs/design.md)
    RUN_DIR/transfer/<method>.npz     transfer (H, W, C), t_far (H, W), dirs (H, W, 3),
                                      albedo (3,), samples (), has_sun ()
                                      -- `save_transfer_images`
    RUN_DIR/transfer/light.npz        sh (K, 3): the run's SH light; env_map (Hm, Wm, 3):
                                      its lat-long environment (optional); phase_g ();
                                      sun_dir (3,) and
                                      sun_irradiance (3,) of a direct sun (optional)
                                      -- `save_light`

``C = K`` for SH methods (relightable; ``K + 1`` with a direct sun's transmittance
channel, ``has_sun``); the reference stores in-scattered RGB (``C = 3``,
`shfit.render.image.render_reference_images`), so it is shown under the run's own light only.

Phase and direct sun (docs/design.md, physics). With ``phase_g != 0`` each ray sees its
own effective light, still linear in the light's SH, so the page holds *light basis
images* ``B_i``, the in-scattered image of the unit light ``e_i`` (`light_basis`), and
sums ``Σ_i l_i B_i``: relighting keeps the run's phase. A direct sun's transmittance was
computed for the run's sun direction only: the page holds its image per unit irradiance
and scales its strength (not its direction). As `shfit.render.image.relight` does, the page
clamps a pixel's in-scattered light at zero (a ringing fit can sum below it) before the
background is added.

The page's light (`page_light` is its Python twin, and the browser test checks the two
agree) is the run's SH light, scaled and turned about ``+z`` by an azimuth
(`rotate_sh_z`), plus an optional sun: a von Mises-Fisher lobe of power ``strength`` per
channel and ``κ = 1/size²`` (the same lobe as `shfit.scene.lighting.sky`), projected in closed
form (`sun_sh`). Background (`page_background`): the run's environment map looked up
along each ray (bilinear, as `shfit.scene.lighting.Environment.radiance`), turned and scaled
with the light, plus the added sun's lobe; or the light's band-limited radiance
``Σ l_k Y_k(d)`` (what `relight` does with an SH light); or black. A map larger than
`ENV_MAX_HEIGHT` rows is box-filtered down for the page.

Tone map (`tonemap`, the shader's is the same): ``x · 2^exposure``, clamped to [0, 1],
the sRGB transfer function, 8 bits rounded to nearest.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import io as _io
import json
import math
import tomllib
from importlib import resources
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from shfit.core.sh import sh_basis
from shfit.io.volumes import atomic_write
from shfit.render.image import TransferImages, transfer_images
from shfit.scene.lighting import Environment
from shfit.scene.phase import effective_light, hg, phase_light
from shfit.transport.sun import Sun

__all__ = [
    "TRANSFER_DIR",
    "LIGHT_FILE",
    "REFERENCE",
    "VIEWER_FILE",
    "ViewerError",
    "save_transfer_images",
    "load_transfer_images",
    "save_light",
    "save_run_transfer",
    "run_transfer_images",
    "write_run_viewer",
    "load_light",
    "RunLight",
    "light_basis",
    "run_methods",
    "best_method",
    "tonemap",
    "srgb_oetf",
    "rotate_sh_z",
    "vmf_legendre",
    "sun_sh",
    "page_light",
    "page_background",
    "sun_lobe_radiance",
    "ENV_MAX_HEIGHT",
    "viewer_html",
    "write_viewer",
]

#: Folder of a run directory that holds the transfer images.
TRANSFER_DIR = "transfer"
#: The run's light inside `TRANSFER_DIR`.
LIGHT_FILE = "light.npz"
#: Name of the reference method (RGB transfer, fixed light).
REFERENCE = "reference"
#: Default page name, beside ``gallery.png`` in ``RUN_DIR/images``.
VIEWER_FILE = "viewer.html"
#: Largest finite float16 value; larger data cannot be stored in the page.
_F16_MAX = 65504.0
#: Stored arrays are scaled by a power of two so their largest magnitude lands at or
#: below this (exact scaling; keeps small coefficients out of float16's subnormals).
_F16_TARGET = 16384.0
#: Extra terms of the backward continued fraction in `vmf_legendre` beyond
#: ``max(bands, κ)`` (its error falls geometrically past ``l ≈ κ``).
_VMF_EXTRA_TERMS = 64

_PAYLOAD_FORMAT = "shfit-viewer/1"
_TEMPLATE = "viewer_template.html"
_DATA_MARK = "/*SHFIT_DATA*/"
_TITLE_MARK = "<!--SHFIT_TITLE-->"


class ViewerError(ValueError):
    """A run directory or transfer file that cannot be shown (names file and cause)."""


# --------------------------------------------------------------------------------------
# Run directory


def _npz_bytes(arrays: dict) -> bytes:
    buf = _io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def save_transfer_images(run_dir, name: str, images) -> Path:
    """Write a method's `shfit.render.image.TransferImages` to ``RUN_DIR/transfer/<name>.npz``.

    Atomic (temporary file, then rename). Arrays keep their dtype (float32 by default).

    Args:
        run_dir: the run directory (created if missing).
        name: method name (``"reference"``, ``"exact_sh"``, ``"dense"``, a model name).
        images: ``transfer (H, W, C)``, ``t_far (H, W)``, ``dirs (H, W, 3)``,
            ``albedo (3,)``, ``samples``.

    Returns:
        The file written.
    """
    if not name or "/" in name or name.startswith(".") or name == Path(LIGHT_FILE).stem:
        raise ViewerError(f"save_transfer_images(name={name!r}): expected a plain method"
                          f" name (not {Path(LIGHT_FILE).stem!r})")
    arrays = dict(transfer=np.asarray(images.transfer), t_far=np.asarray(images.t_far),
                  dirs=np.asarray(images.dirs), albedo=np.asarray(images.albedo),
                  samples=np.asarray(int(images.samples)),
                  has_sun=np.asarray(bool(getattr(images, "has_sun", False))))
    _check_images(arrays, f"save_transfer_images({name!r})")
    path = Path(run_dir) / TRANSFER_DIR / f"{name}.npz"
    atomic_write(path, _npz_bytes(arrays))
    return path


def _check_images(a: dict, where: str) -> None:
    t = a["transfer"]
    if t.ndim != 3 or t.shape[2] < 1:
        raise ViewerError(f"{where}: transfer must be (H, W, C); got shape {t.shape}")
    H, W, _ = t.shape
    want = {"t_far": (H, W), "dirs": (H, W, 3), "albedo": (3,)}
    for key, shape in want.items():
        if a[key].shape != shape:
            raise ViewerError(f"{where}: {key} must have shape {shape} to match transfer"
                              f" {t.shape}; got {a[key].shape}")
    for key in ("transfer", "t_far", "dirs", "albedo"):
        if not np.all(np.isfinite(a[key])):
            raise ViewerError(f"{where}: {key} holds NaN/Inf values")


def load_transfer_images(run_dir, name: str):
    """Read ``RUN_DIR/transfer/<name>.npz`` back as `shfit.render.image.TransferImages`.

    Raises:
        ViewerError: the file is missing, does not parse, lacks a key or has
            inconsistent shapes (the message names the file and the key).
    """

    path = Path(run_dir) / TRANSFER_DIR / f"{name}.npz"
    a = _read_npz(path, ("transfer", "t_far", "dirs", "albedo"))
    _check_images(a, str(path))
    samples = int(a["samples"]) if "samples" in a else 0
    has_sun = bool(a["has_sun"]) if "has_sun" in a else False
    if has_sun and a["transfer"].shape[2] < 2:
        raise ViewerError(f"{path}: has_sun needs a transfer channel besides the sun's")
    return TransferImages(a["transfer"], a["t_far"], a["dirs"], a["albedo"], samples,
                          has_sun)


def _read_npz(path: Path, keys) -> dict:
    if not path.is_file():
        raise ViewerError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: np.asarray(z[k]) for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, ValueError, OSError, EOFError ...
        raise ViewerError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})"
                          ) from None
    missing = [k for k in keys if k not in out]
    if missing:
        raise ViewerError(f"{path}: missing key(s) {', '.join(missing)}; has"
                          f" {', '.join(sorted(out)) or 'none'}")
    return out


@dataclasses.dataclass(frozen=True)
class RunLight:
    """A run's light as the page needs it (`load_light`).

    Attributes:
        sh: ``(K, 3)`` SH coefficients of the environment.
        env_map: ``(Hm, Wm, 3)`` the run's lat-long environment, or None.
        phase_g: the HG asymmetry the transfer images were rendered with.
        sun_dir, sun_irradiance: ``(3,)`` the direct sun (towards the sun; RGB), or None.
    """

    sh: np.ndarray
    env_map: np.ndarray | None = None
    phase_g: float = 0.0
    sun_dir: np.ndarray | None = None
    sun_irradiance: np.ndarray | None = None

    @property
    def sun(self):
        """The direct sun as a `shfit.transport.sun.Sun`, or None."""
        if self.sun_dir is None:
            return None

        return Sun(self.sun_dir, self.sun_irradiance)


def save_light(run_dir, light_sh, env=None, *, phase_g: float = 0.0, sun=None) -> Path:
    """Write the run's light to ``RUN_DIR/transfer/light.npz`` (atomic).

    Args:
        light_sh: ``(K, 3)`` SH coefficients of the run's environment (`project_sh`).
        env: optional: the run's `shfit.scene.lighting.Environment` (or its ``(Hm, Wm, 3)``
            map), the page's environment background.
        phase_g: the HG asymmetry of the run (``[scene] phase_g``).
        sun: the run's direct sun (a `shfit.transport.sun.Sun`, ``[light] sun_mode = "direct"``)
            or None.
    """
    sh = np.asarray(light_sh, np.float64)
    _check_sh(sh, "save_light(light_sh=...)")
    g = float(phase_g)
    if not (math.isfinite(g) and -1 < g < 1):
        raise ViewerError(f"save_light(phase_g={phase_g!r}): expected a value in (-1, 1)")
    arrays = {"sh": sh, "phase_g": np.asarray(g)}
    if env is not None:
        m = np.asarray(getattr(env, "map", env))
        if m.ndim != 3 or m.shape[2] != 3 or min(m.shape[:2]) < 2 \
                or not np.all(np.isfinite(m)) or m.min() < 0:
            raise ViewerError(f"save_light(env=...): expected a finite, non-negative"
                              f" (Hm, Wm, 3) lat-long map; got shape {m.shape}")
        arrays["env_map"] = m
    if sun is not None:
        arrays["sun_dir"] = np.asarray(sun.direction, np.float64)
        arrays["sun_irradiance"] = np.asarray(sun.irradiance, np.float64)
    path = Path(run_dir) / TRANSFER_DIR / LIGHT_FILE
    atomic_write(path, _npz_bytes(arrays))
    return path


def _check_sh(sh: np.ndarray, where: str) -> int:
    K = sh.shape[0] if sh.ndim == 2 else 0
    bands = int(round(math.sqrt(K)))
    if sh.ndim != 2 or sh.shape[1] != 3 or K < 1 or bands * bands != K:
        raise ViewerError(f"{where}: expected (L*L, 3) SH coefficients; got {sh.shape}")
    if not np.all(np.isfinite(sh)):
        raise ViewerError(f"{where}: holds NaN/Inf values")
    return bands


def load_light(run_dir) -> RunLight:
    """The run's `RunLight` from ``RUN_DIR/transfer/light.npz``."""
    path = Path(run_dir) / TRANSFER_DIR / LIGHT_FILE
    a = _read_npz(path, ("sh",))
    _check_sh(a["sh"], str(path))
    sun_dir, sun_e = a.get("sun_dir"), a.get("sun_irradiance")
    if (sun_dir is None) != (sun_e is None) or (
            sun_dir is not None and (sun_dir.shape != (3,) or sun_e.shape != (3,))):
        raise ViewerError(f"{path}: sun_dir and sun_irradiance must both be (3,) or absent")
    return RunLight(a["sh"], a.get("env_map"), float(a.get("phase_g", 0.0)), sun_dir,
                    sun_e)


def light_basis(images, *, phase_g: float = 0.0, sun_dir=None):
    """What the page sums: ``(B (H, W, K), U (H, W, 3) or None)`` with the in-scattered
    radiance of `shfit.render.image.relight` ``= Σ_i l_i B_i + E U`` (before albedo, clamp and
    background), i.e. ``B_i`` is the image of the unit light ``e_i``.

    ``phase_g = 0``: the transfer channels themselves. Otherwise each ray's effective
    light (`shfit.scene.phase.phase_light` of the identity, `shfit.scene.phase.effective_light`, the
    sum `shfit.render.transfer.compose_lit` does). ``U`` is the direct sun per unit irradiance,
    ``P_sun 4π p(s·d)`` towards ``sun_dir`` (the direction the images' sun channel was
    rendered for), or None without a sun channel.
    """


    P = np.asarray(images.transfer)
    has_sun = bool(getattr(images, "has_sun", False))
    K = P.shape[2] - int(has_sun)
    bands = int(round(math.sqrt(K)))
    dirs = jnp.asarray(images.dirs, P.dtype)
    if phase_g == 0.0:
        B = P[..., :K]
    else:
        M = 4 * math.pi * phase_light(jnp.eye(K, dtype=P.dtype), phase_g, bands)
        B = np.asarray(jnp.einsum("hwk,hwkc->hwc", jnp.asarray(P[..., :K]),
                                  effective_light(M, dirs)))
    U = None
    if has_sun:
        if sun_dir is None:
            raise ViewerError("transfer images with a sun channel need the run's sun_dir")
        s = np.asarray(sun_dir, np.float64)
        p = np.asarray(hg(dirs @ jnp.asarray(s / np.linalg.norm(s), P.dtype), phase_g))
        U = np.repeat(P[..., K:] * (4 * math.pi * p)[..., None], 3, axis=-1)
    return B, U


def save_run_transfer(run_dir, images: dict, light_sh, env=None, *, phase_g: float = 0.0,
                      sun=None) -> list[Path]:
    """Everything the page needs from a run: each method's transfer images
    (`save_transfer_images`) and the run's light (`save_light`, with its environment
    map when ``env``, an `Environment`, is given).

    Returns:
        The files written.
    """
    if not images:
        raise ViewerError("save_run_transfer: no transfer images given")
    paths = [save_transfer_images(run_dir, name, im) for name, im in images.items()]
    paths.append(save_light(run_dir, light_sh, env, phase_g=phase_g, sun=sun))
    return paths


def run_transfer_images(setup, kept: dict) -> dict:
    """Each kept method's `shfit.render.image.TransferImages` of a run's view.

    Args:
        setup: the run's `shfit.app.run.RunSetup` (volume, camera, direct sun, march
            keywords).
        kept: ``{name: (field, sun_field)}`` of the SH methods as the run rendered them
            (``sun_field`` the direct sun's transmittance, or None), or ``{name:
            TransferImages}`` already rendered (a method whose bounces the run renders on
            their own, `shfit.app.run`), and ``{"reference": TransferImages}`` (RGB,
            fixed light).

    Returns:
        ``{name: TransferImages}`` (one `shfit.render.image.transfer_images` pass per SH
        method, its sun channel included with a direct sun).
    """

    out = {}
    for name, item in kept.items():
        if name == REFERENCE or isinstance(item, TransferImages):  # rendered by the run
            out[name] = item
            continue
        field, sun_field = item
        sun = setup.sun if sun_field is not None else None
        out[name] = transfer_images(setup.volume, field, setup.camera, sun=sun,
                                    sun_field=sun_field, **setup.render_kw)
    return out


def write_run_viewer(run_dir, setup, kept: dict) -> Path:
    """What ``shfit run`` does with ``[output] viewer = true``, after ``metrics.json``:
    the kept methods' transfer images (`run_transfer_images`) and the run's light saved
    under ``RUN_DIR/transfer/`` (`save_run_transfer`), then the page (`write_viewer`)."""
    images = run_transfer_images(setup, kept)
    save_run_transfer(run_dir, images, setup.light_sh, setup.env, phase_g=setup.phase_g,
                      sun=setup.sun)
    return write_viewer(run_dir)


def _read_metrics(run_dir: Path) -> dict:
    path = run_dir / "metrics.json"
    if not path.is_file():
        raise ViewerError(f"{run_dir}: not a run directory (no metrics.json)")
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ViewerError(f"{path}: not readable JSON ({e})") from None
    if not isinstance(m, dict):
        raise ViewerError(f"{path}: expected a JSON object at the top level")
    return m


def run_methods(run_dir) -> list[str]:
    """Methods with a transfer file in ``RUN_DIR/transfer``, sorted (reference last)."""
    d = Path(run_dir) / TRANSFER_DIR
    names = sorted(p.stem for p in d.glob("*.npz") if p.name != LIGHT_FILE) if d.is_dir() \
        else []
    return sorted(names, key=lambda n: (n == REFERENCE, n))


def best_method(metrics: dict, available) -> str:
    """The fitted model (a method with a ``model`` entry) of lowest ``image.flip`` among
    ``available``; else the SH method of lowest FLIP; else the first available SH one."""
    avail = [n for n in available if n != REFERENCE]
    if not avail:
        raise ViewerError("no relightable (SH) method among the transfer images")
    methods = metrics.get("methods", {}) if isinstance(metrics, dict) else {}

    def flip(n):
        v = (methods.get(n) or {}).get("image", {}).get("flip")
        return v if isinstance(v, int | float) and math.isfinite(v) else math.inf

    fitted = [n for n in avail if "model" in (methods.get(n) or {})]
    pool = fitted or avail
    return min(pool, key=lambda n: (flip(n), pool.index(n)))


# --------------------------------------------------------------------------------------
# Tone map and the page's light, in Python (the page's JS does the same)


def srgb_oetf(x):
    """The sRGB transfer function of linear values in [0, 1]."""
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308),
                                                                   1 / 2.4) - 0.055)


def tonemap(img, exposure: float = 0.0) -> np.ndarray:
    """Linear HDR ``(..., 3)`` to 8-bit sRGB: ``x · 2^exposure``, clamp to [0, 1], sRGB
    transfer function, ``round(255 v)``. The page's shader does exactly this."""
    x = np.clip(np.asarray(img, np.float64) * 2.0 ** float(exposure), 0.0, 1.0)
    return np.round(255.0 * srgb_oetf(x)).astype(np.uint8)


def rotate_sh_z(light_sh, angle: float) -> np.ndarray:
    """SH coefficients of a light turned by ``angle`` radians about ``+z``
    (``L'(φ) = L(φ - angle)``): each ``(m, -m)`` pair turns by ``m · angle``."""
    sh = np.asarray(light_sh, np.float64)
    bands = int(round(math.sqrt(sh.shape[0])))
    out = sh.copy()
    for l in range(1, bands):
        for m in range(1, l + 1):
            c, s = math.cos(m * angle), math.sin(m * angle)
            a, b = sh[l * l + l + m], sh[l * l + l - m]
            out[l * l + l + m] = a * c - b * s
            out[l * l + l - m] = a * s + b * c
    return out


def vmf_legendre(bands: int, kappa: float) -> np.ndarray:
    """Legendre moments ``A_l = ∫ f P_l(cos γ) dω`` of the normalised von Mises-Fisher
    lobe ``f ∝ exp(κ (cos γ - 1))`` (``∫ f dω = 1``), ``l = 0..bands-1``.

    ``A_l = I_{l+1/2}(κ) / I_{1/2}(κ)``; from the Bessel recurrence the ratios
    ``ρ_l = A_l / A_{l-1}`` obey ``ρ_l = 1 / ((2l+1)/κ + ρ_{l+1})``, run backwards from
    ``ρ = 0`` far enough out (stable for every ``κ > 0``; ``A_l → 1`` as ``κ → ∞``).
    """
    if not (kappa > 0 and math.isfinite(kappa)):
        raise ValueError(f"vmf_legendre(kappa={kappa}): expected a finite value > 0")
    n = int(bands + math.ceil(kappa) + _VMF_EXTRA_TERMS)
    rho = 0.0
    ratios = np.zeros(bands)
    for l in range(n, 0, -1):
        rho = 1.0 / ((2 * l + 1) / kappa + rho)
        if l < bands:
            ratios[l] = rho
    out = np.ones(bands)
    for l in range(1, bands):
        out[l] = out[l - 1] * ratios[l]
    return out


def sun_sh(bands: int, direction, size_deg: float, strength, rgb=(1.0, 1.0, 1.0)
           ) -> np.ndarray:
    """SH coefficients ``(bands², 3)`` of `shfit.scene.lighting.sky`'s sun lobe alone, in
    closed form: ``c_lm = strength · rgb · A_l(κ) · Y_lm(s)`` (`vmf_legendre`, the zonal
    rotation of `shfit.core.sh.rotate_zonal`), ``κ = 1/size²`` (size in radians)."""

    s = np.asarray(direction, np.float64)
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.linalg.norm(s) == 0:
        raise ValueError(f"sun_sh(direction={direction!r}): expected a non-zero 3-vector")
    kappa = 1.0 / math.radians(size_deg) ** 2
    A = vmf_legendre(bands, kappa)
    ls = np.repeat(np.arange(bands), 2 * np.arange(bands) + 1)
    Y = np.asarray(sh_basis(np.asarray(s / np.linalg.norm(s), np.float32), bands),
                   np.float64)
    col = np.broadcast_to(np.asarray(strength, np.float64) * np.asarray(rgb, np.float64),
                          (3,))
    return (A[ls] * Y)[:, None] * col[None, :]


def _sun_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


def page_light(base_sh, *, env_scale: float = 1.0, azimuth_deg: float = 0.0,
               sun_azimuth_deg: float = 0.0, sun_elevation_deg: float = 45.0,
               sun_size_deg: float = 3.0, sun_strength: float = 0.0) -> np.ndarray:
    """The page's light for its control values (Python twin of the page's JS):
    ``rotate_sh_z(env_scale · base, azimuth) + sun_sh(...)`` (sun at azimuth/elevation
    in degrees, ``+x`` towards ``+y``, elevation above the ``xy`` plane)."""
    base = np.asarray(base_sh, np.float64)
    bands = int(round(math.sqrt(base.shape[0])))
    out = rotate_sh_z(env_scale * base, math.radians(azimuth_deg))
    if sun_strength > 0:
        out = out + sun_sh(bands, _sun_direction(sun_azimuth_deg, sun_elevation_deg),
                           sun_size_deg, sun_strength)
    return out


def sun_lobe_radiance(dirs, direction, size_deg: float, strength) -> np.ndarray:
    """Radiance ``(..., 3)`` of the page's added sun lobe along ``dirs (..., 3)``:
    ``strength · κ / (2π (1 - e^{-2κ})) · e^{κ (cos γ - 1)}`` (``∫ dω = strength``,
    `shfit.scene.lighting.sky`'s lobe before its rasterisation), white."""
    d = np.asarray(dirs, np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    s = np.asarray(direction, np.float64)
    s = s / np.linalg.norm(s)
    kappa = 1.0 / math.radians(size_deg) ** 2
    lobe = kappa / (2 * math.pi * -math.expm1(-2 * kappa)) * np.exp(kappa * (d @ s - 1))
    return np.repeat((float(strength) * lobe)[..., None], 3, -1)


def page_background(dirs, env_map, *, env_scale: float = 1.0, azimuth_deg: float = 0.0,
                    sun_azimuth_deg: float = 0.0, sun_elevation_deg: float = 45.0,
                    sun_size_deg: float = 3.0, sun_strength: float = 0.0) -> np.ndarray:
    """The page's environment background along ``dirs (..., 3)`` (Python twin of its
    shader): ``env_scale · env(R_z(-azimuth) d)`` (bilinear,
    `shfit.scene.lighting.Environment.radiance`) plus `sun_lobe_radiance`."""

    a = math.radians(azimuth_deg)
    d = np.asarray(dirs, np.float64)
    c, s = math.cos(a), math.sin(a)
    turned = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1],
                       d[..., 2]], -1)
    env = Environment(np.asarray(env_map, np.float32))
    out = env_scale * np.asarray(env.radiance(turned.astype(np.float32)), np.float64)
    if sun_strength > 0:
        out = out + sun_lobe_radiance(d, _sun_direction(sun_azimuth_deg, sun_elevation_deg),
                                      sun_size_deg, sun_strength)
    return out


#: Largest environment map the page holds (rows; columns twice that): larger maps are
#: box-filtered down by an integer factor (`_page_env_map`).
ENV_MAX_HEIGHT = 512


def _page_env_map(m: np.ndarray) -> np.ndarray:
    """``m`` box-filtered by the smallest integer factor that brings it to at most
    `ENV_MAX_HEIGHT` rows (rows and columns cropped to a multiple of it)."""
    H, W = m.shape[:2]
    f = -(-H // ENV_MAX_HEIGHT)
    if f <= 1:
        return m
    h, w = H // f, W // f
    return m[: h * f, : w * f].reshape(h, f, w, f, 3).mean(axis=(1, 3))


# --------------------------------------------------------------------------------------
# The page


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


def viewer_html(images: dict, light, *, metrics: dict | None = None,
                initial: str | None = None, title: str = "shfit viewer",
                sun: dict | None = None) -> str:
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
    methods = []
    for name in names:
        im = images[name]
        arrs = dict(transfer=np.asarray(im.transfer), t_far=np.asarray(im.t_far),
                    dirs=np.asarray(im.dirs), albedo=np.asarray(im.albedo))
        _check_images(arrs, f"method {name!r}")
        has_sun = bool(getattr(im, "has_sun", False))
        C = arrs["transfer"].shape[2] - int(has_sun)
        if arrs["t_far"].shape != (H, W):
            raise ViewerError(f"method {name!r}: image {arrs['t_far'].shape} differs from"
                              f" {names[0]!r} {(H, W)}")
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
        methods.append(entry)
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
                   scene=(metrics.get("scene") if isinstance(metrics, dict) else None))
    data = json.dumps(payload, separators=(",", ":")).replace("</", "<\\/")
    template = resources.files("shfit.app").joinpath(_TEMPLATE).read_text(encoding="utf-8")
    if _DATA_MARK not in template or _TITLE_MARK not in template:
        raise RuntimeError(f"shfit/{_TEMPLATE} lacks its placeholders (broken install)")
    return template.replace(_TITLE_MARK, html.escape(title)).replace(_DATA_MARK, data)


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
    out = Path(out_html) if out_html is not None else run_dir / "images" / VIEWER_FILE
    scene = metrics.get("scene", {}) if isinstance(metrics.get("scene"), dict) else {}
    title = f"shfit viewer: {scene.get('name', run_dir.name)}"
    page = viewer_html(images, light, metrics=metrics,
                       initial=method, title=title, sun=_sun_from_config(run_dir))
    atomic_write(out, page)
    return out
