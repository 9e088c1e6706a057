"""A run's bounces and direct sun: the multiple-scattering grids of ``[render] bounces
= N`` (`MultipleScattering`, `stage_multiple_scattering`) and how each method carries
them (added to its image, folded into its field, or fitted by its own model), and the
direct sun's transmittance per method (`stage_sun`).

What a method's single-scattering field holds of bounces 2..N, by the phase
(`MultipleScattering.folded`, `MultipleScattering.separate`), is in the class docstring
and in docs/design.md (physics, bounces).
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from shfit._internal.timing import timed
from shfit.app.models import MODELS, fit_model
from shfit.app.run.setup import RunSetup, ms_reference_resolution, ms_resolution
from shfit.core.volume import trilinear
from shfit.fields import tucker as tk
from shfit.fields.base import DenseGrid
from shfit.fields.dense import dense_grid_sweep, grid_points
from shfit.fields.multiscatter import SunFittedBounces, bounces_transfer, ms_fields
from shfit.render import image as render
from shfit.scene.phase import effective_light, hg, phase_light
from shfit.transport.sun import SunFitted, SunGrid, sun_transmittance_at, sun_transmittance_grid

__all__ = ["MultipleScattering", "stage_multiple_scattering", "stage_sun"]


def _from_grid(model: str | None) -> bool:
    """Whether ``model`` fits the SH grid at ``[fit] grid_resolution`` rather than the
    samples (`shfit.app.models.FitModel.from_grid`: Tucker)."""
    entry = MODELS.get(model)
    return entry is not None and entry.from_grid


def _fit_grid_res(setup: RunSetup) -> tuple[int, int, int]:
    """The nodes of the grid a `_from_grid` model fits (``[fit] grid_resolution``)."""
    vol = setup.volume
    return tk.grid_shape(vol.bbox_min, vol.bbox_max, setup.cfg.fit.grid_resolution)


def stage_sun(setup: RunSetup, field, model: str | None = None, samples=None):
    """The direct sun's transmittance for ``field``, timed: ``(sun_field, s, compile_s)``
    (``(None, 0, 0)`` without a direct sun). Moving the sun costs this: one sweep
    (`RunSetup.sun_field`, ``model`` None: the baselines), or for a fitted ``model``
    the exact ``T`` (plus the folded bounces' sun channel) at its own ``samples``, or
    at its grid's nodes for a model fitted to the grid, fitted by the same model
    (`shfit.transport.sun.SunFitted`; `shfit.fields.multiscatter.SunFittedBounces`
    when bounces are folded in)."""
    if setup.sun is None:
        return None, 0.0, 0.0
    if model is None:
        return timed(lambda: setup.sun_field(field), repeat=False)
    if _from_grid(model):
        return timed(lambda: _fit_sun_grid(setup, model), repeat=False)
    return timed(lambda: _fit_sun_samples(setup, model, samples), repeat=False)


def _fit_sun_grid(setup: RunSetup, model: str):
    """`stage_sun`'s fit for a model fitted to the grid: ``T`` swept at its nodes."""
    vol = setup.volume
    res = _fit_grid_res(setup)
    T = sun_transmittance_grid(vol, res, setup.sun.direction, step=setup.vis_step)
    if setup.ms is not None:
        T = T + setup.ms.methods_sun_at(grid_points(vol, res).reshape(-1, 3)
                                        ).reshape(T.shape)
    return _sun_fitted(setup)(fit_model(model, setup.cfg, None, None, vol,
                                        camera=setup.camera, grid=T[..., None]))


def _fit_sun_samples(setup: RunSetup, model: str, samples):
    """`stage_sun`'s fit for a model fitted to the samples: exact ``T`` at them."""
    T = sun_transmittance_at(setup.volume, samples.points, setup.sun.direction,
                             step=setup.vis_step)
    if setup.ms is not None:
        T = T + setup.ms.methods_sun_at(samples.points)
    return _sun_fitted(setup)(fit_model(model, setup.cfg, samples.points, T[:, None],
                                        setup.volume, camera=setup.camera))


def _sun_fitted(setup: RunSetup):
    """The fitted sun field's class: `shfit.transport.sun.SunFitted` (``T``, clamped to [0, 1]),
    or with bounces folded in `shfit.fields.multiscatter.SunFittedBounces` (clamped at 0:
    the scattered sunlight's fluence may exceed 1)."""
    if setup.ms is not None and setup.ms.folded is not None:
        return SunFittedBounces
    return SunFitted


def _sun_bytes(sun_T) -> int:
    return 0 if sun_T is None else int(sun_T.storage_bytes)


def _sun_info(sun_T, seconds) -> dict:
    if sun_T is None:
        return {}
    shape = getattr(getattr(sun_T, "values", None), "shape", None)
    return dict(sun_field=type(sun_T).__name__, sun_precompute_s=seconds,
                sun_resolution=None if shape is None else list(shape))


@dataclasses.dataclass(frozen=True)
class MultipleScattering:
    """The bounces 2..N of ``[render] bounces = N`` (`shfit.fields.multiscatter`): ``reference``
    the grid at twice the ``[dense]`` resolution (at most the volume's own), seeded by
    its own dense transfer (what the reference and exact SH add to their exact single
    scattering), ``methods`` the grid at the ``[dense]`` resolution (what the dense grid
    and the fitted models carry); each the *diffuse* part (`shfit.fields.multiscatter.Bounces`,
    shaded with the isotropic phase) ``(gx, gy, gz, K[+1])``, the last channel the direct
    sun's bounces. With ``phase_g > 0`` also the *forward* parts ``reference_forward``
    and ``methods_forward`` (shaded with the HG phase; None otherwise).

    What a method's single-scattering field holds (`folded`): at ``g = 0`` the diffuse
    grid (its phase is the field's), at ``g > 0`` the forward grid (the diffuse one is
    rendered on its own, `separate`), at ``g < 0`` nothing (the diffuse one on its
    own)."""

    reference: jax.Array
    methods: jax.Array
    reference_s: float
    methods_s: float
    bounce_means: list
    _K: int = 0
    _box: tuple = ()
    phase_g: float = 0.0
    reference_forward: jax.Array | None = None
    methods_forward: jax.Array | None = None
    #: for ``bounces = "all"``: each grid's `shfit.fields.msolve.SolveInfo` as a dict
    solves: dict | None = None

    @property
    def folded(self) -> jax.Array | None:
        """The methods' grid added to their single-scattering field (class docstring)."""
        return self.methods if self.phase_g == 0.0 else self.methods_forward

    @property
    def separate(self) -> jax.Array | None:
        """The methods' grid rendered on its own with the isotropic phase, or None."""
        return None if self.phase_g == 0.0 else self.methods

    def _at(self, grid, points, channels):
        if grid is None:
            n = jnp.asarray(points).shape[0]
            return jnp.zeros((n,) if isinstance(channels, int) else (n, self._K),
                             self.methods.dtype)
        g = grid[..., channels]
        lo, hi = self._box
        return trilinear(g, lo, hi, jnp.asarray(points, g.dtype))

    def methods_sky_at(self, points):
        """The `folded` grid's SH channels at ``points`` (zeros when nothing is)."""
        return self._at(self.folded, points, slice(0, self._K))

    def methods_sun_at(self, points):
        """The `folded` grid's sun channel at ``points``."""
        return self._at(self.folded, points, self._K)

    def separate_sky_at(self, points):
        return self._at(self.separate, points, slice(0, self._K))

    def separate_sun_at(self, points):
        return self._at(self.separate, points, self._K)


def _warn_unconverged(which: str, res, info, cfg) -> None:
    if info is not None and not info.converged:
        warnings.warn(f"[render] bounces = \"all\": the {which} multiple-scattering grid"
                      f" ({'x'.join(map(str, res))}) stopped at [render] ms_max_iter ="
                      f" {cfg.render.ms_max_iter} sweeps with relative residual"
                      f" {info.residual:.3g} > ms_tol = {cfg.render.ms_tol:g}; its best"
                      " iterate is kept", RuntimeWarning, stacklevel=3)


def stage_multiple_scattering(setup: RunSetup) -> RunSetup:
    """The two multiple-scattering grids of a run with ``[render] bounces`` > 1 or
    ``"all"`` (timed), on the setup; the setup itself with ``bounces = 1``. The methods'
    grid is at ``[render] ms_resolution``, the reference's twice as fine
    (`shfit.app.run.setup.ms_reference_resolution`)."""

    cfg = setup.cfg
    if not cfg.render.scatters:
        return setup
    vol, rc = setup.volume, cfg.render
    kw = setup.transfer_kw
    sun_dir = None if setup.sun is None else setup.sun.direction

    def grid(res, start=None):
        return bounces_transfer(vol, res, setup.bands, rc.bounces, phase_g=setup.phase_g,
                                sun_dir=sun_dir, solver=rc.ms_solver, tol=rc.ms_tol,
                                max_iter=rc.ms_max_iter, start=start, **kw)

    res, ref_res = ms_resolution(cfg, vol), ms_reference_resolution(cfg, vol)
    # the methods' grid first: for "all" its solution starts the reference's solve
    meth, meth_s, _ = timed(lambda: grid(res), repeat=False)
    _warn_unconverged("methods'", res, meth.solve, cfg)
    ref, ref_s, _ = timed(lambda: grid(ref_res, meth if meth.solve else None),
                          repeat=False)
    _warn_unconverged("reference's", ref_res, ref.solve, cfg)
    ms = MultipleScattering(ref.diffuse, meth.diffuse, ref_s, meth_s,
                            [float(jnp.mean(p[..., 0])) for p in ref.per_bounce],
                            setup.bands ** 2, (vol.bbox_min, vol.bbox_max),
                            phase_g=float(setup.phase_g), reference_forward=ref.forward,
                            methods_forward=meth.forward,
                            solves=None if ref.solve is None else dict(
                                reference=ref.solve.as_dict(),
                                methods=meth.solve.as_dict()))
    return dataclasses.replace(setup, ms=ms)


def _plus_ms(setup: RunSetup, img, which: str):
    """``img`` plus the image of bounces 2..N from the ``which`` grid (the diffuse part
    with the isotropic phase, the forward part with the run's), and its info."""
    if setup.ms is None:
        return img, {}

    grid, fwd = setup.ms.reference, setup.ms.reference_forward

    def extra():
        out = render.ms_image(setup.volume, grid, setup.light_sh, setup.camera, sun=setup.sun,
                       **setup.render_kw)
        if fwd is not None:
            out = out + render.ms_image(setup.volume, fwd, setup.light_sh, setup.camera,
                                 sun=setup.sun, phase_g=setup.phase_g, **setup.render_kw)
        return out

    extra, run_s, _ = timed(extra, repeat=False)
    return np.asarray(img) + np.asarray(extra), dict(
        ms_grid=list(grid.shape[:3]), ms_s=setup.ms.reference_s, ms_render_s=run_s)


def _with_ms_grid(setup: RunSetup, field, sun_T):
    """The dense grid (and its sun grid) with the methods' `MultipleScattering.folded`
    bounces added (trilinear at the dense grid's nodes where ``[render] ms_resolution``
    differs from ``[dense] resolution``)."""
    if setup.ms is None:
        return field, sun_T, {}

    g = setup.ms.folded
    info = dict(ms_grid=list(setup.ms.methods.shape[:3]), ms_s=setup.ms.methods_s)
    if g is None:
        return field, sun_T, info
    K = setup.bands ** 2
    shape = tuple(field.values.shape[:3])
    if tuple(g.shape[:3]) != shape:
        pts = grid_points(setup.volume, shape).reshape(-1, 3)
        g = jnp.concatenate([setup.ms.methods_sky_at(pts)]
                            + ([setup.ms.methods_sun_at(pts)[:, None]]
                               if sun_T is not None else []), axis=-1)
        g = g.reshape(shape + (-1,))
    field = DenseGrid(field.values + g[..., :K].astype(field.values.dtype),
                      field.bbox_min, field.bbox_max)
    if sun_T is not None:
        sun_T = SunGrid(sun_T.values + g[..., K].astype(sun_T.values.dtype),
                        sun_T.bbox_min, sun_T.bbox_max)
    return field, sun_T, info


def _samples_with_ms(setup: RunSetup, samples):
    """The samples' transfer plus the methods' `MultipleScattering.folded` bounces at
    them (what a fitted model fits with ``bounces > 1``)."""
    if setup.ms is None:
        return samples, {}
    vals = samples.values + setup.ms.methods_sky_at(samples.points)
    return dataclasses.replace(samples, values=vals), dict(
        ms_grid=list(setup.ms.methods.shape[:3]), ms_s=setup.ms.methods_s)


def _separate_ms_image(setup: RunSetup, field=None, sun_field=None):
    """The image of the methods' `MultipleScattering.separate` bounces (isotropic phase,
    no background): the dense grid's own (``field`` None) or the given fitted ``field``
    and ``sun_field``; None when the bounces are folded into the field."""
    if setup.ms is None or setup.ms.separate is None:
        return None
    if field is None:
        return render.ms_image(setup.volume, setup.ms.separate, setup.light_sh, setup.camera,
                        sun=setup.sun, **setup.render_kw)
    return render.render_image(setup.volume, field, setup.light_sh, setup.camera,
                               background=None, sun=setup.sun, sun_field=sun_field,
                               **setup.render_kw)


def _viewer_images_with_ms(setup: RunSetup, field, sun_T, ms_field, ms_sun):
    """A method's `shfit.render.image.TransferImages` for the viewer when its diffuse bounces
    are rendered on their own (``phase_g != 0``): the single-scattering field's transfer
    images plus, per pixel, the channels ``ΔP`` that the page's HG basis turns into the
    diffuse bounces' isotropic image. With ``E(d)`` the effective-light matrix of the
    pixel's ray (``E_{ki} = 4π Σ_j G_{kij} g^{l_j} Y_j(d)``, symmetric and positive
    definite: the HG lobe is positive), ``ΔP = E(d)^{-1} P_ms`` makes ``ΔP · l'(d) =
    P_ms · l`` for every light; the sun's ``ΔP_sun = P_ms,sun / (4π p(s·d))``. Exact
    for relighting (the diffuse part stays linear in the light); the page clamps the
    sum at zero where the run clamped each part."""
    kw = dict(sun=setup.sun, **setup.render_kw)
    single = render.transfer_images(setup.volume, field, setup.camera, sun_field=sun_T, **kw)
    if ms_field is None:  # the dense grid's own
        ms_field, ms_sun = ms_fields(setup.volume, setup.ms.separate, setup.bands,
                                     sun=setup.sun)
    ms_ti = render.transfer_images(setup.volume, ms_field, setup.camera, sun_field=ms_sun,
                                   **kw)
    P, Pm = single.transfer, ms_ti.transfer
    K = setup.bands ** 2
    dt = P.dtype
    M = 4 * np.pi * phase_light(jnp.eye(K, dtype=dt), setup.phase_g, setup.bands)
    E = effective_light(M, single.dirs)  # (H, W, K, K): rows k, light i
    dP = jnp.linalg.solve(E, Pm[..., :K, None])[..., 0]
    if setup.sun is not None:
        s = jnp.asarray(setup.sun.direction, dt)
        p = hg(single.dirs @ s, setup.phase_g)
        dP = jnp.concatenate([dP, Pm[..., K:] / (4 * np.pi * p)[..., None]], axis=-1)
    return dataclasses.replace(single, transfer=P + dP.astype(dt))


def _grid_with_ms(setup: RunSetup, model: str):
    """For a model fitted to the grid (`_from_grid`: Tucker) with bounces folded into the
    field: the SH grid swept at ``[fit] grid_resolution`` plus the methods'
    `MultipleScattering.folded` bounces at its nodes (what the model fits); None
    otherwise (`fit_model`'s own sweep)."""
    if not _from_grid(model) or setup.ms is None or setup.ms.folded is None:
        return None
    vol = setup.volume
    res = _fit_grid_res(setup)
    grid = dense_grid_sweep(vol, res, setup.bands, **setup.transfer_kw)
    pts = grid_points(vol, res).reshape(-1, 3)
    return grid + setup.ms.methods_sky_at(pts).reshape(grid.shape)


def _fit_separate_ms(setup: RunSetup, model: str, samples):
    """A fitted ``model``'s own fit of the `MultipleScattering.separate` bounces (the
    same model and samples as its single-scattering field; a model fitted to the grid,
    Tucker: of the grid at ``[fit] grid_resolution``), with its sun channel
    (`shfit.transport.sun.SunFitted`): ``(field, sun_field | None)``, or
    ``(None, None)`` when nothing is separate."""
    if setup.ms is None or setup.ms.separate is None:
        return None, None
    cfg, vol = setup.cfg, setup.volume
    if _from_grid(model):
        res = _fit_grid_res(setup)
        pts = grid_points(vol, res).reshape(-1, 3)
        sky = setup.ms.separate_sky_at(pts).reshape(tuple(res) + (-1,))
        field = fit_model(model, cfg, None, None, vol, camera=setup.camera,
                          light_sh=setup.light_sh, grid=sky)
        sun = None if setup.sun is None else SunFittedBounces(fit_model(
            model, cfg, None, None, vol, camera=setup.camera,
            grid=setup.ms.separate_sun_at(pts).reshape(tuple(res) + (1,))))
        return field, sun
    pts = samples.points
    field = fit_model(model, cfg, pts, setup.ms.separate_sky_at(pts), vol,
                      camera=setup.camera, light_sh=setup.light_sh)
    sun = None if setup.sun is None else SunFittedBounces(fit_model(
        model, cfg, pts, setup.ms.separate_sun_at(pts)[:, None], vol, camera=setup.camera))
    return field, sun


def _reference_for_viewer(ti, img, setup: RunSetup):
    """The reference's `TransferImages` as the viewer shows it: its RGB transfer, with
    the bounces 2..N (an added image under the run's light) folded in, so that
    ``albedo * transfer + T_far L_env`` is the reference image."""
    if setup.ms is None:
        return ti
    alb = np.asarray(ti.albedo)
    single = np.asarray(render.compose(ti, jnp.eye(3, dtype=ti.transfer.dtype), setup.env))
    extra = (np.asarray(img) - single) / np.where(alb > 0, alb, 1.0)
    return dataclasses.replace(ti, transfer=ti.transfer + jnp.asarray(extra, ti.transfer.dtype))
