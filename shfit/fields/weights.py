"""Importance weights for fitting what the image sees, and the image-weighted field error.

Point weights (`point_weights`, ``kind``):

- ``"none"``: 1 everywhere.
- ``"density"``: the extinction ``sigma_t(x)``; a camera sample at ``x`` adds
  ``T (1 - exp(-sigma_t h)) ≈ T sigma_t h`` times the in-scattered radiance, so a
  field error where ``sigma_t = 0`` never reaches the image.
- ``"camera"``: ``sigma_t(x) T(x -> o)``, with ``T`` the transmittance from ``x`` to
  the camera's origin ``o`` (one march from each point towards ``o``, `transmittance_to`):
  the weight of ``x`` in the image of that camera (up to the step and the frustum).
- ``"views"``: ``sigma_t(x)`` times ``T`` averaged over ``views`` cameras on a Fibonacci
  sphere around the camera's target at the camera's distance (`view_origins`, default
  `DEFAULT_VIEWS`): a weight for every view of the volume, not one.

Weights are normalised to mean 1 over the points given (only ratios matter to a
least-squares fit); all-zero weights (points in empty space) are an error.

Channel weights (`channel_weights`): ``"uniform"`` (1 per SH coefficient) or
``"light"``: the light's energy in each SH band, ``e_l = 1/(2l+1) Σ_m Σ_rgb l_{lm}^2``
(the mean over the band's coefficients; a band's energy is invariant under rotations of
the light), applied to every coefficient of band ``l``, divided by the largest and
floored at `CHANNEL_WEIGHT_FLOOR` (so no weight is zero and every normal system stays
positive definite). An error ``e_k`` in coefficient ``k`` changes the shaded radiance by
``Σ_k l_k e_k``: with errors uncorrelated across coefficients its mean square is
``Σ_k l_k^2 e_k^2``, which these weights follow band by band. Channel weights change a
fit only where channels share unknowns (a Tucker field's ``U_sh``); a linear fit with
one Gram for all channels (global, local, MLS) solves each channel on its own, so only
its point weights change it.

`field_image_rms` is the field error measured the same way:
``sqrt(Σ_i w_i Σ_k c_k (pred - ref)^2 / Σ_i w_i Σ_k c_k ref^2)`` (with ``light_sh``: the
error of the shaded radiance ``(pred - ref) @ light_sh`` itself).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from shfit._internal.chunks import chunked_map
from shfit.core.sh import fibonacci_rule
from shfit.core.volume import Volume, ray_box, sample_density
from shfit.transport.sweep import grid_points

__all__ = [
    "point_weights",
    "channel_weights",
    "field_image_rms",
    "transmittance_to",
    "view_origins",
    "dilate_nodes",
    "node_weights",
    "NODE_WEIGHT_FLOOR",
    "POINT_WEIGHTS",
    "CHANNEL_WEIGHTS",
    "DEFAULT_VIEWS",
    "CHANNEL_WEIGHT_FLOOR",
    "WEIGHT_STEP_VOXELS",
]

POINT_WEIGHTS = ("none", "density", "camera", "views")
CHANNEL_WEIGHTS = ("uniform", "light")
#: Cameras of the ``"views"`` weights.
DEFAULT_VIEWS = 12
#: Smallest channel weight, relative to the largest: a band the light leaves dark still
#: counts 1/1000 (its coefficients stay defined, the normal systems positive definite).
CHANNEL_WEIGHT_FLOOR = 1e-3
#: March step of the weights' transmittance, in voxels of the smallest edge: an
#: importance weight needs no radiometric accuracy (the radiance march uses half a
#: voxel, the visibility march one); the midpoint march is second order in the step.
WEIGHT_STEP_VOXELS = 2.0
#: Floor of `node_weights`, relative to their mean: empty space still pins a grid fit
#: weakly (as the proximal ridge of `shfit.fields.tucker` does), and no node row is singular.
NODE_WEIGHT_FLOOR = 1e-3
#: Points per chunk of `transmittance_to` (static).
_CHUNK = 2048


def _check_points(points, who):
    p = jnp.asarray(points)
    if not jnp.issubdtype(p.dtype, jnp.floating):
        p = p.astype(jnp.float32)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"{who}: points must be (n, 3) with n >= 1; got {p.shape}")
    if not bool(jnp.all(jnp.isfinite(p))):
        raise ValueError(f"{who}: points hold NaN/Inf values")
    return p


@functools.partial(jax.jit, static_argnames=("n_steps", "chunk"))
def _tau_to_jit(volume, points, target, step, n_steps, chunk):
    lo, hi = volume.bbox_min.astype(points.dtype), volume.bbox_max.astype(points.dtype)
    h = jnp.asarray(step, points.dtype)

    def fn(p):
        v = target - p
        dist = jnp.linalg.norm(v, axis=-1)
        d = v / jnp.where(dist > 0, dist, 1.0)[:, None]
        t_near, t_far = ray_box(p, d, lo, hi)
        t_far = jnp.maximum(jnp.minimum(t_far, dist), t_near)

        def body(j, tau):
            s0 = t_near + j * h
            seg = jnp.clip(t_far - s0, 0.0, h)
            x = p + (s0 + 0.5 * seg)[:, None] * d
            return tau + seg * sample_density(volume, x)

        return jax.lax.fori_loop(0, n_steps, body, jnp.zeros(p.shape[:1], p.dtype))

    tau = chunked_map(fn, points, chunk)
    return volume.sigma_scale * tau


def transmittance_to(volume: Volume, points: Float[ArrayLike, "n 3"],
                     target: Float[ArrayLike, "3"], *, step: float | None = None
                     ) -> Float[Array, " n"]:
    """``T(x_i -> target) = exp(-∫ sigma_t)`` along the segment from each point to
    ``target`` (a camera's origin), by a midpoint march of ``step`` (default
    `WEIGHT_STEP_VOXELS` voxels) over the part inside the volume's box. ``(n,)`` in the
    points' dtype."""
    p = _check_points(points, "transmittance_to")
    t = jnp.asarray(target, p.dtype)
    if t.shape != (3,) or not bool(jnp.all(jnp.isfinite(t))):
        raise ValueError(f"transmittance_to: target must be a finite 3-vector; got {target!r}")
    vs = np.asarray(volume.voxel_size, np.float64)
    h = WEIGHT_STEP_VOXELS * float(vs.min()) if step is None else float(step)
    if not (math.isfinite(h) and h > 0):
        raise ValueError(f"transmittance_to: step={step!r}: expected a positive length")
    diag = float(np.linalg.norm(np.asarray(volume.extent, np.float64)))
    n_steps = int(math.ceil(diag / h)) + 1
    return jnp.exp(-_tau_to_jit(volume, p, t, h, n_steps, _CHUNK))


def view_origins(centre: Float[ArrayLike, "3"], radius: float, views: int = DEFAULT_VIEWS
                 ) -> np.ndarray:
    """``views`` camera origins ``(views, 3)`` on a Fibonacci sphere of ``radius``
    around ``centre`` (float64 numpy)."""
    if isinstance(views, bool) or not isinstance(views, int | np.integer) or views < 1:
        raise ValueError(f"weight_views={views!r}: expected a positive int")
    if not (math.isfinite(float(radius)) and float(radius) > 0):
        raise ValueError(f"view_origins: radius={radius!r}: expected a positive distance")
    dirs, _ = fibonacci_rule(int(views), jnp.float64 if jax.config.read("jax_enable_x64")
                             else jnp.float32)
    return np.asarray(centre, np.float64) + float(radius) * np.asarray(dirs, np.float64)


def point_weights(volume: Volume, points: Float[ArrayLike, "n 3"], kind: str = "density", *,
                  camera=None, views: int = DEFAULT_VIEWS, step: float | None = None
                  ) -> Float[Array, " n"]:
    """Importance weight of each point (module docstring), normalised to mean 1.

    Args:
        volume: the medium.
        points: ``(n, 3)`` sample positions (or grid nodes, flattened).
        kind: one of `POINT_WEIGHTS`.
        camera: anything with ``origin`` and ``target`` 3-vectors (a
            `shfit.core.camera.Camera`); needed for ``"camera"`` and ``"views"``.
        views: cameras of ``"views"`` (`DEFAULT_VIEWS`).
        step: march step of the transmittance (`transmittance_to`).

    Raises:
        ValueError: an unknown ``kind``, no camera where one is needed, or weights that
        are zero at every point (nothing would be fitted).
    """
    if kind not in POINT_WEIGHTS:
        raise ValueError(f"weights={kind!r}: expected one of {POINT_WEIGHTS}")
    p = _check_points(points, "point_weights")
    if kind == "none":
        return jnp.ones(p.shape[:1], p.dtype)
    sigma = volume.sigma_scale * sample_density(volume, p)
    if kind == "density":
        w = sigma
    else:
        if camera is None or not hasattr(camera, "origin") or not hasattr(camera, "target"):
            raise ValueError(f"weights={kind!r} needs a camera (with origin and target)")
        origin = np.asarray(camera.origin, np.float64)
        if kind == "camera":
            T = transmittance_to(volume, p, origin, step=step)
        else:
            target = np.asarray(camera.target, np.float64)
            radius = float(np.linalg.norm(origin - target))
            T = sum(transmittance_to(volume, p, o, step=step)
                    for o in view_origins(target, radius, views)) / views
        w = sigma * T
    total = float(jnp.sum(w))
    if not (math.isfinite(total) and total > 0):
        raise ValueError(f"weights={kind!r}: the weight is zero at all {p.shape[0]} points"
                         " (no density, or none seen from the camera): nothing to fit")
    return w * (p.shape[0] / total)


def channel_weights(kind: str = "uniform", light_sh: Float[ArrayLike, "K 3"] | None = None,
                    bands: int | None = None, *, floor: float = CHANNEL_WEIGHT_FLOOR
                    ) -> Float[Array, " K"]:
    """Per-SH-coefficient weights ``(K,)`` (module docstring): ``"uniform"`` (needs
    ``bands`` or ``light_sh``) or ``"light"`` (needs ``light_sh (K, 3)``), the band
    energy over the largest band's, floored at ``floor`` (`CHANNEL_WEIGHT_FLOOR`)."""
    if kind not in CHANNEL_WEIGHTS:
        raise ValueError(f"channel_weights={kind!r}: expected one of {CHANNEL_WEIGHTS}")
    if kind == "uniform":
        if light_sh is not None:
            K = int(np.shape(light_sh)[0])
        elif bands is not None:
            K = int(bands) ** 2
        else:
            raise ValueError("channel_weights('uniform') needs bands or light_sh")
        return jnp.ones((K,), jnp.float32)
    if light_sh is None:
        raise ValueError("channel_weights='light' needs the light's SH (light_sh)")
    if not (0 < float(floor) <= 1):
        raise ValueError(f"channel_weights: floor={floor}: expected a value in (0, 1]")
    L = np.asarray(light_sh, np.float64)
    if L.ndim != 2 or int(round(math.sqrt(L.shape[0]))) ** 2 != L.shape[0] \
            or not np.all(np.isfinite(L)):
        raise ValueError(f"channel_weights: light_sh must be finite (K, 3) with K = L*L;"
                         f" got shape {L.shape}")
    nb = int(round(math.sqrt(L.shape[0])))
    e = np.sum(L * L, axis=1)
    band = np.concatenate([np.full(2 * l + 1, e[l * l:(l + 1) ** 2].mean()) for l in range(nb)])
    top = band.max()
    if not top > 0:
        raise ValueError("channel_weights='light': the light is zero in every band")
    w = np.maximum(band / top, float(floor))
    dt = jnp.asarray(light_sh).dtype if jnp.issubdtype(jnp.asarray(light_sh).dtype,
                                                        jnp.floating) else jnp.float32
    return jnp.asarray(w, dt)


def dilate_nodes(weights: Float[ArrayLike, "gx gy gz"]) -> Float[Array, "gx gy gz"]:
    """Each node's weight replaced by the largest within one node (a 3x3x3 max filter):
    a node reaches the image through trilinear interpolation in the eight cells around
    it, so a node of zero density beside the cloud still matters."""
    w = jnp.asarray(weights)
    if w.ndim != 3:
        raise ValueError(f"dilate_nodes: weights must be (gx, gy, gz); got {w.shape}")
    return jax.lax.reduce_window(w, -jnp.inf, jax.lax.max, (3, 3, 3), (1, 1, 1), "SAME")


def node_weights(volume: Volume, resolution, kind: str = "views", *, camera=None,
                 views: int = DEFAULT_VIEWS, step: float | None = None
                 ) -> Float[Array, "gx gy gz"]:
    """`point_weights` at the nodes of a cell-centred grid of ``resolution`` over the
    volume's box (`shfit.fields.dense.grid_points`), dilated by one node (`dilate_nodes`) and
    floored at `NODE_WEIGHT_FLOOR` (``"none"``: ones)."""

    nodes = grid_points(volume, resolution)
    shape = nodes.shape[:3]
    if kind == "none":
        return jnp.ones(shape, nodes.dtype)
    w = point_weights(volume, nodes.reshape(-1, 3), kind, camera=camera, views=views,
                      step=step).reshape(shape)
    return jnp.maximum(dilate_nodes(w), NODE_WEIGHT_FLOOR)


def field_image_rms(pred: Float[ArrayLike, "n K"], ref: Float[ArrayLike, "n K"],
                    point_weights: Float[ArrayLike, " n"] | None = None,
                    channel_weights: Float[ArrayLike, " K"] | None = None, *,
                    light_sh: Float[ArrayLike, "K 3"] | None = None) -> float:
    """Importance- and light-weighted relative field error (float64):
    ``sqrt(Σ_i w_i Σ_k c_k (pred - ref)_ik^2 / Σ_i w_i Σ_k c_k ref_ik^2)``; with
    ``light_sh`` the channel sum is that of the shaded radiance,
    ``|(pred - ref)_i @ light_sh|^2`` over ``|ref_i @ light_sh|^2`` (then
    ``channel_weights`` must be None). Defaults: ``w = 1``, ``c = 1``."""
    p = np.asarray(pred, np.float64)
    r = np.asarray(ref, np.float64)
    if p.shape != r.shape or p.ndim != 2:
        raise ValueError(f"field_image_rms: pred and ref must be the same (n, K); got {p.shape}"
                         f" and {r.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(r))):
        raise ValueError("field_image_rms: pred or ref holds NaN/Inf values")
    n, K = p.shape
    w = np.ones(n) if point_weights is None else np.asarray(point_weights, np.float64)
    if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"field_image_rms: point_weights must be ({n},) finite and >= 0")
    if light_sh is not None:
        if channel_weights is not None:
            raise ValueError("field_image_rms: give channel_weights or light_sh, not both")
        L = np.asarray(light_sh, np.float64)
        if L.ndim != 2 or L.shape[0] != K:
            raise ValueError(f"field_image_rms: light_sh must be ({K}, C); got {L.shape}")
        err = np.sum(((p - r) @ L) ** 2, axis=1)
        den = np.sum((r @ L) ** 2, axis=1)
    else:
        c = np.ones(K) if channel_weights is None else np.asarray(channel_weights, np.float64)
        if c.shape != (K,) or not np.all(np.isfinite(c)) or np.any(c < 0):
            raise ValueError(f"field_image_rms: channel_weights must be ({K},) finite and >= 0")
        err = (p - r) ** 2 @ c
        den = r ** 2 @ c
    d = float(w @ den)
    if not d > 0:
        raise ValueError("field_image_rms: the weighted reference is zero")
    return float(math.sqrt(float(w @ err) / d))
