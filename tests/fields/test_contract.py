"""The transfer-field contract, over every fitted model of the table
(`shfit.app.models.MODELS`) plus `Exact` and `DenseGrid` (shfit.fields.base).

Invariants, each on a tiny fit (an 8^3 cloud, 200 samples, 2 SH bands):

- ``eval`` gives ``(n, K)`` float32, finite;
- ``fold_light(l)`` is None (the field cannot fold) or a field whose ``eval`` is
  ``eval @ l`` to float32 round-off;
- the fused march (the field's shader, `shfit.render.shading.make_shader`) renders the
  two-pass image to float32 round-off, or the field does not trace and the fused path
  refuses it by name;
- ``storage_bytes > 0``; float16 storage (``with_storage("float16")``) halves exactly
  the stored value arrays (``storage_bytes`` drops by the bytes saved, geometry kept),
  evaluates in float32, and moves ``eval`` by at most ``float16_error_bound`` (plus
  float32 round-off). MLS states its bound per query instead (``NotImplementedError``;
  checked in test_poly's ``test_mls_float16_round_trip_within_lebesgue_bound``).

A guard against passing trivially: every table entry is here, and the renders are not
black.
"""

from __future__ import annotations

import functools
import warnings

import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shfit.app.config import config_from_dict
from shfit.app.models import MODELS, fit_model
from shfit.fields.base import Exact
from shfit.render.image import render_image
from shfit.render.shading import traceable
from shfit.scene import lighting as L
from shfit.scene.scenes import make_scene

#: float32 round-off of a field's sums of O(100) terms, relative to its largest value.
TOL_ROUND_F32 = 1e-5
#: The fused and two-pass renders: the same samples and weights, summed in another
#: order (float32 round-off of a march of O(10) steps), relative to the image's max.
TOL_RENDER_F32 = 1e-5

BANDS = 2
#: The fields under test: every model of the table, then the two reference fields.
FIELDS = (*MODELS, "exact", "dense")

#: Tiny fits: low degrees, few cells, ranks within the 6-node grid.
CFG = {"sh": {"bands": BANDS}, "visibility": {"directions": 16, "step": 1.0},
       "fit": {"degree": 2, "local_degree": 1, "cells": 2, "mls_degree": 1,
               "neighbors": 16, "octree_cells": 2, "octree_max_depth": 1,
               "grid_resolution": 6, "rank": [3, 3, 3, 2]}}


@functools.cache
def _scene():
    vol = make_scene("sphere_cloud", 8, sigma_scale=8.0).volume
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(vol.bbox_min), np.asarray(vol.bbox_max)
    pts = rng.uniform(lo + 0.05, hi - 0.05, (200, 3))
    vals = helpers.target(pts, BANDS * BANDS)
    queries = jnp.asarray(rng.uniform(lo, hi, (64, 3)), jnp.float32)
    return vol, jnp.asarray(pts, jnp.float32), jnp.asarray(vals, jnp.float32), queries


@functools.cache
def _field(name):
    vol, pts, vals, _ = _scene()
    grid = helpers.random_grid(vol, res=6, bands=BANDS)
    if name == "dense":
        return grid
    if name == "exact":
        return Exact(vol, BANDS, 16, None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ill-conditioned cells are regularised: fine here
        return fit_model(name, config_from_dict(CFG), pts, vals, vol,
                         grid=grid.values if MODELS[name].from_grid else None)


def _light():
    return L.project_sh(helpers.sky(16), BANDS)


def test_every_table_entry_is_tested():
    assert set(MODELS) <= set(FIELDS) and len(MODELS) >= 6


@pytest.mark.parametrize("name", FIELDS)
def test_eval_shape_dtype_finite(name):
    v = _field(name).eval(_scene()[3])
    assert v.shape == (64, BANDS * BANDS) and v.dtype == jnp.float32
    assert bool(jnp.isfinite(v).all())


@pytest.mark.parametrize("name", FIELDS)
def test_fold_light_is_eval_times_the_light(name):
    field, q, light = _field(name), _scene()[3], _light()
    folded = field.fold_light(light)
    if name == "exact":
        assert folded is None  # marches per query: nothing to fold into
        return
    assert folded is not None, name
    want = np.asarray(field.eval(q) @ light)
    got = np.asarray(folded.eval(q))
    assert got.shape == (64, 3)
    np.testing.assert_allclose(got, want, atol=TOL_ROUND_F32 * np.abs(want).max())


@pytest.mark.parametrize("name", FIELDS)
def test_the_shader_renders_the_two_pass_image(name):
    vol, field, light = _scene()[0], _field(name), _light()
    cam = helpers.camera(8, 6)
    two_pass = np.asarray(render_image(vol, field, light, cam, background=None, fused=False))
    assert np.isfinite(two_pass).all() and two_pass.max() > 0
    if not traceable(field, jnp.float32):
        assert name == "exact"
        with pytest.raises(ValueError, match="does not trace"):
            render_image(vol, field, light, cam, background=None, fused=True)
        return
    fused = np.asarray(render_image(vol, field, light, cam, background=None, fused=True))
    np.testing.assert_allclose(fused, two_pass, atol=TOL_RENDER_F32 * two_pass.max())


def _array_leaves(field):
    return [a for a in jax.tree_util.tree_leaves(field) if isinstance(a, jax.Array)]


@pytest.mark.parametrize("name", FIELDS)
def test_float16_storage_halves_the_values_within_the_bound(name):
    field, q = _field(name), _scene()[3]
    assert field.storage_bytes > 0
    half = field.with_storage("float16")
    if field.storage_dtype is None:  # Exact stores no values of its own
        assert name == "exact" and half.storage_bytes == field.storage_bytes
        return
    assert field.storage_dtype == "float32" and half.storage_dtype == "float16"
    pairs = [(a, b) for a, b in zip(_array_leaves(field), _array_leaves(half), strict=True)
             if b.dtype == jnp.float16]
    saved = sum(a.nbytes - b.nbytes for a, b in pairs)
    assert pairs and all(a.dtype == jnp.float32 for a, _ in pairs)
    assert saved == sum(a.nbytes for a, _ in pairs) // 2
    assert field.storage_bytes - half.storage_bytes == saved
    v, v16 = np.asarray(field.eval(q)), half.eval(q)
    assert v16.dtype == jnp.float32
    err = float(np.abs(np.asarray(v16) - v).max())
    if name == "mls":
        with pytest.raises(NotImplementedError, match="lebesgue"):
            field.float16_error_bound()
        assert err < 1e-2 * np.abs(v).max()  # its own bound: test_poly
        return
    assert err <= field.float16_error_bound() + TOL_ROUND_F32 * np.abs(v).max()
