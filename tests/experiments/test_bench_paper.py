"""experiments.bench_paper's bookkeeping (no benchmark runs here): issue 11's targets
from a small table of rows (`experiments._targets.paper_field_targets`), the equal-FLIP
interpolation on the storage front they read (`experiments._fronts.storage_front_matches`),
and the resume rule of an interrupted run."""

from __future__ import annotations

import importlib
import json
import math

import pytest


@pytest.fixture(scope="module")
def bp():
    return importlib.import_module("experiments.bench_paper")  # imports shfit (jax)


@pytest.fixture(scope="module")
def tg():
    return importlib.import_module("experiments._targets")


@pytest.fixture(scope="module")
def fr():
    return importlib.import_module("experiments._fronts")


def _rows():
    """Three swept grids (FLIP 0.04 / 0.02 / 0.005 at 1 / 8 / 64 kB), exact SH at 0.004,
    the bare march at 0.1 s, and four fits: one between the first two grids, one at FLIP
    0.008 between the last two, one finer than the finest grid, one Tucker."""
    rows = dict(bare_march=dict(kind="floor", render_s=0.1),
                exact_sh=dict(kind="exact_sh", image=dict(flip=0.004)))
    for R, kb, flip, pre in ((5, 1, 0.04, 1.0), (20, 8, 0.02, 2.0), (40, 64, 0.005, 8.0)):
        for build in ("sweep", "naive"):
            rows[f"dense_{build}@{R}"] = dict(kind="dense", build=build, longest=R,
                                             storage_bytes=kb * 1000, precompute_s=pre,
                                             render_s=0.2, extrapolated=False,
                                             image=dict(flip=flip))

    def fit(model, kb, flip, pre, render=0.15):
        return dict(kind="fitted", model=model, samples=1000, strategy="density",
                    weights="none", storage_bytes=kb * 1000, precompute_s=pre,
                    render_s=render, render_vs_bare=render / 0.1, image=dict(flip=flip))

    rows["global@1000"] = fit("global", 0.5, 0.03, 3.0)
    rows["local@1000"] = fit("local", 2, 0.008, 4.0)
    rows["mls@1000"] = fit("mls", 40, 0.0045, 20.0, render=1.0)
    rows["tucker@8x8x8x6"] = dict(fit("tucker", 4, 0.012, 5.0, render=0.12), samples=None)
    return rows


def test_field_targets_interpolate_on_the_dense_front(tg, fr):
    rows = _rows()
    eq = fr.storage_front_matches(rows)
    t = {x["key"]: x for x in tg.paper_field_targets(rows, eq)}
    # Two fields at FLIP <= 0.01: local (bracketed) and MLS (finer than every grid).
    assert t["flip_at"]["pair"] == "mls@1000" and t["flip_at"]["reached"] is True
    assert t["flip_at"]["measured"] == pytest.approx(0.0045)
    # local's equal-FLIP grid: log-log between 8 kB at 0.02 and 64 kB at 0.005.
    s = (math.log(0.008) - math.log(0.02)) / (math.log(0.005) - math.log(0.02))
    dense_kb = math.exp(math.log(8) + s * (math.log(64) - math.log(8)))
    dense_s = math.exp(math.log(2.0) + s * (math.log(8.0) - math.log(2.0)))
    # MLS's lower bound (the finest grid, 64 kB / 40 kB = 1.6) loses to local's ratio.
    assert t["storage"]["pair"] == "local@1000"
    assert t["storage"]["measured"] == pytest.approx(dense_kb / 2, rel=1e-12)
    assert t["storage"]["reached"] is (dense_kb / 2 >= 20)
    assert t["precompute"]["measured"] == pytest.approx(4.0 / dense_s, rel=1e-12)
    assert t["flip_exact"]["measured"] == pytest.approx(0.0045 / 0.004)
    assert t["flip_exact"]["reached"] is True
    assert t["render_bare"]["pair"] == "tucker@8x8x8x6"
    assert t["render_bare"]["measured"] == pytest.approx(1.2)
    assert t["render_bare"]["reached"] is True


def test_field_targets_none_at_the_flip(tg, fr):
    """No field at FLIP <= 0.01: the storage ratio is of the bracketed fields, not
    reached; without fits there are no targets."""
    rows = _rows()
    for k in ("local@1000", "mls@1000"):
        del rows[k]
    t = {x["key"]: x for x in tg.paper_field_targets(rows, fr.storage_front_matches(rows))}
    assert t["flip_at"]["reached"] is False
    assert t["storage"]["reached"] is False and t["precompute"]["reached"] is False
    assert "none at <= 0.01" in t["storage"]["target"]
    no_fits = {k: r for k, r in rows.items() if r["kind"] != "fitted"}
    assert tg.paper_field_targets(no_fits, fr.storage_front_matches(no_fits)) == []


def test_fit_names(bp):
    assert bp.fit_name("global", 250, "isosurface", "none") == "global@250"
    assert bp.fit_name("local", 1000, "density", "views") == "local@1000/density+views"
    assert bp.fit_name("tucker", None, None, "views", rank=(8, 8, 8, 6)) == \
        "tucker@8x8x8x6+views"


def test_resume_only_an_interrupted_run_of_the_same_code(bp, tmp_path):
    machine = dict(git="a" * 40, dirty=False)
    args = dict(scenes=["paper", "wdas"], models=["global"])
    now = dict(machine=machine, quick=False, args=args)
    out = tmp_path / "bench_paper.json"
    assert bp.resumable(out, now) == {}  # nothing there
    prev = dict(machine=machine, quick=False, args=args, complete=False,
                scenes=dict(paper=dict(rows={}, started="t0"), wdas=dict(skipped="absent")))
    out.write_text(json.dumps(prev))
    assert list(bp.resumable(out, now)) == ["paper"]  # skipped scenes are measured again
    for change in (dict(complete=True), dict(quick=True),
                   dict(args=dict(args, models=["local"])),
                   dict(machine=dict(machine, git="b" * 40)),
                   dict(machine=dict(machine, dirty=True))):
        out.write_text(json.dumps(dict(prev, **change)))
        assert bp.resumable(out, now) == {}, change
    out.write_text(json.dumps(prev))
    assert bp.resumable(out, dict(now, machine=dict(machine, dirty=True))) == {}
    out.write_text("{not json")
    assert bp.resumable(out, now) == {}
