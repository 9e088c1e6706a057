"""Compiled shapes are bucketed where counts vary (docs/design.md, "Pipeline"): a fit,
an evaluation or an exact transfer at a nearby count reuses the compiled program, and
padding changes no value. Compilations are counted from JAX's own monitoring events
(`backend_compile_duration` carries the jitted function's name), never timed."""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shfit import fit_polynomial, transfer_at
from shfit.fields.poly import poly_basis
from shfit.scene import scenes

#: float32 normal equations against float64 lstsq on a well-conditioned degree-2 basis:
#: the Gram's condition (~1e2 here) times float32 round-off (6e-8), with margin.
TOL_LSTSQ_F32 = 1e-4
#: One evaluation compiled for two batch shapes: a few float32 ulps (2^-23 = 1.2e-7) of
#: the largest value (seen: 1 ulp on an AMD EPYC, 0 on the machine the test was written on).
TOL_SHAPES = 4 * 2.0 ** -23


@contextlib.contextmanager
def compiles():
    """The names of the programs XLA compiles inside the block."""
    names: list[str] = []

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            names.append(kw.get("fun_name", ""))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield names
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def test_the_counter_sees_a_compilation():
    """Guard: the listener does report compilations (else the tests below pass vacuously)."""
    with compiles() as names:
        jax.jit(lambda x: x * 3.0 + 1.0)(jnp.ones(5)).block_until_ready()
    assert any("<lambda>" in n for n in names), names


@pytest.fixture(scope="module")
def samples():
    vol = scenes.sphere_cloud(12, sigma_scale=6.0).volume
    rng = np.random.default_rng(3)
    pts = jnp.asarray(rng.uniform(-0.8, 0.8, (220, 3)), jnp.float32)
    return vol, pts, transfer_at(vol, pts, 2, directions=16)


def test_nearby_sample_counts_share_the_fit_and_eval_programs(samples):
    _, pts, vals = samples
    f = fit_polynomial(pts[:200], vals[:200], 2)  # compiles for the bucket of 200
    f.eval(pts[:150])
    with compiles() as names:
        g = fit_polynomial(pts[:197], vals[:197], 2)  # same bucket (200 = 25 * 8)
        g.eval(pts[:145])
    assert not [n for n in names if "_global_fit_jit" in n or "_eval_padded" in n], names
    # padding weighs zero: the fit is numpy's least squares on the 197 samples alone
    P = np.asarray(poly_basis((pts[:197] - g.centre) / g.half, 2), np.float64)
    c, *_ = np.linalg.lstsq(P, np.asarray(vals[:197], np.float64), rcond=None)
    fitted = np.asarray(g.eval(pts[:197]), np.float64)
    np.testing.assert_allclose(fitted, P @ c, atol=TOL_LSTSQ_F32 * np.abs(P @ c).max())


def test_padded_evaluation_is_each_points_own(samples):
    """Within one bucket (one compiled program) a point's value does not depend on the
    rest of the batch or the padding: bit for bit. Across buckets (7 points against 220,
    padded to 224) XLA vectorises a different shape, so the values agree to float32
    round-off (`TOL_SHAPES`)."""
    _, pts, vals = samples
    f = fit_polynomial(pts, vals, 2)
    np.testing.assert_array_equal(np.asarray(f.eval(pts[:197])),
                                  np.asarray(f.eval(pts[:200]))[:197])  # both bucket 208
    np.testing.assert_allclose(np.asarray(f.eval(pts[:7])), np.asarray(f.eval(pts))[:7],
                               rtol=0, atol=TOL_SHAPES * float(np.abs(f.eval(pts)).max()))


def test_nearby_point_counts_share_the_transfer_program(samples):
    vol, pts, _ = samples
    transfer_at(vol, pts[:100], 2, directions=16)
    with compiles() as names:
        transfer_at(vol, pts[:97], 2, directions=16)  # one bucket with 100 (128: 2 chunks)
    assert not [n for n in names if "_transfer_jit" in n], names
