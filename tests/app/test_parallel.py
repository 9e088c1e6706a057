"""Many devices through JAX's SPMD (`shfit.app.parallel`): sharded equals one device.

One subprocess with 4 simulated CPU devices (``XLA_FLAGS`` set before jax is imported)
computes each sharded kernel twice, with no mesh and under the mesh of
``[parallel] devices = 4``, and compares: the fused march (`render_image`, a dense grid;
`bare_march`), the two-pass march (``fused=False``: its pass 1, `march_record`, and the
reference's), the reference (`render_reference`), the dense sweep
(`dense_grid_sweep`), the bounce sweep (`bounce`), the visibility (`transfer_at`), the
global fit (`fit_polynomial`) and the local fit's assembly (`fit_local`). Counts are
chosen not to be multiples of devices x chunk (143 pixels in chunks of 32: 5 chunks,
padded to 8; 1001 points in chunks of 64 and of 96). The same process checks the bad
input: a device count above the visible one and an unreachable coordinator (a closed
local port, a 2 s initialisation timeout), each one line naming the value.

Tolerances: the per-ray and per-point kernels (march, reference, visibility) run the
same ops on the same rows, so they must agree to `ROWS_RTOL` (float32 round-off of
XLA vectorising a different batch shape); the sums reordered by ``psum`` (sweeps,
Gram matrices) to `SUM_RTOL`: a few float32 ulps (2^-23 = 1.2e-7) times the number of
partial sums (4 devices) and the growth of the summands, relative to the largest value.
The fit's coefficients go through the solve, so their agreement is the sums' times the
Gram's condition number: `FIT_RTOL` on its evaluation at the samples.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

#: Per-row kernels: the same ops per ray / point on either path (float32 round-off).
ROWS_RTOL = 1e-6
#: Sums over directions or samples reordered by psum: ~10 float32 ulps of the largest.
SUM_RTOL = 2e-6
#: Converged bounces (GMRES to the residual 1e-5 on either path): each within
#: 1e-5 / (1 − ρ) of the solution (ρ <= 0.9 at this cloud's albedo), relative to the
#: largest value of the max norm, with a factor 10 for the max norm over the RMS.
CONVERGED_RTOL = 2e-3
#: The global fit's evaluation: the Gram's reordered sums through the solve
#: (condition number of the equilibrated degree-3 Legendre Gram here ~1e2).
FIT_RTOL = 1e-4

SCRIPT = textwrap.dedent(r"""
    import json, socket, sys
    import numpy as np
    import jax, jax.numpy as jnp
    import helpers as H
    from shfit.app.config import ConfigError, ParallelConfig
    from shfit.app.parallel import devices_for, start_distributed

    out = {}
    # an unreachable coordinator, first (it must run before any device is touched)
    s = socket.socket(); s.bind(("127.0.0.1", 0)); port = s.getsockname()[1]; s.close()
    try:
        start_distributed(ParallelConfig(coordinator=f"127.0.0.1:{port}", num_processes=2,
                                         process_id=1), timeout_s=2)
        out["coordinator"] = None
    except ConfigError as e:
        out["coordinator"] = str(e)
    out["visible"] = len(jax.devices())
    try:
        devices_for(ParallelConfig(devices=5))
        out["too_many"] = None
    except ConfigError as e:
        out["too_many"] = str(e)

    from shfit.fields.dense import dense_grid_sweep
    from shfit.fields.multiscatter import bounce, bounce_operator, bounces_transfer
    from shfit.fields.poly import fit_local, fit_polynomial
    from shfit.render.image import bare_march, render_image
    from shfit.render.reference import render_reference
    from shfit.scene.scenes import make_scene
    from shfit.transport.visibility import transfer_at

    vol = make_scene("sphere_cloud", 16).volume
    cam = H.camera(13, 11)  # 143 pixels
    light = H.sky(16)
    grid = H.random_grid(vol)
    rng = np.random.default_rng(0)
    pts = jnp.asarray(rng.uniform(-0.9, 0.9, (1001, 3)), jnp.float32)

    def run():
        r = {}
        r["march"] = render_image(vol, grid, light, cam, chunk=32)
        r["packed"] = render_image(vol, grid, light, cam, chunk=32, fused=False)
        r["bare"] = bare_march(vol, cam, chunk=32)
        r["reference"] = render_reference(vol, light, cam, directions=32, chunk=32)
        r["sweep"] = dense_grid_sweep(vol, 8, 2, directions=23)
        r["bounce"] = bounce(vol, r["sweep"], directions=23)
        # the operator with its optical depths kept (sharded with the directions), and
        # the converged sum through it
        r["bounce_cached"] = bounce_operator(vol, 8, directions=23)(r["sweep"])
        r["converged"] = bounces_transfer(vol, 8, 2, "all", directions=23,
                                          first=r["sweep"], tol=1e-5).diffuse
        r["visibility"] = transfer_at(vol, pts, 2, directions=16)
        f = fit_polynomial(pts, r["visibility"], 3, chunk=96)
        r["fit_eval"] = f.eval(pts)
        loc = fit_local(pts, r["visibility"], cells=2, degree=1, chunk=96)
        r["local_eval"] = loc.eval(pts)
        return {k: np.asarray(v, np.float64) for k, v in r.items()}

    from shfit.app.jaxcache import enable_compilation_cache
    enable_compilation_cache()
    one = run()
    dev = devices_for(ParallelConfig(devices=4))
    with dev.context():
        four = run()
    out["record"] = dev.record()
    out["err"] = {k: float(np.max(np.abs(one[k] - four[k])) / max(np.max(np.abs(one[k])),
                                                                  1e-30)) for k in one}
    out["finite"] = {k: bool(np.all(np.isfinite(four[k]))) for k in four}
    print("RESULT " + json.dumps(out))
""")


def _run_four_devices() -> dict:
    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
                        ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("JAX_COORDINATOR_ADDRESS", None)
    env["PYTHONPATH"] = os.pathsep.join([str(root / "tests"), str(root)])
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, cwd=root,
                          capture_output=True, text=True, timeout=900)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stderr[-3000:]
    return json.loads(lines[-1][len("RESULT "):])


def test_sharded_equals_one_device_and_bad_input():
    r = _run_four_devices()
    assert r["visible"] == 4
    assert r["record"] == {"count": 4, "kinds": ["cpu"], "platform": "cpu", "processes": 1}
    assert all(r["finite"].values()), r["finite"]
    err = r["err"]
    for k in ("march", "packed", "bare", "reference", "visibility"):
        assert err[k] <= ROWS_RTOL, (k, err[k])
    for k in ("sweep", "bounce", "bounce_cached"):
        assert err[k] <= SUM_RTOL, (k, err[k])
    assert err["converged"] <= CONVERGED_RTOL, err["converged"]
    for k in ("fit_eval", "local_eval"):
        assert err[k] <= FIT_RTOL, (k, err[k])
    # bad input: one line naming the value
    too_many = r["too_many"]
    assert too_many is not None and "\n" not in too_many
    assert "[parallel] devices = 5" in too_many and "only 4 visible" in too_many
    coord = r["coordinator"]
    assert coord is not None and "\n" not in coord
    assert "[parallel] coordinator = '127.0.0.1:" in coord


def test_cli_refuses_more_devices_than_visible(tmp_path, capsys):
    """``shfit run`` with ``[parallel] devices`` above the visible count exits 2 with one
    line naming the value, before any stage (nothing is written)."""
    import jax

    from shfit.app.cli import main

    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "out"
    n = len(jax.devices()) + 1
    code = main(["run", str(root / "configs" / "default.toml"), "--out", str(out),
                 "--quiet", "--set", f"parallel.devices={n}"])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert f"[parallel] devices = {n}" in lines[0] and "visible" in lines[0], lines[0]
    assert not out.exists()
