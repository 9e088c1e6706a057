"""Visibility throughput (bench_visibility, bench_speed_error): density lookups per
second of the visibility march and the dense builds, against the machine's
random-gather rate.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from shfit.core.sh import sphere_rule
from shfit.fields import dense as dense
from shfit.transport import visibility as vis

from ._timing import REPEATS, timed


def gather_limit(n_elems: int, repeats: int = REPEATS, R: int = 65536, S: int = 64) -> float:
    """Random scalar gathers per second (millions) from a float32 array of ``n_elems``:
    a jitted loop of ``S`` rounds of ``R`` gathers, the median of ``repeats`` calls."""
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.random(n_elems, np.float32))
    idx = jnp.asarray(rng.integers(0, n_elems, R), jnp.int32)

    @jax.jit
    def loop(a, idx):
        def body(j, acc):
            i = (idx + j * 7919) % n_elems
            return acc + a.at[i].get(mode="promise_in_bounds")
        return jax.lax.fori_loop(0, S, body, jnp.zeros(R, jnp.float32))

    return R * S / timed(lambda: loop(a, idx), repeats).median_s / 1e6


def cloud_points(vol, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points uniform in the volume's box."""
    rng = np.random.default_rng(seed)
    return rng.uniform(np.asarray(vol.bbox_min), np.asarray(vol.bbox_max), (n, 3))


def _full_steps(vol, step: float) -> int:
    """Steps of a fixed-trip march across the box diagonal (the naive march's count)."""
    diag = float(np.linalg.norm(np.asarray(vol.bbox_max, float) - np.asarray(vol.bbox_min,
                                                                            float)))
    return max(1, math.ceil(diag / step))


def bench_transfer(vol, n_points: int, dtype: str, repeats: int = REPEATS,
                   directions: int = 256, bands: int = 4) -> dict:
    """`transfer_at` at ``n_points`` box points: lookups per second."""
    if dtype == "float64":
        vol = vol.replace(density=jnp.asarray(vol.density, jnp.float64))
    pts = jnp.asarray(cloud_points(vol, n_points), vol.density.dtype)
    dirs, _ = sphere_rule(directions)
    step = vis.default_step(vol)
    lookups = vis.count_lookups(vol, pts, dirs, step=step)
    full = n_points * directions * _full_steps(vol, step)
    t = timed(lambda: vis.transfer_at(vol, pts, bands, directions=directions), repeats)
    run = t.median_s
    return dict(method="transfer_at", shape=list(vol.shape), dtype=dtype, points=n_points,
                directions=directions, bands=bands, lookups=lookups, full_steps=full,
                **t.record("run_s"), Mlookups_per_s=lookups / run / 1e6,
                full_steps_Mps=full / run / 1e6)


def bench_dense(vol, res, method: str, dtype: str, repeats: int = REPEATS,
                directions: int = 256, bands: int = 4, sample: int | None = None) -> dict:
    """Time one dense-grid build. With ``sample`` (naive only), time `transfer_at` on
    that many random grid nodes and extrapolate to the whole grid by the lookup count
    (the naive build is `transfer_at` over the nodes, so its rate is the same)."""
    if dtype == "float64":
        vol = vol.replace(density=jnp.asarray(vol.density, jnp.float64))
    res = tuple(res)
    dirs, _ = sphere_rule(directions)
    step = vis.default_step(vol)
    g = np.asarray(dense.grid_points(vol, res)).reshape(-1, 3)
    march = vis.count_lookups(vol, g, dirs, step=step)
    extrapolated, scale = False, 1.0
    if method == "naive" and sample is not None and sample < len(g):
        sub = g[np.random.default_rng(5).choice(len(g), sample, replace=False)]
        sub = jnp.asarray(sub, vol.density.dtype)
        t = timed(lambda: vis.transfer_at(vol, sub, bands, directions=directions), repeats)
        scale = march / vis.count_lookups(vol, sub, dirs, step=step)
        lookups, extrapolated = march, True
    elif method == "naive":
        t = timed(lambda: dense.dense_grid_naive(vol, res, bands, directions=directions),
                  repeats)
        lookups = march
    else:
        t = timed(lambda: dense.dense_grid_sweep(vol, res, bands, directions=directions),
                  repeats)
        lookups = dense.sweep_lookups(vol, res, directions=directions, step=step)
    run = t.median_s * scale
    return dict(method=f"dense_{method}", shape=list(vol.shape), grid=list(res), dtype=dtype,
                directions=directions, bands=bands, lookups=lookups, run_s=run,
                run_min_s=t.min_s * scale, run_max_s=t.max_s * scale,
                compile_s=t.compile_s, repeats=len(t.runs),
                Mlookups_per_s=lookups / run / 1e6, march_equiv_Mps=march / run / 1e6,
                extrapolated=extrapolated)
