"""One experiment end to end: `run_experiment` runs the stages in order under a
progress bar (`shfit.app.run.progress.Stages`) and writes the run folder
(`shfit.app.run`'s module docstring).

Every stage's wall time and peak resident memory (`shfit.app.memory.peak_during`) go to
``metrics.json`` ``stages.<name>``, and the run's peak to ``peak_rss_bytes``. The write
stage's figures there are measured up to just before ``metrics.json`` itself is written
(the last thing the stage does); the viewer stage, which runs after it (the page reads
``metrics.json``), is added by rewriting ``metrics.json`` (atomically) once it ends."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from shfit.app.cache import Cache, format_bytes, to_json
from shfit.app.config import Config, config_to_toml
from shfit.app.estimate import check_memory, estimate_run
from shfit.app.memory import peak_during, rss_bytes
from shfit.app.parallel import Devices, devices_for
from shfit.app.run.bounces import stage_multiple_scattering
from shfit.app.run.output import (
    _check_out_dir,
    loaded_note,
    scene_note,
    stage_write,
    summary_table,
)
from shfit.app.run.progress import Stages
from shfit.app.run.setup import RunSetup
from shfit.app.run.stages import (
    stage_dense,
    stage_exact_sh,
    stage_fit,
    stage_reference,
    stage_samples,
)
from shfit.app.viewer import write_run_viewer
from shfit.io.volumes import atomic_write

__all__ = ["run_experiment"]

#: The baseline methods' stages, in the order they run (``reference`` always runs).
_BASELINE_STAGES = {"reference": stage_reference, "exact_sh": stage_exact_sh,
                    "dense": stage_dense}


def _methods(cfg: Config) -> tuple[list[str], list[str]]:
    """The run's baseline methods (reference first) and its fitted models."""
    methods = [m for m in _BASELINE_STAGES if m == "reference" or m in cfg.render.methods]
    fitted = list(cfg.fit.models) if "fitted" in cfg.render.methods else []
    if not cfg.dense.enabled and "dense" in methods:
        methods.remove("dense")
    return methods, fitted


def _stage_names(cfg: Config, methods, fitted, viewer: bool) -> list[str]:
    """The progress bar's stages, in the order `run_experiment` runs them."""
    return (["scene", "probes"] + (["multiple scattering"] if cfg.render.scatters else [])
            + methods + (["samples"] if fitted else []) + [f"fit {m}" for m in fitted]
            + ["write"]
            + (["viewer"] if viewer else []))


def run_experiment(cfg: Config, out_dir, *, progress: bool = False, echo: bool = False,
                   cache_dir=None, viewer: bool | None = None) -> dict:
    """Run one experiment into ``out_dir``; returns the metrics dict (see module doc).

    ``viewer`` (default ``[output] viewer``): also save each method's transfer images
    and write the relighting page ``images/viewer.html`` (`shfit.app.viewer`). With
    ``progress``, a bar on stderr, cleared before an error propagates."""
    viewer = cfg.output.viewer if viewer is None else bool(viewer)
    out = Path(out_dir)
    toml_text = config_to_toml(cfg)
    _check_out_dir(out, toml_text)
    methods, fitted = _methods(cfg)
    names = _stage_names(cfg, methods, fitted, viewer)
    # a procedural scene's shape is in the config: refuse what cannot fit at any
    # occupancy before building it (a file's shape is known once loaded: after "scene")
    check_memory(estimate_run(cfg, names), cfg)
    # [parallel]: the devices the stages are sharded over (bad values refused here,
    # before any work; shfit.app.parallel)
    devices = devices_for(cfg)
    whole = peak_during()
    with devices.context(), whole, Stages(names, progress) as stages:
        record, page = _run_stages(cfg, out, toml_text, stages, Cache(cache_dir), methods,
                                   fitted, viewer, chatty=echo or progress, whole=whole,
                                   names=names, devices=devices)
    if echo:
        print(summary_table(record))
        solves = ((record["lighting"].get("multiple_scattering") or {}).get("solve") or {})
        if solves:
            print("\nevery bounce (bounces = \"all\"): " + "; ".join(
                f"{grid} grid {s['sweeps']} sweeps to residual {s['residual']:.2g}"
                f" ({s['solver']}{'' if s['converged'] else ', NOT converged'})"
                for grid, s in solves.items()))
        print(f"\nwrote {out}/metrics.json, config.toml, images/ in {record['wall_s']:.1f} s,"
              f" peak {format_bytes(record['peak_rss_bytes'])}")
        if page is not None:
            print(f"relight it in a browser: {page}")
    return json.loads(to_json(record))


def _peaks(stages: Stages, whole: peak_during, est, devices: Devices) -> dict:
    """``metrics.json``'s ``stages`` (each stage's seconds and peak, the open one's so
    far), ``peak_rss_bytes`` (the run's peak: the larger of the whole run's block and
    every stage's), ``peak_rss_stage`` (the stage that reached it) and ``estimate``
    (`shfit.app.estimate.Estimate.to_json`, made before the probes), and ``devices``
    (`shfit.app.parallel.Devices.record`)."""
    rec = stages.so_far()
    top = max(rec, key=lambda k: rec[k]["peak_rss_bytes"], default=None)
    stage_peak = rec[top]["peak_rss_bytes"] if top is not None else 0
    return dict(stages=rec, peak_rss_bytes=max(int(whole.so_far()), stage_peak),
                peak_rss_stage=top, estimate=est.to_json(), devices=devices.record())


def _run_stages(cfg: Config, out: Path, toml_text: str, stages: Stages, cache: Cache,
                methods, fitted, viewer: bool, chatty: bool, whole: peak_during, names,
                devices: Devices):
    """`run_experiment`'s stages, each under ``stages``: ``(metrics record, viewer page
    or None)``."""
    kept: dict | None = {} if viewer else None
    t_start = time.perf_counter()
    results: dict[str, dict[str, Any]] = {}
    images: dict[str, np.ndarray] = {}
    base = rss_bytes()  # the estimates' base: the RSS before the first stage
    with stages.stage("scene"):
        setup = RunSetup.from_config(cfg, probes=False)
    # the estimate from the volume itself (its shape and occupied voxels), before the
    # probes: the first stage whose size the scene decides
    est = estimate_run(cfg, names, setup.volume, base_bytes=base)
    check_memory(est, cfg)
    if chatty:
        for line in (scene_note(setup.scene), loaded_note(setup.scene, est)):
            if line:
                stages.note(line)
    # config.toml first: a run killed at any point leaves a folder that is empty or
    # holds its config.toml, which a rerun of the same config resumes into
    # (`_check_out_dir`; images/ alone would read as a foreign folder)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "config.toml", toml_text)
    (out / "images").mkdir(exist_ok=True)
    with stages.stage("probes"):
        setup = setup.with_probes(cache)
    if cfg.render.scatters:
        with stages.stage("multiple scattering"):
            setup = stage_multiple_scattering(setup)
    for name in methods:
        with stages.stage(name):
            results[name], images[name] = _BASELINE_STAGES[name](setup, cache, kept)
    samples = None
    if fitted:
        with stages.stage("samples"):
            samples = stage_samples(setup)
    for model in fitted:
        with stages.stage(f"fit {model}"):
            results[model], images[model] = stage_fit(setup, model, samples, kept)
    with stages.stage("write"):
        record = stage_write(out, setup, results, images, time.perf_counter() - t_start,
                             extra=lambda: _peaks(stages, whole, est, devices))
    page = None
    if viewer and any(name != "reference" for name in kept):
        with stages.stage("viewer"):
            page = write_run_viewer(out, setup, kept)
        record.update(_peaks(stages, whole, est, devices))
        atomic_write(out / "metrics.json", to_json(record))
    elif viewer and chatty:
        stages.note("viewer: not written (every SH method was read from the cache)")
    return record, page
