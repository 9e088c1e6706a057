"""Where the SH samples go, in one namespace: `place_samples`, the dispatcher over
every named strategy (`STRATEGIES`), and re-exports of `shfit.sampling.placement` (the
placement strategies), `shfit.sampling.adaptive` (error-driven adaptive placement) and
`shfit.sampling.refine` (optimistix refinement of sample positions), so that
``shfit.sampling.X`` (configs, experiments) keeps working. The dispatcher lives here,
above both `shfit.sampling.placement` and `shfit.sampling.adaptive` (adaptive placement builds
on the
placement strategies), so the imports run one way.
"""

from __future__ import annotations

from jaxtyping import Array, Float

from shfit.core.metrics import field_rel_rms as field_rel_rms
from shfit.core.volume import Volume
from shfit.sampling.adaptive import AdaptiveResult as AdaptiveResult
from shfit.sampling.adaptive import adaptive_samples as adaptive_samples
from shfit.sampling.placement import DEFAULT_COARSE as DEFAULT_COARSE
from shfit.sampling.placement import DEFAULT_DEPTH as DEFAULT_DEPTH
from shfit.sampling.placement import DEFAULT_INSIDE_FRACTION as DEFAULT_INSIDE_FRACTION
from shfit.sampling.placement import DEFAULT_OFFSET as DEFAULT_OFFSET
from shfit.sampling.placement import DEFAULT_OUTSIDE_FRACTION as DEFAULT_OUTSIDE_FRACTION
from shfit.sampling.placement import DEFAULT_THRESHOLD_FRACTION as DEFAULT_THRESHOLD_FRACTION
from shfit.sampling.placement import coarse_density as coarse_density
from shfit.sampling.placement import density_samples as density_samples
from shfit.sampling.placement import isosurface_samples as isosurface_samples
from shfit.sampling.placement import jittered_grid_samples as jittered_grid_samples
from shfit.sampling.placement import primitive_samples as primitive_samples
from shfit.sampling.placement import uniform_samples as uniform_samples
from shfit.sampling.refine import REFINE_METHODS as REFINE_METHODS
from shfit.sampling.refine import REFINE_RIDGE as REFINE_RIDGE
from shfit.sampling.refine import RefineResult as RefineResult
from shfit.sampling.refine import poly_basis_size as poly_basis_size
from shfit.sampling.refine import probe_residuals as probe_residuals
from shfit.sampling.refine import refine_samples as refine_samples

__all__ = [
    "STRATEGIES",
    "place_samples",
    "isosurface_samples",
    "primitive_samples",
    "uniform_samples",
    "density_samples",
    "jittered_grid_samples",
    "coarse_density",
    "AdaptiveResult",
    "adaptive_samples",
    "RefineResult",
    "refine_samples",
    "probe_residuals",
    "field_rel_rms",
    "poly_basis_size",
    "REFINE_METHODS",
    "REFINE_RIDGE",
]

STRATEGIES = ("isosurface", "primitives", "uniform", "density", "jittered_grid", "adaptive")


def place_samples(strategy: str, volume: Volume, count: int, *, seed: int = 0,
                  scene=None, **kw) -> Float[Array, "count 3"]:
    """Place ``count`` samples with a named strategy (one of `STRATEGIES`).

    Args:
        strategy: ``"isosurface"``, ``"primitives"`` (needs ``scene`` with centres, or
            ``centres=``/``radii=`` in ``kw``), ``"uniform"``, ``"density"``,
            ``"jittered_grid"`` or ``"adaptive"`` (needs ``bands=``; see
            `adaptive_samples`; the budget is spent in full, so exactly ``count``).
        volume: the medium.
        count: number of points (> 0).
        seed: random seed.
        scene: the `shfit.scene.scenes.Scene` (for ``"primitives"``).
        **kw: passed to the strategy's function.

    Returns:
        ``(count, 3)`` world positions inside the bbox.
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy={strategy!r}: expected one of {STRATEGIES}")
    if strategy == "isosurface":
        return isosurface_samples(volume, count, seed=seed, **kw)
    if strategy == "primitives":
        centres = kw.pop("centres", None)
        src = centres if centres is not None else scene
        if src is None:
            raise ValueError("strategy='primitives' needs scene=... (with centres) or centres=...")
        return primitive_samples(src, count, volume=volume, seed=seed, **kw)
    if strategy == "uniform":
        return uniform_samples(volume, count, seed=seed, **kw)
    if strategy == "density":
        return density_samples(volume, count, seed=seed, **kw)
    if strategy == "jittered_grid":
        return jittered_grid_samples(volume, count, seed=seed, **kw)
    kw.pop("target_error", None)
    return adaptive_samples(volume, count, seed=seed, target_error=None, **kw).points
