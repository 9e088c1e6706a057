"""The image-error refinement's cost (issue 27, item 4): wall time and peak memory of
``[sampling] refine = "lm"`` with ``refine_objective = "image"``, the transfer's
Jacobian point by point (`shfit.sampling.refine.pointwise`: block-diagonal, 3
linearised marches) against plain forward mode (``3n`` JVPs of the march), side by
side in one run.

A held-out cloud (`shfit.scene.scenes.cumulus` at 32 voxels, 10 spheres, not the
default scene) under a procedural sky, HG g = 0.6 (each pixel's effective light),
density samples, the global cubic (4 bands), Levenberg-Marquardt:

- ``compare``: 150 samples, 64x48, 3 steps, 64 directions, both Jacobians (the dense
  one costs minutes per step beyond this);
- ``target``: the issue's case, 300 samples at 64x48, 20 steps, 256 directions (the
  default ``[visibility] directions``), point by point: target <= 60 s;
- ``large``: 1000 samples, 64x48, 5 steps, 256 directions, point by point.

Seconds are the solver's wall time, compilation included (the first call of each
shape compiles; ``compile`` in the JSON is JAX's compile events inside it), the peak
the process's resident memory during the solve (`shfit.app.memory.peak_during`).

    python -m experiments.bench_refine_speed          # ~7 min on 2 cores
    python -m experiments.bench_refine_speed --quick  # smoke: tiny cases
"""

from __future__ import annotations

import argparse
import time

CASES = {"compare": dict(n=150, width=64, height=48, steps=3, directions=64,
                         jacobians=("pointwise", "dense")),
         "target": dict(n=300, width=64, height=48, steps=20, directions=256,
                        jacobians=("pointwise",)),
         "large": dict(n=1000, width=64, height=48, steps=5, directions=256,
                       jacobians=("pointwise",))}
QUICK = {"compare": dict(n=40, width=24, height=16, steps=2, directions=16,
                         jacobians=("pointwise", "dense"))}
TARGET_S = 60.0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run (< 1 min)")
    args = ap.parse_args()

    from shfit._internal.timing import compile_clock
    from shfit.app.memory import peak_during
    from shfit.core.camera import Camera
    from shfit.sampling import place_samples
    from shfit.sampling import refine as rf
    from shfit.scene import lighting, scenes

    from ._common import finish_facts, log, machine_facts, results_path, write_json

    facts = machine_facts()
    facts["dtype"] = "float32"
    vol = scenes.cumulus(32, n_spheres=10, sigma_scale=8.0, albedo=0.95, seed=5).volume
    env = lighting.sky((0.25, 0.45, 1.0), (1.0, 0.9, 0.75), (0.25, 0.2, 0.15), height=32,
                       width=64)
    light = lighting.project_sh(env, 4)
    result = dict(machine=facts, settings=dict(
        cloud=dict(kind="cumulus", resolution=32, n_spheres=10, sigma_scale=8.0,
                   albedo=0.95, seed=5), phase_g=0.6, bands=4, degree=3, method="lm",
        strategy="density", target_s=TARGET_S), cases=[])
    for name, c in (QUICK if args.quick else CASES).items():
        cam = Camera((0.3, -3.4, 0.9), fov=45.0, width=c["width"], height=c["height"])
        tkw = dict(directions=c["directions"])
        pts = place_samples("density", vol, c["n"], seed=0)
        pts = getattr(pts, "points", pts)
        img = rf.image_target(vol, cam, light, bands=4, degree=3, phase_g=0.6,
                              transfer_kw=tkw)
        for jac in c["jacobians"]:
            clock = compile_clock()
            with peak_during() as peak, clock.measure():
                t0 = time.perf_counter()
                res = rf.refine_samples(vol, pts, None, None, bands=4, degree=3,
                                        method="lm", max_steps=c["steps"], transfer_kw=tkw,
                                        objective="image", image=img,
                                        pointwise_jacobian=jac == "pointwise")
                wall = time.perf_counter() - t0
            row = dict(case=name, jacobian=jac, samples=c["n"], width=c["width"],
                       height=c["height"], steps=c["steps"], directions=c["directions"],
                       solver_s=res.wall_s, wall_s=wall, compile_s=clock.total,
                       peak_rss_bytes=peak.bytes, num_steps=res.num_steps,
                       error_before=res.error_before, error_after=res.error_after,
                       reverted=res.reverted, result=res.result,
                       per_step_s=res.wall_s / max(res.num_steps, 1))
            result["cases"].append(row)
            log(f"{name:8s} {jac:9s} n={c['n']:5d} {c['width']}x{c['height']}"
                f" {c['steps']:2d} steps {c['directions']:3d} dirs: {res.wall_s:7.1f} s"
                f" ({row['per_step_s']:.2f} s/step, compile {clock.total:.1f} s),"
                f" peak {peak.bytes / 2**30:.2f} GiB, error {res.error_before:.4f} ->"
                f" {res.error_after:.4f}")
            write_json(results_path("bench_refine_speed", args.quick),
                       dict(result, machine=finish_facts(facts)))


if __name__ == "__main__":
    main()
