"""The pinhole camera: one ray through each pixel centre (docs/design.md, camera)."""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["Camera"]


class Camera(eqx.Module):
    """A pinhole camera (docs/design.md): at ``origin`` looking at ``target``, world up
    ``+z``, ``fov`` the horizontal field of view in degrees, one ray through each pixel
    centre, row 0 at the top of the image, column 0 at the left.

    Camera right is ``forward x up`` (so a camera looking along ``+y`` has ``+x`` on
    its right) and camera up is ``right x forward``.
    """

    origin: Float[Array, "3"]
    target: Float[Array, "3"]
    fov: float = eqx.field(static=True, default=40.0)
    width: int = eqx.field(static=True, default=64)
    height: int = eqx.field(static=True, default=64)

    def __init__(self, origin, target=(0.0, 0.0, 0.0), fov=40.0, width=64, height=64):
        self.origin = np.asarray(origin, np.float64)
        self.target = np.asarray(target, np.float64)
        self.fov = float(fov)
        self.width = int(width)
        self.height = int(height)

    def __check_init__(self):
        for name in ("origin", "target"):
            v = getattr(self, name)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"Camera({name}=...) must be a finite 3-vector; got {v}")
        if not 0 < self.fov < 180:
            raise ValueError(f"Camera(fov={self.fov}): expected degrees in (0, 180)")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"Camera(width={self.width}, height={self.height}): need >= 1")
        f = self.target - self.origin
        if np.linalg.norm(f) == 0:
            raise ValueError("Camera: origin and target coincide")
        f = f / np.linalg.norm(f)
        if np.linalg.norm(np.cross(f, [0.0, 0.0, 1.0])) < 1e-6:
            raise ValueError("Camera: the view direction is parallel to the world up +z")

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(forward, right, up)`` unit vectors (float64 numpy)."""
        f = self.target - self.origin
        f = f / np.linalg.norm(f)
        r = np.cross(f, [0.0, 0.0, 1.0])
        r = r / np.linalg.norm(r)
        u = np.cross(r, f)
        return f, r, u

    def rays(self, dtype=jnp.float32) -> tuple[Array, Array]:
        """``origins (H, W, 3)`` and unit ``dirs (H, W, 3)`` of the pixel-centre rays."""
        f, r, u = self.basis()
        tx = math.tan(math.radians(self.fov) / 2)
        ty = tx * self.height / self.width
        x = (2 * (np.arange(self.width) + 0.5) / self.width - 1) * tx
        y = (1 - 2 * (np.arange(self.height) + 0.5) / self.height) * ty
        d = f + x[None, :, None] * r + y[:, None, None] * u
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        o = np.broadcast_to(self.origin, d.shape)
        return jnp.asarray(o, dtype), jnp.asarray(d, dtype)
