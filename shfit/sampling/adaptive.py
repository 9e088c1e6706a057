"""Error-driven adaptive sample placement: add samples where the current fit is worst
on validation probes, refit, repeat to a target error or a budget
(`adaptive_samples`; ``"adaptive"`` in `shfit.sampling.place_samples`).

The probes and the initial set come from `shfit.sampling.placement` (`density_samples`,
`isosurface_samples`); exact SH at the samples from `shfit.transport.visibility.transfer_at`;
the default fit is `shfit.fields.poly.fit_polynomial`; the error is
`shfit.core.metrics.field_rel_rms`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from shfit.core.metrics import field_rel_rms
from shfit.core.volume import Volume
from shfit.fields.poly import fit_polynomial, num_terms
from shfit.sampling.placement import (
    check_count,
    check_volume,
    clip_to_box,
    density_samples,
    isosurface_samples,
    require_density,
)
from shfit.transport.visibility import transfer_at

__all__ = ["AdaptiveResult", "adaptive_samples"]


@dataclasses.dataclass(frozen=True)
class AdaptiveResult:
    """What `adaptive_samples` found.

    Attributes:
        points: ``(n, 3)`` sample positions (``n`` = the budget, or fewer when the
            target error was reached first), in the order they were added.
        values: ``(n, K)`` exact SH transfer at ``points``.
        field: the final fitted `TransferField` (fitted on all ``n`` samples).
        trajectory: ``((n_samples, probe_rel_rms), ...)`` after each fit.
        test_trajectory: the same on held-out ``test_probes`` (empty when none given).
        probes, probe_values: ``(P, 3)``, ``(P, K)`` the validation probes that drove it.
        reached_target: whether ``target_error`` was met.
        transfer_s, fit_s: wall seconds spent in `transfer_at` and in fit + probe eval.
    """

    points: Array
    values: Array
    field: object
    trajectory: tuple
    test_trajectory: tuple
    probes: Array
    probe_values: Array
    reached_target: bool
    transfer_s: float
    fit_s: float


def _default_fit_fn(degree: int):
    def fit_fn(points, values):
        return fit_polynomial(points, values, degree)

    return fit_fn


def _sub_seeds(seed: int, n: int) -> list[int]:
    return [int(s) for s in np.random.default_rng(seed).integers(0, 2**31 - 1, size=n)]


def adaptive_samples(volume: Volume, count: int, *, bands: int,
                     fit_fn: Callable | None = None, degree: int = 3,
                     probes=2048, probe_values=None, initial=None, batch=None,
                     target_error: float | None = None, jitter: float = 1.0,
                     test_probes=None, test_values=None, seed: int = 0,
                     transfer_kw: dict | None = None) -> AdaptiveResult:
    """Error-driven placement: add samples where the fitted field is worst, refit, repeat.

    1. Validation probes (``probes`` points drawn by `density_samples`, or given) get
       their exact SH once, in one `transfer_at` call.
    2. An initial set (``initial`` points from `isosurface_samples`, or given) is
       computed and fitted with ``fit_fn``.
    3. Each round: the squared error ``e_i = |f(p_i) - t(p_i)|^2`` at every probe;
       ``batch`` probes are picked *without replacement with probability proportional
       to* ``e_i`` (Gumbel top-k, so the batch spreads over all bad regions instead of
       piling onto the single worst one); a new sample goes near each, jittered
       uniformly by up to ``jitter`` voxels per axis (clipped to the bbox); their exact
       SH comes from one batched `transfer_at` call; refit.
    4. Stop when the probe rel. RMS error is at most ``target_error`` or the budget
       ``count`` is spent (the last batch is trimmed, so ``n == count`` exactly).

    The probes that steer the placement are also the ones it is judged on, so its
    ``trajectory`` is optimistic; pass independent ``test_probes`` (and optionally
    ``test_values``) for an honest ``test_trajectory``.

    Args:
        volume: the medium (must have some density).
        count: sample budget (> 0, at least the basis size of the default fit).
        bands: SH bands ``L``; values are ``(n, L*L)``.
        fit_fn: ``fit_fn(points (n, 3), values (n, K)) -> TransferField``; default
            `shfit.fields.poly.fit_polynomial` of ``degree``.
        degree: degree of the default fit (checks the budget against its basis).
        probes: number of validation probes, or an ``(P, 3)`` array.
        probe_values: ``(P, K)`` exact SH at given probes (computed when omitted).
        initial: number of initial samples (default ``max(2 * basis, count // 4)``,
            capped at ``count``) or an ``(n0, 3)`` array.
        batch: samples added per round (default ``max(1, (count - n0) // 8)``).
        target_error: stop once the probe rel. RMS is at or below this.
        jitter: jitter half-width in voxels of the volume.
        test_probes, test_values: held-out ``(Q, 3)`` probes (and ``(Q, K)`` values).
        seed: random seed.
        transfer_kw: keyword arguments of `transfer_at` (``directions``, ``step``).

    Returns:
        `AdaptiveResult`.
    """
    volume = check_volume(volume)
    count = check_count(count)
    require_density(volume, "adaptive_samples")
    fit_fn, n_basis = _resolve_fit(fit_fn, degree, count)
    if target_error is not None and not (np.isfinite(target_error) and target_error > 0):
        raise ValueError(f"target_error={target_error}: expected a positive error or None")
    if not (np.isfinite(jitter) and jitter >= 0):
        raise ValueError(f"jitter={jitter}: expected a finite number of voxels >= 0")
    s_probe, s_init, s_pick = _sub_seeds(seed, 3)
    exact = _ExactTransfer(volume, bands, dict(transfer_kw or {}))
    probes, probe_values = _probe_set(volume, probes, probe_values, bands, s_probe, exact)
    if test_probes is not None:
        test_probes = jnp.asarray(test_probes, volume.density.dtype)
        test_values = exact(test_probes) if test_values is None else jnp.asarray(test_values)
    points = _initial_points(volume, initial, count, n_basis, s_init)
    if batch is None:
        batch = max(1, (count - points.shape[0]) // 8)
    batch = check_count(batch, "batch")
    values = exact(points)

    rng = np.random.default_rng(s_pick)
    pv = np.asarray(probe_values, np.float64)
    traj, test_traj = [], []
    t_fit = 0.0
    reached = False
    while True:
        t0 = time.perf_counter()
        field = fit_fn(points, values)
        pred = np.asarray(field.eval(probes), np.float64)
        t_fit += time.perf_counter() - t0
        err_i = np.sum((pred - pv) ** 2, axis=1)
        rel = float(np.sqrt(err_i.sum() / max(np.sum(pv**2), 1e-300)))
        n = int(points.shape[0])
        traj.append((n, rel))
        if test_probes is not None:
            test_traj.append((n, field_rel_rms(field.eval(test_probes), test_values)))
        if target_error is not None and rel <= target_error:
            reached = True
            break
        if n >= count:
            break
        new = _near_worst(volume, probes, err_i, min(batch, count - n), jitter, rng)
        points = jnp.concatenate([points, new], 0)
        values = jnp.concatenate([values, exact(new)], 0)
    return AdaptiveResult(points, values, field, tuple(traj), tuple(test_traj), probes,
                          probe_values, reached, exact.seconds, t_fit)


def _resolve_fit(fit_fn, degree: int, count: int):
    """``(fit_fn, n_basis)``: the default fit of ``degree`` (the budget checked against
    its basis), or the given one (basis size 1: nothing to check)."""
    if fit_fn is not None:
        return fit_fn, 1
    need = num_terms(degree)
    if count < need:
        raise ValueError(
            f"adaptive_samples(count={count}): the sample budget is smaller than the"
            f" {need} coefficients a degree-{degree} polynomial basis needs"
        )
    return _default_fit_fn(degree), need


class _ExactTransfer:
    """Exact SH transfer at points (one `transfer_at` call each), timing itself."""

    def __init__(self, volume: Volume, bands: int, transfer_kw: dict):
        self.volume, self.bands, self.kw = volume, bands, transfer_kw
        self.seconds = 0.0

    def __call__(self, p):
        t0 = time.perf_counter()
        out = transfer_at(self.volume, jnp.asarray(p, self.volume.density.dtype), self.bands,
                          **self.kw)
        out = jax.block_until_ready(out)
        self.seconds += time.perf_counter() - t0
        return out


def _probe_set(volume: Volume, probes, probe_values, bands: int, seed: int, exact):
    """The validation probes ``(P, 3)`` (drawn by `density_samples` when ``probes`` is a
    count) and their exact SH ``(P, K)`` (computed when not given), both checked."""
    if isinstance(probes, int | np.integer):
        probes = density_samples(volume, check_count(probes, "probes"), seed=seed)
    probes = jnp.asarray(probes, volume.density.dtype)
    if probes.ndim != 2 or probes.shape[1] != 3 or probes.shape[0] == 0:
        raise ValueError(f"probes: expected an int or an (P, 3) array; got {probes.shape}")
    probe_values = exact(probes) if probe_values is None else jnp.asarray(probe_values)
    if probe_values.shape != (probes.shape[0], bands * bands):
        raise ValueError(f"probe_values: expected shape {(probes.shape[0], bands * bands)};"
                         f" got {probe_values.shape}")
    return probes, probe_values


def _initial_points(volume: Volume, initial, count: int, n_basis: int, seed: int):
    """The initial samples: ``initial`` points from `isosurface_samples` (default
    ``max(2 * n_basis, count // 4)``, capped at ``count``) or the given array."""
    if initial is None:
        initial = min(count, max(2 * n_basis, count // 4))
    if isinstance(initial, int | np.integer):
        initial = check_count(initial, "initial")
        if initial > count:
            raise ValueError(f"initial={initial}: expected at most count={count}")
        return isosurface_samples(volume, initial, seed=seed)
    points = jnp.asarray(initial, volume.density.dtype)
    if points.ndim != 2 or points.shape[1] != 3 or not 0 < points.shape[0] <= count:
        raise ValueError(f"initial: expected an int or an (n0 <= count, 3) array;"
                         f" got shape {points.shape}")
    return points


def _near_worst(volume: Volume, probes, err_i: np.ndarray, m: int, jitter: float, rng):
    """``m`` new samples, each jittered uniformly by up to ``jitter`` voxels per axis
    around a probe drawn without replacement with probability ∝ ``err_i`` (Gumbel top-k),
    clipped to the box."""
    lo = np.asarray(volume.bbox_min, np.float64)
    hi = np.asarray(volume.bbox_max, np.float64)
    vox = (hi - lo) / np.asarray(volume.shape)
    keys = np.log(np.maximum(err_i, 1e-300)) + rng.gumbel(size=err_i.shape)
    pick = np.argsort(-keys, kind="stable")[:m]
    new = np.asarray(probes, np.float64)[pick] + jitter * vox * rng.uniform(-1, 1, (m, 3))
    return clip_to_box(new, volume)
