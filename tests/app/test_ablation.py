"""Ablation sweeps: parsing ``--sweep`` flags, run ids, reading ``results.jsonl``, and the
checks `run_ablation` makes before it runs anything.

The resumable end-to-end ablation (killed with SIGKILL, rerun) is in ``test_cli.py``.
"""

from __future__ import annotations

import json

import pytest

from shfit.app.ablation import (
    RUN_ID_READABLE_CHARS,
    parse_sweeps,
    read_results,
    run_ablation,
    run_id,
)
from shfit.app.config import ConfigError, config_from_dict
from shfit.app.run import ExperimentError


def test_parse_sweeps_reads_values_as_toml():
    sweeps = parse_sweeps(["sampling.count=100, 200", "fit.basis=legendre,monomial",
                           "fit.ridge=0.0,1e-3", "dense.enabled=true,false",
                           'scene.kind="cumulus"'])
    assert sweeps == {"sampling.count": [100, 200], "fit.basis": ["legendre", "monomial"],
                      "fit.ridge": [0.0, 1e-3], "dense.enabled": [True, False],
                      "scene.kind": ["cumulus"]}
    assert isinstance(sweeps["sampling.count"][0], int)


@pytest.mark.parametrize("text, match", [
    ("sampling.count", "expected section.key=v1,v2"),
    ("sampling.count=1,,2", "empty value"),
    ("fit.nodegree=1,2", "unknown key 'nodegree'"),
    ("nosection.count=1", "expected section.key with section one of"),
    ("ablate.sweep=1", "expected section.key with section one of"),
])
def test_parse_sweeps_bad_flags(text, match):
    with pytest.raises(ConfigError, match=match) as e:
        parse_sweeps([text])
    assert str(e.value).startswith(f"--sweep {text!r}")


def test_run_ids_are_readable_stable_and_distinct():
    a = run_id({"sampling.count": 100, "fit.degree": 3})
    assert a.startswith("count=100_degree=3_") and a == run_id({"sampling.count": 100,
                                                                 "fit.degree": 3})
    assert a != run_id({"sampling.count": 100, "fit.degree": 2})
    # the hash is of the full params, so equal readable parts still differ
    assert run_id({"scene.seed": 1}) != run_id({"probes.seed": 1})
    assert run_id({"scene.path": "a/b c.vdb"}).startswith("path=a-bc.vdb_")
    long = run_id({"scene.path": "x" * 200})
    assert len(long) == RUN_ID_READABLE_CHARS + 1 + 8
    assert len(run_id({})) == 8


def test_read_results_skips_blank_and_torn_lines(tmp_path):
    path = tmp_path / "results.jsonl"
    assert read_results(path) == []
    rows = [{"run_id": "a", "params": {}}, {"run_id": "b", "params": {"x": 1}}]
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n\n" + '{"run_id": "c", "par')
    assert read_results(path) == rows


def test_run_ablation_checks_before_it_runs(tmp_path):
    cfg = config_from_dict({}, source="base.toml")
    with pytest.raises(ConfigError, match="nothing to sweep"):
        run_ablation(cfg, {}, tmp_path / "a")
    # every combination is validated before any runs: nothing is written
    out = tmp_path / "b"
    with pytest.raises(ConfigError, match=r"\[sh\] bands: 99 is above"):
        run_ablation(cfg, {"sh.bands": [2, 99]}, out)
    assert not (out / "runs").exists() and not (out / "results.jsonl").exists()
    # a folder that holds another ablation, or something else, is refused
    with pytest.raises(ExperimentError, match="holds another ablation"):
        run_ablation(cfg, {"sh.bands": [2, 3]}, out)
    other = tmp_path / "c"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(ExperimentError, match="holds no shfit ablation"):
        run_ablation(cfg, {"sh.bands": [2]}, other)
