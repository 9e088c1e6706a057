"""Transfer fields (shfit.fields.base): the reference fields and folding a light.

Invariants: `DenseGrid` is the cell-centred trilinear interpolation of its values, zero
outside its box, and stores its values; `Exact` is the exact transfer (``sqrt(4π)`` in
the DC band and zero elsewhere in empty space) and stores the density; folding a light
into a field (`fold_light`) gives a field whose ``eval`` is ``eval @ light``, for every
field linear in its values, and ``None`` for the others. float16 storage
(`TransferField.astype`) moves ``eval`` by at most the field's stated
`TransferField.float16_error_bound`, halves the stored values' bytes, evaluates in
float32, and renders as the float32 copy of the same (rounded) values does.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import fitted_field, np_trilinear

from shfit.fields.base import (
    FP16_SUBNORMAL_ERROR,
    FP16_UNIT_ROUNDOFF,
    DenseGrid,
    Exact,
    FoldedGrid,
)
from shfit.render import image as render
from shfit.scene import lighting as L
from shfit.scene import scenes as scenes
from shfit.transport.sun import SunGrid
from shfit.transport.visibility import transfer_at

#: float32 round-off on values of order 1 after ~20 flops.
TOL_F32 = 2e-5
#: Fibonacci rule of 256 directions on bands 1-2 of an unshadowed sphere (whose exact
#: integral is zero): measured 1.3e-3 (1.2e-2 at 64 directions).
TOL_FIB256_BANDS12 = 3e-3
#: Folded vs unfolded evaluation: the same sums in another order (float32).
TOL_FOLD_F32 = 1e-5
#: float64 round-off of two evaluations of the same sums (x64), relative to max|value|.
ROUND_TRIP_SLACK_F64 = 1e-12
#: A float16 field's render against the render of its float32 copy (the same rounded
#: values, read as float32 either way): float32 round-off of the march, relative.
RENDER_TOL_F32 = 1e-6


def test_dense_grid_eval_and_storage():
    rng = np.random.default_rng(0)
    lo, hi = np.asarray([-1.0, -0.5, -1.0]), np.asarray([1.0, 0.5, 0.25])
    vals = rng.normal(size=(5, 4, 3, 9)).astype(np.float32)
    g = DenseGrid(jnp.asarray(vals), jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32))
    pts = rng.uniform(-1.2, 1.2, (400, 3)).astype(np.float32)
    pts[:3] = [lo, hi, (1.0, 0.0, 0.0)]  # corners and a face
    want = np_trilinear(vals, lo, hi, pts)
    assert np.any(want == 0) and np.any(want != 0)  # points inside and outside
    np.testing.assert_allclose(np.asarray(g.eval(jnp.asarray(pts))), want,
                               atol=TOL_F32 * np.abs(vals).max())
    assert g.storage_bytes == vals.nbytes
    assert g.bands == 3 and g.name == "dense"
    with pytest.raises(ValueError, match="square"):
        DenseGrid(jnp.zeros((2, 2, 2, 3)), jnp.zeros(3), jnp.ones(3))


def test_exact_eval_and_storage():
    empty = scenes.empty_scene(8).volume
    f = Exact(empty, 3, directions=256)
    pts = jnp.asarray(np.random.default_rng(1).uniform(-0.9, 0.9, (10, 3)), jnp.float32)
    t = np.asarray(f.eval(pts))
    want = np.zeros((10, 9))
    want[:, 0] = math.sqrt(4 * math.pi)  # ∫ Y_0 dω over an unshadowed sphere
    np.testing.assert_allclose(t[:, 0], want[:, 0], rtol=TOL_F32)
    np.testing.assert_allclose(t[:, 1:], want[:, 1:], atol=TOL_FIB256_BANDS12)
    assert f.storage_bytes == np.asarray(empty.density).nbytes
    assert f.bands == 3 and f.name == "exact_sh"
    cloud = scenes.sphere_cloud(16, sigma_scale=8.0).volume
    np.testing.assert_array_equal(np.asarray(Exact(cloud, 2, directions=64).eval(pts)),
                                  np.asarray(transfer_at(cloud, pts, 2, directions=64)))


@pytest.mark.parametrize("name", ["dense", "global", "local", "mls"])
def test_fold_light_equals_eval_at_light(name):
    vol = scenes.sphere_cloud(16, sigma_scale=8.0).volume
    field = fitted_field(name, vol)
    light = L.project_sh(L.sky((0.2, 0.4, 1.0), (0.9, 0.9, 1.0), (0.3, 0.25, 0.2),
                               height=16, width=32), 2)
    folded = field.fold_light(light)
    assert folded is not None
    pts = jnp.asarray(np.random.default_rng(2).uniform(-1.1, 1.1, (300, 3)), jnp.float32)
    want = np.asarray(field.eval(pts), np.float64) @ np.asarray(light, np.float64)
    got = np.asarray(folded.eval(pts))
    assert got.shape == (300, 3)
    np.testing.assert_allclose(got, want, atol=TOL_FOLD_F32 * np.abs(want).max())
    if name == "dense":
        assert isinstance(folded, FoldedGrid) and folded.bands == field.bands
        assert folded.storage_bytes == 3 * field.storage_bytes // 4


def test_fields_that_cannot_fold_say_so():
    vol = scenes.sphere_cloud(16, sigma_scale=8.0).volume
    light = jnp.ones((4, 3))
    assert Exact(vol, 2).fold_light(light) is None  # not linear in stored values
    poly = fitted_field("global", vol)
    assert poly.fold_light(jnp.ones((9, 3))) is None  # a light of other bands


# --------------------------------------------------------------------- float16 storage

#: Tucker's float16 round trip (its elementwise `shfit.fields.tucker.float16_error_bound`):
#: tests/fields/test_tucker.py.
FP16_KINDS = ["dense", "folded", "global", "local"]


def _field16(kind, vol):
    """A float32 field of ``kind``."""
    if kind == "folded":
        light = jnp.asarray(np.random.default_rng(7).normal(size=(4, 3)), jnp.float32)
        return fitted_field("dense", vol).fold_light(light)
    return fitted_field(kind, vol)


def _stored_nbytes(f) -> int:
    """Bytes of the values a field stores in its storage dtype (the rest is geometry)."""
    arrays = {"DenseGrid": lambda f: [f.values], "FoldedGrid": lambda f: [f.values],
              "GlobalPoly": lambda f: [f.coeffs],
              "LocalPoly": lambda f: [f.coeffs, f.background.coeffs]}
    return sum(int(a.nbytes) for a in arrays[type(f).__name__](f))


@pytest.mark.parametrize("kind", FP16_KINDS)
def test_float16_round_trip_within_stated_bound(kind, x64):
    """``|eval of the float16 copy - eval| <= float16_error_bound``: stated from
    ``FP16_UNIT_ROUNDOFF`` times the basis' amplification (1 for grids: trilinear weights
    are convex; `shfit.fields.poly.basis_amplification` for polynomials), read back in float64
    so only the storage rounding differs."""
    vol = scenes.sphere_cloud(16, sigma_scale=8.0).volume
    f = _field16(kind, vol)
    h = f.astype("float16")
    assert h.storage_dtype == "float16" and f.storage_dtype == "float32"
    # inside the fits' sample box (helpers.fitted_field samples [lo + 0.1, hi - 0.1])
    pts = np.random.default_rng(5).uniform(-0.85, 0.85, (500, 3))
    got = np.asarray(h.eval(jnp.asarray(pts, jnp.float32)))
    assert got.dtype == np.float32  # evaluated in float32, not float16
    ref = np.asarray(f.astype("float64").eval(pts))
    d = np.abs(np.asarray(h.astype("float64").eval(pts)) - ref)
    bound = h.float16_error_bound()
    assert d.max() <= bound + ROUND_TRIP_SLACK_F64 * np.abs(ref).max()
    assert d.max() > 0  # something was rounded
    # a real bound: at most the amplification times the largest coefficient's rounding
    cmax = max(float(np.abs(np.asarray(a, np.float64)).max()) for a in h._stored_arrays())
    assert bound <= h.float16_amplification * (FP16_UNIT_ROUNDOFF * cmax
                                               + FP16_SUBNORMAL_ERROR) * (1 + 1e-12)
    # the float32 evaluation of the float16 field: float32 round-off off the float64 one
    np.testing.assert_allclose(got, np.asarray(h.astype("float64").eval(pts)), rtol=0,
                               atol=TOL_F32 * max(np.abs(ref).max(), 1.0))
    # storage: the stored values' bytes halve, geometry stays float32
    assert f.storage_bytes - h.storage_bytes == _stored_nbytes(f) // 2


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["dense", "global", "local", "mls"])
def test_float16_render_equals_render_of_its_float32_copy(kind):
    """The float16 field renders as the float32 copy of its (rounded) values, under a HG
    phase: the path where the shaders read the stored values themselves (no light
    folded in first; a folded light is float32 whatever the storage). (Tucker renders
    from its decompressed float32 grid: tests/fields/test_tucker.py.)"""
    from helpers import camera

    vol = scenes.sphere_cloud(16, sigma_scale=8.0).volume
    f16 = fitted_field(kind, vol).astype("float16")
    f32 = f16.astype("float32")
    light = L.project_sh(L.sky((0.2, 0.4, 1.0), (0.9, 0.9, 1.0), (0.3, 0.25, 0.2),
                               height=16, width=32), 2)
    a, b = (np.asarray(render.render_image(vol, f, light, camera(8, 6), background=None,
                                           phase_g=0.6)) for f in (f16, f32))
    assert a.dtype == np.float32 and np.abs(b).max() > 0
    np.testing.assert_allclose(a, b, rtol=0, atol=RENDER_TOL_F32 * np.abs(b).max())


def test_float16_sun_grid_reads_as_its_float32_copy():
    rng = np.random.default_rng(8)
    T = rng.uniform(0, 1, (5, 6, 7)).astype(np.float16)
    lo, hi = jnp.asarray([-1.0, -1.0, -0.5]), jnp.asarray([1.0, 0.5, 1.0])
    g16, g32 = SunGrid(jnp.asarray(T), lo, hi), SunGrid(jnp.asarray(T, jnp.float32), lo, hi)
    pts = jnp.asarray(rng.uniform(-1.1, 1.1, (300, 3)), jnp.float32)
    a = g16.eval(pts)
    assert a.dtype == jnp.float32 and g16.storage_bytes * 2 == g32.storage_bytes
    np.testing.assert_allclose(np.asarray(a), np.asarray(g32.eval(pts)), rtol=0, atol=TOL_F32)


def test_float16_refuses_values_beyond_its_range():
    vals = jnp.full((2, 2, 2, 4), 7e4, jnp.float32)  # float16's largest is 65504
    g = DenseGrid(vals, jnp.zeros(3), jnp.ones(3))
    with pytest.raises(ValueError, match="float16"):
        g.astype("float16")
    with pytest.raises(ValueError, match="storage_dtype"):
        g.with_storage("bfloat16")
    assert Exact(scenes.empty_scene(4).volume, 2).storage_dtype is None
