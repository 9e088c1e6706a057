"""Converged multiple scattering (issue 23): sweeps and seconds each solver takes to a
residual, the sweep's order of accuracy on a known answer, and what ``bounces = "all"``
costs a whole run beside ``bounces = 3``.

Run:  python -m experiments.bench_converged [--quick] [--scenes default,wdas] [--g 0,0.6]
                                            [--order 16,32,64] [--runs]
Out:  experiments/results/bench_converged.json, .md and .png (residual per sweep;
      ``--quick``: the ``_quick`` files, git-ignored), the Markdown printed;
      ``--plot-only`` redraws the .md and .png from the JSON.

1. **Solvers** (per cloud and HG ``g``: ``configs/default.toml``, the 64^3 sphere cloud,
   and ``configs/wdas_cloud.toml``, the Disney cloud, skipped without ``../shared/data``;
   albedo 0.99, the config's sky and direct sun). The system ``(I − K) x = K t`` of the
   methods' multiple-scattering grid (``[render] ms_resolution``; the similarity
   relation's reduced medium for ``g > 0``) solved by each of
   `shfit.fields.msolve.SOLVERS` to ``tol`` = 1e-2 and 1e-3 (``--max-iter`` sweeps at
   most): sweeps after the first bounce (which every solver needs, ``b = K t``), the true
   residual reached and the wall seconds (the operator compiled before, one sweep's
   median time beside). The Neumann sum's and the extrapolation's residuals are exact at
   every sweep, so their 1e-2 row is read off the 1e-3 solve's history (seconds in
   proportion). ``neumann_over_gmres``: the plain sum's sweeps over GMRES's at equal
   residual (the issue's target: at least 5 at albedo 0.99).
2. **Order of accuracy** (``--order``): the known answer of
   tests/fields/test_multiscatter.py: a ball of albedo 1 (radius 0.7, optical radius
   2.1) under a uniform light of radiance 1 stays at radiance 1 everywhere; the
   converged transfer's error ``max`` and RMS ``|L − 1|`` over all nodes, inside the
   ball, and the ball's mean, at 16^3, 32^3 and 64^3 (32 and 128 directions: the
   angular error apart from the spatial one), the observed order between successive
   grids.
3. **Runs** (``--runs``): ``shfit run configs/default.toml`` with ``bounces = 3`` and
   ``"all"``, one after the other in fresh processes on this machine: wall seconds and
   each stage's from metrics.json, the reference's FLIP against the other's reference.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from shfit.app.config import load_config
from shfit.app.run import RunSetup
from shfit.app.run.setup import ms_resolution
from shfit.core.volume import Volume
from shfit.fields import multiscatter as msc
from shfit.fields.dense import dense_grid_sweep, grid_points
from shfit.fields.msolve import SOLVERS, solve_converged
from shfit.transport.sun import sun_transmittance_grid

from . import _common as C

SCENES = {"default": "configs/default.toml", "wdas": "configs/wdas_cloud.toml"}
ALBEDO = 0.99
TOLS = (1e-2, 1e-3)


def _system(name: str, g: float, quick: bool):
    """The methods' grid system of cloud ``name`` at albedo `ALBEDO` and HG ``g``:
    ``(K, b, facts)``."""
    over = [f"scene.albedo={ALBEDO}", f"scene.phase_g={g}", "render.bounces=1"]
    if quick:
        over += ["render.ms_resolution=16", "visibility.directions=64"]
    cfg = load_config(C.ROOT / SCENES[name], over)
    setup = RunSetup.from_config(cfg, probes=False)
    vol = setup.volume
    red = msc.reduced_medium(vol, g)
    res = ms_resolution(cfg, vol)
    kw = setup.transfer_kw
    t = dense_grid_sweep(red, res, setup.bands, **kw)
    T = sun_transmittance_grid(red, res, setup.sun.direction, step=kw["step"])
    u = jnp.concatenate([t, T.astype(t.dtype)[..., None]], axis=-1)
    K = msc.bounce_operator(red, res, **kw)
    b = jax.block_until_ready(K(u))  # compiles the sweep
    times = []
    for _ in range(C.REPEATS):
        t0 = time.perf_counter()
        jax.block_until_ready(K(b))
        times.append(time.perf_counter() - t0)
    facts = dict(scene=name, config=SCENES[name], phase_g=g, albedo=ALBEDO,
                 shape=list(vol.shape), grid=list(res), channels=int(u.shape[-1]),
                 directions=cfg.visibility.directions,
                 reduced_albedo=float(np.asarray(red.albedo).reshape(-1)[0]),
                 sweep_s=float(np.median(times)), sweep_min_s=float(min(times)),
                 sweep_max_s=float(max(times)))
    return K, b, facts


def _from_history(info, tol: float) -> dict | None:
    """The row of a solver whose every history entry is an exact residual after that
    many sweeps (Neumann, extrapolated): the first sweep count reaching ``tol``."""
    h = np.asarray(info.history)
    hit = np.nonzero(h <= tol)[0]
    if not len(hit):
        return None
    n = int(hit[0]) + 1
    return dict(solver=info.solver, tol=tol, sweeps=n, residual=float(h[n - 1]),
                converged=True, seconds=info.seconds * n / max(info.sweeps, 1),
                from_history=True)


def bench_solvers(name: str, g: float, args) -> dict:
    K, b, facts = _system(name, g, args.quick)
    C.log(f"{name} g={g:g}: grid {facts['grid']}, reduced albedo"
          f" {facts['reduced_albedo']:.4f}, sweep {facts['sweep_s']:.2f} s")
    rows = []
    for solver in SOLVERS:
        exact_history = solver in ("neumann", "extrapolated")
        tols = (min(TOLS),) if exact_history else TOLS
        for tol in tols:
            _, info = solve_converged(K, b, solver=solver, tol=tol, max_iter=args.max_iter)
            row = {k: v for k, v in info.as_dict().items() if k != "history"}
            row["history"] = [float(h) for h in info.history]
            rows.append(row)
            C.log(f"  {solver:12s} tol {tol:g}: {info.sweeps} sweeps, residual"
                  f" {info.residual:.2e}, {info.seconds:.1f} s")
            if exact_history:
                for t in TOLS:
                    if t != tol:
                        r = _from_history(info, t)
                        if r is not None:
                            rows.append(r)
    ratio = {}
    for tol in TOLS:
        by = {r["solver"]: r for r in rows if r["tol"] == tol and r["converged"]}
        if "gmres" in by and "neumann" in by:
            ratio[f"{tol:g}"] = by["neumann"]["sweeps"] / by["gmres"]["sweeps"]
    return dict(facts, rows=rows, neumann_over_gmres=ratio)


def _ball(n: int, R: float, sigma: float):
    x = np.asarray(grid_points(Volume(np.zeros((n,) * 3, np.float32), (-1.0,) * 3,
                                      (1.0,) * 3), n), np.float64)
    r = np.linalg.norm(x, axis=-1)
    return Volume((r <= R).astype(np.float32), (-1.0,) * 3, (1.0,) * 3, sigma, 1.0), r


def bench_order(sizes, directions) -> list:
    rows = []
    R, sigma = 0.7, 3.0
    for D in directions:
        prev = None
        for n in sizes:
            vol, r = _ball(n, R, sigma)
            t0 = time.perf_counter()
            t = dense_grid_sweep(vol, n, 1, directions=D)
            b = msc.bounces_transfer(vol, n, 1, "all", directions=D, first=t, tol=1e-5,
                                     max_iter=500)
            L = np.asarray(t[..., 0] + b.diffuse[..., 0], np.float64) / math.sqrt(4 * math.pi)
            inside = r <= R
            e = L - 1
            row = dict(grid=n, directions=D, sweeps=b.solve.sweeps,
                       residual=b.solve.residual, seconds=time.perf_counter() - t0,
                       max_abs=float(np.abs(e).max()), rms=float(np.sqrt(np.mean(e ** 2))),
                       inside_max_abs=float(np.abs(e[inside]).max()),
                       inside_rms=float(np.sqrt(np.mean(e[inside] ** 2))),
                       inside_mean=float(L[inside].mean()))
            if prev is not None:
                ratio = prev["grid"] / n
                for k in ("rms", "inside_rms", "max_abs"):
                    row[f"order_{k}"] = float(math.log(prev[k] / row[k]) / math.log(1 / ratio))
                row["order_deficit"] = float(math.log((1 - prev["inside_mean"])
                                                      / (1 - row["inside_mean"]))
                                             / math.log(1 / ratio))
            rows.append(row)
            prev = row
            C.log(f"  ball {n}^3, {D} directions: max |L-1| {row['max_abs']:.2e}, RMS"
                  f" {row['rms']:.2e}, inside mean {row['inside_mean']:.4f}"
                  + (f", order (RMS) {row['order_rms']:.2f}" if "order_rms" in row else ""))
    return rows


def _run(bounces: str, out: Path) -> dict:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "shfit.app.cli", "run",
                           str(C.ROOT / SCENES["default"]), "--out", str(out), "--quiet",
                           "--set", f"render.bounces={bounces}"],
                          capture_output=True, text=True, cwd=C.ROOT)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"bench_converged: shfit run failed:\n{proc.stderr[-2000:]}")
    m = json.loads((out / "metrics.json").read_text())
    return dict(bounces=bounces, wall_s=wall, run_s=m["wall_s"],
                stages={k: v["seconds"] for k, v in m["stages"].items()},
                peak_rss_bytes=m.get("peak_rss_bytes"),
                ms=m["lighting"]["multiple_scattering"],
                flip={k: v["image"]["flip"] for k, v in m["methods"].items()})


def bench_runs() -> dict:
    from shfit.core.metrics import image_error
    from shfit.io.images import read_exr

    with tempfile.TemporaryDirectory() as tmp:
        out = {}
        for n in ("3", '"all"'):
            key = n.strip('"')
            out[key] = _run(n, Path(tmp) / key)
            C.log(f"  default run, bounces = {key}: {out[key]['wall_s']:.0f} s wall,"
                  f" multiple scattering {out[key]['stages']['multiple scattering']:.0f} s")
        ref3 = read_exr(Path(tmp) / "3" / "images" / "reference.exr")
        refa = read_exr(Path(tmp) / "all" / "images" / "reference.exr")
        err, _ = image_error(ref3, refa)
        cov = np.abs(refa) > 0
        out["reference_3_vs_all"] = dict(
            flip=err["flip"], mean_abs_rel=float(np.mean(np.abs(ref3 - refa)[cov])
                                                 / np.mean(refa[cov])))
    return out


def markdown(r: dict) -> str:
    m = r["machine"]
    lines = ["# Converged multiple scattering (experiments/bench_converged.py)", "",
             f"Machine: {m['cpu']} ({m['cpus']} CPUs), {m['backend']}, {m['dtype']}; commit"
             f" {str(m['git'])[:10]}{' (dirty)' if m['dirty'] else ''}; load"
             f" {m['loadavg_start'][0]:.1f} -> {m.get('loadavg_end', ['?'])[0]}.", "",
             "## Sweeps to a residual (the methods' grid; after the first bounce)", ""]
    for c in r["solvers"]:
        lines += [f"**{c['scene']}**, g = {c['phase_g']:g}, albedo {c['albedo']} (reduced"
                  f" {c['reduced_albedo']:.4f}), grid {'x'.join(map(str, c['grid']))},"
                  f" {c['channels']} channels, {c['directions']} directions; one sweep"
                  f" {c['sweep_s']:.2f} s ({c['sweep_min_s']:.2f}-{c['sweep_max_s']:.2f})", "",
                  "| solver | tol | sweeps | residual | seconds |", "|---|---:|---:|---:|---:|"]
        for row in sorted(c["rows"], key=lambda x: (-x["tol"], SOLVERS.index(x["solver"]))):
            mark = "" if row["converged"] else " (not reached)"
            lines.append(f"| {row['solver']} | {row['tol']:g} | {row['sweeps']}{mark} |"
                         f" {row['residual']:.2e} | {row['seconds']:.1f} |")
        ratios = ", ".join(f"{v:.1f} at {k}" for k, v in c["neumann_over_gmres"].items())
        lines += ["", f"Neumann's sweeps over GMRES's: {ratios or '-'}.", ""]
    if r.get("order"):
        lines += ["## Order of accuracy: albedo 1 under a uniform light (radiance 1 exactly)",
                  "", "| grid | directions | max abs | RMS | inside RMS | inside mean |"
                  " order (RMS) | order (deficit) |", "|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for o in r["order"]:
            lines.append(f"| {o['grid']} | {o['directions']} | {o['max_abs']:.2e} |"
                         f" {o['rms']:.2e} | {o['inside_rms']:.2e} | {o['inside_mean']:.4f} |"
                         f" {C.fnum(o.get('order_rms'), '.2f')} |"
                         f" {C.fnum(o.get('order_deficit'), '.2f')} |")
        lines.append("")
    if r.get("runs"):
        ru = r["runs"]
        lines += ["## The default run, bounces = 3 and \"all\" (same machine, one after the"
                  " other)", "", "| bounces | wall s | multiple scattering s | reference s |"
                  " ms sweeps (ref / methods) |", "|---|---:|---:|---:|---:|"]
        for k in ("3", "all"):
            x = ru[k]
            sv = x["ms"].get("solve")
            sw = f"{sv['reference']['sweeps']} / {sv['methods']['sweeps']}" if sv else "-"
            lines.append(f"| {k} | {x['wall_s']:.0f} | {x['stages']['multiple scattering']:.0f}"
                         f" | {x['stages']['reference']:.0f} | {sw} |")
        d = ru["reference_3_vs_all"]
        lines += ["", f"The 3-bounce reference against the converged one: FLIP {d['flip']:.4f},"
                  f" mean |diff| / mean {d['mean_abs_rel']:.3f}.", ""]
    return "\n".join(lines) + "\n"


def plot(r: dict, path: Path) -> Path:
    """Relative residual against sweeps for each solver, one panel per cloud and g (the
    1e-3 solves' histories)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = r["solvers"]
    fig, axes = plt.subplots(1, len(cases), figsize=(3.6 * len(cases), 3.2), squeeze=False)
    for ax, c in zip(axes[0], cases, strict=True):
        for row in c["rows"]:
            if row.get("from_history") or row["tol"] != min(TOLS) or not row.get("history"):
                continue
            h = row["history"]
            if len(h) == 1:  # BiCGStab (lineax) reports its residual at the end only
                ax.semilogy([row["sweeps"]], h, marker="x", ls="none",
                            label=f"{row['solver']} (end)")
            else:
                ax.semilogy(range(1, len(h) + 1), h, marker=".", label=row["solver"])
        for t in TOLS:
            ax.axhline(t, color="0.7", lw=0.8, ls="--")
        ax.set_title(f"{c['scene']}, g = {c['phase_g']:g}", fontsize=9)
        ax.set_xlabel("sweeps after the first bounce")
    axes[0][0].set_ylabel("relative residual")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"Converged bounces at albedo {r['albedo']}: residual per sweep", fontsize=10)
    fig.tight_layout()
    return C.save_figure(fig, path, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scenes", default="default,wdas")
    ap.add_argument("--g", default="0,0.6")
    ap.add_argument("--max-iter", type=int, default=400)
    ap.add_argument("--order", default="16,32,64", help="grid sizes ('' to skip)")
    ap.add_argument("--order-directions", default="32,128")
    ap.add_argument("--runs", action="store_true", help="time the default run, 3 vs all")
    ap.add_argument("--plot-only", action="store_true",
                    help="redraw the figure and the Markdown from the JSON")
    args = ap.parse_args(argv)
    if args.plot_only:
        path = C.results_path("bench_converged", args.quick)
        out = json.loads(path.read_text())
        C.write_text(path.with_suffix(".md"), markdown(out))
        C.log(f"wrote {plot(out, path.with_suffix('.png'))}")
        return 0
    facts = C.machine_facts()
    solvers = []
    for name in args.scenes.split(","):
        if name == "wdas" and not C.WDAS.is_file():
            C.log(f"wdas: skipped ({C.WDAS} is absent)")
            continue
        for g in (float(x) for x in args.g.split(",")):
            solvers.append(bench_solvers(name, g, args))
    order = []
    if args.order:
        sizes = [int(x) for x in args.order.split(",")]
        dirs = [int(x) for x in args.order_directions.split(",")]
        order = bench_order(sizes[:2] if args.quick else sizes, dirs[:1] if args.quick else dirs)
    runs = bench_runs() if args.runs else None
    out = dict(machine=C.finish_facts(facts), albedo=ALBEDO, tols=list(TOLS),
               solvers=solvers, order=order, runs=runs)
    path = C.results_path("bench_converged", args.quick)
    C.write_json(path, out)
    md = markdown(out)
    C.write_text(path.with_suffix(".md"), md)
    plot(out, path.with_suffix(".png"))
    print(md)
    C.log(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
