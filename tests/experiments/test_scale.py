"""The scale series' arithmetic (`experiments._scale`): a method's costs at a fixed FLIP
read on its own storage front, and log-log slopes, against values built to have a known
answer (power laws, so log-log interpolation is exact up to float64 round-off:
`EXACT_RTOL`)."""

from __future__ import annotations

import math

import pytest

from experiments._scale import front_at, loglog_slope

#: Power laws are straight lines in log-log: only float64 round-off of log/exp remains.
EXACT_RTOL = 1e-12


def _row(storage, flip, **costs):
    return dict(storage_bytes=storage, image=dict(flip=flip), **costs)


def _power_rows():
    """Storage s = 1e3 * 2^i and FLIP = 0.1 * (s / 1e3)^-0.5: every cost a power of s."""
    rows = {}
    for i in range(5):
        s = 1e3 * 2.0 ** i
        rows[f"p{i}"] = _row(s, 0.1 * (s / 1e3) ** -0.5, precompute_s=2.0 * (s / 1e3) ** 1.5)
    return rows


def test_front_at_interpolates_log_log_exactly_on_a_power_law():
    rows = _power_rows()
    flip = 0.06  # between p1 (0.0707) and p2 (0.05)
    out = front_at(rows, flip, ("storage_bytes", "precompute_s"))
    assert out["bracketed"] and out["between"] == ["p1", "p2"]
    s = 1e3 * (flip / 0.1) ** -2.0  # the power law solved for storage
    assert out["storage_bytes"] == pytest.approx(s, rel=EXACT_RTOL)
    assert out["precompute_s"] == pytest.approx(2.0 * (s / 1e3) ** 1.5, rel=EXACT_RTOL)


def test_front_at_sides_and_off_front_points():
    rows = _power_rows()
    # a bigger point of no lower error is off the front and never brackets
    rows["worse"] = _row(5e3, 0.09, precompute_s=1.0)
    above = front_at(rows, 0.2, ("storage_bytes",))
    assert not above["bracketed"] and above["side"] == "above"
    assert above["bound"] == {"storage_bytes": 1e3}
    below = front_at(rows, 0.001, ("storage_bytes",))
    assert not below["bracketed"] and below["side"] == "below"
    assert "worse" not in front_at(rows, 0.06, ("storage_bytes",))["front"]
    # a point reached exactly takes that point's figure
    exact = front_at(rows, rows["p2"]["image"]["flip"], ("storage_bytes",))
    assert exact["bracketed"]
    assert exact["storage_bytes"] == pytest.approx(rows["p2"]["storage_bytes"], rel=EXACT_RTOL)
    # rows without a FLIP or a storage are ignored; none left: no front
    empty = front_at({"a": _row(None, 0.1), "b": dict(storage_bytes=1.0)}, 0.1, ())
    assert empty == dict(bracketed=False, side=None, front=[])


def test_loglog_slope():
    xs = [64 ** 3, 96 ** 3, 128 ** 3, 256 ** 3]
    assert loglog_slope(xs, [3.0 * x ** 1.1 for x in xs]) == pytest.approx(1.1, rel=1e-9)
    assert loglog_slope(xs, [7.0] * 4) == pytest.approx(0.0, abs=1e-12)
    # non-positive and missing values are left out; under two distinct x: None
    assert loglog_slope([1, 2, 4], [None, 0.0, 5.0]) is None
    assert loglog_slope([2, 2], [1.0, 3.0]) is None
    assert loglog_slope([1, math.e, 5], [1.0, math.e ** 2, None]) == pytest.approx(2.0)
