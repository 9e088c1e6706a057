"""bench_visibility's side of a baseline comparison: the visibility march and the
reference render, measured in whatever ``shfit`` this process imports.

Run as a file, not a module: ``python experiments/_march_side.py --out DIR [--quick]
[--repeats N]``, by `experiments.bench_visibility` once with the current tree and once
in a temporary ``git worktree`` of the baseline revision (that worktree first on
``PYTHONPATH`` and the working directory, so its ``shfit`` is the one imported), so the
same measurement runs on both codes. It imports nothing from ``experiments`` and reads
``shfit`` in either layout (the subpackages, or the flat modules of the revisions before
them), public names only.

Writes ``DIR/side.json`` (per cloud the `transfer_at` timings; the reference render's)
and ``DIR/<name>.npy`` (the transfer values and the image, for the differences).
Timing: a first call (compile + run), then ``--repeats`` calls, each blocked until
ready: the median and min-max of those, ``compile_s`` the first call less the median.
"""

from __future__ import annotations

import argparse
import importlib
import json
import statistics
import time
from pathlib import Path

import jax
import numpy as np


def _module(*names):
    """The first of ``names`` that imports (the same module before and after the
    subpackages)."""
    for name in names:
        try:
            return importlib.import_module(name)
        except ImportError:
            continue
    raise ImportError(f"none of {', '.join(names)} imports")


def _block(x):
    return jax.tree_util.tree_map(
        lambda a: a.block_until_ready() if isinstance(a, jax.Array) else a, x)


def _timed(fn, repeats: int) -> tuple[object, dict]:
    t0 = time.perf_counter()
    out = _block(fn())
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _block(fn())
        runs.append(time.perf_counter() - t0)
    med = statistics.median(runs) if runs else first
    return out, dict(median_s=med, min_s=min(runs, default=med), max_s=max(runs, default=med),
                     first_s=first, compile_s=max(first - med, 0.0), repeats=len(runs))


def thick(repeats: int, out: Path, n_points: int, res: int, directions: int = 256,
          bands: int = 4, sigmas=(12.0, 48.0)) -> list[dict]:
    """`transfer_at` on the sphere cloud at each sigma, ``n_points`` drawn by density."""
    import shfit

    sampling = _module("shfit.sampling")
    rows = []
    for sigma in sigmas:
        vol = shfit.make_scene("sphere_cloud", res, sigma_scale=sigma).volume
        pts = sampling.density_samples(vol, n_points, seed=0)
        t, rec = _timed(lambda vol=vol, pts=pts: shfit.transfer_at(
            vol, pts, bands, directions=directions), repeats)
        np.save(out / f"transfer_{sigma:g}.npy", np.asarray(t))
        rows.append(dict(sigma_scale=sigma, res=res, points=n_points, directions=directions,
                         bands=bands, values=f"transfer_{sigma:g}.npy", **rec))
    return rows


def reference(repeats: int, out: Path, size: int, directions: int = 512) -> dict:
    """`render_reference` at ``size`` pixels square (bench_render's camera and sky)."""
    import shfit

    render = _module("shfit.render.image", "shfit.render")
    lighting = _module("shfit.scene.lighting", "shfit.lighting")
    vol = shfit.make_scene("sphere_cloud", 64).volume
    env = lighting.sky((0.25, 0.45, 1.0), (0.95, 0.95, 1.0), (0.35, 0.3, 0.25),
                       sun_dir=(0.6, -0.5, 0.65), sun_size_deg=3.0, sun_strength=30.0)
    cam = render.Camera((0.35, -3.2, 0.45), (0.0, 0.0, 0.0), fov=42.0, width=size,
                        height=size)
    kw = {}
    if hasattr(render, "build_occupancy"):
        kw["occupancy"] = render.build_occupancy(vol)
    img, rec = _timed(lambda: render.render_reference(vol, env, cam, directions=directions,
                                                      **kw), repeats)
    np.save(out / "reference.npy", np.asarray(img))
    return dict(size=size, directions=directions, image="reference.npy", **rec)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    import shfit

    result = dict(shfit=str(Path(shfit.__file__).resolve().parent),
                  thick=thick(a.repeats, a.out, 256 if a.quick else 2048, 24 if a.quick else 64),
                  reference=reference(max(1, a.repeats - 1), a.out, 16 if a.quick else 64))
    (a.out / "side.json").write_text(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
