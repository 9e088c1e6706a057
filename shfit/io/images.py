"""Images: float32 RGB OpenEXR (`write_exr` / `read_exr`) and 8-bit sRGB PNG previews
(`write_png`, with the tone map documented there; the sRGB curve `srgb_oetf`).

`write_exr` / `read_exr` store float32 RGB through the ``OpenEXR`` package; `write_png`
encodes through Pillow. Every writer is atomic (`shfit.io.volumes.atomic_path`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from shfit.io.files import ShfitIOError, atomic_path

__all__ = ["read_exr", "write_exr", "write_png", "srgb_oetf"]


def _as_rgb(rgb, path: Path, fn: str) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or min(a.shape[:2]) < 1:
        raise ShfitIOError(f"{path}: {fn} needs an (H, W, 3) RGB image; got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.floating) and not np.issubdtype(a.dtype, np.integer):
        raise ShfitIOError(f"{path}: {fn} needs a numeric image; got dtype {a.dtype}")
    # OpenEXR's bindings ignore strides: always hand over a fresh C-contiguous buffer.
    return np.ascontiguousarray(a, dtype=np.float32)


def write_exr(path: str | os.PathLike, rgb) -> None:
    """Write an ``(H, W, 3)`` image as a float32 RGB OpenEXR file (ZIP compressed).

    Any strides or dtype are accepted (copied to a contiguous float32 array); non-finite
    values are written as they are. The write is atomic.
    """
    import OpenEXR  # a compiled extension: loaded on the first EXR read/write

    path = Path(path)
    a = _as_rgb(rgb, path, "write_exr")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        try:
            with OpenEXR.File(header, {"RGB": a}) as f:
                f.write(str(tmp))
        except Exception as e:  # noqa: BLE001 - the bindings raise bare RuntimeErrors
            raise ShfitIOError(f"{path}: cannot write EXR ({e})") from e


def read_exr(path: str | os.PathLike) -> np.ndarray:
    """Read an OpenEXR image as float32 ``(H, W, 3)`` RGB.

    RGB and RGBA files give their colour channels (alpha is dropped); a luminance-only
    file (``Y``) is repeated into three channels. Half or float pixels become float32.
    """
    import OpenEXR  # a compiled extension: loaded on the first EXR read/write

    path = Path(path)
    if not path.is_file():
        raise ShfitIOError(f"{path}: no such file")
    try:
        with OpenEXR.File(str(path)) as f:
            channels = {name: np.array(c.pixels) for name, c in f.channels().items()}
    except Exception as e:  # noqa: BLE001 - the bindings raise bare RuntimeErrors
        raise ShfitIOError(f"{path}: not a readable OpenEXR file ({e})") from e
    if "RGB" in channels:
        img = channels["RGB"]
    elif "RGBA" in channels:
        img = channels["RGBA"][..., :3]
    elif all(c in channels for c in "RGB"):
        img = np.stack([channels[c] for c in "RGB"], axis=-1)
    elif "Y" in channels:
        img = np.repeat(channels["Y"][..., None], 3, axis=-1)
    else:
        raise ShfitIOError(
            f"{path}: EXR has no RGB, RGBA or Y channels (channels: {sorted(channels)})"
        )
    return np.ascontiguousarray(img, dtype=np.float32)


def srgb_oetf(x) -> np.ndarray:
    """The sRGB transfer function of linear values in [0, 1] (float64): ``12.92 x`` up to
    ``0.0031308``, else ``1.055 x**(1/2.4) - 0.055``. The one copy in Python: `write_png`
    and the relighting page's `shfit.app.viewer.tonemap` use it (the page's shader has
    its own)."""
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308),
                                                                   1 / 2.4) - 0.055)


def write_png(path: str | os.PathLike, rgb, *, exposure: float = 0.0) -> None:
    """Write an 8-bit sRGB PNG preview of a linear HDR ``(H, W, 3)`` image.

    Tone map: ``v = clip(rgb * 2**exposure, 0, 1)``, then the sRGB OETF (`srgb_oetf`:
    ``12.92 v`` up to ``0.0031308``, else ``1.055 v**(1/2.4) - 0.055``), then
    ``round(255 * v)``. Non-finite input is refused (a preview must not hide NaNs).
    The write is atomic; Pillow (a matplotlib dependency) encodes the file.
    """
    from PIL import Image

    path = Path(path)
    a = _as_rgb(rgb, path, "write_png").astype(np.float64)
    bad = ~np.isfinite(a)
    if bad.any():
        raise ShfitIOError(f"{path}: write_png got {int(bad.sum())} NaN/Inf values")
    v = srgb_oetf(np.clip(a * 2.0 ** float(exposure), 0.0, 1.0))
    u8 = np.ascontiguousarray(np.round(255.0 * v).astype(np.uint8))
    with atomic_path(path) as tmp:
        Image.fromarray(u8, mode="RGB").save(tmp, format="PNG")
