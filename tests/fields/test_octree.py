"""shfit.fields.octree: the octree-refined partition of unity of local fits.

One small tree (2000 uniform samples in [-1, 1]^3, degree 1, three root cells on an
axis, two levels) is shared by most tests, so the batched box fit compiles once.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shfit.app.cli import main
from shfit.fields.octree import OctreePoly, fit_octree
from shfit.fields.poly import COND_LIMIT_F32, fit_local

N = 2000
#: The feature the split rule must find (a Gaussian of width 0.14 at this corner).
FEATURE = np.array([0.55, 0.55, 0.55])
#: float32 sums of at most ``max_candidates`` (<= 24 here) normalised weights: a few
#: units of eps32 (1.2e-7) times that count.
PU_TOL_F32 = 1e-5
#: An exact linear field reproduced in float32: each leaf's solve loses about
#: ``eps32 * cond`` (cond <= 300, asserted) plus the relative ridge's bias (1e-6).
POLY_TOL_F32 = 1e-4
#: Difference quotients at step ``h`` and ``h / 8`` of a C0 (C1) function converge to
#: the largest first (second) derivative; a jump (kink) would grow them 8x.
REFINE_RATIO_MAX = 1.5


def _points(seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (N, 3)).astype(np.float32)


def _linear(x):
    return np.stack([1 + 0.3 * x[:, 0] - 0.2 * x[:, 2], 0.5 * x[:, 1], 0.2 + x[:, 2],
                     x[:, 0] - x[:, 1]], -1).astype(np.float32)


def _feature(x):
    y = _linear(x)
    y[:, 0] += np.exp(-np.sum((x - FEATURE) ** 2, -1) / 0.04)
    return y


def _fit(values_fn, seed=0, max_depth=2):
    x = _points(seed)
    return fit_octree(x, values_fn(x), degree=1, base_cells=3, max_depth=max_depth,
                      margin=1.5)


@pytest.fixture(scope="module")
def tree():
    return _fit(_feature)


def _inside(n, seed=1):
    return jnp.asarray(np.random.default_rng(seed).uniform(-0.98, 0.98, (n, 3)), jnp.float32)


def test_tree_has_a_level_jump_and_no_ill_conditioned_leaf(tree):
    levels = np.asarray(tree.leaf_level)
    assert tree.depth == 2 and levels.min() == 0, np.bincount(levels)
    assert tree.cond <= COND_LIMIT_F32
    assert tree.max_candidates <= 8 * (tree.depth + 1)
    counted = sum(a.size * a.dtype.itemsize for a in (
        tree.coeffs, tree.root, tree.children, tree.grid_lo, tree.cell_size))
    assert tree.storage_bytes == counted + tree.background.storage_bytes


def test_partition_of_unity(tree):
    p = _inside(4000)
    w, ids = tree.blend_weights(p)
    np.testing.assert_allclose(np.asarray(jnp.sum(w, -1)), 1.0, atol=PU_TOL_F32)
    assert float(jnp.min(w)) >= 0.0
    # top_k keeps every positive bump: no point has more than max_candidates
    assert int(jnp.max(tree.support_count(p))) <= tree.max_candidates


def test_split_rule_refines_where_the_residual_is(tree):
    c = np.asarray(tree.leaf_centre)
    lev = np.asarray(tree.leaf_level)
    d = np.max(np.abs(c - FEATURE), -1)
    # the finest leaves gather at the feature; the leaves far from it never split
    assert lev[np.argmin(d)] == tree.depth
    assert d[lev == tree.depth].mean() < 0.6 * d[lev == 0].mean(), (d, lev)
    assert np.all(lev[d > 1.2] == 0)
    # and the refined tree beats its root lattice where the feature is
    coarse = _fit(_feature, max_depth=0)
    q = jnp.asarray(FEATURE + np.random.default_rng(2).uniform(-0.2, 0.2, (500, 3)),
                    jnp.float32)
    truth = _feature(np.asarray(q))
    err = lambda f: np.sqrt(np.mean((np.asarray(f.eval(q)) - truth) ** 2))  # noqa: E731
    assert err(tree) < 0.4 * err(coarse), (err(tree), err(coarse))


def test_c0_and_c1_across_a_level_jump(tree):
    """Largest |Δf|/h and |Δf'|/h along axis-aligned lines through the feature (each
    crosses a level jump), f' by forward-mode AD in float32, at steps h and h/8."""
    h = 1e-2 / 8
    t = np.arange(-0.95, 0.95, h)
    p = np.tile(FEATURE, (3, t.size, 1))
    for axis in range(3):
        p[axis, :, axis] = t
    e = np.zeros_like(p)
    for axis in range(3):
        e[axis, :, axis] = 1.0
    v, dv = jax.jvp(tree.eval, (jnp.asarray(p.reshape(-1, 3), jnp.float32),),
                    (jnp.asarray(e.reshape(-1, 3), jnp.float32),))
    v, dv = np.asarray(v).reshape(3, t.size, -1), np.asarray(dv).reshape(3, t.size, -1)

    def quotient(a, step):
        return np.abs(np.diff(a[:, ::step], axis=1)).max() / (h * step)

    assert quotient(v, 1) <= REFINE_RATIO_MAX * quotient(v, 8)  # C0: no jump in f
    assert quotient(dv, 1) <= REFINE_RATIO_MAX * quotient(dv, 8)  # C1: no jump in f'


def test_reproduces_an_exact_linear_field():
    f = _fit(_linear)
    assert f.cond <= 300
    p = _inside(2000, seed=3)
    err = np.abs(np.asarray(f.eval(p)) - _linear(np.asarray(p))).max()
    assert err <= POLY_TOL_F32, err


def test_depth_zero_is_the_local_partition_of_unity():
    """A tree that never splits is `fit_local` on the same lattice (no cell of either
    borrows: every root support holds plenty of samples)."""
    x = _points()
    y = _feature(x)
    f = fit_octree(x, y, degree=1, base_cells=2, max_depth=0)
    g = fit_local(x, y, degree=1, cells=2, min_samples=1)
    assert not bool(jnp.any(g.borrowed))
    p = _inside(1000)
    np.testing.assert_allclose(np.asarray(f.eval(p)), np.asarray(g.eval(p)), atol=2e-5)


def test_chunk_size_independent_and_jittable(tree):
    p = _inside(1000)
    ref = np.asarray(tree.eval(p))
    small = dataclasses.replace(tree, chunk=77)
    np.testing.assert_allclose(np.asarray(small.eval(p)), ref, rtol=1e-6, atol=1e-6)
    # static shapes: the field traces as a PyTree argument
    shape = jax.eval_shape(tree.eval, jax.ShapeDtypeStruct((123, 3), jnp.float32))
    assert shape.shape == (123, 4) and shape.dtype == jnp.float32


def test_fold_light(tree):
    light = jnp.asarray(np.random.default_rng(4).normal(size=(4, 3)), jnp.float32)
    p = _inside(500)
    folded = tree.fold_light(light)
    assert isinstance(folded, OctreePoly)
    np.testing.assert_allclose(np.asarray(folded.eval(p)), np.asarray(tree.eval(p) @ light),
                               rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kw, key", [(dict(margin=0.5), "margin"),
                                     (dict(max_depth=-1), "max_depth"),
                                     (dict(degree=(2, 9)), "degree"),
                                     (dict(storage_dtype="int8"), "storage_dtype")])
def test_bad_arguments(kw, key):
    x = _points()[:50]
    with pytest.raises(ValueError, match=key):
        fit_octree(x, _linear(x), **kw)


@pytest.mark.parametrize("override, key", [("fit.octree_max_depth=-1", "octree_max_depth"),
                                           ("fit.octree_margin=0.5", "octree_margin"),
                                           ("fit.octree_cells=0", "octree_cells")])
def test_bad_config_exits_2(tmp_path, capsys, override, key):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[fit]\nmodel = "octree"\n')
    code = main(["run", str(cfg), "--out", str(tmp_path / "out"), "--set", override])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert key in lines[0], lines[0]


def test_float16_storage_within_its_bound(tree):
    half = tree.with_storage("float16")
    assert half.coeffs.dtype == jnp.float16 and half.storage_dtype == "float16"
    assert tree.storage_bytes - half.storage_bytes == tree.coeffs.size * 2 \
        + tree.background.coeffs.size * 2
    p = _inside(500)
    out = half.eval(p)
    assert out.dtype == jnp.float32
    assert float(jnp.max(jnp.abs(out - tree.eval(p)))) <= half.float16_error_bound() + 1e-6


def test_inherited_child_is_its_parents_polynomial():
    """A child too thin to fit takes its parent's polynomial in its own coordinates."""
    from shfit.fields.octree import restriction
    from shfit.fields.poly import poly_basis

    c = np.random.default_rng(5).normal(size=(10, 3))
    u = np.random.default_rng(6).uniform(-1, 1, (200, 3))
    for octant in [(0, 0, 0), (1, 0, 1), (1, 1, 1)]:
        T = restriction(2, "legendre", octant)
        up = u / 2 + (np.asarray(octant) - 0.5) / 2
        parent = np.asarray(poly_basis(jnp.asarray(up, jnp.float32), 2)) @ c
        child = np.asarray(poly_basis(jnp.asarray(u, jnp.float32), 2)) @ (T @ c)
        np.testing.assert_allclose(child, parent, atol=POLY_TOL_F32)
