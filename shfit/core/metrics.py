"""Field and image error against a reference.

- `field_rel_rms(pred, ref)`: ``||pred - ref||_F / ||ref||_F`` over probe points
  ``(n, K)`` (all coefficients together).
- `rel_mse(img, ref)`: ``mean((img - ref)^2) / mean(ref^2)`` (all pixels and channels).
- `psnr(img, ref)`: ``10 log10(peak^2 / mse)`` on linear HDR values with
  ``peak = max(ref)``; ``inf`` for identical images.
- `flip(img, ref)`: HDR-FLIP (`flip_evaluator`, NVIDIA's reference implementation)
  on linear RGB; returns the mean and the ``(H, W)`` error map. HDR-FLIP needs
  non-negative input: tiny negative values (round-off of a fitted field) are clipped
  to zero, larger ones refused.
- `image_error(img, ref)`: the one image-error record of a render (``metrics.json``'s
  ``image`` entry): rel. MSE and PSNR of the raw image, HDR-FLIP of the image clamped
  at zero, and the fraction and minimum of negative values; with the FLIP map.
- `image_metrics(img, ref)`: the ``rel_mse``, ``psnr_db`` and ``flip`` entries of
  `image_error`.

All functions take numpy or JAX arrays, compute in float64 numpy and return Python
floats (and numpy maps).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["field_rel_rms", "rel_mse", "psnr", "flip", "flip_ldr", "image_error",
           "image_metrics", "FLIP_NEGATIVE_TOL"]

#: Negative values down to ``-FLIP_NEGATIVE_TOL * max(ref)`` are clipped to zero before
#: FLIP (round-off and the ringing of truncated SH lighting); below that is an error.
FLIP_NEGATIVE_TOL = 1e-2


def _pair(a, b, what, ndim=None):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"{what}: shapes differ: {a.shape} vs reference {b.shape}")
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{what}: expected {ndim}-d arrays; got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"{what}: empty arrays")
    for name, x in (("prediction", a), ("reference", b)):
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{what}: the {name} holds {int(np.sum(~np.isfinite(x)))}"
                             " NaN/Inf values")
    return a, b


def field_rel_rms(pred, ref) -> float:
    """``||pred - ref||_F / ||ref||_F`` of transfer vectors ``(n, K)`` on probe points."""
    p, r = _pair(pred, ref, "field_rel_rms", ndim=2)
    den = np.linalg.norm(r)
    if den == 0:
        raise ValueError("field_rel_rms: the reference is all zero")
    return float(np.linalg.norm(p - r) / den)


def rel_mse(img, ref) -> float:
    """``mean((img - ref)^2) / mean(ref^2)`` over all pixels and channels."""
    a, b = _pair(img, ref, "rel_mse")
    den = np.mean(b * b)
    if den == 0:
        raise ValueError("rel_mse: the reference image is all zero")
    return float(np.mean((a - b) ** 2) / den)


def psnr(img, ref) -> float:
    """PSNR in dB on linear HDR values, peak ``max(ref)``; ``inf`` when identical."""
    a, b = _pair(img, ref, "psnr")
    peak = float(np.max(b))
    if peak <= 0:
        raise ValueError("psnr: the reference's peak is <= 0")
    mse = float(np.mean((a - b) ** 2))
    if mse == 0:
        return math.inf
    return 10.0 * math.log10(peak * peak / mse)


def flip(img, ref, **parameters) -> tuple[float, np.ndarray]:
    """Mean HDR-FLIP error and its ``(H, W)`` map (``flip_evaluator.evaluate`` in "HDR"
    mode, linear RGB in, no colour map). ``parameters`` go to FLIP (``ppd``,
    ``startExposure``, ``stopExposure``, ``numExposures``, ``tonemapper``); by default
    FLIP picks the exposure range from the reference."""
    import flip_evaluator  # a compiled extension: loaded on the first FLIP only

    a, b = _pair(img, ref, "flip", ndim=3)
    if a.shape[2] != 3:
        raise ValueError(f"flip: expected (H, W, 3) RGB images; got {a.shape}")
    peak = max(float(np.max(b)), 0.0)
    for name, x in (("prediction", a), ("reference", b)):
        lo = float(np.min(x))
        if lo < -FLIP_NEGATIVE_TOL * max(peak, 1e-30):
            raise ValueError(f"flip: the {name} has negative radiance (min {lo:.4g},"
                             f" reference peak {peak:.4g}); HDR-FLIP needs values >= 0")
    a = np.ascontiguousarray(np.clip(a, 0, None), np.float32)
    b = np.ascontiguousarray(np.clip(b, 0, None), np.float32)
    err, mean, _ = flip_evaluator.evaluate(b, a, "HDR", inputsRGB=False, applyMagma=False,
                                           computeMeanError=True, parameters=parameters)
    return float(mean), np.asarray(err)[..., 0]


def flip_ldr(img, ref) -> float:
    """Mean LDR-FLIP error of two 8-bit sRGB images ``(H, W, 3)`` uint8 (or sRGB values
    in ``[0, 1]``): what a user sees on a display, e.g. a page's frame against the
    tone-mapped PNG of a render (``flip_evaluator.evaluate`` in "LDR" mode)."""
    import flip_evaluator

    def srgb(x):
        x = np.asarray(x)
        x = x.astype(np.float32) / 255.0 if x.dtype == np.uint8 else x.astype(np.float32)
        return np.ascontiguousarray(np.clip(x, 0.0, 1.0))

    a, b = (np.ascontiguousarray(x, np.float32)
            for x in _pair(srgb(img), srgb(ref), "flip_ldr", ndim=3))
    _, mean, _ = flip_evaluator.evaluate(b, a,
                                         "LDR", inputsRGB=True, applyMagma=False,
                                         computeMeanError=True)
    return float(mean)


def image_error(img, ref) -> tuple[dict, np.ndarray]:
    """The image error of a render ``img`` against ``ref``, and its FLIP map ``(H, W)``.

    ``rel_mse`` and ``psnr_db`` are of the raw image (float32, as rendered). A fitted
    field can overshoot below zero (negative radiance), which HDR-FLIP refuses, so
    ``flip`` is the FLIP of the image clamped at zero (what a display shows), and the
    fraction of negative pixel-channels (``negative_fraction``) and the image's minimum
    (``min_value``) are recorded beside it so nothing is hidden.
    """
    img = np.asarray(img, np.float32)
    ref = np.asarray(ref, np.float32)
    flip_mean, flip_map = flip(np.maximum(img, 0.0), ref)
    out = {"rel_mse": rel_mse(img, ref), "psnr_db": psnr(img, ref), "flip": flip_mean,
           "negative_fraction": float(np.mean(img < 0)), "min_value": float(img.min())}
    return out, flip_map


def image_metrics(img, ref, *, with_flip: bool = True) -> dict:
    """``{"rel_mse", "psnr_db", "flip"}`` of `image_error` (``docs/design.md``'s
    ``image.*`` entries); ``flip`` is omitted (and not computed) when ``with_flip`` is
    False."""
    if not with_flip:
        img, ref = np.asarray(img, np.float32), np.asarray(ref, np.float32)
        return {"rel_mse": rel_mse(img, ref), "psnr_db": psnr(img, ref)}
    err = image_error(img, ref)[0]
    return {k: err[k] for k in ("rel_mse", "psnr_db", "flip")}
