"""The ``shfit`` command end to end, on a tiny scene: outputs, schema, bad input, resume.

Bad input must exit 2 with one line on stderr and no traceback; a run folder without
``metrics.json`` is never left looking complete; an ablation killed with SIGKILL loses
no finished run and the rerun completes the rest.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import helpers
import numpy as np
import pytest
from test_estimate import assert_estimate_bounds

from shfit.app.ablation import read_results
from shfit.app.cache import format_bytes
from shfit.app.cli import main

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

[dense]
resolution = 6

[sampling]
strategy = "density"
count = 60

[fit]
model = ["global", "local"]
degree = 2
local_degree = 1
cells = 3

[render]
step = 1.0
reference_directions = 32

[probes]
count = 100
"""


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    return p


def _run_cli(args, capsys):
    code = main([str(a) for a in args])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_run_writes_complete_record(tiny, tmp_path, capsys):
    out = tmp_path / "run"
    code, stdout, err = _run_cli(["run", tiny, "--out", out, "--quiet"], capsys)
    assert code == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["scene"]["shape"] == [16, 16, 16]
    assert 0 < m["scene"]["occupied_fraction"] < 1
    assert m["sh_bands"] == 2
    for name in ("reference", "exact_sh", "dense", "global", "local"):
        meth = m["methods"][name]
        for key in ("storage_bytes", "precompute_s", "render_s", "compile_s"):
            assert meth[key] is not None and meth[key] >= 0, (name, key)
        assert set(meth["image"]) >= {"rel_mse", "psnr_db", "flip"}
        assert (out / "images" / f"{name}.exr").is_file()
        assert (out / "images" / f"{name}.png").is_file()
    for name in ("global", "local"):
        meth = m["methods"][name]
        assert meth["samples"] == 60 and meth["model"] == name
        assert meth["field_rel_rms"] > 0 and meth["cond"] > 0
    assert m["methods"]["reference"]["image"]["rel_mse"] == 0
    # the floor every render pays, and each render as a multiple of it in the summary
    assert m["render"]["bare_march_s"] > 0 and m["render"]["bare_march_compile_s"] >= 0
    assert "x bare march" in stdout
    assert (out / "images" / "dense_flip.png").is_file()
    assert (out / "images" / "gallery.png").is_file()
    assert "| method |" in stdout and "reference" in stdout
    # every stage timed and its peak memory measured, beside the estimate made before it
    # (tests/app/test_estimate.py); the run's peak printed beside its wall time
    assert list(m["stages"]) == ["scene", "probes", "reference", "exact_sh", "dense",
                                 "samples", "fit global", "fit local", "write", "viewer"]
    assert_estimate_bounds(m)
    assert f"s, peak {format_bytes(m['peak_rss_bytes'])}" in stdout
    # [output] viewer (default): every method's transfer images, the light, the page,
    # and the page under the run's own light shows the run's own PNGs
    for name in ("reference", "exact_sh", "dense", "global", "local"):
        assert (out / "transfer" / f"{name}.npz").is_file(), name
    assert (out / "transfer" / "light.npz").is_file()
    # orbit mode's data: the density and each SH method but exact SH (no grid of its own)
    assert sorted(p.stem for p in (out / "orbit").glob("*.npz")) == ["dense", "global",
                                                                     "local", "volume"]
    assert (out / "images" / "viewer.html").is_file() and "viewer.html" in stdout
    if helpers.available():
        _page_shows_the_pngs(out)
    # the resolved config reruns to the same config
    from shfit.app.config import load_config

    assert load_config(out / "config.toml") == load_config(tiny)
    # the EXR holds what the metrics measured
    from shfit.io.images import read_exr

    img = read_exr(out / "images" / "reference.exr")
    assert img.shape == (12, 12, 3) and np.all(np.isfinite(img)) and img.max() > 0


#: The page against the run's PNGs: both tone-map the same way (`shfit.app.viewer.tonemap`,
#: `shfit.io.images.write_png`); they differ by float16 storage and float32 GPU round-off
#: (one level each, tests/app/test_viewer.py), and relighting is linear where the run's
#: renders clamp negative in-scattering of a ringing fit at zero (none at this size).
PAGE_VS_PNG_LSB = 2


def _page_shows_the_pngs(run):
    from PIL import Image

    with helpers.chromium() as drv:
        state = helpers.open_page(drv, run / "images" / "viewer.html")
        assert state["ready"] and state["error"] is None, state
        for name in ("reference", "exact_sh", "dense", "global", "local"):
            drv.execute_script("window.shfitState.set(arguments[0])",
                               {"method": name, "background": "env", "view": "image"})
            got = helpers.page_pixels(drv).astype(int)
            png = np.asarray(Image.open(run / "images" / f"{name}.png").convert("RGB"))
            assert np.abs(got - png).max() <= PAGE_VS_PNG_LSB, name


def test_rerun_into_same_folder_is_allowed_other_is_refused(tiny, tmp_path, capsys):
    out = tmp_path / "run"
    assert _run_cli(["run", tiny, "--out", out, "--quiet",
                     "--set", "render.methods=[\"reference\"]"], capsys)[0] == 0
    code, _, err = _run_cli(["run", tiny, "--out", out, "--quiet", "--set", "sh.bands=3",
                             "--set", "render.methods=[\"reference\"]"], capsys)
    assert code == 2
    assert "holds another experiment" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("case", ["malformed", "unknown_key", "bad_value", "missing_volume",
                                  "corrupt_npz_volume",
                                  "corrupt_volume", "missing_exr", "corrupt_exr",
                                  "missing_config", "bad_set", "bad_sweep"])
def test_bad_input_exits_2_with_one_line(case, tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    args = ["run", cfg, "--out", tmp_path / "out", "--quiet"]
    expect = None
    if case == "malformed":
        cfg.write_text("[scene\n")
        expect = "malformed TOML"
    elif case == "unknown_key":
        cfg.write_text("[scene]\nshape = 3\n")
        expect = "unknown key [scene] 'shape'"
    elif case == "bad_value":
        cfg.write_text("[sh]\nbands = -1\n")
        expect = "[sh] bands"
    elif case == "missing_volume":
        cfg.write_text('[scene]\nkind = "file"\npath = "nothere.vdb"\n')
        expect = "nothere.vdb"
    elif case == "corrupt_volume":
        (tmp_path / "bad.vdb").write_bytes(b"not a vdb at all, just bytes" * 4)
        cfg.write_text('[scene]\nkind = "file"\npath = "bad.vdb"\n')
        expect = "bad.vdb"
    elif case == "corrupt_npz_volume":  # one .npz reader: run exits 2 as info does
        (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 truncated")
        cfg.write_text('[scene]\nkind = "file"\npath = "bad.npz"\n')
        expect = "bad.npz: not a readable .npz"
    elif case == "missing_exr":
        cfg.write_text('[light]\nkind = "envmap"\npath = "sky.exr"\n')
        expect = "sky.exr"
    elif case == "corrupt_exr":
        (tmp_path / "sky.exr").write_bytes(b"\x76\x2f\x31\x01garbage")
        cfg.write_text('[light]\nkind = "envmap"\npath = "sky.exr"\n')
        expect = "sky.exr"
    elif case == "missing_config":
        expect = "config file not found"
    elif case == "bad_set":
        cfg.write_text(TINY)
        args += ["--set", "fit.degree=nine"]
        expect = "[fit] degree"
    elif case == "bad_sweep":
        cfg.write_text(TINY)
        args = ["ablate", cfg, "--out", tmp_path / "abl", "--sweep", "fit.nodegree=1,2"]
        expect = "unknown key 'nodegree'"
    code, _, err = _run_cli(args, capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert expect in lines[0], lines[0]
    out = tmp_path / "out"
    assert not (out / "metrics.json").exists()


def test_help_and_usage_errors(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    assert "run" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["frobnicate"])
    assert e.value.code == 2


def test_an_internal_value_error_exits_1_not_2(tiny, monkeypatch, capsys):
    """A ValueError raised deep inside a run is a bug, not bad input."""
    import shfit.app.cli

    def broken(*a, **k):
        raise ValueError("a shape mismatch deep inside")

    monkeypatch.setattr(shfit.app.cli, "run_experiment", broken)
    code, _, err = _run_cli(["run", tiny, "--quiet"], capsys)
    assert code == 1
    assert "internal error: ValueError: a shape mismatch deep inside" in err
    assert len(err.strip().splitlines()) == 1


def _results(path):
    return read_results(path)


def test_ablation_resumes_after_sigkill(tiny, tmp_path):
    out = tmp_path / "abl"
    cmd = [sys.executable, "-m", "shfit.app.cli", "ablate", str(tiny), "--out", str(out),
           "--quiet", "--sweep", "sampling.count=40,60", "--sweep", "fit.degree=1,2",
           "--set", 'fit.model="global"', "--set", 'render.methods=["reference", "fitted"]']
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    results = out / "results.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if len(_results(results)) >= 1:
            break
        time.sleep(0.2)
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = _results(results)
    # killed mid-sweep: something finished, something left (else the test is vacuous)
    assert proc.returncode == -signal.SIGKILL
    assert 1 <= len(before) < 4
    done_before = {r["run_id"] for r in before}
    # rerun completes the rest and keeps what was finished
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    after = _results(results)
    ids = [x["run_id"] for x in after]
    assert len(after) == 4 and len(set(ids)) == 4
    assert done_before <= set(ids)
    for name in ("error_vs_samples.png", "error_vs_degree.png", "speed_vs_error.png",
                 "gallery.png"):
        assert (out / "plots" / name).is_file(), name
    # a third run (in this process: no second interpreter to start) does nothing new
    from shfit.app.cli import main

    assert main(cmd[3:]) == 0
    assert len(_results(results)) == 4


# ---------------------------------------------------------------------------------------
# shfit view / shfit info, the viewer a run writes, the terminal
# ---------------------------------------------------------------------------------------


def _fake_run(path, *, transfer=True):
    """A run folder as `shfit run` leaves it, with one small SH method (no render)."""
    import jax.numpy as jnp

    from shfit.app import viewer as viewer
    from shfit.render.image import TransferImages

    path.mkdir(parents=True)
    (path / "metrics.json").write_text(json.dumps(
        {"scene": {"name": "fake"}, "methods": {"dense": {"image": {"flip": 0.1}}}}))
    if transfer:
        rng = np.random.default_rng(0)
        d = rng.normal(size=(4, 5, 3))
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        viewer.save_transfer_images(path, "dense", TransferImages(
            jnp.asarray(rng.random((4, 5, 4)), jnp.float32), jnp.full((4, 5), 0.5),
            jnp.asarray(d, jnp.float32), jnp.ones(3)))
        viewer.save_light(path, np.eye(4, 3))
    return path


def test_view_writes_the_page(tmp_path, capsys):
    run = _fake_run(tmp_path / "run")
    code, out, err = _run_cli(["view", run, "--out", tmp_path / "page.html"], capsys)
    assert code == 0, err
    assert (tmp_path / "page.html").is_file() and "page.html" in out
    assert _run_cli(["view", run], capsys)[0] == 0
    assert (run / "images" / "viewer.html").is_file()


def _write_npz(path):
    d = np.zeros((4, 5, 6), np.float32)
    d[1:3, 1:4, 2:5] = 0.5
    np.savez(path, density=d, bbox_min=[-1.0, -1.0, -1.0], bbox_max=[1.0, 1.5, 2.0])
    return path


def test_info_prints_the_volume(tmp_path, capsys):
    code, out, err = _run_cli(["info", _write_npz(tmp_path / "v.npz")], capsys)
    assert code == 0, err
    assert "shape 4 x 5 x 6" in out and "non-zero 15%" in out and "0.5" in out


@pytest.mark.parametrize("case, expect", [
    ("view_not_a_run", "not a run directory"),
    ("view_missing", "not a directory"),
    ("view_no_transfer", "no transfer images"),
    ("view_bad_method", "relightable methods are dense"),
    ("view_corrupt_transfer", "not a readable .npz"),
    ("info_missing", "no such file"),
    ("info_unknown", "unknown volume format"),
    ("info_corrupt", "not a readable .npz"),
])
def test_view_and_info_bad_input_exit_2(case, expect, tmp_path, capsys):
    if case == "view_not_a_run":
        args = ["view", tmp_path]
    elif case == "view_missing":
        args = ["view", tmp_path / "nothere"]
    elif case == "view_no_transfer":
        args = ["view", _fake_run(tmp_path / "run", transfer=False)]
    elif case == "view_bad_method":
        args = ["view", _fake_run(tmp_path / "run"), "--method", "global"]
    elif case == "view_corrupt_transfer":
        run = _fake_run(tmp_path / "run")
        (run / "transfer" / "dense.npz").write_bytes(b"PK\x03\x04 truncated")
        args = ["view", run]
    elif case == "info_missing":
        args = ["info", tmp_path / "nothere.vdb"]
    elif case == "info_unknown":
        (tmp_path / "v.raw").write_bytes(b"")
        args = ["info", tmp_path / "v.raw"]
    else:
        (tmp_path / "v.npz").write_bytes(b"not a zip")
        args = ["info", tmp_path / "v.npz"]
    code, _, err = _run_cli(args, capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert expect in lines[0], lines[0]


def test_warnings_print_above_the_progress_bar(capsys):
    """A warning raised during a stage is written on its own line above the bar, never
    into the middle of the bar's line (tqdm.write)."""
    import warnings

    from shfit.app.run import Stages

    stages = Stages(["one", "two"], True)
    try:
        with stages.stage("one"):
            pass
        with stages.stage("two"):
            warnings.warn("an ill-conditioned fit, say", UserWarning, stacklevel=1)
    finally:
        stages.close()
    err = capsys.readouterr().err
    pieces = [p for chunk in err.split("\n") for p in chunk.split("\r")]
    hits = [p for p in pieces if "an ill-conditioned fit, say" in p]
    assert hits, err
    assert all("█" not in p and "/2 [" not in p for p in hits), hits
    assert warnings.showwarning.__module__ == "warnings"  # restored after the run


def test_a_failing_run_clears_the_progress_bar_before_its_error(tmp_path, capsys):
    """With the progress bar on, a run that fails inside a stage has the bar's line
    blanked and the cursor back at column 0 before the CLI prints its one-line error
    (the bar is closed on the way out, `shfit.app.run.Stages`)."""
    import re
    import warnings

    cfg = tmp_path / "c.toml"
    cfg.write_text('[scene]\nkind = "file"\npath = "nothere.vdb"\n')
    code, _, err = _run_cli(["run", cfg, "--out", tmp_path / "out"], capsys)
    assert code == 2, err
    head, sep, tail = err.partition("shfit: error:")
    assert sep and "nothere.vdb" in tail and "\r" not in tail, err
    assert re.search(r"scene +\S* *0/\d+ \[", head), err  # guard: the bar was drawn
    assert head[-1:] in ("\r", "\n"), repr(head[-80:])  # the error starts at column 0
    last_drawn = head.rstrip("\r\n").replace("\n", "\r").rsplit("\r", 1)[-1]
    assert last_drawn.strip() == "", repr(last_drawn)  # ... of a blanked line
    assert warnings.showwarning.__module__ == "warnings"  # restored after the failure


def test_file_scene_reports_normalisation_and_resampling(tmp_path):
    from shfit.app.config import config_from_dict
    from shfit.app.run import build_scene, scene_note

    path = _write_npz(tmp_path / "v.npz")
    cfg = config_from_dict({"scene": {"kind": "file", "path": str(path), "resolution": 8}})
    scene = build_scene(cfg)
    p = scene.params
    assert p["original_shape"] == [4, 5, 6] and scene.volume.shape[2] == 8
    assert p["original_bbox_min"] == [-1, -1, -1] and p["original_bbox_max"] == [1, 1.5, 2]
    note = scene_note(scene)
    assert "4x5x6 voxels" in note and "normalised" in note and "resampled to 8" in note
    keep = config_from_dict({"scene": {"kind": "file", "path": str(path), "resolution": 0,
                                       "normalize": False}})
    assert scene_note(build_scene(keep)) is None
