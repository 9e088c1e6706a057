"""The target-image check both inverse problems share (`shfit.inverse.light`,
`shfit.inverse.density`)."""

from __future__ import annotations

import numpy as np

from shfit.render.image import Camera


def check_image(image, camera: Camera, name="image") -> np.ndarray:
    """``image`` as a numpy array, checked to be a finite ``(height, width, 3)`` image of
    ``camera``'s size (the error names ``name``)."""
    img = np.asarray(image)
    want = (camera.height, camera.width, 3)
    if img.shape != want:
        raise ValueError(f"{name}: shape {img.shape} does not match the camera's"
                         f" (height, width, 3) = {want}")
    if not np.all(np.isfinite(img)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return img
