"""Ablations across machines: ``shfit ablate CONFIG --shard I/N`` and ``shfit ablate
--merge OUT DIR...``.

The slices of a sweep cover every run exactly once (``runs[I-1::N]``); the merge of the
slices equals the unsharded ablation's ``results.jsonl`` up to its timing fields (every
``*_s``); slices of different ablations, a run found twice with different results, and
bad ``--shard`` / ``--merge`` values exit 2 with one line naming the value.
"""

from __future__ import annotations

import json
import shutil

import pytest

from shfit.app.ablation import parse_shard, read_results, sweep_run_ids
from shfit.app.cli import main
from shfit.app.config import ConfigError

#: A scene and render small enough that a run takes well under a second once compiled.
TINY = """
[scene]
kind = "sphere_cloud"
resolution = 16
n_spheres = 8
sigma_scale = 8.0

[light]
kind = "sky"
map_height = 16

[camera]
width = 12
height = 12
origin = [0.0, -4.0, 0.3]

[sh]
bands = 2

[visibility]
directions = 24
step = 1.0

[sampling]
count = 60

[fit]
model = ["global"]
degree = 2

[render]
step = 1.0
reference_directions = 32
methods = ["reference", "fitted"]

[probes]
count = 100
"""

SWEEP = ["--sweep", "sampling.count=40,60", "--sweep", "fit.degree=1,2"]


def _cli(args, capsys):
    code = main([str(a) for a in args])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _one_line_error(args, capsys) -> str:
    """The one stderr line of a command that must exit 2."""
    try:
        code, _, err = _cli(args, capsys)
    except SystemExit as e:  # argparse's own usage errors
        code, err = e.code, capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


#: ``metrics.json``'s measurements of the process rather than of the result (each
#: stage's seconds and resident memory, the run's peak, the estimate made from the
#: resident memory at the start): like the timings, no two runs share them.
MEASURED = frozenset({"stages", "peak_rss_bytes", "peak_rss_stage", "estimate"})


def _without_timings(x):
    """``x`` less its timing fields (every ``*_s`` key) and the process's measurements
    (`MEASURED`), which no two runs share."""
    if isinstance(x, dict):
        return {k: _without_timings(v) for k, v in x.items()
                if not k.endswith("_s") and k not in MEASURED}
    if isinstance(x, list):
        return [_without_timings(v) for v in x]
    return x


# ---------------------------------------------------------------------------------------
# Slices, without running anything


def test_slices_cover_the_sweep_exactly_once():
    sweeps = {"sampling.count": [100, 200, 400], "fit.degree": [1, 2],
              "sh.bands": [2, 3, 4, 5, 6]}
    ids = sweep_run_ids(sweeps)
    assert len(ids) == len(set(ids)) == 30
    for n in (1, 2, 3, 4, 7, 30, 31):
        slices = [sweep_run_ids(sweeps, (i, n)) for i in range(1, n + 1)]
        assert sorted(r for s in slices for r in s) == sorted(ids), n
        assert max(map(len, slices)) - min(map(len, slices)) <= 1, n
        assert slices == [ids[i - 1::n] for i in range(1, n + 1)], n


def test_parse_shard():
    assert parse_shard("2/5") == (2, 5)
    assert parse_shard(" 1 / 1 ") == (1, 1)
    for text, match in (("0/3", "counts from 1"), ("4/3", "between 1 and N=3"),
                        ("a/b", "expected I/N"), ("1/0", "at least 1"), ("-1/3", "expected"),
                        ("1/2/3", "expected"), ("", "expected"), ("1.5/3", "expected")):
        with pytest.raises(ConfigError, match=match) as e:
            parse_shard(text)
        assert str(e.value).startswith(f"--shard {text!r}:")
    with pytest.raises(ConfigError, match="between 1 and N=2"):
        sweep_run_ids({"fit.degree": [1, 2]}, (3, 2))


@pytest.mark.parametrize("value, expect", [
    ("0/3", "--shard '0/3': I must be between 1 and N=3 (I counts from 1)"),
    ("4/3", "--shard '4/3': I must be between 1 and N=3"),
    ("a/b", "--shard 'a/b': expected I/N"),
    ("1/0", "--shard '1/0': N (the number of slices) must be at least 1"),
])
def test_bad_shard_exits_2_naming_it(value, expect, tmp_path, capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    line = _one_line_error(["ablate", cfg, "--shard", value, "--out", tmp_path / "o"] + SWEEP,
                           capsys)
    assert expect in line, line
    assert not (tmp_path / "o").exists()


def test_bad_merge_exits_2(tmp_path, capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    empty = tmp_path / "empty"
    empty.mkdir()
    unrun = tmp_path / "unrun"
    unrun.mkdir()
    (unrun / "ablate.json").write_text(json.dumps(
        {"base": {}, "sweeps": {"fit.degree": [1, 2]}, "shard": [1, 2]}))
    out = tmp_path / "m"
    for args, expect in (
        (["--merge"], "argument --merge: expected at least one argument"),
        (["--merge", out], f"--merge {out}: no slice folders to merge"),
        (["--merge", out, empty], f"--merge {empty}: no readable ablate.json"),
        (["--merge", out, unrun], f"--merge {unrun}: no finished runs"),
        ([cfg, "--merge", out, empty], "takes no CONFIG"),
        (["--merge", out, empty, "--shard", "1/2"], "takes no --shard"),
        ([], "the following arguments are required: config"),
    ):
        line = _one_line_error(["ablate", *args], capsys)
        assert expect in line, (args, line)
    assert not out.exists()


# ---------------------------------------------------------------------------------------
# A 2x2 sweep: unsharded, in two slices sharing one cache, merged


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = tmp_path_factory.mktemp("shard")
    cfg = root / "tiny.toml"
    cfg.write_text(TINY)
    common = ["ablate", cfg, "--quiet", *SWEEP]
    assert main([str(a) for a in common + ["--out", root / "all"]]) == 0
    for i in (1, 2):
        assert main([str(a) for a in common + ["--out", root / f"s{i}", "--shard", f"{i}/2",
                                               "--cache", root / "shared"]]) == 0
    assert main([str(a) for a in ["ablate", "--merge", root / "m", root / "s2",
                                  root / "s1"]]) == 0
    return root


def test_merged_slices_equal_the_unsharded_ablation(sweep):
    whole = read_results(sweep / "all" / "results.jsonl")
    s1, s2 = (read_results(sweep / f"s{i}" / "results.jsonl") for i in (1, 2))
    ids = [r["run_id"] for r in whole]
    assert len(ids) == 4
    assert [r["run_id"] for r in s1] == ids[0::2] and [r["run_id"] for r in s2] == ids[1::2]
    merged = read_results(sweep / "m" / "results.jsonl")
    assert [r["run_id"] for r in merged] == ids
    assert _without_timings(merged) == _without_timings(whole)
    # the slices shared one cache (the reference is computed once, then read back)
    assert [r["metrics"]["methods"]["reference"].get("cached", False) for r in merged] == [
        False, True, True, True]
    assert not (sweep / "s1" / "cache").exists() and (sweep / "shared").is_dir()
    # the merged folder reads as the unsharded ablation: its plan, runs and plots
    assert (json.loads((sweep / "m" / "ablate.json").read_text())
            == json.loads((sweep / "all" / "ablate.json").read_text()))
    assert json.loads((sweep / "s1" / "ablate.json").read_text())["shard"] == [1, 2]
    for rid in ids:
        assert (sweep / "m" / "runs" / rid / "metrics.json").is_file(), rid
    for name in ("error_vs_samples.png", "error_vs_degree.png", "speed_vs_error.png",
                 "gallery.png"):
        assert (sweep / "m" / "plots" / name).is_file(), name
        assert (sweep / "s1" / "plots" / name).is_file(), name


def test_slices_resume_and_keep_to_their_folder(sweep, capsys):
    cfg = sweep / "tiny.toml"
    before = (sweep / "s1" / "results.jsonl").read_text()
    code, out, _ = _cli(["ablate", cfg, "--quiet", *SWEEP, "--out", sweep / "s1",
                         "--shard", "1/2", "--cache", sweep / "shared"], capsys)
    assert code == 0 and out.startswith("2 runs in")
    assert (sweep / "s1" / "results.jsonl").read_text() == before
    line = _one_line_error(["ablate", cfg, "--quiet", *SWEEP, "--out", sweep / "s1",
                            "--shard", "2/2"], capsys)
    assert "holds another ablation" in line
    # the merged folder completes as an unsharded ablation: nothing left to run
    code, out, _ = _cli(["ablate", cfg, "--quiet", *SWEEP, "--out", sweep / "m"], capsys)
    assert code == 0 and out.startswith("4 runs in")


def test_merge_refuses_slices_of_another_ablation(sweep, tmp_path, capsys):
    def copy(name, edit_plan=None, edit_rows=None):
        d = tmp_path / name
        d.mkdir()
        plan = json.loads((sweep / "s2" / "ablate.json").read_text())
        rows = read_results(sweep / "s2" / "results.jsonl")
        (d / "ablate.json").write_text(json.dumps(edit_plan(plan) if edit_plan else plan))
        rows = edit_rows(rows) if edit_rows else rows
        (d / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        return d

    def bands(plan):
        plan["base"]["sh"]["bands"] = 3
        return plan

    def sweeps(plan):
        plan["sweeps"]["fit.degree"] = [1, 3]
        return plan

    def flip(rows):
        rows[0]["metrics"]["methods"]["global"]["image"]["flip"] += 1.0
        return rows

    s1, out = sweep / "s1", tmp_path / "m"
    for d, expect in ((copy("bands", bands), "(its [sh] bands (3 vs 2) differs)"),
                      (copy("sweeps", sweeps), "(its sweep fit.degree ([1, 3] vs [1, 2])"),
                      (copy("flip", edit_rows=flip), "with different results")):
        line = _one_line_error(["ablate", "--merge", out, s1, sweep / "s2", d], capsys)
        assert line.startswith(f"shfit: error: --merge {d}: ") and expect in line, line
    assert not out.exists()
    # a slice given twice is the same runs; a slice's own folder is not a merge target
    code, _, _ = _cli(["ablate", "--merge", out, s1, s1, sweep / "s2"], capsys)
    assert code == 0 and len(read_results(out / "results.jsonl")) == 4
    line = _one_line_error(["ablate", "--merge", s1, s1, sweep / "s2"], capsys)
    assert "holds another ablation" in line


def test_an_empty_slice_runs_nothing_and_merges(sweep, tmp_path, capsys):
    """Slice 5 of 5 of a 4-run sweep has no runs: it is a slice, not missing results."""
    empty = tmp_path / "s5"
    code, out, err = _cli(["ablate", sweep / "tiny.toml", "--quiet", *SWEEP, "--out", empty,
                           "--shard", "5/5"], capsys)
    assert code == 0 and out.startswith("0 runs in"), err
    assert not (empty / "runs").exists()
    code, _, err = _cli(["ablate", "--merge", tmp_path / "m", sweep / "s1", sweep / "s2",
                         empty], capsys)
    assert code == 0 and err == "", err
    assert len(read_results(tmp_path / "m" / "results.jsonl")) == 4


def test_merge_of_incomplete_slices_warns(sweep, tmp_path, capsys):
    code, out, err = _cli(["ablate", "--merge", tmp_path / "m", sweep / "s1"], capsys)
    assert code == 0, err
    assert err.strip().splitlines() == [
        "shfit: warning: 2 of the sweep's 4 runs are missing from the slices; merge again"
        " once they have run"]
    assert [r["run_id"] for r in read_results(tmp_path / "m" / "results.jsonl")] == [
        r["run_id"] for r in read_results(sweep / "s1" / "results.jsonl")]
    shutil.rmtree(tmp_path / "m")
