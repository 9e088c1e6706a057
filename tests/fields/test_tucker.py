"""Tucker-compressed SH grids (`shfit.fields.tucker`).

Invariants: an exactly low-rank grid is reproduced (HOSVD is exact on it); ``eval`` is
the trilinear lookup of ``decompress()``; float16 storage moves each decompressed value
by at most `float16_error_bound`; weighted ALS never increases its objective and does
lower it; bad ranks, weights and dtypes are ValueErrors naming the argument.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shfit.core.camera import Camera
from shfit.core.volume import Volume
from shfit.fields import tucker as tucker
from shfit.fields.base import DenseGrid, FoldedGrid
from shfit.fields.tucker import (
    FP16_UNIT_ROUNDOFF,
    TuckerField,
    TuckerGrid,
    check_rank,
    float16_error_bound,
    grid_shape,
    tucker_from_grid,
    tucker_from_samples,
)
from shfit.render import image as render
from shfit.render import shading as shading
from shfit.transport.sun import Sun, sun_grid

#: Exact low-rank reproduction in float64 (the issue's bound; HOSVD's own error is
#: round-off, ~1e-15 relative).
LOW_RANK_TOL_F64 = 1e-6
#: float32 agreement of two evaluation orders of the same multilinear form: a few ulps
#: of float32 (eps 1.2e-7) times the largest |value| (sums of <= 8 * r terms).
EVAL_TOL_F32 = 1e-5
#: Slack on top of the float16 bound for float64 round-off of the two contractions.
BOUND_SLACK_F64 = 1e-12
BOX = ((-1.0, -2.0, 0.5), (1.0, 1.0, 2.5))
#: One grid shape, rank and sweep count for most tests, so the jitted ALS compiles once
#: per dtype (compiles dominate this file's time on a loaded CPU).
SHAPE = (9, 7, 6, 9)
RANK = (3, 2, 3, 2)
ITER = 3


def low_rank_grid(rng, shape=(9, 7, 6, 9), rank=(3, 2, 3, 2)):
    core = rng.normal(size=rank)
    Us = [np.linalg.qr(rng.normal(size=(n, r)))[0] for n, r in zip(shape, rank, strict=True)]
    return np.einsum("abde,ia,jb,kd,ce->ijkc", core, *Us)


def dense_of(field: TuckerField, dtype=None) -> DenseGrid:
    return DenseGrid(field.decompress(dtype), field.bbox_min, field.bbox_max)


def query_points(rng, n=700):
    lo, hi = np.asarray(BOX[0]), np.asarray(BOX[1])
    pad = 0.1 * (hi - lo)  # some outside the box (zero there) and in the edge cells
    return rng.uniform(lo - pad, hi + pad, size=(n, 3))


@pytest.mark.parametrize("iterations", [0, ITER])
def test_exact_low_rank_grid_reproduced_f64(x64, iterations):
    rng = np.random.default_rng(0)
    G = low_rank_grid(rng)
    w = rng.uniform(0.1, 1.0, size=G.shape[:3])
    f = tucker_from_grid(G, BOX, RANK, weights=w, iterations=iterations)
    assert f.core.dtype == jnp.float64
    err = np.abs(np.asarray(f.decompress()) - G).max() / np.abs(G).max()
    assert err < LOW_RANK_TOL_F64
    assert f.storage_bytes < G.size * 8


def test_eval_equals_trilinear_of_decompressed_f32():
    rng = np.random.default_rng(1)
    G = (low_rank_grid(rng) + 0.05 * rng.normal(size=(9, 7, 6, 9))).astype(np.float32)
    f = tucker_from_grid(G, BOX, RANK, iterations=ITER)
    p = query_points(rng)
    a = np.asarray(f.eval(p))
    b = np.asarray(dense_of(f).eval(p))
    assert a.dtype == np.float32 and a.shape == (p.shape[0], 9)
    assert np.abs(a - b).max() <= EVAL_TOL_F32 * np.abs(b).max()
    lo, hi = np.asarray(BOX[0]), np.asarray(BOX[1])
    outside = np.any((p < lo) | (p > hi), axis=1)
    assert outside.any() and np.all(a[outside] == 0)


def test_eval_chunking_and_leading_axes():
    rng = np.random.default_rng(2)
    f = tucker_from_grid(low_rank_grid(rng).astype(np.float32), BOX, (3, 2, 3, 2),
                         iterations=0)
    p = query_points(rng, n=9000)  # more than one EVAL_CHUNK
    whole = np.asarray(f.eval(p))
    parts = np.concatenate([np.asarray(f.eval(p[i:i + 1000])) for i in range(0, 9000, 1000)])
    np.testing.assert_allclose(whole, parts, rtol=0, atol=EVAL_TOL_F32 * np.abs(whole).max())
    assert f.eval(p[:12].reshape(3, 4, 3)).shape == (3, 4, 9)


def test_eval_under_jit_and_fold_light():
    rng = np.random.default_rng(3)
    G = low_rank_grid(rng).astype(np.float32)
    f = tucker_from_grid(G, BOX, RANK, iterations=ITER)
    p = jnp.asarray(query_points(rng, 300), jnp.float32)
    light = jnp.asarray(rng.normal(size=(9, 3)), jnp.float32)
    jitted = jax.jit(lambda fld, q: fld.eval(q))(f, p)
    np.testing.assert_allclose(jitted, f.eval(p), rtol=0, atol=1e-6)
    ref = np.asarray(f.eval(p)) @ np.asarray(light)
    folded = f.fold_light(light, expand=False)
    assert isinstance(folded, TuckerField)
    assert folded.channels == 3 and folded.bands == f.bands == 3
    expanded = f.fold_light(light)  # small grid: decompressed into a FoldedGrid
    assert isinstance(expanded, FoldedGrid) and expanded.bands == 3
    for g in (folded, expanded):
        np.testing.assert_allclose(np.asarray(g.eval(p)), ref, rtol=0,
                                   atol=EVAL_TOL_F32 * np.abs(ref).max())
    with pytest.raises(ValueError, match="light_sh"):
        f.fold_light(jnp.ones((4, 3)))


def test_float16_round_trip_within_stated_bound(x64):
    rng = np.random.default_rng(4)
    G = low_rank_grid(rng) + 0.1 * rng.normal(size=(9, 7, 6, 9))
    f = tucker_from_grid(G, BOX, RANK, iterations=ITER)
    f16 = f.astype("float16")
    assert f16.core.dtype == jnp.float16 and f16.U_x.dtype == jnp.float16
    assert f16.eval(np.zeros((1, 3))).dtype == jnp.float32  # evaluated in float32
    d = np.abs(np.asarray(f16.decompress(jnp.float64)) - np.asarray(f.decompress()))
    bound = float16_error_bound(f)
    assert np.all(d <= bound + BOUND_SLACK_F64 * np.abs(G).max())
    # the bound is about 5 * 2^-11 relative: a real bound, not a vacuous one
    assert bound.max() < 8 * FP16_UNIT_ROUNDOFF * np.abs(G).max() * 10
    assert d.max() > 0
    # storage halves (the scale and the box stay float32)
    fixed = f.scale.nbytes + f.bbox_min.nbytes + f.bbox_max.nbytes
    assert f16.storage_bytes - fixed == (f.storage_bytes - fixed) // 4


def test_storage_dtype_argument():
    rng = np.random.default_rng(5)
    G = low_rank_grid(rng).astype(np.float32)
    f = tucker_from_grid(G, BOX, (3, 2, 3, 2), iterations=0, storage_dtype="float16")
    assert f.storage_dtype == "float16"
    n_values = 3 * 2 * 3 * 2 + 9 * 3 + 7 * 2 + 6 * 3 + 9 * 2
    assert f.storage_bytes == 2 * n_values + 4 + 24
    with pytest.raises(ValueError, match="storage_dtype"):
        tucker_from_grid(G, BOX, (3, 2, 3, 2), storage_dtype="bfloat16")


def test_weighted_als_never_increases_objective_and_lowers_it():
    rng = np.random.default_rng(6)
    G = (low_rank_grid(rng, rank=(4, 4, 4, 4)) + 0.2 * rng.normal(size=(9, 7, 6, 9))
         ).astype(np.float32)
    w = rng.uniform(size=G.shape[:3]) ** 4  # far from uniform: HOSVD is not optimal
    cw = rng.uniform(0.05, 1.0, size=9)
    f = tucker_from_grid(G, BOX, RANK, weights=w, channel_weights=cw, iterations=ITER)
    J = np.asarray(f.objective, np.float64)
    assert J.shape == (ITER + 1,)
    assert np.all(np.diff(J) <= 1e-6 * J[0])  # float32 round-off of the sum
    assert J[-1] < 0.97 * J[0]
    # the objective is what it says: recompute it from the decompressed field
    R = G.astype(np.float64) - np.asarray(f.decompress(), np.float64)
    wn = w / w.mean()
    cn = cw / cw.mean()
    np.testing.assert_allclose(np.sum(wn[..., None] * cn * R * R), J[-1], rtol=1e-3)
    assert np.isfinite(float(f.cond))


def test_zero_weights_rows_keep_values_never_nan():
    """Node weights that vanish on whole slabs: the proximal ridge keeps those rows."""
    rng = np.random.default_rng(7)
    G = (low_rank_grid(rng) + 0.05 * rng.normal(size=(9, 7, 6, 9))).astype(np.float32)
    w = np.ones(G.shape[:3], np.float32)
    w[:4] = 0.0
    w[:, :, -2:] = 0.0
    f = tucker_from_grid(G, BOX, RANK, weights=w, iterations=ITER)
    for a in (f.core, f.U_x, f.U_y, f.U_z, f.U_sh, f.objective):
        assert np.all(np.isfinite(np.asarray(a)))
    J = np.asarray(f.objective)
    assert np.all(np.diff(J) <= 1e-6 * J[0])


@pytest.mark.parametrize("weights, match", [
    (np.zeros((9, 7, 6)), "all zero"),
    (-np.ones((9, 7, 6)), ">= 0"),
    (np.full((9, 7, 6), np.nan), "NaN"),
    (np.ones((3, 3)), "shape"),
])
def test_bad_weights_are_clear_errors(weights, match):
    G = low_rank_grid(np.random.default_rng(8)).astype(np.float32)
    with pytest.raises(ValueError, match=match):
        tucker_from_grid(G, BOX, (2, 2, 2, 2), weights=weights)


def test_bad_channel_weights():
    G = low_rank_grid(np.random.default_rng(8)).astype(np.float32)
    cw = np.ones(9)
    cw[3] = 0.0
    with pytest.raises(ValueError, match="channel_weights"):
        tucker_from_grid(G, BOX, (2, 2, 2, 2), channel_weights=cw)


@pytest.mark.parametrize("rank", [(0, 2, 2, 2), (2, -1, 2, 2), (10, 2, 2, 2), (2, 2, 2, 10),
                                  (2, 2, 2), (2.5, 2, 2, 2), "abcd", 4, (True, 2, 2, 2)])
def test_bad_rank_names_rank(rank):
    G = low_rank_grid(np.random.default_rng(9)).astype(np.float32)
    with pytest.raises(ValueError, match="rank"):
        tucker_from_grid(G, BOX, rank)
    with pytest.raises(ValueError, match="rank"):
        check_rank(rank, G.shape)


def test_bad_grid_and_box():
    G = low_rank_grid(np.random.default_rng(10)).astype(np.float32)
    with pytest.raises(ValueError, match="L\\*L"):
        tucker_from_grid(G[..., :8], BOX, (2, 2, 2, 2))
    bad = G.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        tucker_from_grid(bad, BOX, (2, 2, 2, 2))
    with pytest.raises(ValueError, match="box"):
        tucker_from_grid(G, ((0, 0, 0), (0, 1, 1)), (2, 2, 2, 2))


def test_grid_shape():
    assert grid_shape((0, 0, 0), (2, 1, 0.5), 64) == (64, 32, 16)
    assert grid_shape((0, 0, 0), (1, 1, 1), (5, 6, 7)) == (5, 6, 7)
    for bad in (1, (2, 2), (2, 2, 1), True):
        with pytest.raises(ValueError, match="grid_resolution"):
            grid_shape((0, 0, 0), (1, 1, 1), bad)


def test_from_samples_recovers_low_rank_trilinear_field(x64):
    """Samples of the trilinear field of a low-rank grid: the fit with no dense grid
    recovers the field (smoothness off: the data determine every node)."""
    rng = np.random.default_rng(11)
    G = low_rank_grid(rng)
    lo, hi = np.asarray(BOX[0]), np.asarray(BOX[1])
    P = rng.uniform(lo, hi, size=(2500, 3))
    Y = np.asarray(DenseGrid(jnp.asarray(G), jnp.asarray(lo), jnp.asarray(hi)).eval(P))
    f = tucker_from_samples(P, Y, (3, 2, 3, 2), G.shape[:3], BOX, iterations=8,
                            smoothness=0.0)
    J = np.asarray(f.objective)
    assert J.min() < 1e-12 * J[0]
    Q = query_points(rng, 400)
    ref = np.asarray(DenseGrid(jnp.asarray(G), jnp.asarray(lo), jnp.asarray(hi)).eval(Q))
    assert np.abs(np.asarray(f.eval(Q)) - ref).max() < LOW_RANK_TOL_F64 * np.abs(G).max()


def test_from_samples_smoothness_fills_empty_nodes():
    """A slab of nodes with no sample: smoothness keeps the fit finite and close there."""
    rng = np.random.default_rng(12)
    lo, hi = np.asarray(BOX[0]), np.asarray(BOX[1])
    P = rng.uniform(lo, hi, size=(3000, 3)).astype(np.float32)
    P = P[(P[:, 0] < -0.2) | (P[:, 0] > 0.2)]  # a gap across x
    Y = np.stack([np.cos(P[:, 0]) * (1 + 0.3 * P[:, 1]), P[:, 2] * 0.5 + 0.1 * P[:, 0],
                  0.2 * P[:, 1], 1 + 0 * P[:, 0]], 1).astype(np.float32)
    f = tucker_from_samples(P, Y, (3, 3, 3, 4), 16, BOX, weights=np.ones(len(P)))
    gap = np.array([[0.0, -0.5, 1.5], [0.1, 0.5, 1.0]], np.float32)
    ref = np.stack([np.cos(gap[:, 0]) * (1 + 0.3 * gap[:, 1]), gap[:, 2] * 0.5 + 0.1 * gap[:, 0],
                    0.2 * gap[:, 1], 1 + 0 * gap[:, 0]], 1)
    out = np.asarray(f.eval(gap))
    assert np.all(np.isfinite(out))
    assert np.abs(out - ref).max() < 0.05
    J = np.asarray(f.objective)  # weighted misfit; weights normalised to mean 1
    assert np.min(J) < 1e-3 * np.sum(Y.astype(np.float64) ** 2)


def test_from_samples_bad_input():
    rng = np.random.default_rng(13)
    P = rng.uniform(-1, 1, size=(50, 3))
    Y = rng.normal(size=(50, 4))
    with pytest.raises(ValueError, match="rank"):
        tucker_from_samples(P, Y, (2, 2, 2, 5), 8, ((-1, -1, -1), (1, 1, 1)))
    with pytest.raises(ValueError, match="inside the box"):
        tucker_from_samples(P + 10, Y, (2, 2, 2, 2), 8, ((-1, -1, -1), (1, 1, 1)))
    with pytest.raises(ValueError, match="all zero"):
        tucker_from_samples(P, Y, (2, 2, 2, 2), 8, ((-1, -1, -1), (1, 1, 1)),
                            weights=np.zeros(50))
    with pytest.raises(ValueError, match="values"):
        tucker_from_samples(P, Y[:10], (2, 2, 2, 2), 8, ((-1, -1, -1), (1, 1, 1)))


#: Renders of the same grid by two shading paths (trilinear corners of a folded grid vs
#: the separable contraction): float32 round-off of sums over ~100 march samples.
RENDER_TOL_F32 = 1e-5


@pytest.mark.parametrize("expand, phase_g", [(True, 0.0), (False, 0.0), (True, 0.5),
                                             (False, 0.5)])
def test_render_equals_render_of_decompressed_grid(monkeypatch, expand, phase_g):
    """The light folded (isotropic) or not (a HG phase: the march reads K channels), from
    the decompressed grid (``expand``) or from the factors."""
    rng = np.random.default_rng(14)
    d = rng.uniform(size=(9, 7, 6)).astype(np.float32) ** 2
    vol = Volume(d, BOX[0], BOX[1], sigma_scale=3.0)
    G = (low_rank_grid(rng) + 0.05 * rng.normal(size=SHAPE)).astype(np.float32)
    f = tucker_from_grid(G, BOX, RANK, iterations=ITER)
    light = jnp.asarray(np.abs(rng.normal(size=(9, 3))), jnp.float32)
    cam = Camera((0.3, -5.0, 1.6), (0.0, -0.5, 1.5), fov=40.0, width=12, height=10)
    if not expand:  # the folded 3-channel Tucker field evaluated in the march
        monkeypatch.setattr(tucker, "FOLD_EXPAND_MAX_BYTES", 0)
    a = np.asarray(render.render_image(vol, f, light, cam, background=None, phase_g=phase_g))
    b = np.asarray(render.render_image(vol, dense_of(f), light, cam, background=None,
                                       phase_g=phase_g))
    assert np.abs(b).max() > 0
    np.testing.assert_allclose(a, b, rtol=0, atol=RENDER_TOL_F32 * np.abs(b).max())


def test_render_grid_keeps_the_sh_factor_and_equals_the_decompressed_grid():
    """``r_sh < K``: the spatially decompressed `TuckerGrid` and ``U_sh``; its eval, and
    its light folded (once, or per ray by the HG shader), equal the decompressed grid's."""
    rng = np.random.default_rng(15)
    G = (low_rank_grid(rng) + 0.05 * rng.normal(size=SHAPE)).astype(np.float32)
    f = tucker_from_grid(G, BOX, RANK, iterations=ITER)
    g = f.render_grid()
    assert isinstance(g, TuckerGrid) and g.values.shape == f.grid_shape + (RANK[3],)
    assert g.U_sh.shape == (9, RANK[3]) and g.bands == 3
    p = jnp.asarray(query_points(rng), jnp.float32)
    ref = np.asarray(dense_of(f).eval(p))
    np.testing.assert_allclose(np.asarray(g.eval(p)), ref, rtol=0,
                               atol=EVAL_TOL_F32 * np.abs(ref).max())
    light = jnp.asarray(rng.normal(size=(9, 3)), jnp.float32)
    folded = g.fold_light(light)
    assert isinstance(folded, FoldedGrid)
    np.testing.assert_allclose(np.asarray(folded.eval(p)), ref @ np.asarray(light), rtol=0,
                               atol=EVAL_TOL_F32 * np.abs(ref @ np.asarray(light)).max())
    sh = shading.make_shader(f, None)  # transfer images / the HG inner shader
    assert isinstance(sh, shading.GridShader) and sh.factor is not None
    np.testing.assert_allclose(np.asarray(sh(None, p, None)), ref, rtol=0,
                               atol=EVAL_TOL_F32 * np.abs(ref).max())
    lit = shading.make_lit_shader(f, light, phase_g=0.5)
    assert lit._factored
    with pytest.raises(ValueError, match="light_sh"):
        g.fold_light(jnp.ones((4, 3)))
    # r_sh = K: nothing to gain from the factor, the K-channel decompressed grid
    full = tucker_from_grid(G, BOX, (3, 2, 3, 9), iterations=0).render_grid()
    assert isinstance(full, DenseGrid) and full.values.shape[-1] == 9


@pytest.mark.parametrize("phase_g", [0.0, 0.5])
def test_render_with_sun_equals_render_of_decompressed_grid(phase_g):
    """A HG phase and a direct sun: the per-ray light folded into ``U_sh`` (``r_sh``
    channels per sample) against the decompressed K-channel grid, the same sun field."""
    rng = np.random.default_rng(16)
    d = rng.uniform(size=(9, 7, 6)).astype(np.float32) ** 2
    vol = Volume(d, BOX[0], BOX[1], sigma_scale=3.0)
    G = (low_rank_grid(rng) + 0.05 * rng.normal(size=SHAPE)).astype(np.float32)
    f = tucker_from_grid(G, BOX, RANK, iterations=ITER)
    light = jnp.asarray(np.abs(rng.normal(size=(9, 3))), jnp.float32)
    cam = Camera((0.3, -5.0, 1.6), (0.0, -0.5, 1.5), fov=40.0, width=12, height=10)
    sun = Sun(np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8]),
              np.array([2.0, 1.8, 1.5]))
    sT = sun_grid(vol, vol.shape, sun.direction)
    kw = dict(background=None, phase_g=phase_g, sun=sun, sun_field=sT)
    a = np.asarray(render.render_image(vol, f, light, cam, **kw))
    b = np.asarray(render.render_image(vol, dense_of(f), light, cam, **kw))
    assert np.abs(b).max() > 0
    np.testing.assert_allclose(a, b, rtol=0, atol=RENDER_TOL_F32 * np.abs(b).max())


# --------------------------------------------------------------------------- config / experiment


def test_tucker_config_keys():
    from shfit.app.config import ConfigError, config_from_dict

    cfg = config_from_dict({"fit": {"model": "tucker", "rank": [4, 4, 4, 3],
                                    "grid_resolution": 16, "storage_dtype": "float16"}})
    assert cfg.fit.rank == (4, 4, 4, 3) and cfg.fit.grid_resolution == 16
    assert cfg.fit.storage_dtype == "float16"
    d = config_from_dict({}).fit
    assert d.rank == (12, 12, 12, 8) and d.grid_resolution == 64 and d.storage_dtype == "float32"
    bad = [({"rank": [0, 4, 4, 3]}, "[fit] rank"), ({"rank": [4, 4, 4]}, "[fit] rank"),
           ({"model": "tucker", "rank": [20, 4, 4, 3], "grid_resolution": 16}, "[fit] rank"),
           ({"model": "tucker", "rank": [4, 4, 4, 17]}, "[fit] rank"),
           ({"storage_dtype": "float8"}, "[fit] storage_dtype"),
           ({"grid_resolution": 1}, "[fit] grid_resolution")]
    for table, key in bad:
        with pytest.raises(ConfigError, match=key.replace("[", "\\[").replace("]", "\\]")):
            config_from_dict({"fit": table})


def test_bad_rank_exits_2_with_one_line(tmp_path, capsys):
    from shfit.app.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text('[fit]\nmodel = "tucker"\nrank = [-1, 4, 4, 4]\n')
    code = main(["run", str(cfg), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "[fit] rank" in err


def test_fit_model_tucker_from_grid_and_samples():
    from shfit.app.config import ConfigError, config_from_dict
    from shfit.app.run import fit_model

    rng = np.random.default_rng(15)
    G = low_rank_grid(rng).astype(np.float32)
    vol = Volume(rng.uniform(size=(9, 7, 6)).astype(np.float32), BOX[0], BOX[1])
    cfg = config_from_dict({"sh": {"bands": 3}, "fit": {
        "model": "tucker", "rank": list(RANK), "grid_resolution": 9,
        "storage_dtype": "float16", "weights": "density"}})
    f = fit_model("tucker", cfg, None, None, vol, grid=jnp.asarray(G))
    assert isinstance(f, TuckerField) and f.rank == RANK and f.storage_dtype == "float16"
    # the grid's short axis (6 nodes) is below r_z = 7: named, not a crash
    cfg_bad = config_from_dict({"sh": {"bands": 3}, "fit": {
        "model": "tucker", "rank": [3, 2, 7, 2], "grid_resolution": 9}})
    with pytest.raises(ConfigError, match="\\[fit\\] rank"):
        fit_model("tucker", cfg_bad, None, None, vol, grid=jnp.asarray(G))
    pts = rng.uniform(np.asarray(BOX[0]), np.asarray(BOX[1]), size=(500, 3)).astype(np.float32)
    vals = np.asarray(dense_of(f).eval(pts))
    cfg_s = config_from_dict({"sh": {"bands": 3}, "fit": {
        "model": "tucker_samples", "rank": list(RANK), "grid_resolution": 9}})
    fs = fit_model("tucker_samples", cfg_s, jnp.asarray(pts), jnp.asarray(vals), vol)
    assert isinstance(fs, TuckerField) and fs.grid_shape == grid_shape(*BOX, 9)
    assert np.all(np.isfinite(np.asarray(fs.objective)))


#: A linear target is exactly of multilinear rank (2, 2, 2, 4) (x, y, z and 1 per axis)
#: and trilinear between nodes: float32 least-squares round-off, as in
#: tests/app/test_run.py's linear reproduction.
TOL_LINEAR_REPRODUCTION = 1e-3


def test_fit_model_tucker_samples_reproduces_a_linear_target():
    from shfit.app.config import config_from_dict
    from shfit.app.run import fit_model
    from shfit.core import metrics as metrics

    rng = np.random.default_rng(16)
    vol = Volume(np.ones((8, 8, 8), np.float32), (-1, -1, -1), (1, 1, 1))
    # inside the outermost node centres (+-0.875): beyond them trilinear is clamped
    pts = jnp.asarray(rng.uniform(-0.87, 0.87, size=(400, 3)), jnp.float32)
    coef = rng.normal(size=(4, 4))
    target = np.asarray(pts) @ coef[:3] + coef[3]
    cfg = config_from_dict({"sh": {"bands": 2}, "fit": {
        "model": "tucker_samples", "rank": [2, 2, 2, 4], "grid_resolution": 8}})
    field = fit_model("tucker_samples", cfg, pts, jnp.asarray(target, jnp.float32), vol)
    probe = jnp.asarray(rng.uniform(-0.8, 0.8, size=(64, 3)), jnp.float32)
    truth = np.asarray(probe) @ coef[:3] + coef[3]
    assert metrics.field_rel_rms(field.eval(probe), truth) < TOL_LINEAR_REPRODUCTION
