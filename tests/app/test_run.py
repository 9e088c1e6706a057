"""One experiment's pieces on a tiny scene: the run set-up, each fitted model, the cache
of shared work, the summary table and the JSON encoding of results.

The end-to-end ``shfit run`` (outputs, schema, bad input) is in ``test_cli.py``.
"""

from __future__ import annotations

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest
from test_estimate import assert_estimate_bounds

from shfit.app.cache import Cache, cache_key, to_json
from shfit.app.config import ConfigError, config_from_dict
from shfit.app.run import FITTED, RunSetup, fit_model, run_experiment, summary_table
from shfit.core import metrics as metrics
from shfit.transport.visibility import DEFAULT_STEP_VOXELS, default_step

#: A 12^3 cloud, 8x8 pixels, 2 SH bands: every stage compiles in seconds.
TINY = {
    "scene": {"kind": "sphere_cloud", "resolution": 12, "n_spheres": 6, "sigma_scale": 8.0},
    "light": {"kind": "sky", "map_height": 8},
    "camera": {"width": 8, "height": 8, "origin": [0.0, -4.0, 0.3]},
    "sh": {"bands": 2},
    "visibility": {"directions": 16, "step": 1.0},
    "dense": {"resolution": 4},
    "sampling": {"strategy": "density", "count": 80},
    "fit": {"model": ["global", "mls", "local"], "degree": 1, "local_degree": 1,
            "mls_degree": 1, "cells": 2, "neighbors": 16},
    "render": {"step": 1.0, "reference_directions": 16, "ms_resolution": 4},
    "probes": {"count": 50},
}

#: A degree-1 fit reproduces a linear target up to float32 least-squares round-off
#: (small, well-conditioned systems) and the models' default ridge (relative 1e-6 or
#: less of the Gram trace), so 1e-3 relative leaves two orders of margin.
TOL_LINEAR_REPRODUCTION = 1e-3


def _cfg(**sections):
    doc = {k: dict(v) for k, v in TINY.items()}
    for sec, kv in sections.items():
        doc[sec] = {**doc.get(sec, {}), **kv}
    return config_from_dict(doc, source="tiny")


@pytest.fixture(scope="module")
def setup():
    return RunSetup.from_config(_cfg())


def test_run_setup_from_a_tiny_config(setup):
    cfg = setup.cfg
    assert setup.volume.shape == (12, 12, 12)
    assert setup.bands == 2 and setup.light_sh.shape == (4, 3)
    assert (setup.camera.width, setup.camera.height) == (8, 8)
    voxel = default_step(setup.volume) / DEFAULT_STEP_VOXELS
    assert setup.vis_step == pytest.approx(cfg.visibility.step * voxel, rel=1e-12)
    assert setup.render_step == pytest.approx(cfg.render.step * voxel, rel=1e-12)
    assert setup.transfer_kw == {"directions": 16, "step": setup.vis_step}
    assert setup.render_kw["step"] == setup.render_step
    assert setup.probes.shape == (50, 3) and setup.probe_values.shape == (50, 4)
    assert np.all(np.isfinite(np.asarray(setup.probe_values)))
    # the probes are drawn inside the box
    p = np.asarray(setup.probes)
    assert np.all(p >= np.asarray(setup.volume.bbox_min) - 1e-6)
    assert np.all(p <= np.asarray(setup.volume.bbox_max) + 1e-6)
    # without probes: the same scene, no probes yet; with_probes adds the same ones
    bare = RunSetup.from_config(cfg, probes=False)
    assert bare.probes is None and bare.probe_values is None
    again = bare.with_probes()
    np.testing.assert_array_equal(np.asarray(again.probes), p)


@pytest.mark.parametrize("model", [m for m in FITTED if not m.startswith("tucker")])
def test_fit_model_reproduces_a_linear_target(model, setup):
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(setup.volume.bbox_min), np.asarray(setup.volume.bbox_max)
    pts = jnp.asarray(rng.uniform(lo, hi, size=(400, 3)), jnp.float32)
    coef = rng.normal(size=(4, 4))
    target = np.asarray(pts) @ coef[:3] + coef[3]
    field = fit_model(model, setup.cfg, pts, jnp.asarray(target, jnp.float32), setup.volume)
    assert field.storage_bytes > 0
    probe = jnp.asarray(rng.uniform(0.8 * lo, 0.8 * hi, size=(64, 3)), jnp.float32)
    truth = np.asarray(probe) @ coef[:3] + coef[3]
    assert metrics.field_rel_rms(field.eval(probe), truth) < TOL_LINEAR_REPRODUCTION


def test_fit_model_refuses_an_unknown_model(setup):
    with pytest.raises(ConfigError, match="'spline' is not one of"):
        fit_model("spline", setup.cfg, setup.probes, setup.probe_values, setup.volume)


def test_cache_get_put_and_misses(tmp_path):
    cache = Cache(tmp_path / "cache")
    assert cache.get("dense", "abc") is None
    img = np.arange(12, dtype=np.float32).reshape(2, 2, 3)
    cache.put("dense", "abc", {"render_s": 1.5, "psnr": math.inf}, {"image": img})
    info, arrays = cache.get("dense", "abc")
    assert info == {"render_s": 1.5, "psnr": None}  # JSON: inf is stored as null
    np.testing.assert_array_equal(arrays["image"], img)
    assert cache.get("dense", "abd") is None and cache.get("exact_sh", "abc") is None
    (tmp_path / "cache" / "dense-abc.npz").write_bytes(b"torn")
    assert cache.get("dense", "abc") is None  # unreadable: a miss, not an error
    nothing = Cache(None)
    nothing.put("dense", "abc", {}, {"image": img})
    assert nothing.get("dense", "abc") is None


def test_cache_key_follows_the_selected_keys_only():
    cfg = _cfg()
    sel = {"scene": None, "render": ("step",)}
    assert cache_key(cfg, sel) == cache_key(_cfg(), sel)
    assert cache_key(cfg, sel) != cache_key(_cfg(render={"step": 0.5}), sel)
    assert cache_key(cfg, sel) != cache_key(_cfg(scene={"seed": 3}), sel)
    # keys outside the selection do not change it
    assert cache_key(cfg, sel) == cache_key(_cfg(render={"reference_directions": 32}), sel)
    assert cache_key(cfg, sel) == cache_key(_cfg(fit={"degree": 2}), sel)


def test_a_second_run_reads_the_shared_work_from_the_cache(tmp_path):
    cfg = _cfg(render={"methods": ["reference", "dense"]})
    cache_dir = tmp_path / "cache"
    first = run_experiment(cfg, tmp_path / "a", cache_dir=cache_dir)
    assert "cached" not in first["methods"]["reference"]
    assert {p.name.split("-")[0] for p in cache_dir.iterdir()} == {"probes", "reference",
                                                                   "dense"}
    # a different fit does not change the reference, dense grid or probes: all hits
    second = run_experiment(_cfg(render={"methods": ["reference", "dense"]},
                                 fit={"degree": 2}), tmp_path / "b", cache_dir=cache_dir)
    for name in ("reference", "dense"):
        assert second["methods"][name]["cached"] is True
        assert second["methods"][name]["image"] == first["methods"][name]["image"]
        assert second["methods"][name]["field_rel_rms"] == first["methods"][name][
            "field_rel_rms"]
    assert set(second["methods"]) == {"reference", "dense"}
    assert second["methods"]["reference"]["image"]["rel_mse"] == 0


def test_summary_table():
    m = {"methods": {
        "reference": {"storage_bytes": 6912, "precompute_s": 0.0, "render_s": 1.23456,
                      "compile_s": 0.5, "field_rel_rms": None,
                      "image": {"psnr_db": None, "flip": 0.0}},
        "global": {"storage_bytes": 480, "precompute_s": 0.25, "render_s": 0.012,
                   "compile_s": 2.0, "field_rel_rms": 0.031234,
                   "image": {"psnr_db": 31.234, "flip": 0.05}},
    }, "render": {"bare_march_s": 0.008}}
    lines = summary_table(m).splitlines()
    assert lines[0].startswith("| method | storage | precompute s | render s | x bare march |")
    assert len(lines) == 4
    assert lines[2] == ("| reference | 6.9 kB | 0.00 | 1.235 | 154.32 | 0.50 | - | - |"
                        " 0.0000 |")
    assert lines[3] == ("| global | 480 B | 0.25 | 0.012 | 1.50 | 2.00 | 0.0312 | 31.23 |"
                        " 0.0500 |")
    # a record without the floor (written before it was measured): "-" in its column
    del m["render"]
    assert summary_table(m).splitlines()[3].startswith("| global | 480 B | 0.25 | 0.012 | - |")


def test_to_json_makes_arrays_lists_and_non_finite_null():
    text = to_json({"a": np.float32(1.5), "b": jnp.arange(3), "c": (1, math.nan),
                    "d": np.array([[1.0, math.inf]])})
    assert json.loads(text) == {"a": 1.5, "b": [0, 1, 2], "c": [1, None], "d": [[1.0, None]]}
    with pytest.raises(TypeError, match="not JSON serialisable"):
        to_json({"x": object()})


def test_a_run_with_bounces_and_a_sun_adds_light_to_every_method(tmp_path):
    """``[render] bounces = 2`` with a direct sun, end to end through `run_experiment`
    (the path the default config takes): every method records its bounce grid, the
    reference its own single-scattering image against itself with the bounces (leaving
    them out darkens it: a positive error), and the run's lighting section names the
    phase's treatment. ``g = 0.6``: the forward/diffuse split, the longest bounce path
    (tests/fields/test_multiscatter.py checks ``g = 0`` and ``g < 0`` below the run)."""
    phase_g = 0.6
    cfg = _cfg(render={"bounces": 2, "methods": ["reference", "exact_sh", "dense", "fitted"]},
               scene={"albedo": 0.9, "phase_g": phase_g},
               light={"sun_mode": "direct", "sun_dir": [0.3, -0.5, 0.8],
                      "sun_strength": 2.0},
               fit={"model": ["global"]})
    record = run_experiment(cfg, tmp_path / "out")
    ms = record["lighting"]["multiple_scattering"]
    assert ms["approximation"] and ms["reference_grid"] and ms["methods_grid"]
    for name in ("reference", "exact_sh", "dense", "global"):
        m = record["methods"][name]
        assert m["ms_grid"] and m["ms_s"] >= 0, name
        assert math.isfinite(m["image"]["flip"]), name
    single = record["methods"]["reference"]["single_scattering_image"]
    assert single["rel_mse"] > 0
    saved = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert saved["lighting"]["bounces"] == 2
    # the bounce grids' stage is measured, and the estimate bounds every stage's peak
    assert "multiple scattering" in saved["stages"]
    assert_estimate_bounds(saved)


def test_a_converged_run_records_its_solve_and_an_unconverged_one_warns(tmp_path, capsys):
    """``[render] bounces = "all"`` end to end: metrics.json records each grid's solver,
    sweeps (``iterations``) and true relative residual (docs/design.md); a solve stopped
    by ``ms_max_iter`` warns with the residual it reached and keeps its best iterate."""
    cfg = _cfg(render={"bounces": "all", "methods": ["reference", "dense", "fitted"]},
               scene={"albedo": 0.95, "phase_g": 0.6}, fit={"model": ["global"]},
               light={"sun_mode": "direct", "sun_dir": [0.3, -0.5, 0.8],
                      "sun_strength": 2.0})
    record = run_experiment(cfg, tmp_path / "out", echo=True)
    ms = record["lighting"]["multiple_scattering"]
    assert record["lighting"]["bounces"] == "all"
    said = capsys.readouterr().out
    assert "every bounce (bounces = \"all\"): reference grid" in said
    assert f"methods grid {ms['solve']['methods']['sweeps']} sweeps to residual" in said
    assert ms["iterations"] >= 1 and 0 < ms["residual"] <= cfg.render.ms_tol
    for grid in ("reference", "methods"):
        s = ms["solve"][grid]
        assert s["solver"] == "gmres" and s["converged"] and s["residual"] <= 1e-3, s
    assert ms["methods_grid"] == [4, 4, 4] and ms["reference_grid"] == [8, 8, 8]
    for name in ("reference", "dense", "global"):
        assert math.isfinite(record["methods"][name]["image"]["flip"]), name
    assert_estimate_bounds(json.loads((tmp_path / "out" / "metrics.json").read_text()))
    from shfit.app.run import stage_multiple_scattering
    short = _cfg(render={"bounces": "all", "ms_max_iter": 1, "ms_tol": 1e-3},
                 scene={"albedo": 0.95})
    with pytest.warns(RuntimeWarning, match=r"ms_max_iter = 1 sweeps with relative"
                                            r" residual .* > ms_tol = 0.001"):
        out = stage_multiple_scattering(RunSetup.from_config(short))
    assert not out.ms.solves["methods"]["converged"]
