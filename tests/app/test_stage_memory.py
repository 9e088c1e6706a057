"""Each stage of a run is timed and its peak resident memory measured
(`shfit.app.run.Stages.records`, ``metrics.json`` ``stages``), the open stage's figures
included (what the write stage records of itself)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from shfit.app.memory import rss_bytes
from shfit.app.run import Stages

#: A block that touches this many bytes must show at least this share of them in its
#: peak: the allocation is resident while the block runs (touched pages), less what the
#: allocator may have kept from before (free pages it reuses).
ALLOC = 200_000_000
SEEN_SHARE = 0.75


@pytest.mark.skipif(rss_bytes() is None, reason="needs /proc (Linux)")
def test_a_stage_records_its_time_and_its_peak():
    stages = Stages(["alloc", "idle"], False)
    with stages:
        with stages.stage("alloc"):
            a = np.ones(ALLOC // 8)  # touched: resident
            del a
        with stages.stage("idle"):
            time.sleep(0.05)
            open_ = stages.so_far()
    rec = stages.records
    assert list(rec) == ["alloc", "idle"]
    alloc = rec["alloc"]
    assert alloc["peak_rss_bytes"] - alloc["rss_start_bytes"] >= SEEN_SHARE * ALLOC, alloc
    assert alloc["seconds"] > 0
    # the idle stage's peak is its own (the high-water mark was reset), not the alloc's
    idle = rec["idle"]
    if idle["peak_exact"]:
        assert idle["peak_rss_bytes"] < alloc["peak_rss_bytes"] - ALLOC // 2, rec
    assert idle["seconds"] >= 0.05
    # so_far, inside the open stage: the finished one as recorded, the open one so far
    assert open_["alloc"] == alloc
    assert 0 < open_["idle"]["seconds"] <= idle["seconds"]
    assert open_["idle"]["peak_rss_bytes"] > 0


def test_a_failing_stage_is_still_recorded():
    stages = Stages(["boom"], False)
    with pytest.raises(RuntimeError), stages, stages.stage("boom"):
        raise RuntimeError("inside")
    assert set(stages.records["boom"]) == {"seconds", "peak_rss_bytes", "peak_exact",
                                           "rss_start_bytes"}


@pytest.mark.skipif(rss_bytes() is None, reason="needs /proc (Linux)")
def test_nested_blocks_sharing_a_peak_each_close_themselves():
    """Three nested blocks whose innermost sets the peak of all three (the two outer ones
    then hold equal figures, as a benchmark's block around a run's block does): each
    closes its own entry, every one sees the allocation, and none is left open (the
    scale series once failed here: blocks were told apart by value)."""
    from shfit.app.memory import peak_during

    open_before = len(peak_during._open)
    with peak_during() as a:
        with peak_during() as b:
            with peak_during() as c:
                x = np.ones(ALLOC // 8)
                x[::512] = 2.0  # touched, so resident
                del x
            # a and b now hold c's peak; b then grows past it before it closes
            y = np.ones(2 * ALLOC // 8)
            y[::512] = 2.0
            del y
    assert len(peak_during._open) == open_before
    for p in (a, b, c):
        assert p.bytes >= SEEN_SHARE * ALLOC, p
    assert a.bytes >= b.bytes >= SEEN_SHARE * 2 * ALLOC, (a, b)
