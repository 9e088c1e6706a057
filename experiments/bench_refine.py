"""Sample refinement objective: FLIP at equal sample count for ``[sampling] refine``
none / probes / image (issue 15 item 3).

    python -m experiments.bench_refine --quick   # 32^3 default scene, 32^2, 100 samples,
                                                 # 32 directions, 250 probes, 5 LM steps
    python -m experiments.bench_refine           # 48^2, 200 samples, 64 directions,
                                                 # 500 probes, 10 LM steps

The quick run is a smoke run of every arm, not a result: LM's Jacobian is 3n JVPs of a
march of all n samples (about n^2 x directions a step), so 100 samples at 32 directions
cost about an eighth of the full run's per step.

The default config (``configs/default.toml``: sphere cloud, sky and direct sun, g = 0.6)
at a small size, the global cubic (``[fit] model = "global"``, degree 3), placed by
``[sampling] strategy`` (isosurface) with the same seed, then for each arm the run's own
stages (`shfit.app.run.stage_samples`, `stage_fit`): ``refine = "none"``, or
``"lm"`` with ``refine_objective = "probes"`` (the run's probes) or ``"image"`` (the
run's camera and light). FLIP, rel. MSE and PSNR of each fitted render against the
run's reference (`stage_reference`), field rel. RMS on the probes, the objective
before/after and the wall seconds of the refinement (compilation included).

Writes ``experiments/results/bench_refine.json`` (``--quick``: ``bench_refine_quick.json``)
with the machine facts. Wall seconds on this machine's CPU, float32.
"""

from __future__ import annotations

import argparse
import time

from shfit.app import config as C
from shfit.app import run as E
from shfit.app.cache import Cache

from ._common import ROOT, finish_facts, image_error, log, machine_facts, results_path, write_json

ARMS = (("none", "probes"), ("lm", "probes"), ("lm", "image"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--steps", type=int, default=None)
    args = ap.parse_args()
    q = args.quick
    # the full run is small too: LM's Jacobian is 3n forward-mode marches per step
    size = dict(res=32, count=100, steps=5, dirs=32, probes=250, width=32) if q else \
        dict(res=32, count=200, steps=10, dirs=64, probes=500, width=48)
    if args.steps:
        size["steps"] = args.steps
    base = [f"scene.resolution={size['res']}", f"camera.width={size['width']}",
            f"camera.height={size['width']}",
            f"sampling.count={size['count']}", "fit.model=\"global\"", "fit.degree=3",
            f"visibility.directions={size['dirs']}", f"probes.count={size['probes']}",
            f"sampling.refine_steps={size['steps']}"]
    facts = machine_facts()
    out = dict(size=size, arms={})
    ref_img = None
    cache = Cache(None)
    for refine, obj in ARMS:
        cfg = C.load_config(ROOT / "configs" / "default.toml",
                            base + [f"sampling.refine=\"{refine}\"",
                                    f"sampling.refine_objective=\"{obj}\""])
        setup = E.RunSetup.from_config(cfg, cache=cache)
        if ref_img is None:
            ref_info, ref_img = E.stage_reference(setup, cache)
            out["reference_s"] = ref_info.get("precompute_s")
        t0 = time.perf_counter()
        samples = E.stage_samples(setup)
        info, img = E.stage_fit(setup, "global", samples)
        err = image_error(img, ref_img)
        name = refine if refine == "none" else f"{refine}_{obj}"
        row = dict(flip=float(err["flip"]), rel_mse=float(err["rel_mse"]),
                   psnr_db=float(err["psnr_db"]), field_rel_rms=info["field_rel_rms"],
                   precompute_s=info["precompute_s"], wall_s=time.perf_counter() - t0,
                   **{k: v for k, v in info.items() if k.startswith("refine")})
        out["arms"][name] = row
        log(name, row)
    out["machine"] = finish_facts(facts)
    path = results_path("bench_refine", q)
    write_json(path, out)
    log("wrote", path)


if __name__ == "__main__":
    main()
