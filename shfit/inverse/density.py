"""Inverse rendering of the density: a density grid recovered from several views.

`fit_density` runs gradient descent on the mean squared image error over all views,
through `shfit.render.image.render_image(..., differentiable=True)` (a ``lax.scan`` march
over every sample, reverse-mode differentiable in the density; docs/design.md, "Physics
and conventions"):

- *Transfer.* Shading needs the SH transfer of the *current* estimate. By default
  (``transfer="exact"``) it is the exact transfer (`shfit.transport.visibility.transfer_at`) of
  the current density at the voxel centres of a coarse grid (``min(level,
  transfer_resolution)^3``, 16^3 by default: `transfer_grid`), a `shfit.fields.base.DenseGrid`
  recomputed **and differentiated** every iteration: the gradient is the full one of
  the image loss (camera-ray attenuation, in-scattering weights and self-shadowing),
  up to the trilinear interpolation of the coarse transfer grid. ``transfer="fixed"``
  rebuilds the transfer at the level's own resolution every ``transfer_every``
  iterations and holds it fixed in between (no gradient through the shadowing). That
  is cheaper per iteration but unstable: with the shadowing held fixed, more density
  looks brighter, each rebuild then darkens the estimate and the loss jumps up; on a
  small blob the mass ran away where the exact mode converged (an observation, not a
  committed measurement).
- *Positivity.* ``density = softplus(theta)``; the optimiser works on ``theta``.
- *Optimiser.* Adam (``beta = (0.9, 0.999)``, ``eps = 1e-8``, the values of Mitsuba 3's
  ``mi.ad.Adam`` and optax), written out in `_adam_step` (optax is not installed here;
  the same update as the Mitsuba tutorial's optimiser, so the comparison in
  ``experiments/bench_inverse.py`` is like for like).
- *Coarse to fine.* The default schedule halves the resolution down to at least
  `MIN_LEVEL_RESOLUTION` (32 -> 8, 16, 32), the iterations split evenly between the
  levels; a level starts from the previous ``theta`` trilinearly upsampled
  (``jax.image.resize``, cell-centred: the grid convention of docs/design.md), with a
  fresh Adam state.
- *Memory.* Each view's render and loss is wrapped in ``jax.checkpoint``: the backward
  pass recomputes one view's march at a time instead of keeping every view's residuals.
  XLA's compiled memory analysis of the gradient step (experiments/bench_inverse.py,
  ``density.memory`` in experiments/results/bench_inverse.json: 32^3, 32x32 views,
  3 bands, a 16^3 transfer grid of 32 directions) gives the same temporaries with and
  without the checkpoint: the step's memory is the reverse-mode shadow march of the
  differentiated transfer grid (shared by the views; bounded by
  `DEFAULT_TRANSFER_RESOLUTION` and the directions), and each further view adds little
  either way (why the checkpoint saves nothing at this size is not established).
- The camera-ray step is half a voxel of the current level and every ray is marched
  through the whole box (`shfit.render.image.full_occupancy`): empty space may fill in.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from shfit.core.volume import Volume
from shfit.fields.base import DenseGrid
from shfit.render.image import Camera, full_occupancy, render_image
from shfit.scene.lighting import Environment, project_sh
from shfit.transport.visibility import DEFAULT_STEP_VOXELS, transfer_at

from ._checks import check_image

__all__ = [
    "DensityFit",
    "DensityState",
    "fit_density",
    "image_loss",
    "transfer_grid",
    "default_schedule",
    "volume_mass",
    "MIN_LEVEL_RESOLUTION",
    "TRANSFER_MODES",
    "DEFAULT_TRANSFER_RESOLUTION",
    "DEFAULT_TRANSFER_DIRECTIONS",
    "ADAM_BETAS",
    "ADAM_EPS",
]

#: Coarsest level of the default coarse-to-fine schedule.
MIN_LEVEL_RESOLUTION = 8
#: `fit_density`'s transfer modes (module docstring).
TRANSFER_MODES = ("exact", "fixed")
#: Largest edge of the differentiated transfer grid (``transfer="exact"``): 16^3 nodes
#: bound the reverse-mode shadow march (nodes x directions x steps residuals) for a 32^3
#: density (its memory: ``density.memory`` in experiments/results/bench_inverse.json).
DEFAULT_TRANSFER_RESOLUTION = 16
#: Sphere directions of `fit_density`'s transfer (its quadrature error by direction
#: count: ``convergence.by_directions`` in experiments/results/bench_visibility.json).
DEFAULT_TRANSFER_DIRECTIONS = 128
#: Adam's moment decay rates and denominator epsilon (Mitsuba 3's and optax's defaults).
ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8


def volume_mass(volume: Volume) -> float:
    """``Σ density * voxel volume``: the medium's total density (world units)."""
    return float(jnp.sum(volume.density) * jnp.prod(volume.voxel_size))


def image_loss(volume: Volume, field, light, targets: Sequence[tuple[Camera, Array]], *,
               background: Environment | str | None = "light", step: float | None = None,
               checkpoint: bool = True) -> Array:
    """Mean squared image error over views, through the differentiable renderer.

    ``mean_v mean_pixels |render_image(volume, field, light, camera_v) - target_v|^2``
    (all three channels), every ray marched through the whole box
    (`shfit.render.image.full_occupancy`), each view under ``jax.checkpoint`` when
    ``checkpoint`` (memory of one view's reverse pass at a time). Differentiable in
    ``volume.density`` (with ``field`` held fixed) and in ``light``.
    """
    with jax.ensure_compile_time_eval():
        occ = full_occupancy(volume)
    # Only the density, the field and the light are traced through the checkpoint; the
    # box (which sets the step and the trip count) stays concrete.
    rest = (volume.bbox_min, volume.bbox_max, volume.sigma_scale, volume.albedo)
    total = jnp.zeros((), volume.density.dtype)
    for cam, tgt in targets:
        def one(dens, fld, lt, cam=cam, tgt=tgt):
            # The renderer reads the box with float() (step, trip count, ray
            # intervals): evaluate whatever does not depend on the traced arguments
            # eagerly, so it runs under jit and jax.checkpoint.
            with jax.ensure_compile_time_eval():
                vol = Volume(dens, *rest)
                img = render_image(vol, fld, lt, cam, background=background, step=step,
                                   occupancy=occ, differentiable=True)
            return jnp.mean(jnp.square(img - tgt))

        if checkpoint:
            one = jax.checkpoint(one)
        total = total + one(volume.density, field, light)
    return total / len(targets)


def transfer_grid(volume: Volume, resolution: int, bands: int, *,
                  directions: int = DEFAULT_TRANSFER_DIRECTIONS) -> DenseGrid:
    """The exact SH transfer of ``volume`` (`shfit.transport.visibility.transfer_at`, step half a
    voxel of the volume) at the voxel centres of a ``resolution^3`` grid over its box,
    as a `shfit.fields.base.DenseGrid`. Traceable and differentiable in ``volume.density``
    (the box must be concrete): the transfer `fit_density` differentiates."""
    with jax.ensure_compile_time_eval():
        lo, hi = np.asarray(volume.bbox_min, np.float64), np.asarray(volume.bbox_max, np.float64)
        h = DEFAULT_STEP_VOXELS * float(np.min((hi - lo) / np.asarray(volume.shape)))
        n = int(math.ceil(float(np.linalg.norm(hi - lo)) / h)) + 1
        shape = (int(resolution),) * 3
        t = transfer_at(volume, _cell_centres(lo, hi, shape, volume.density.dtype), bands,
                        directions=directions, step=h, max_steps=n)
    return DenseGrid(t.reshape(shape + (bands * bands,)), volume.bbox_min, volume.bbox_max)


def default_schedule(resolution: int, iterations: int) -> tuple[tuple[int, int], ...]:
    """Coarse to fine: ``((res, iterations), ...)`` halving ``resolution`` down to at
    least `MIN_LEVEL_RESOLUTION` (at most as many levels as iterations), the iterations
    split evenly (the remainder to the finest level)."""
    res = [int(resolution)]
    while res[0] // 2 >= MIN_LEVEL_RESOLUTION and res[0] % 2 == 0:
        res.insert(0, res[0] // 2)
    res = res[-max(1, min(len(res), int(iterations))):]
    n = int(iterations) // len(res)
    its = [n] * len(res)
    its[-1] += int(iterations) - n * len(res)
    return tuple(zip(res, its, strict=True))


def _cell_centres(lo, hi, shape, dtype):
    """``(nx*ny*nz, 3)`` voxel centres ``lo + (index + 0.5) * voxel`` (x-major order)."""
    axes = [lo[a] + (np.arange(shape[a]) + 0.5) * (hi[a] - lo[a]) / shape[a] for a in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return jnp.asarray(g, dtype)


def _softplus_inv(y):
    y = np.asarray(y, np.float64)
    return np.where(y > 20, y, np.log(np.expm1(np.maximum(y, 1e-30))))


def _upsample(theta, res):
    return jax.image.resize(theta, (res,) * 3, method="linear")


@jax.jit
def _adam_step(theta, grad, m, v, t, lr):
    """One Adam update (bias-corrected), ``t`` the 1-based step count."""
    b1, b2 = ADAM_BETAS
    m = b1 * m + (1 - b1) * grad
    v = b2 * v + (1 - b2) * grad * grad
    mhat = m / (1 - b1 ** t)
    vhat = v / (1 - b2 ** t)
    return theta - lr * mhat / (jnp.sqrt(vhat) + ADAM_EPS), m, v


@dataclasses.dataclass
class DensityState:
    """Where `fit_density` stands (what a checkpoint holds; numpy arrays).

    ``level``: index into the schedule; ``step``: iterations done in that level;
    ``theta``, ``m``, ``v``: parameter and Adam moments at that level's resolution;
    ``loss``, ``seconds``: per finished iteration (all levels).
    """

    level: int
    step: int
    theta: np.ndarray
    m: np.ndarray
    v: np.ndarray
    loss: list
    seconds: list

    def to_arrays(self) -> dict:
        return dict(level=np.int64(self.level), step=np.int64(self.step), theta=self.theta,
                    m=self.m, v=self.v, loss=np.asarray(self.loss, np.float64),
                    seconds=np.asarray(self.seconds, np.float64))

    @classmethod
    def from_arrays(cls, a) -> DensityState:
        return cls(int(a["level"]), int(a["step"]), np.asarray(a["theta"]),
                   np.asarray(a["m"]), np.asarray(a["v"]), [float(x) for x in a["loss"]],
                   [float(x) for x in a["seconds"]])


@dataclasses.dataclass(frozen=True)
class DensityFit:
    """The result of `fit_density`.

    Attributes:
        volume: the recovered `Volume` at the finest level's resolution.
        loss: ``(iterations,)`` image loss (mean squared error over views and pixels)
            at each iteration's parameter, before its update.
        seconds: ``(iterations,)`` wall time of each iteration (loss, gradient and
            update; the first of each level includes compilation, a transfer rebuild
            is counted in the iteration that needs it).
        schedule: ``((resolution, iterations), ...)`` as run.
        final_loss: the loss at the returned volume (with its own transfer).
    """

    volume: Volume
    loss: np.ndarray
    seconds: np.ndarray
    schedule: tuple
    final_loss: float

    @property
    def time_per_iteration(self) -> float:
        """Median wall time of the iterations that did not compile."""
        starts, i = set(), 0
        for _, n in self.schedule:
            starts.add(i)
            i += n
        s = [t for j, t in enumerate(self.seconds) if j not in starts]
        return float(np.median(s)) if s else float("nan")


class _LRU:
    """A small least-recently-used map (the compiled gradients of recent problems)."""

    def __init__(self, size: int):
        self.size, self.items = size, {}

    def get(self, key):
        v = self.items.pop(key, None)
        if v is not None:
            self.items[key] = v
        return v

    def put(self, key, value):
        self.items.pop(key, None)
        self.items[key] = value
        while len(self.items) > self.size:
            self.items.pop(next(iter(self.items)))


#: `fit_density`'s jitted value-and-gradient by problem content (`_problem_key`): a fit
#: resumed from its checkpoint, or run again on the same targets, reuses the compiled
#: function (the jit cache is per function object, and each call makes a new closure).
_COMPILED = _LRU(2)


def _problem_key(tgt, l_sh, background, lo, hi, sigma_scale, albedo, bands, transfer,
                 transfer_resolution, transfer_directions, dt) -> tuple:
    """Everything the loss closes over, as a hashable key (array contents by digest)."""

    def digest(a):
        a = np.ascontiguousarray(np.asarray(a))
        return (a.shape, str(a.dtype), hashlib.sha256(a.tobytes()).hexdigest())

    cams = tuple((tuple(np.asarray(c.origin, np.float64).tolist()),
                  tuple(np.asarray(c.target, np.float64).tolist()), c.fov, c.width,
                  c.height) for c, _ in tgt)
    bg = ("light",) if isinstance(background, str) else ("env", digest(background.map))
    return (cams, tuple(digest(im) for _, im in tgt), digest(l_sh), bg,
            tuple(lo.tolist()), tuple(hi.tolist()), float(sigma_scale),
            tuple(np.broadcast_to(np.asarray(albedo, np.float64), (3,)).tolist()),
            int(bands), transfer, int(transfer_resolution), int(transfer_directions),
            str(dt))


def _check_targets(targets):
    if not isinstance(targets, list | tuple) or not targets:
        raise ValueError("targets: expected a non-empty list of (camera, image) pairs")
    out = []
    for i, t in enumerate(targets):
        if not (isinstance(t, tuple | list) and len(t) == 2 and isinstance(t[0], Camera)):
            raise ValueError(f"targets[{i}]: expected a (Camera, image) pair")
        out.append((t[0], check_image(t[1], t[0], f"targets[{i}] image")))
    return out



def _check_density_inputs(targets, dtype, bbox, resolution, iterations, learning_rate,
                          schedule, init_density, transfer, transfer_resolution,
                          transfer_directions, transfer_every):
    """`fit_density`'s checks, in its order: the checked targets, the dtype, the box
    ``(lo, hi)`` (float64) and the schedule."""
    tg = _check_targets(targets)
    dt = jnp.dtype(dtype)
    if dt == jnp.float64 and not jax.config.read("jax_enable_x64"):
        raise ValueError("dtype=float64 needs jax_enable_x64")
    lo, hi = (np.asarray(b, np.float64) for b in bbox)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ValueError(f"bbox={bbox!r}: expected (bbox_min, bbox_max), two 3-vectors"
                         " with bbox_min < bbox_max")
    for name, v in (("iterations", iterations), ("resolution", resolution),
                    ("transfer_every", transfer_every),
                    ("transfer_resolution", transfer_resolution),
                    ("transfer_directions", transfer_directions)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"{name}={v!r}: expected an integer >= 1")
    if transfer not in TRANSFER_MODES:
        raise ValueError(f"transfer={transfer!r}: expected one of {TRANSFER_MODES}")
    if not (math.isfinite(learning_rate) and learning_rate > 0):
        raise ValueError(f"learning_rate={learning_rate!r}: expected a number > 0")
    if not (math.isfinite(init_density) and init_density > 0):
        raise ValueError(f"init_density={init_density!r}: expected a number > 0")
    sched = default_schedule(resolution, iterations) if schedule is None else \
        tuple((int(r), int(n)) for r, n in schedule)
    if sum(n for _, n in sched) != iterations or any(r < 2 or n < 0 for r, n in sched):
        raise ValueError(f"schedule={sched}: resolutions >= 2 and iterations summing to"
                         f" iterations={iterations}")
    return tg, dt, lo, hi, sched


def _shading_light(light, bands, dt):
    """``(l_sh (K, 3), background, bands)`` of `fit_density`'s ``light``: an
    `Environment`'s projection and its map, or SH coefficients and ``"light"``."""
    if isinstance(light, Environment):
        bands = 3 if bands is None else int(bands)
        return project_sh(light, bands).astype(dt), Environment(light.map.astype(dt)), bands
    l_sh = jnp.asarray(light, dt)
    K = l_sh.shape[0]
    bands = int(round(math.sqrt(K))) if bands is None else int(bands)
    if l_sh.shape != (bands * bands, 3):
        raise ValueError(f"light: expected an Environment or ({bands * bands}, 3) SH"
                         f" coefficients; got shape {l_sh.shape}")
    return l_sh, "light", bands


@dataclasses.dataclass(frozen=True, eq=False)  # hashed by identity (jit closes over it)
class _Objective:
    """`fit_density`'s loss of ``theta`` (``density = softplus(theta)``) and the transfer
    it shades with (module docstring, "Transfer")."""

    targets: list
    l_sh: Array
    background: Environment | str
    lo: Array
    hi: Array
    sigma_scale: float
    albedo: object
    bands: int
    transfer_resolution: int
    transfer_directions: int

    def volume(self, theta):
        return Volume(jax.nn.softplus(theta), self.lo, self.hi, self.sigma_scale, self.albedo)

    def loss_exact(self, theta):
        vol = self.volume(theta)
        field = transfer_grid(vol, min(theta.shape[0], self.transfer_resolution), self.bands,
                              directions=self.transfer_directions)
        return image_loss(vol, field, self.l_sh, self.targets, background=self.background)

    def loss_fixed(self, theta, values):
        return image_loss(self.volume(theta), DenseGrid(values, self.lo, self.hi), self.l_sh,
                          self.targets, background=self.background)

    def fixed_transfer(self, theta):
        return transfer_grid(self.volume(theta), theta.shape[0], self.bands,
                             directions=self.transfer_directions).values


def _descend(vg, obj: _Objective, sched, state: DensityState, transfer: str,
             transfer_every: int, learning_rate: float, dt, on_iteration):
    """Adam over the schedule's levels from ``state`` (updated in place, handed to
    ``on_iteration`` after every iteration): the final ``theta``."""
    theta = jnp.asarray(state.theta, dt)
    m, v = jnp.asarray(state.m, dt), jnp.asarray(state.v, dt)
    lr = jnp.asarray(learning_rate, dt)
    for level in range(state.level, len(sched)):
        res, n_it = sched[level]
        if theta.shape != (res,) * 3:  # a new level: upsample, fresh Adam state
            theta = _upsample(theta, res)
            m, v = jnp.zeros_like(theta), jnp.zeros_like(theta)
            state.step = 0
        values = None
        for it in range(state.step, n_it):
            t0 = time.perf_counter()
            if transfer == "exact":
                loss, g = vg(theta)
            else:
                if values is None or it % transfer_every == 0:
                    values = obj.fixed_transfer(theta)
                loss, g = vg(theta, values)
            theta, m, v = _adam_step(theta, g, m, v, jnp.asarray(it + 1, dt), lr)
            theta.block_until_ready()
            state.loss.append(float(loss))
            state.seconds.append(time.perf_counter() - t0)
            state.level, state.step = level, it + 1
            state.theta, state.m, state.v = np.asarray(theta), np.asarray(m), np.asarray(v)
            if on_iteration is not None:
                on_iteration(state)
        if level + 1 < len(sched):
            state.level, state.step = level + 1, 0
    return theta


def fit_density(targets: Sequence[tuple[Camera, Array]], light, *, bbox,
                resolution: int = 32, iterations: int = 64, learning_rate: float = 0.05,
                sigma_scale: float = 1.0, albedo=1.0, bands: int | None = None,
                schedule: Sequence[tuple[int, int]] | None = None,
                init_density: float = 0.05, transfer: str = "exact",
                transfer_resolution: int = DEFAULT_TRANSFER_RESOLUTION,
                transfer_directions: int = DEFAULT_TRANSFER_DIRECTIONS,
                transfer_every: int = 8, dtype=jnp.float32,
                state: DensityState | None = None,
                on_iteration: Callable[[DensityState], None] | None = None) -> DensityFit:
    """Recover a density grid from several views by gradient descent (module docstring).

    Args:
        targets: ``[(camera, image (H, W, 3)), ...]`` linear HDR views of the medium.
        light: an `Environment` (its SH projection shades, the map itself is the
            background, as in `shfit.render.image.render_reference`) or ``(K, 3)`` SH
            coefficients (background: their band-limited radiance).
        bbox: ``(bbox_min, bbox_max)`` of the grid (world units).
        resolution: the finest grid, ``resolution^3`` (32 by default).
        iterations: total gradient steps over all levels.
        learning_rate: Adam's step size on ``theta`` (``density = softplus(theta)``).
        sigma_scale, albedo: the medium's known extinction scale and albedo.
        bands: SH bands of the shading (default 3 for an `Environment`, else from
            ``light``'s shape).
        schedule: ``((res, iterations), ...)`` coarse to fine (default
            `default_schedule`); its iterations must sum to ``iterations``.
        init_density: the constant density everything starts from.
        transfer: ``"exact"`` (default): the transfer of the current density at the
            nodes of a ``min(level, transfer_resolution)^3`` grid, recomputed and
            differentiated every iteration (the full gradient); ``"fixed"``: the
            transfer at the level's own voxel centres, rebuilt every
            ``transfer_every`` iterations and held fixed (no gradient through the
            shadowing; cheaper, but it can diverge: module docstring).
        transfer_resolution, transfer_directions: the transfer grid's largest edge and
            its sphere quadrature.
        transfer_every: (``transfer="fixed"``) rebuild period in iterations.
        dtype: float32 (default) or float64 (needs ``jax_enable_x64``).
        state: resume from this `DensityState` (a checkpoint) instead of the start.
        on_iteration: called with the `DensityState` after every iteration (e.g. to
            write a checkpoint).

    Returns:
        `DensityFit` (volume, per-iteration loss and seconds, schedule, final loss).
    """
    tg, dt, lo, hi, sched = _check_density_inputs(
        targets, dtype, bbox, resolution, iterations, learning_rate, schedule, init_density,
        transfer, transfer_resolution, transfer_directions, transfer_every)
    l_sh, background, bands = _shading_light(light, bands, dt)
    tgt = [(c, jnp.asarray(im, dt)) for c, im in tg]
    lo_j, hi_j = jnp.asarray(lo, dt), jnp.asarray(hi, dt)
    obj = _Objective(tgt, l_sh, background, lo_j, hi_j, sigma_scale, albedo, bands,
                     transfer_resolution, transfer_directions)
    key = _problem_key(tgt, l_sh, background, lo, hi, sigma_scale, albedo, bands, transfer,
                       transfer_resolution, transfer_directions, dt)
    vg = _COMPILED.get(key)
    if vg is None:  # one compiled gradient per problem (a resumed fit reuses it)
        vg = jax.jit(jax.value_and_grad(obj.loss_exact if transfer == "exact"
                                        else obj.loss_fixed))
        _COMPILED.put(key, vg)
    if state is None:
        r0 = sched[0][0]
        theta0 = np.full((r0,) * 3, _softplus_inv(init_density), dt)
        state = DensityState(0, 0, theta0, np.zeros_like(theta0), np.zeros_like(theta0),
                             [], [])
    theta = _descend(vg, obj, sched, state, transfer, transfer_every, learning_rate, dt,
                     on_iteration)
    vol = obj.volume(theta)
    vol = Volume(jnp.asarray(np.asarray(vol.density)), lo_j, hi_j, sigma_scale, albedo)
    # The final loss by the compiled gradient's value (no second compilation).
    if transfer == "exact":
        final = float(vg(theta)[0])
    else:
        final = float(vg(theta, obj.fixed_transfer(theta))[0])
    return DensityFit(vol, np.asarray(state.loss), np.asarray(state.seconds), sched, final)
