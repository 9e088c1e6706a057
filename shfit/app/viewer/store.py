"""A run's transfer images and light on disk: what ``shfit run`` saves for the relighting
page and `shfit.app.viewer.page` reads back.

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
"""

from __future__ import annotations

import dataclasses
import io as _io
import json
import math
from pathlib import Path

import numpy as np

from shfit.io.npz import read_npz
from shfit.io.volumes import ShfitIOError, atomic_write
from shfit.render.image import TransferImages, transfer_images
from shfit.transport.sun import Sun

__all__ = [
    "TRANSFER_DIR",
    "LIGHT_FILE",
    "REFERENCE",
    "ViewerError",
    "save_transfer_images",
    "load_transfer_images",
    "save_light",
    "load_light",
    "RunLight",
    "save_run_transfer",
    "run_transfer_images",
    "run_methods",
    "best_method",
]

#: Folder of a run directory that holds the transfer images.
TRANSFER_DIR = "transfer"
#: The run's light inside `TRANSFER_DIR`.
LIGHT_FILE = "light.npz"
#: Name of the reference method (RGB transfer, fixed light).
REFERENCE = "reference"


class ViewerError(ValueError):
    """A run directory or transfer file that cannot be shown (names file and cause)."""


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
    try:
        out = read_npz(path)
    except ShfitIOError as e:  # no such file, or not a readable .npz
        raise ViewerError(str(e)) from None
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
