"""experiments.report: tables written from result JSON, --check, provenance flags, and
the staleness rule (`experiments._stale`: definitions compared as code).

Each test points the report at a temporary folder (results, docs and Markdown files of
its own, and for the staleness tests a git repository of its own), so nothing here
reads the project's committed results.
"""

from __future__ import annotations

import json
import subprocess
import types

import pytest

from experiments import _paper_blocks, _provenance, _stale
from experiments import report as report_module


@pytest.fixture
def report(tmp_path, monkeypatch):
    """The report's entry points, its results and docs folders under ``tmp_path``."""
    (tmp_path / "experiments" / "results").mkdir(parents=True)
    (tmp_path / "docs").mkdir()
    monkeypatch.setattr(_provenance, "ROOT", tmp_path)
    monkeypatch.setattr(_provenance, "RESULTS", tmp_path / "experiments" / "results")
    monkeypatch.setattr(_provenance, "DEFAULT_METRICS",
                        tmp_path / "docs" / "default_metrics.json")
    return types.SimpleNamespace(main=report_module.main, RESULTS=_provenance.RESULTS,
                                 flags=_provenance.flags, script_of=_provenance.script_of,
                                 _fit_label=_paper_blocks._fit_label)


def _machine(commit="0" * 40, dirty=False):
    return dict(git=commit, dirty=dirty, command="bench_render.py", cpu="Test CPU", cpus=2,
                backend="cpu", loadavg_start=[1.5, 1.0, 1.0], loadavg_end=[2.5, 1.0, 1.0])


def _render_json(machine):
    def row(t, **kw):
        return dict(render_s=t, render_min_s=0.9 * t, render_max_s=1.1 * t, repeats=5,
                    compile_s=0.5, timed_size=32, **kw)

    return dict(machine=machine, timed_size=32, error_size=32, scenes=dict(cloud=dict(
        shape=[8, 8, 8], methods=dict(
            bare_march=row(0.2),
            dense=row(0.3, error_size=32, vs_reference=dict(flip=0.0123)),
        ))))


def _write(report, name, obj):
    p = report.RESULTS / f"{name}.json"
    p.write_text(json.dumps(obj))
    return p


def _markdown(tmp_path, *blocks):
    f = tmp_path / "README.md"
    f.write_text("# t\n\nprose stays\n\n" + "\n\nbetween\n\n".join(
        f"<!-- report:{b} -->\nstale text 9.99\n<!-- /report -->" for b in blocks) + "\n\nend\n")
    return f


def test_table_regenerated_from_json(report, tmp_path, capsys):
    _write(report, "bench_render", _render_json(_machine()))
    f = _markdown(tmp_path, "render")
    assert report.main(["--check", "--files", str(f)]) == 1  # the placeholder differs
    assert "stale text 9.99" in f.read_text()  # --check rewrites nothing
    assert report.main(["--files", str(f)]) == 0
    text = f.read_text()
    assert "stale text" not in text and text.startswith("# t\n\nprose stays\n")
    assert text.rstrip().endswith("end")
    # Every figure comes from the JSON: the median with its min-max, the ratio to the
    # bare march, the FLIP, and both sizes.
    assert "| bare_march | 0.200 (0.180–0.220) | 1x | 0.50 | - | 32 | - |" in text
    assert "| dense | 0.300 (0.270–0.330) | 1.5x | 0.50 | 0.0123 | 32 | 32 |" in text
    assert "2-core CPU (Test CPU), load average 1.5 at the start, 2.5 at the end" in text
    capsys.readouterr()
    assert report.main(["--check", "--files", str(f)]) == 0
    assert "every table matches" in capsys.readouterr().out
    # A second regeneration is a fixed point.
    assert report.main(["--files", str(f)]) == 0
    assert f.read_text() == text


def test_check_fails_on_hand_edited_table(report, tmp_path, capsys):
    _write(report, "bench_render", _render_json(_machine()))
    f = _markdown(tmp_path, "render")
    report.main(["--files", str(f)])
    edited = f.read_text().replace("0.0123", "0.0100")
    f.write_text(edited)
    capsys.readouterr()
    assert report.main(["--check", "--files", str(f)]) == 1
    out = capsys.readouterr()
    assert "block 'render'" in out.err
    assert "-| dense | 0.300 (0.270–0.330) | 1.5x | 0.50 | 0.0100 |" in out.out  # the diff
    assert f.read_text() == edited


def test_missing_result_and_bad_markers(report, tmp_path, capsys):
    f = _markdown(tmp_path, "render")
    report.main(["--files", str(f)])
    assert "`experiments/results/bench_render.json` is absent" in f.read_text()
    f.write_text("<!-- report:nonesuch -->\n<!-- /report -->\n")
    assert report.main(["--check", "--files", str(f)]) == 2
    assert "unknown block 'nonesuch'" in capsys.readouterr().err
    f.write_text("<!-- report:render -->\nno end\n")
    assert report.main(["--check", "--files", str(f)]) == 2
    assert "has no <!-- /report -->" in capsys.readouterr().err


def _git(cwd, *args):
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True,
                          text=True).stdout.strip()


def _repo(tmp_path):
    """A git repository: experiments/bench_render.py imports shfit.a (directly) and,
    through experiments/_common.py, shfit.c by a package re-export; shfit/a.py imports
    shfit/b.py relatively (inside a function); shfit/unrelated.py is imported by none."""
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "config", "user.email", "t@example.com")
    _git(tmp_path, "config", "user.name", "t")
    files = {
        "shfit/__init__.py": "from .c import C as C\nfrom .unrelated import U as U\n",
        "shfit/a.py": "def f():\n    from . import b\n    return b.x\n",
        "shfit/b.py": "x = 1\n",
        "shfit/c.py": "C = 1\n",
        "shfit/unrelated.py": "U = 1\n",
        "experiments/__init__.py": "",
        "experiments/_common.py": "from shfit import C\n",
        "experiments/bench_render.py": "import numpy\nfrom ._common import C\n"
                                       "from shfit.a import f\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    _git(tmp_path, "add", *files)
    _git(tmp_path, "commit", "-q", "-m", "one")
    return _git(tmp_path, "rev-parse", "HEAD")


def _change(tmp_path, rel, text, msg):
    (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
    (tmp_path / rel).write_text(text)
    _git(tmp_path, "add", "-A")
    _git(tmp_path, "commit", "-q", "-m", msg)
    return _git(tmp_path, "rev-parse", "HEAD")


def test_measured_code_follows_imports_and_names(report, tmp_path):
    _repo(tmp_path)
    script = report.script_of("bench_render", _render_json(_machine()))
    assert script == tmp_path / "experiments" / "bench_render.py"
    for command in ("python -m experiments.bench_render --quick", "bench_render.py --quick"):
        got = report.script_of("x", dict(machine=dict(command=command)))
        assert got == tmp_path / "experiments" / "bench_render.py", command
    assert report.script_of("default_metrics", dict(machine=dict(
        command="shfit run configs/default.toml"))) == tmp_path / "shfit" / "app" / "cli.py"
    tree = _stale.WorkTree(tmp_path)
    # a: imported; b: a's function-local relative import; c: re-exported by the package
    # and imported through _common; not unrelated.py, not the package's __init__.py.
    mods = _stale.closure(tree, "experiments/bench_render.py")
    assert mods[0] == "experiments/bench_render.py"
    assert sorted(m for m in mods if m.startswith("shfit/")) == \
        ["shfit/a.py", "shfit/b.py", "shfit/c.py"]
    # By name: f (used by the script), x (b.x inside f), C (through _common); not U.
    got = _stale.reached(tree, "experiments/bench_render.py")
    assert {n: [p for p, _ in v] for n, v in got.items()} == \
        {"C": ["shfit/c.py"], "f": ["shfit/a.py"], "x": ["shfit/b.py"]}


def test_stale_only_when_measured_code_changed(report, tmp_path, capsys):
    one = _repo(tmp_path)

    def flags(obj):
        p = _write(report, "bench_render", obj)
        return " ".join(report.flags("bench_render", p, json.loads(p.read_text())))

    assert flags(_render_json(_machine(one))) == ""
    # A module the benchmark does not reach, the package's re-exports and the script
    # itself change: the result is not stale.
    _change(tmp_path, "shfit/unrelated.py", "U = 2\n", "two: unrelated")
    _change(tmp_path, "shfit/__init__.py", "from .c import C as C\n", "three: init")
    _change(tmp_path, "experiments/bench_render.py",
            "from ._common import C\nfrom shfit.a import f\n", "four: the script")
    assert flags(_render_json(_machine(one))) == ""
    # A definition reached only transitively (b.x in a's function) changes: stale,
    # naming it.
    five = _change(tmp_path, "shfit/b.py", "x = 2\n", "five: b")
    f = flags(_render_json(_machine(one)))
    assert "stale" in f and "x (shfit/b.py)" in f and "shfit/a.py" not in f
    assert flags(_render_json(_machine(five))) == ""  # measured after the change
    # A docstring and a comment change, the code does not: still fresh; code: stale.
    _change(tmp_path, "shfit/b.py", '"""The b module."""\n# x is two\nx = 2\n', "doc: b")
    assert flags(_render_json(_machine(five))) == ""
    _change(tmp_path, "shfit/b.py", '"""The b module."""\nx = 3\n', "code: b")
    assert "x (shfit/b.py)" in flags(_render_json(_machine(five)))
    _change(tmp_path, "shfit/b.py", "x = 2\n", "back: b")
    # Through _common's package import: stale.
    _change(tmp_path, "shfit/c.py", "C = 2\n", "six: c")
    assert "C (shfit/c.py)" in flags(_render_json(_machine(five)))
    # Dirty, unrecorded and unknown commits.
    six = _git(tmp_path, "rev-parse", "HEAD")
    f = flags(_render_json(_machine(six, dirty=True)))
    assert "dirty" in f and "stale" not in f
    assert "no provenance" in flags(dict(scenes={}, machine="2 CPU cores"))
    assert "commit unknown" in flags(_render_json(_machine("1" * 40)))
    # The first provenance form (git: {head, dirty}) is read too.
    f = flags(_render_json(dict(_machine(), git=dict(head=one, dirty=True))))
    assert "stale" in f and "dirty" in f
    # main prints the flags and does not fail on them.
    _write(report, "bench_render", _render_json(_machine(one)))
    md = _markdown(tmp_path, "render")
    report.main(["--files", str(md)])
    capsys.readouterr()
    assert report.main(["--check", "--files", str(md)]) == 0
    assert "flag: experiments/results/bench_render.json: stale" in capsys.readouterr().out


_MODULE_A = '''"""Module a."""

from . import b


def f(n):
    """Twice b's x, n times."""
    return [2 * b.x] * n


def g():
    return f(1)
'''


def test_moved_definitions_and_rewritten_imports_stay_fresh(report, tmp_path):
    """The restructuring's case: a function moved to another module (the package
    subdivided), the imports rewritten, a docstring reworded: fresh. Its body changed:
    stale, naming it. A new definition it reaches: stale (appeared)."""
    _repo(tmp_path)
    one = _change(tmp_path, "shfit/a.py", _MODULE_A, "a: f and g")

    def flags():
        p = _write(report, "bench_render", _render_json(_machine(one)))
        return " ".join(report.flags("bench_render", p, json.loads(p.read_text())))

    # f moves to shfit/core/twice.py, a.py and the script import it from there, b moves
    # to shfit/core/b.py; the docstrings change.
    _change(tmp_path, "shfit/core/__init__.py", "from .twice import f as f\n", "core")
    _change(tmp_path, "shfit/core/b.py", "x = 1\n", "move b")
    (tmp_path / "shfit" / "b.py").unlink()
    _change(tmp_path, "shfit/core/twice.py",
            '"""Twice."""\n\nfrom shfit.core import b\n\n\ndef f(n):\n'
            '    """Twice x, n times (moved)."""\n    return [2 * b.x] * n\n', "move f")
    _change(tmp_path, "shfit/a.py", '"""Module a, after the move."""\n\nfrom .core import f\n'
            '\n\ndef g():\n    return f(1)\n', "a imports f")
    _change(tmp_path, "experiments/bench_render.py",
            "import numpy\nfrom ._common import C\nfrom shfit.core import f\n",
            "script imports from the new home")
    assert flags() == ""
    # The body changes: stale, naming f (and only f).
    _change(tmp_path, "shfit/core/twice.py",
            'from shfit.core import b\n\n\ndef f(n):\n    return [3 * b.x] * n\n', "f: 3x")
    f = flags()
    assert "stale" in f and "f (shfit/core/twice.py)" in f
    assert "g (" not in f and "x (" not in f
    # Back to the measured body, then f calls a new helper: the helper appeared.
    _change(tmp_path, "shfit/core/twice.py",
            'from shfit.core import b\n\n\ndef _twice(v):\n    return 2 * v\n\n\n'
            'def f(n):\n    return [_twice(b.x)] * n\n', "f: a helper")
    f = flags()
    assert "_twice (appeared, shfit/core/twice.py)" in f and "f (shfit/core/twice.py)" in f


def test_paper_fields_from_json(report, tmp_path):
    """bench_paper's placement and weighted-pair table, from a small JSON."""
    pair = dict(unweighted="local@1000", weighted="local@1000+views", weights="views",
                flip=[0.02, 0.015], flip_ratio=0.75, storage_ratio_interp=[0.5, None])
    scene = dict(scene=dict(name="cloud", shape=[8, 8, 8]), timed_size=64, error_size=64,
                 placement=dict(local=dict(count=1000, best="density",
                                           flip=dict(isosurface=0.02, density=0.018))),
                 weight_pairs=[pair], plots=["bench_paper_cloud_fronts.png"])
    _write(report, "bench_paper", dict(machine=_machine(), scenes=dict(
        cloud=scene, smoke=dict(skipped="smoke1.vdb absent"))))
    f = _markdown(tmp_path, "paper_fields")
    assert report.main(["--files", str(f)]) == 0
    text = f.read_text()
    assert "cloud (8x8x8), 64x64:" in text
    assert "| local | 1000 | 0.0200 | 0.0180 | density |" in text
    assert "| local@1000 | views | 0.0200 | 0.0150 | 0.750 | 0.5x / - |" in text
    assert "`experiments/results/bench_paper_cloud_fronts.png`" in text
    assert "smoke: skipped (smoke1.vdb absent)." in text


def test_paper_targets_with_field_targets(report, tmp_path):
    """bench_paper's issue-7 and issue-11 targets, one column per scene; a Tucker fit is
    labelled by its rank (it has no sample count)."""
    def ft(key, want, v, ok, pair):
        return dict(key=key, want=want, measured=v, reached=ok, pair=pair)

    scene = dict(scene=dict(name="cloud", shape=[8, 8, 8]), timed_size=64, error_size=64,
                 rows={},
                 targets=[dict(key="storage", measured=12.0, discrete=15.0, reached=False)],
                 field_targets=[ft("flip_at", "<= 0.01", 0.0091, True, "tucker@8x8x8x6"),
                                ft("storage", ">= 20x", 31.0, True, "tucker@8x8x8x6"),
                                ft("render_bare", "<= 1.25x", 3.7, False, "tucker@8x8x8x6")])
    _write(report, "bench_paper", dict(machine=_machine(), scenes=dict(cloud=scene)))
    f = _markdown(tmp_path, "paper_targets")
    assert report.main(["--files", str(f)]) == 0
    text = f.read_text()
    assert "| storage, dense / fitted at equal FLIP | >= 1000x | 12x (discrete 15x), no |" \
        in text
    assert "| best field FLIP | <= 0.01 | 0.0091, yes (tucker@8x8x8x6) |" in text
    assert "| storage, dense / field at equal FLIP | >= 20x | 31x, yes (tucker@8x8x8x6) |" \
        in text
    assert "| render, fastest Tucker field / bare march | <= 1.25x | 3.7x, no" in text
    assert "precompute, that field" not in text  # not measured: no row
    assert report._fit_label(dict(model="tucker", rank=[8, 8, 8, 6], grid_nodes=64,
                                  storage_dtype="float16", strategy=None,
                                  weights="views")) == \
        "Tucker rank 8x8x8x6 of the 64-node swept grid, float16, views-weighted"


def test_scale_from_json(report, tmp_path):
    """bench_scale's block: the answers that have a verdict, storage at equal FLIP per
    method and size (interpolated, a bound, or none), and the per-stage slopes."""
    def front(**kw):
        return {"0.02": kw}

    def level(name, occ, fronts):
        return dict(level=name, occupied_voxels=occ, fronts=fronts,
                    stages={"reference": dict(peak_rss_bytes=1.5e9)})

    lv = [level("64", 48_000, dict(dense=front(bracketed=True, storage_bytes=392_000),
                                   tucker=front(bracketed=False, side="above",
                                                bound=dict(storage_bytes=4400)),
                                   local=front(bracketed=False, side="below"))),
          level("128", 400_000, dict(dense=front(bracketed=True, storage_bytes=420_000)))]
    slope = dict(vs_voxels=0.03, vs_occupied=0.031)
    stages = {"fit local": dict(compute_s=dict(vs_occupied=0.91), added_rss_bytes=slope,
                                peak_rss_bytes=slope),
              "scene": dict(compute_s=dict(vs_occupied=None), seconds=dict(vs_occupied=0.5),
                            added_rss_bytes=slope, peak_rss_bytes=slope)}
    _write(report, "bench_scale", dict(
        machine=dict(_machine(), dtype="float32"), flips=[0.02], size=64, directions=128,
        samples=2000, commits=["a" * 40],
        answer={"noise@0.02": dict(verdict="no", text="No: the dense grid stays flat."),
                "noise@0.01": dict(verdict=None, text="not answered")},
        clouds=dict(noise=dict(levels=lv, slopes=dict(
            stages=stages, at_flip=dict(dense={"0.02": dict(storage_bytes=slope)}))))))
    f = _markdown(tmp_path, "scale")
    assert report.main(["--files", str(f)]) == 0
    text = f.read_text()
    assert "- No: the dense grid stays flat." in text and "not answered" not in text
    assert "| method | 64 (0.048 M occ.) | 128 (0.4 M occ.) | slope vs voxels |" in text
    assert "| dense | 392.0 kB | 420.0 kB | 0.03 |" in text
    assert "| tucker | <= 4.4 kB |  | - |" in text
    assert "| local | none |  | - |" in text
    assert "| fit local | 0.91 | 0.03 | 0.03 |" in text
    assert "| scene | 0.50 (with compiles) | 0.03 | 0.03 |" in text
    assert "largest stage peak per size: 64 1.5 GB, 128 1.5 GB" in text
    assert "Points measured at `aaaaaaaaa`" in text


def test_converged_from_json(report, tmp_path):
    """The converged block: sweeps per solver and residual with the Neumann / GMRES
    ratio, a solve that did not reach its residual marked, and the Mitsuba rows with the
    target verdict only where the issue sets one (g = 0, 0.6 at albedo 0.99)."""
    def row(solver, tol, sweeps, converged=True):
        return dict(solver=solver, tol=tol, sweeps=sweeps, converged=converged,
                    residual=tol / 2, seconds=1.0)

    _write(report, "bench_converged", dict(
        machine=_machine(), albedo=0.99, tols=[0.01, 0.001], solvers=[dict(
            scene="default", phase_g=0.6, grid=[32, 32, 32], sweep_s=1.5,
            neumann_over_gmres={"0.01": 3.0, "0.001": 2.75},
            rows=[row("gmres", 0.01, 5), row("gmres", 0.001, 8),
                  row("neumann", 0.01, 15), row("neumann", 0.001, 22),
                  row("bicgstab", 0.001, 400, converged=False)])]))
    m = dict(scene="sphere_cloud", albedo=0.99, g=0.0, **{"global": -0.09},
             mean_abs_rel=0.0386, noise_mean_abs_rel=0.009, flip=0.029,
             noise_flip_halves=0.009)
    _write(report, "mitsuba_converged_a0.99", dict(machine=_machine(), rows=[
        m, dict(m, g=0.85), dict(m, mean_abs_rel=0.01, flip=0.01)]))
    f = _markdown(tmp_path, "converged")
    assert report.main(["--files", str(f)]) == 0
    text = f.read_text()
    assert "| default | 0.6 | 32x32x32 | 0.001 | 8 | > 400 | - | 22 | 2.8x | 1.50 |" in text
    assert "| default | 0.6 | 32x32x32 | 0.01 | 5 | - | - | 15 | 3.0x | 1.50 |" in text
    assert "| sphere_cloud | 0 | 0.99 | -0.090 | 0.0386 | 0.0090 | 0.0290 | 0.0090 | no |" in text
    assert "| sphere_cloud | 0.85 | 0.99 | -0.090 | 0.0386 | 0.0090 | 0.0290 | 0.0090 | - |" in text
    assert "| sphere_cloud | 0 | 0.99 | -0.090 | 0.0100 | 0.0090 | 0.0100 | 0.0090 | yes |" in text
