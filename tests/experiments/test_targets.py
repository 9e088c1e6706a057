"""The shared equal-error bookkeeping of bench_paper and bench_speed_error (no benchmark
runs here): the per-cost rule (`experiments._fronts.per_cost_equal_errors`) against a
hand-computed log-log interpolation, issue 11's targets on bench_speed_error's rows
(`experiments._targets.speed_field_targets`: the same rule bench_paper's go through) and
the pairing of weighted fits with their unweighted twins."""

from __future__ import annotations

import importlib
import math

import pytest


@pytest.fixture(scope="module")
def tg():
    return importlib.import_module("experiments._targets")  # imports shfit (jax)


@pytest.fixture(scope="module")
def fr():
    return importlib.import_module("experiments._fronts")


def _row(kind, label, model, kb, flip, pre, **kw):
    return dict(kind=kind, label=label, model=model, bands=4, storage_bytes=kb * 1000,
                precompute_s=pre, render_s=0.1, image=dict(sun=dict(flip=flip)), **kw)


def _rows():
    """Two swept grids (FLIP 0.04 / 0.005 at 1 / 8 kB, built in 1 / 4 s), exact SH at
    0.0015, a fit between the grids (FLIP 0.01, 0.5 kB, 2 s) with its weighted twin, and
    one finer than every grid (FLIP 0.002, 20 kB)."""
    fit = dict(samples=1000, degree=2, strategy="density")
    return [_row("dense", "dense 5", "dense", 1, 0.04, 1.0),
            _row("dense", "dense 20", "dense", 8, 0.005, 4.0),
            dict(_row("exact_sh", "exact", "exact_sh", 0, 0.0015, 0.0), storage_bytes=None),
            _row("fitted", "a", "local", 0.5, 0.01, 2.0, weights="none", **fit),
            _row("fitted", "a+views", "local", 0.6, 0.012, 2.5, weights="views", **fit),
            _row("fitted", "b", "mls", 20, 0.002, 9.0, weights="none", **fit)]


def test_per_cost_rule_interpolates_each_cost_on_its_own_front(fr):
    rows = _rows()
    unbracketed = fr.per_cost_equal_errors(rows, ["sun"])
    a = rows[3]["equal_error"]["sun"]
    s = (math.log(0.01) - math.log(0.04)) / (math.log(0.005) - math.log(0.04))  # 2/3
    assert a["storage"]["bracket"] == "inside"
    assert a["storage"]["dense_at"] == pytest.approx(math.exp(math.log(1000) + s *
                                                              math.log(8)), rel=1e-12)
    assert a["storage"]["ratio"] == pytest.approx(4000 / 500, rel=1e-12)
    assert a["precompute"]["ratio"] == pytest.approx(2.0 / 4.0 ** s, rel=1e-12)
    b = rows[5]["equal_error"]["sun"]["storage"]
    assert b["bracket"] == "finer" and b["ratio"] == pytest.approx(8000 / 20000)
    assert unbracketed == [dict(label="b", light="sun", flip=0.002, bracket="finer")]


def test_speed_field_targets_and_weight_pairs(tg, fr):
    rows = _rows()
    fr.per_cost_equal_errors(rows, ["sun"])
    res = dict(rows=rows, lights=["sun"],
               render_floor=dict(size=64, rows={"tucker@6x6x6x4": dict(x_bare=1.1)}))
    t = tg.speed_field_targets(res)
    assert [x["target"] for x in t] == [
        "sun: best field FLIP (b; 2 fields at <= 0.01)",
        "sun: storage, dense at equal FLIP / field (a, FLIP 0.0100)",
        "sun: precompute, that field / swept dense at equal FLIP",
        "sun: best field FLIP / exact-SH FLIP",
        "render: tucker@6x6x6x4 / bare march (64^2)"]
    assert all(set(x) == {"target", "want", "measured", "reached"} for x in t)
    assert t[0]["reached"] is True and t[0]["measured"] == 0.002
    # a's ratio (8, interpolated) beats b's lower bound (0.4); 8 < 20: not reached.
    assert t[1]["measured"] == pytest.approx(8.0) and t[1]["reached"] is False
    assert t[2]["reached"] is True  # 2 s against 4**(2/3) = 2.52 s: <= 1.5x
    assert t[3]["measured"] == pytest.approx(0.002 / 0.0015) and t[3]["reached"] is True
    assert t[4]["reached"] is True
    (pair,) = tg.speed_weight_pairs(rows, ["sun"])
    assert (pair["unweighted"], pair["weighted"]) == ("a", "a+views")
    assert pair["flip"] == dict(sun=[0.01, 0.012])


def test_goal(tg):
    g = tg.goal("k", "what", ">=", 20, 25.0, pair="p")
    assert g == dict(key="k", target="what", want=">= 20x", measured=25.0, pair="p",
                     reached=True)
    assert tg.goal("k", "w", "<=", 1.5, None)["reached"] is None
    assert tg.goal("k", "w", ">", 1, 3.0, also=False)["reached"] is False
