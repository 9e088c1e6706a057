"""Environment light: lat-long HDR maps, procedural skies, SH projection, lookup.

Convention (docs/design.md, stable). A lat-long map has ``H`` rows and ``W`` columns of RGB
radiance. Row 0 looks at ``+z`` (up), the last row at ``-z``; pixel centres sit at polar
angle ``θ = π (row + 0.5) / H`` and azimuth ``φ = 2π (col + 0.5) / W``, measured from
``+x`` towards ``+y``. A pixel covers ``θ ∈ [π row/H, π (row+1)/H]`` and the matching
``φ`` range, so its solid angle is exactly ``(cos θ_top - cos θ_bottom) · 2π / W``; the
pixel areas sum to ``4π`` (to round-off).

- `Environment.radiance` is a bilinear lookup between pixel centres (wrapping in ``φ``,
  clamped in ``θ`` between the polar rows and the poles). It is the background seen
  along a camera ray that leaves the volume.
- `project_sh` integrates over the map's own pixels with those exact solid angles
  (``l_k = Σ_pix Ω_pix L_pix Y_k(centre_pix)``), so a map is projected at its own
  resolution, whatever its sharpness: a constant map gives exactly ``sqrt(4π) c`` in
  ``k = 0`` and zero (``m != 0``, exactly; ``m = 0``, to ``O(1/H^2)``) elsewhere.
- `cell_radiance` gives per-direction radiance for a quadrature rule on the sphere that
  conserves the map's power exactly (each map pixel is credited to its nearest rule
  direction): the reference renderer's light, so a small sun is not missed between
  quadrature directions.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from shfit.core.sh import sh_basis
from shfit.core.volume import is_concrete
from shfit.io.images import read_exr

__all__ = [
    "Environment",
    "constant",
    "sky",
    "from_exr",
    "project_sh",
    "pixel_directions",
    "pixel_solid_angles",
    "cell_radiance",
    "sh_radiance",
]

#: Default procedural map size (rows x columns): 0.7 degree pixels, enough to resolve
#: the default 3-degree sun lobe with about 4 pixels per lobe width.
DEFAULT_SKY_HEIGHT = 256
DEFAULT_SKY_WIDTH = 512
#: Default angular size of the sun lobe (degrees): the lobe's 1/sqrt(kappa) width.
DEFAULT_SUN_SIZE_DEG = 3.0


class Environment(eqx.Module):
    """A lat-long HDR environment map (see the module docstring for the convention).

    Attributes:
        map: ``(H, W, 3)`` non-negative, finite RGB radiance, ``H >= 2``, ``W >= 2``.
    """

    map: Float[Array, "H W 3"]

    def __init__(self, map):  # noqa: A002 - the natural name
        m = map if isinstance(map, jax.Array) else jnp.asarray(map)
        if not jnp.issubdtype(m.dtype, jnp.floating):
            m = m.astype(jnp.float32)
        self.map = m

    def __check_init__(self):
        if self.map.ndim != 3 or self.map.shape[2] != 3 or min(self.map.shape[:2]) < 2:
            raise ValueError(
                f"Environment(map=...) must be (H, W, 3) with H, W >= 2; got {self.map.shape}")
        if is_concrete(self.map):
            a = np.asarray(self.map)
            if not np.all(np.isfinite(a)):
                raise ValueError(f"Environment(map=...) holds {int(np.sum(~np.isfinite(a)))}"
                                 " NaN/Inf values; expected finite radiance")
            if a.min() < 0:
                raise ValueError(f"Environment(map=...) has negative radiance"
                                 f" (min {float(a.min()):.4g}); expected >= 0")

    @property
    def height(self) -> int:
        return int(self.map.shape[0])

    @property
    def width(self) -> int:
        return int(self.map.shape[1])

    def radiance(self, dirs: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
        """Bilinear radiance along ``dirs`` ``(..., 3)`` (normalised here): ``(..., 3)``.

        Differentiable in ``map``. A zero direction reads the ``+z`` pole row.
        """
        dirs = jnp.asarray(dirs, self.map.dtype)
        if dirs.shape[-1] != 3:
            raise ValueError(f"Environment.radiance(dirs=...) needs a last axis of 3;"
                             f" got {dirs.shape}")
        H, W = self.map.shape[:2]
        r = jnp.sqrt(jnp.sum(dirs * dirs, -1))
        z = jnp.clip(dirs[..., 2] / jnp.where(r > 0, r, 1.0), -1.0, 1.0)
        theta = jnp.arccos(z)
        phi = jnp.arctan2(dirs[..., 1], dirs[..., 0])
        phi = jnp.where(phi < 0, phi + 2 * jnp.pi, phi)
        v = jnp.clip(theta / jnp.pi * H - 0.5, 0.0, H - 1.0)
        u = phi / (2 * jnp.pi) * W - 0.5
        r0f = jnp.floor(v)
        c0f = jnp.floor(u)
        fv = (v - r0f)[..., None]
        fu = (u - c0f)[..., None]
        r0 = r0f.astype(jnp.int32)
        r1 = jnp.minimum(r0 + 1, H - 1)
        c0 = jnp.mod(c0f.astype(jnp.int32), W)
        c1 = jnp.mod(c0 + 1, W)
        m = self.map
        top = m[r0, c0] * (1 - fu) + m[r0, c1] * fu
        bot = m[r1, c0] * (1 - fu) + m[r1, c1] * fu
        return top * (1 - fv) + bot * fv


def pixel_directions(height: int, width: int, dtype=np.float64) -> np.ndarray:
    """Unit directions of the pixel centres of an ``H x W`` lat-long map: ``(H, W, 3)``."""
    theta = np.pi * (np.arange(height) + 0.5) / height
    phi = 2 * np.pi * (np.arange(width) + 0.5) / width
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    d = np.stack([st * np.cos(phi)[None], st * np.sin(phi)[None],
                  np.broadcast_to(ct, (height, width))], -1)
    return d.astype(dtype)


def pixel_solid_angles(height: int, width: int, dtype=np.float64) -> np.ndarray:
    """Exact solid angle of each pixel row, ``(H,)``: ``(cos θ_top - cos θ_bottom) 2π/W``."""
    edges = np.cos(np.pi * np.arange(height + 1) / height)
    return ((edges[:-1] - edges[1:]) * (2 * np.pi / width)).astype(dtype)


def constant(rgb, *, height: int = 8, width: int = 16, dtype=jnp.float32) -> Environment:
    """A constant environment of radiance ``rgb`` (scalar or RGB); exactly band-limited
    (only ``l_0 = sqrt(4π) rgb`` is non-zero)."""
    c = np.broadcast_to(np.asarray(rgb, np.float64), (3,))
    return Environment(jnp.asarray(np.broadcast_to(c, (height, width, 3)), dtype))


def _vmf_lobe(cos_gamma: np.ndarray, kappa: float) -> np.ndarray:
    """von Mises-Fisher lobe normalised on the sphere: ``∫ f dω = 1`` (stable form)."""
    return kappa / (2 * np.pi * -np.expm1(-2 * kappa)) * np.exp(kappa * (cos_gamma - 1))


def sky(zenith_rgb, horizon_rgb, ground_rgb, *, sun_dir=None,
        sun_size_deg: float = DEFAULT_SUN_SIZE_DEG, sun_strength: float = 0.0,
        sun_rgb=(1.0, 1.0, 1.0), height: int = DEFAULT_SKY_HEIGHT,
        width: int = DEFAULT_SKY_WIDTH, dtype=jnp.float32) -> Environment:
    """A procedural sky rasterised to a lat-long map.

    Above the horizon (``z > 0``) the radiance blends from ``horizon_rgb`` to
    ``zenith_rgb`` with weight ``sqrt(z)`` (a bright band near the horizon); below it is
    ``ground_rgb``. With ``sun_dir`` (a ``(3,)`` direction, normalised here) a sun lobe is
    added: a von Mises-Fisher lobe ``∝ exp(κ (cos γ - 1))`` with ``κ = 1/size²`` (size
    ``sun_size_deg`` in radians, the lobe's angular standard deviation), coloured by
    ``sun_rgb``. **Its power on the map is exact:** the rasterised lobe is renormalised
    over the map's own pixel solid angles so that ``Σ_pix Ω L_sun = sun_strength *
    sun_rgb`` (so its ``l_0`` is ``sun_strength * sun_rgb / sqrt(4π)``). Resolve the lobe
    with at least two pixels per ``sun_size_deg`` (``height >= 360 / sun_size_deg``).

    Returns:
        `Environment` with an ``(height, width, 3)`` map.
    """
    if height < 2 or width < 2:
        raise ValueError(f"sky(height={height}, width={width}): expected both >= 2")
    cols = {}
    for name, v in (("zenith_rgb", zenith_rgb), ("horizon_rgb", horizon_rgb),
                    ("ground_rgb", ground_rgb), ("sun_rgb", sun_rgb)):
        a = np.broadcast_to(np.asarray(v, np.float64), (3,))
        if not (np.all(np.isfinite(a)) and np.all(a >= 0)):
            raise ValueError(f"sky({name}={a.tolist()}): expected finite values >= 0")
        cols[name] = a
    d = pixel_directions(height, width)
    z = d[..., 2:3]
    w = np.sqrt(np.clip(z, 0.0, 1.0))
    above = (1 - w) * cols["horizon_rgb"] + w * cols["zenith_rgb"]
    img = np.where(z > 0, above, cols["ground_rgb"])
    if sun_dir is not None:
        s = np.asarray(sun_dir, np.float64)
        if s.shape != (3,) or not np.all(np.isfinite(s)) or np.linalg.norm(s) == 0:
            raise ValueError(f"sky(sun_dir={sun_dir!r}): expected a non-zero 3-vector")
        if not (sun_size_deg > 0 and np.isfinite(sun_strength) and sun_strength >= 0):
            raise ValueError(f"sky(sun_size_deg={sun_size_deg}, sun_strength={sun_strength}):"
                             " expected a positive size and a strength >= 0")
        s = s / np.linalg.norm(s)
        kappa = 1.0 / math.radians(sun_size_deg) ** 2
        lobe = _vmf_lobe(d @ s, kappa)
        omega = pixel_solid_angles(height, width)[:, None]
        lobe = lobe / np.sum(lobe * omega)
        img = img + sun_strength * lobe[..., None] * cols["sun_rgb"]
    return Environment(jnp.asarray(img, dtype))


def from_exr(path) -> Environment:
    """Read a lat-long EXR (`shfit.io.images.read_exr`) as an `Environment`."""
    return Environment(jnp.asarray(read_exr(path)))


@functools.partial(jax.jit, static_argnames=("bands",))
def _project_jit(m, dirs, omega, bands):
    def row(acc, xs):
        d, L, w = xs
        Y = sh_basis(d, bands)  # (W, K)
        return acc + w * (Y.T @ L), None

    K = bands * bands
    acc0 = jnp.zeros((K, 3), m.dtype)
    acc, _ = jax.lax.scan(row, acc0, (dirs, m, omega))
    return acc


def project_sh(env: Environment, bands: int) -> Float[Array, "K 3"]:
    """SH coefficients ``l_k = ∫ L_env Y_k dω`` of an environment: ``(bands**2, 3)``.

    Quadrature over the map's own pixels (centre values, exact pixel solid angles), row
    by row, in the map's dtype. Differentiable in ``env.map``.
    """
    if not isinstance(bands, int | np.integer) or bands < 1:
        raise ValueError(f"project_sh(bands={bands!r}): expected an integer >= 1")
    H, W = env.map.shape[:2]
    dt = env.map.dtype
    dirs = jnp.asarray(pixel_directions(H, W), dt)
    omega = jnp.asarray(pixel_solid_angles(H, W), dt)
    return _project_jit(env.map, dirs, omega, int(bands))


def sh_radiance(light_sh: Float[Array, "K 3"], dirs: Float[Array, "... 3"]
                ) -> Float[Array, "... 3"]:
    """The band-limited radiance ``Σ_k l_k Y_k(ω)`` of SH lighting along ``dirs``."""
    light_sh = jnp.asarray(light_sh)
    K = light_sh.shape[0]
    bands = int(round(math.sqrt(K)))
    if light_sh.ndim != 2 or light_sh.shape[1] != 3 or bands * bands != K:
        raise ValueError(f"light_sh must be (L*L, 3); got {light_sh.shape}")
    return sh_basis(jnp.asarray(dirs, light_sh.dtype), bands) @ light_sh


def cell_radiance(env: Environment, dirs: Float[Array, "D 3"], weights: Float[Array, " D"],
                  *, chunk_rows: int = 8) -> Float[Array, "D 3"]:
    """Per-direction radiance of a quadrature rule that conserves the map's power.

    Every map pixel is credited to its nearest rule direction (largest dot product);
    direction ``d`` gets ``L_d = Σ_{pix -> d} Ω_pix L_pix / w_d``. Hence
    ``Σ_d w_d L_d = Σ_pix Ω_pix L_pix`` (the map's power) exactly, and a light much
    smaller than the rule's spacing (a sun) is never missed; what remains is the error of
    treating ``V`` as constant over each direction's cell.

    Args:
        env: the environment.
        dirs: ``(D, 3)`` unit directions; weights: ``(D,)`` their solid angles (sum 4π).
        chunk_rows: map rows processed at once (memory ``~ chunk_rows * W * D``).

    Returns:
        ``(D, 3)`` radiance in ``env.map``'s dtype.
    """
    H, W = env.map.shape[:2]
    m = np.asarray(env.map, np.float64)
    pd = pixel_directions(H, W)
    omega = pixel_solid_angles(H, W)
    dirs_np = np.asarray(dirs, np.float64)
    w_np = np.asarray(weights, np.float64)
    if dirs_np.ndim != 2 or dirs_np.shape[1] != 3 or w_np.shape != (dirs_np.shape[0],):
        raise ValueError(f"cell_radiance: dirs must be (D, 3) and weights (D,);"
                         f" got {dirs_np.shape} and {w_np.shape}")
    acc = np.zeros((dirs_np.shape[0], 3))
    for r0 in range(0, H, chunk_rows):
        p = pd[r0:r0 + chunk_rows].reshape(-1, 3)
        nearest = np.argmax(p @ dirs_np.T, axis=1)
        power = (m[r0:r0 + chunk_rows] * omega[r0:r0 + chunk_rows, None, None]).reshape(-1, 3)
        np.add.at(acc, nearest, power)
    return jnp.asarray(acc / w_np[:, None], env.map.dtype)
