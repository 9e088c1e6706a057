"""Speed-up of the sharded kernels on 1 and 2 CPU devices (issue 22, item 5).

Each configuration runs in its own subprocess (``XLA_FLAGS`` must be set before jax is
imported): ``--xla_force_host_platform_device_count=N`` makes N host devices, and
``--xla_cpu_multi_thread_eigen=false`` keeps XLA's Eigen kernels (dots, convolutions)
on the calling thread. It does not make one device one core: XLA's CPU backend still
splits its other kernels over its own thread pool (the one-device march and sweep were
seen at 1.75-1.8 cores of the 2 at 256^3), which is why two devices on two cores gain
little or lose (experiments/README.md, bench_devices). Three configurations:
``1dev_threads`` (one device, XLA's default threading: what a user gets today),
``1dev`` (one device, single-threaded Eigen) and ``2dev`` (two devices, single-threaded
Eigen, under ``[parallel] devices = 2``). The speed-up reported is ``1dev / 2dev`` and
``1dev_threads / 2dev``.

Workloads on the ``sphere_cloud`` scene at ``R``^3 voxels (128 and 256; 48 with
``--quick``): the fused march (`render_image` of a random dense grid of ``R/4`` nodes,
2 bands, a 128^2 image), the reference (`render_reference`, 48^2 pixels, 32
directions), the dense sweep (`dense_grid_sweep`, ``R/2`` nodes, 2 bands, 32
directions) and the global fit (`fit_polynomial`, degree 4, 400k points, 16 values).
Times: median of `REPEATS` compiled calls, the first call's compile time apart
(`_common.timed`).

    python -m experiments.bench_devices [--quick] [--res R]
    # experiments/results/bench_devices.json: per size each configuration's times, the
    # speed-ups and whether the march and the sweep reach `TARGET_SPEEDUP`
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

REPEATS = 3
#: Issue 22's target: two CPU devices give at least this speed-up on `TARGET_WORK` (at
#: 256^3, against one single-threaded device).
TARGET_SPEEDUP = 1.6
TARGET_WORK = ("march", "sweep")
CONFIGS = {"1dev_threads": (1, False), "1dev": (1, True), "2dev": (2, True)}


def _child(devices: int, res: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from shfit import make_scene
    from shfit.app.config import ParallelConfig
    from shfit.app.parallel import devices_for
    from shfit.core.camera import Camera
    from shfit.fields.base import DenseGrid
    from shfit.fields.dense import dense_grid_sweep
    from shfit.fields.poly import fit_polynomial
    from shfit.render.image import render_image
    from shfit.render.reference import render_reference
    from shfit.scene import lighting as L

    from ._common import timed

    vol = make_scene("sphere_cloud", res).volume
    rng = np.random.default_rng(0)
    g = max(4, res // 4)
    vals = rng.uniform(0, 1, (g, g, g, 4)).astype(np.float32)
    vals[..., 0] += 1.0
    grid = DenseGrid(jnp.asarray(vals), vol.bbox_min, vol.bbox_max)
    light = L.sky((0.2, 0.4, 1.0), (0.9, 0.9, 1.0), (0.3, 0.25, 0.2), sun_dir=(1, -1, 1.5),
                  sun_size_deg=6.0, sun_strength=8.0, height=16, width=32)
    cam = Camera((0.2, -3.0, 0.3), (0.0, 0.0, 0.0), fov=45.0, width=128, height=128)
    cam_ref = Camera((0.2, -3.0, 0.3), (0.0, 0.0, 0.0), fov=45.0, width=48, height=48)
    pts = jnp.asarray(rng.uniform(-1, 1, (400_000, 3)), jnp.float32)
    y = jnp.asarray(np.sin(np.asarray(pts) @ rng.normal(size=(3, 16))), jnp.float32)
    work = {
        "march": lambda: render_image(vol, grid, light, cam),
        "reference": lambda: render_reference(vol, light, cam_ref, directions=32),
        "sweep": lambda: dense_grid_sweep(vol, res // 2, 2, directions=32),
        "fit": lambda: fit_polynomial(pts, y, 4).coeffs,
    }
    dev = devices_for(ParallelConfig(devices=devices))
    out = {"devices": dev.record(), "jax_devices": len(jax.devices())}
    with dev.context():
        for name, fn in work.items():
            t = timed(fn, REPEATS)
            out[name] = t.record()
    return out


def _spawn(name: str, res: int) -> dict:
    devices, single = CONFIGS[name]
    env = dict(os.environ)
    flags = [f"--xla_force_host_platform_device_count={devices}"]
    if single:
        flags.append("--xla_cpu_multi_thread_eigen=false")
    env["XLA_FLAGS"] = " ".join(flags)
    env["JAX_PLATFORMS"] = "cpu"
    cmd = [sys.executable, "-m", "experiments.bench_devices", "--child", str(devices),
           "--res", str(res)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"{name} at {res}^3 failed:\n{proc.stderr[-3000:]}")
    row = json.loads(lines[-1][len("RESULT "):])
    row["xla_flags"] = env["XLA_FLAGS"]
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--res", type=int, default=None)
    args = p.parse_args(argv)
    if args.child is not None:
        print("RESULT " + json.dumps(_child(args.child, args.res)), flush=True)
        return 0

    from ._common import finish_facts, machine_facts, results_path, write_json

    facts = machine_facts()
    sizes = [48] if args.quick else ([args.res] if args.res else [128, 256])
    rows = []
    path = results_path("bench_devices", args.quick)
    for res in sizes:
        runs = {name: _spawn(name, res) for name in CONFIGS}
        speed = {}
        for w in ("march", "reference", "sweep", "fit"):
            t2 = runs["2dev"][w]["run_s"]
            speed[w] = {"vs_1dev": runs["1dev"][w]["run_s"] / t2,
                        "vs_1dev_threads": runs["1dev_threads"][w]["run_s"] / t2}
            print(f"{res}^3 {w:9s} 1dev(threads) {runs['1dev_threads'][w]['run_s']:.3f} s"
                  f"  1dev {runs['1dev'][w]['run_s']:.3f} s  2dev {t2:.3f} s"
                  f"  speed-up {speed[w]['vs_1dev']:.2f}x"
                  f" ({speed[w]['vs_1dev_threads']:.2f}x vs threaded)", flush=True)
        rows.append({"resolution": res, "runs": runs, "speedup": speed,
                     "target": {w: speed[w]["vs_1dev"] >= TARGET_SPEEDUP
                                for w in TARGET_WORK}})
        write_json(path, {"machine": finish_facts(facts), "repeats": REPEATS,
                          "target_speedup": TARGET_SPEEDUP, "target_work": list(TARGET_WORK),
                          "rows": rows})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
