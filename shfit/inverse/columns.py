"""The light fit's linear columns: the transfer images under the phase (`phase_columns`),
the sun's channel and the extra (bounce) images beside the SH ones (`_design`), and the
sun direction's check. `shfit.inverse.light` solves with them, `shfit.inverse.sun` fits
the sun's direction through them; docs/design.md has the physics."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from shfit._internal.chunks import chunked_map
from shfit.core.sh import sh_basis
from shfit.render.image import TransferImages
from shfit.scene.phase import check_g, effective_light, hg, phase_light

__all__ = ["PHASE_CHUNK", "phase_columns"]


#: Pixels per chunk of `phase_columns` (its per-pixel ``K x K`` effective-light matrix:
#: 4096 x 25 x 25 floats = 10 MB at 5 bands).
PHASE_CHUNK = 4096


def phase_columns(P: Float[Array, "N K"], dirs: Float[Array, "N 3"], phase_g: float,
                  bands: int) -> Float[Array, "N K"]:
    """The phase-folded SH columns of transfer ``P`` (module docstring, "Phase and
    bounces"): ``X_i(p) = Σ_k P_k(p) E_{ki}(d_p)``, so that ``X @ l`` is the image's
    in-scattering ``Σ_k P_k l'_k(d)`` under HG ``phase_g`` (``P`` itself when ``g = 0``).
    Chunked over pixels (`PHASE_CHUNK`)."""
    g = check_g(phase_g)
    if g == 0.0:
        return P
    K = bands * bands
    dt = P.dtype
    M = 4 * math.pi * phase_light(jnp.eye(K, dtype=dt), g, bands)  # (K, Kp, K_light)
    return _phase_columns(P, dirs.astype(dt), M)


@jax.jit
def _phase_columns(P, dirs, M):
    def one(Pc, dc):
        return jnp.einsum("nk,nki->ni", Pc, effective_light(M, dc),
                          precision=jax.lax.Precision.HIGHEST)

    return chunked_map(one, P, min(PHASE_CHUNK, P.shape[0]), dirs)


def _check_extra(ti: TransferImages, extra_images) -> tuple:
    """``extra_images`` as a tuple of ``(TransferImages, g)`` of ``ti``'s view, bands and
    sun channel (`fit_light`)."""
    out = []
    for i, item in enumerate(extra_images):
        if not (isinstance(item, tuple | list) and len(item) == 2
                and isinstance(item[0], TransferImages)):
            raise ValueError(f"extra_images[{i}]: expected (TransferImages, phase_g)")
        tx, gx = item
        if tx.transfer.shape != ti.transfer.shape or tx.has_sun != ti.has_sun:
            raise ValueError(f"extra_images[{i}]: transfer images of shape"
                             f" {tx.transfer.shape} (sun channel: {tx.has_sun}); expected"
                             f" the view's {ti.transfer.shape} (sun channel: {ti.has_sun})")
        out.append((tx, check_g(gx, f"extra_images[{i}] phase_g")))
    return tuple(out)


def _design(ti: TransferImages, bands: int, background: bool, sun_dir, phase_g,
            extra=()):
    """Columns ``P`` (in-scattering, per unit albedo: the phase-folded SH columns of the
    single scattering and of every ``extra`` part, summed) and ``Y`` (background, per
    unit ``T_far``) of the design; with a sun channel one more column each (the sun's
    ``Σ_parts 4π p_g(s·d) P_sun`` and, since a directional sun is not seen in the sky,
    zero)."""
    K = bands * bands
    C = ti.transfer.shape[-1]
    dt = ti.transfer.dtype
    d = ti.dirs.reshape(-1, 3).astype(dt)
    parts = ((ti, phase_g),) + tuple(extra)
    P = sum(phase_columns(tx.transfer.reshape(-1, C)[:, :K], d, gx, bands)
            for tx, gx in parts)
    Y = sh_basis(d, bands)
    if ti.has_sun:
        mu = d @ jnp.asarray(sun_dir, dt)
        col = sum(tx.transfer.reshape(-1, C)[:, K] * (4 * math.pi * hg(mu, gx))
                  for tx, gx in parts)
        P = jnp.concatenate([P, col[:, None]], axis=1)
        Y = jnp.concatenate([Y, jnp.zeros((Y.shape[0], 1), dt)], axis=1)
    return P, ti.t_far.reshape(-1).astype(dt), Y, jnp.broadcast_to(ti.albedo, (3,)).astype(dt), \
        jnp.asarray(1.0 if background else 0.0, dt)


def _unit_sun_dir(sun_dir) -> np.ndarray:
    """``sun_dir`` as a unit float64 3-vector (checked: finite, non-zero)."""
    s = np.asarray(sun_dir, np.float64)
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.linalg.norm(s) == 0:
        raise ValueError(f"sun_dir={sun_dir!r}: expected a non-zero 3-vector")
    return s / np.linalg.norm(s)
