"""The page's orbit mode (issue 24): size, frame time in headless Chromium, and the same
picture as Python at the run's camera and at cameras the run never rendered.

The default run (`configs/default.toml`: the sphere cloud at 64 voxels, HG g = 0.6, the
direct sun, every bounce) with Tucker added to its models, run in-process by the same
stages as ``shfit run`` (`shfit.app.run.stages`), so each method's fields are at hand;
its page is written by `shfit.app.viewer.write_run_viewer`, as ``shfit run`` writes
``images/viewer.html``. Per method:

- the page's **size** (the whole file, and the method's orbit data in it) and whether
  its grids were downsampled to fit (`shfit.app.viewer.orbit.ORBIT_BUDGET_BYTES`);
- the **frame time** of orbit mode at 256² and 512² at the run's camera
  (``shfitViewer.benchmark``: draw and
  a one-pixel read-back, the median of `FRAMES` frames after one warm-up) in headless
  Chromium with **software WebGL** (SwiftShader through ANGLE, on this machine's CPU
  cores: no GPU), beside the Python render of the same view at the same size
  (`shfit.render.image.render_image` of each of the method's terms, compiled: the
  median of `experiments._timing.REPEATS` calls, compile time apart), and the floor of
  each: the page's march of the density alone (``benchmark(n, {bare: true})``) and
  `shfit.render.image.bare_march`;
- the **image agreement**: the page's snapshot (``shfitViewer.snapshot``) against the
  tone-mapped `render_image` sum, in LDR-FLIP (`shfit.core.metrics.flip_ldr`) and the
  largest 8-bit difference, at the run's camera (96², as its PNGs) and at
  `UNSEEN` cameras (another side, below, and closer; 256²).

Targets (issue 24): orbit mode at 256² at >= 10 frames per second under SwiftShader on
2 cores for the dense and Tucker fields; the snapshot within LDR-FLIP 0.02 of
`render_image` at an unseen camera; the default run's page <= 16 MB.

    python -m experiments.bench_viewer          # ~7 min on 2 cores (the run: ~4)
    python -m experiments.bench_viewer --quick  # smoke: 32 voxels, single scattering
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

#: Frames timed per size (after one warm-up frame).
FRAMES = 3
#: Page sizes timed.
SIZES = (256, 512)
#: Cameras the run never rendered: (origin, target, fov), all at 256².
UNSEEN = (((3.6, 1.8, 1.4), (0.0, 0.0, -0.1), 40.0),
          ((-2.5, -2.8, -1.6), (0.0, 0.0, 0.0), 45.0),
          ((0.8, -2.6, 0.3), (0.1, 0.0, -0.1), 35.0))
UNSEEN_SIZE = 256
TARGET_FPS = 10.0
TARGET_FLIP = 0.02
TARGET_PAGE_BYTES = 16 * 10**6
#: Models of the run: the default's plus Tucker.
MODELS = ["global", "local", "tucker"]


def _setup(quick: bool):
    """The default config's run setup, its multiple scattering and each method's kept
    fields, by the stages ``shfit run`` uses."""
    from shfit.app.cache import Cache
    from shfit.app.config import load_config
    from shfit.app.run.bounces import stage_multiple_scattering
    from shfit.app.run.setup import RunSetup
    from shfit.app.run.stages import stage_dense, stage_fit, stage_samples

    from ._machine import ROOT

    over = [f"fit.model={json.dumps(MODELS)}"]
    if quick:
        over += ["scene.resolution=32", "render.bounces=1", "camera.width=48",
                 "camera.height=48", "sampling.count=500", "probes.count=300",
                 "dense.resolution=16", "fit.grid_resolution=16"]
    cfg = load_config(ROOT / "configs" / "default.toml", over)
    cache = Cache(None)
    setup = RunSetup.from_config(cfg, probes=False).with_probes(cache)
    t0 = time.perf_counter()
    setup = stage_multiple_scattering(setup)
    kept: dict = {}
    info = {"dense": stage_dense(setup, cache, kept)[0]}
    samples = stage_samples(setup)
    for m in MODELS:
        info[m] = stage_fit(setup, m, samples, kept)[0]
    return cfg, setup, kept, info, time.perf_counter() - t0


def _python_image(setup, terms, camera):
    from shfit.render.image import render_image

    out = 0.0
    for i, (field, sun_field, g) in enumerate(terms):
        out = out + render_image(setup.volume, field, setup.light_sh, camera,
                                 background=setup.env if i == 0 else None, phase_g=g,
                                 sun=setup.sun, sun_field=sun_field, **setup.render_kw)
    return out


def _snapshot(drv) -> np.ndarray:
    from PIL import Image

    png = drv.execute_script("return window.shfitViewer.snapshot()")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(png.split(",", 1)[1])))
                      .convert("RGB"))


def _open(drv, page: Path, **q) -> dict:
    drv.get(page.resolve().as_uri() + "?" + "&".join(f"{k}={v}" for k, v in q.items()))
    st = drv.execute_script("return window.shfitViewer ? {ready: window.shfitViewer.ready,"
                            " error: window.shfitViewer.error} : null")
    if not st or not st["ready"]:
        raise RuntimeError(f"the page did not draw: {st}")
    return st


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run (< 2 min)")
    args = ap.parse_args()

    from shfit.app.viewer import tonemap, write_run_viewer
    from shfit.app.viewer.browser import available
    from shfit.app.viewer.browser import headless_chromium as chromium
    from shfit.app.viewer.orbit import ORBIT_BUDGET_BYTES, ORBIT_KEY
    from shfit.core.camera import Camera
    from shfit.core.metrics import flip_ldr
    from shfit.render.image import bare_march

    from ._common import finish_facts, log, machine_facts, results_path, timed, write_json

    if not available():
        raise SystemExit("bench_viewer: needs chromium, chromedriver and selenium"
                         " (Debian: apt install chromium chromium-driver)")
    facts = machine_facts()
    facts["dtype"] = "float32"
    facts["webgl"] = "SwiftShader (software WebGL2 through ANGLE) in headless Chromium"
    cfg, setup, kept, info, fields_s = _setup(args.quick)
    log(f"run stages (multiple scattering, dense, samples, fits): {fields_s:.0f} s")
    out = Path(tempfile.mkdtemp(prefix="bench_viewer_"))
    (out / "metrics.json").write_text(json.dumps({"scene": {"name": "default"},
                                                  "methods": {k: {"image": {}} for k in info}}))
    terms = kept[ORBIT_KEY]
    t0 = time.perf_counter()
    page = write_run_viewer(out, setup, kept)
    page_s = time.perf_counter() - t0
    payload = json.loads(page.read_text().split('id="shfit-data">', 1)[1]
                         .split("</script>", 1)[0].replace("<\\/", "</"))
    orbit = payload["orbit"]
    rows = []
    cam0 = setup.camera
    result = dict(machine=facts, settings=dict(
        config="configs/default.toml", models=MODELS, quick=args.quick, frames=FRAMES,
        sizes=list(SIZES), unseen=[dict(origin=o, target=t, fov=f, size=UNSEEN_SIZE)
                                   for o, t, f in UNSEEN],
        run_camera=dict(origin=np.asarray(cam0.origin).tolist(),
                        target=np.asarray(cam0.target).tolist(), fov=cam0.fov,
                        width=cam0.width, height=cam0.height),
        orbit_budget_bytes=ORBIT_BUDGET_BYTES, targets=dict(
            fps_256=TARGET_FPS, flip=TARGET_FLIP, page_bytes=TARGET_PAGE_BYTES)),
        page=dict(bytes=page.stat().st_size, write_s=page_s, notes=orbit["notes"]),
        methods=rows)
    with chromium() as drv:
        drv.set_script_timeout(900)  # a 512² frame of software WebGL takes seconds
        for entry in orbit["methods"]:
            name = entry["name"]
            mterms = terms[name]
            row = dict(name=name, resampled=entry["resampled"],
                       resample_rel_rms=entry["resample_rel_rms"],
                       terms=[t["kind"] + ("" if t["kind"] == "poly" else
                                           "x".join(map(str, t["shape"])))
                              for t in entry["terms"]],
                       orbit_bytes=sum(len(t.get("data", "")) + 8 * len(t.get("coeffs", []))
                                       for t in entry["terms"]),
                       downsampled=any(name + "'s grids" in n for n in orbit["notes"]))
            # the run's camera, at its size: against the run's own render
            _open(drv, page, mode="orbit", method=name, size=f"{cam0.width}x{cam0.height}")
            got = _snapshot(drv)
            want = tonemap(np.asarray(_python_image(setup, mterms, cam0)))
            row["run_camera"] = dict(flip=flip_ldr(got, want),
                                     max_levels=int(np.abs(got.astype(int) - want).max()))
            row["unseen"] = []
            for o, t, f in UNSEEN:
                q = dict(mode="orbit", method=name, origin=",".join(map(str, o)),
                         target=",".join(map(str, t)), fov=f,
                         size=f"{UNSEEN_SIZE}x{UNSEEN_SIZE}")
                _open(drv, page, **q)
                got = _snapshot(drv)
                cam = Camera(o, t, fov=f, width=UNSEEN_SIZE, height=UNSEEN_SIZE)
                want = tonemap(np.asarray(_python_image(setup, mterms, cam)))
                row["unseen"].append(dict(flip=flip_ldr(got, want),
                                          max_levels=int(np.abs(got.astype(int) - want).max())))
            row["unseen_flip_max"] = max(u["flip"] for u in row["unseen"])
            row["frame"] = {}
            for s in SIZES:
                # the run's own view (the unseen ones above moved the camera)
                drv.execute_script("window.shfitViewer.set(arguments[0])", dict(
                    size=[s, s], origin=np.asarray(cam0.origin).tolist(),
                    target=np.asarray(cam0.target).tolist(), fov=cam0.fov))
                drv.execute_script("window.shfitViewer.benchmark(1)")
                ms = [drv.execute_script("return window.shfitViewer.benchmark(1)")
                      for _ in range(FRAMES)]
                bare = [drv.execute_script("return window.shfitViewer.benchmark(1,"
                                           " {bare: true})") for _ in range(FRAMES)]
                cam = Camera(cam0.origin, cam0.target, fov=cam0.fov, width=s, height=s)
                py = timed(lambda cam=cam, mt=mterms: _python_image(setup, mt, cam))
                py_bare = timed(lambda cam=cam: bare_march(setup.volume, cam,
                                                           **setup.render_kw))
                row["frame"][str(s)] = dict(
                    page_ms=statistics.median(ms), page_ms_min=min(ms),
                    page_ms_max=max(ms),
                    page_fps=1000.0 / statistics.median(ms), python_ms=1000 * py.median_s,
                    python_ms_min=1000 * py.min_s, python_ms_max=1000 * py.max_s,
                    python_compile_s=py.compile_s, page_bare_ms=statistics.median(bare),
                    python_bare_ms=1000 * py_bare.median_s)
            rows.append(row)
            f256 = row["frame"]["256"]
            log(f"{name:8s} {'/'.join(row['terms']):34s} run cam FLIP"
                f" {row['run_camera']['flip']:.4f} (max {row['run_camera']['max_levels']}"
                f" levels), unseen FLIP <= {row['unseen_flip_max']:.4f}; 256²: page"
                f" {f256['page_ms']:.0f} ms ({f256['page_fps']:.2f} fps; bare march"
                f" {f256['page_bare_ms']:.0f}), python {f256['python_ms']:.0f} ms (bare"
                f" {f256['python_bare_ms']:.0f}); 512²: page {row['frame']['512']['page_ms']:.0f}"
                f" ms, python {row['frame']['512']['python_ms']:.0f} ms")
            write_json(results_path("bench_viewer", args.quick), dict(
                result, machine=finish_facts(facts)))
    log(f"page {page.stat().st_size / 1e6:.1f} MB ({'; '.join(orbit['notes']) or 'no notices'})")
    write_json(results_path("bench_viewer", args.quick), dict(result,
                                                             machine=finish_facts(facts)))


if __name__ == "__main__":
    main()
