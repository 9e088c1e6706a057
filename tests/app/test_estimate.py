"""A run's memory estimate (`shfit.app.estimate`): an upper bound of the measured peak
within a stated factor, never a refusal of the default run, and a refusal of an
oversized one before any work, exit 2 with one line naming the estimate, the memory
available and the keys that lower it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shfit.app.cli import main
from shfit.app.config import config_from_dict, load_config
from shfit.app.estimate import MARGIN, check_memory, estimate_run
from shfit.app.run import ExperimentError, build_scene
from shfit.app.run.output import loaded_note

ROOT = Path(__file__).resolve().parents[2]

#: The estimate may exceed the measured peak by at most this factor (the issue's
#: "within 3x"): its fixed per-stage costs are the largest measured, its size terms
#: upper fits, times `MARGIN`.
MAX_OVERESTIMATE = 3.0

#: Bytes in a GB (powers of 1000, as `shfit.app.cache.format_bytes` prints them).
GB = 1e9

def assert_estimate_bounds(m: dict):
    """``metrics.json``'s estimate against its measured peaks: every stage's estimate at
    least the stage's measured peak, the run's at most `MAX_OVERESTIMATE` times its
    measured peak. tests/app/test_cli.py (its tiny run) and tests/app/test_run.py (two
    bounces, a direct sun, every baseline) check it on their end-to-end runs."""
    est, stages = m["estimate"], m["stages"]
    assert set(est["stages"]) == set(stages), (est["stages"], stages)
    for name, s in stages.items():
        assert s["seconds"] >= 0 and s["peak_rss_bytes"] > 0, (name, s)
        assert isinstance(s["peak_exact"], bool)
        assert est["stages"][name]["peak_rss_bytes"] >= s["peak_rss_bytes"], (name, est, s)
        assert est["stages"][name]["seconds"] > 0
    assert est["margin"] == MARGIN
    assert m["peak_rss_stage"] in stages
    assert m["peak_rss_bytes"] >= max(s["peak_rss_bytes"] for s in stages.values())
    assert m["peak_rss_bytes"] <= est["peak_rss_bytes"] <= MAX_OVERESTIMATE * m["peak_rss_bytes"]


def test_the_default_run_is_never_refused():
    """configs/default.toml's estimate, before and after its scene is built, fits in
    4 GB (a machine with 4 GB free runs it) and is refused by no limit above that."""
    cfg = load_config(ROOT / "configs" / "default.toml", ["run.max_memory_gb=4"])
    names = ["scene", "probes", "multiple scattering", "reference", "exact_sh", "dense",
             "samples", "fit global", "fit local", "write", "viewer"]
    before = estimate_run(cfg, names)
    after = estimate_run(cfg, names, build_scene(cfg).volume)
    assert before.occupied_voxels is None and after.occupied_voxels > 0
    assert before.peak_rss_bytes <= after.peak_rss_bytes <= 4 * GB, after.to_json()
    check_memory(before, cfg)
    check_memory(after, cfg)


def test_the_estimate_grows_with_what_a_run_allocates():
    """Each size key raises the stages whose arrays it sizes, and the refusal names the
    key of the stage that dominates."""
    base = {"scene": {"kind": "sphere_cloud", "resolution": 32},
            "camera": {"width": 8, "height": 8}, "dense": {"resolution": 4},
            "fit": {"model": ["local", "tucker"], "grid_resolution": 6,
                    "rank": [2, 2, 2, 2]}}
    names = ["scene", "probes", "reference", "dense", "fit tucker", "write"]

    def est(**sections):
        doc = {k: dict(v) for k, v in base.items()}
        for sec, kv in sections.items():
            doc[sec] = {**doc[sec], **kv}
        return estimate_run(config_from_dict(doc, source="t"), names, base_bytes=0)

    e0 = est()
    stage = {s.name: s for s in e0.stages}
    big_scene = {s.name: s for s in est(scene={"resolution": 256}).stages}
    assert big_scene["scene"].own_bytes >= 64 * stage["scene"].own_bytes
    # 16384x the pixels, 262144x the dense nodes: each stage's own arrays grow over
    # what stays (the density copies, the reference's direction chunk)
    big_cam = {s.name: s for s in est(camera={"width": 1024, "height": 1024}).stages}
    assert big_cam["reference"].own_bytes > 10 * stage["reference"].own_bytes
    assert big_cam["dense"].own_bytes == stage["dense"].own_bytes
    big_dense = {s.name: s for s in est(dense={"resolution": 256}).stages}
    assert big_dense["dense"].own_bytes > 10 * stage["dense"].own_bytes
    assert big_dense["reference"].own_bytes == stage["reference"].own_bytes
    tucker = est(fit={"grid_resolution": 512})
    assert tucker.dominant(1)[0].name == "fit tucker"
    assert tucker.keys()[0] == "[fit] grid_resolution"
    cfg = config_from_dict({**base, "fit": dict(base["fit"], grid_resolution=512),
                            "run": {"max_memory_gb": 1.0}}, source="t.toml")
    with pytest.raises(ExperimentError, match=r"\[fit\] grid_resolution"):
        check_memory(estimate_run(cfg, names, base_bytes=0), cfg)


def _cli(args, capsys):
    code = main([str(a) for a in args])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.mark.parametrize("overrides, expect", [
    (["run.max_memory_gb=0.1"], "100.0 MB [run] max_memory_gb"),
    # a 1024^3 cloud: its density and generator alone exceed 24 GB (the limit given so
    # that the test never depends on this machine's free memory)
    (["scene.resolution=1024", "run.max_memory_gb=24"], "24.0 GB [run] max_memory_gb"),
])
def test_an_oversized_run_is_refused_before_any_work(overrides, expect, tmp_path, capsys):
    out = tmp_path / "out"
    args = ["run", ROOT / "configs" / "default.toml", "--out", out, "--quiet"]
    for o in overrides:
        args += ["--set", o]
    code, _, err = _cli(args, capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    line = lines[0]
    assert line.startswith("shfit: error:") and "estimated peak memory" in line, line
    assert expect in line and "lower [" in line and "[scene] resolution" in line, line
    assert not out.exists()  # refused before the first stage: nothing written


def test_a_file_scene_says_what_it_loaded(tmp_path):
    """The scene note of a file: its shape, voxel size (the normalised box's and the
    file's own), occupied voxels, and the estimate's peak and times."""
    d = np.zeros((4, 5, 6), np.float32)
    d[1:3, 1:4, 2:5] = 0.5  # 18 of 120 voxels
    path = tmp_path / "v.npz"
    np.savez(path, density=d, bbox_min=[0.0, 0.0, 0.0], bbox_max=[2.0, 2.5, 3.0])
    cfg = config_from_dict({"scene": {"kind": "file", "path": str(path)}}, source="f")
    scene = build_scene(cfg)
    assert estimate_run(cfg, ["scene", "probes"]) is None  # shape unknown before loading
    est = estimate_run(cfg, ["scene", "probes", "write"], scene.volume)
    assert est.occupied_voxels == 18 and est.shape == (4, 5, 6)
    first, second = loaded_note(scene, est).splitlines()
    assert first.startswith("loaded v.npz: 4x5x6 voxels (its own voxels)"), first
    # the box normalised to [-1, 1] on its longest axis (3 units over 6 voxels): 1/3
    assert "voxel 0.3333 world units (the file's 0.5)" in first, first
    assert "occupied 15% (18 voxels)" in first, first
    assert second.startswith("estimated peak "), second
