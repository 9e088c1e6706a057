"""What every benchmark in ``experiments/`` shares: machine facts, result files, timing,
image error, and the scene set-up and throughput kernels more than one script measures.

Imported as ``from _common import ...``: a script run as ``python experiments/bench_x.py``
has its own folder first on ``sys.path``, so no path edits are needed (``shfit`` itself
is installed in the environment, ``pip install -e .``).

- `machine_facts()` / `finish_facts(facts)`: platform, CPU model and count, memory,
  Python/jax/numpy/mitsuba versions, backend and dtype, the git commit (``git``) and
  whether the measured code differed from it (``dirty``, ``modified``), the command line,
  and the load average at the start (and, from `finish_facts`, at the end). Every
  results JSON carries it as its top-level ``machine`` object (`experiments/report.py`
  flags results that are dirty, or older than the code they measure).
- `results_path(name, quick)`: ``experiments/results/<name>.json``, or
  ``<name>_quick.json`` for a ``--quick`` run (git-ignored), so a smoke run never
  overwrites a committed result.
- `write_json(path, obj)` / `write_text(path, text)` / `save_figure(fig, path)`: atomic
  (`shfit.io.volumes.atomic_write`); JSON through `shfit.app.cache.to_json` (arrays as lists,
  non-finite floats as null).
- `timed(fn, repeats)`: a first call (compile + run; compile time from JAX's own compile
  events, `shfit.app.run.timed`), then ``repeats`` compiled calls: a `Timing` with
  their median and min-max spread. `REPEATS` (5) unless a script says otherwise.
- `image_error(img, ref)`: `shfit.core.metrics.image_error` (rel. MSE, PSNR, HDR-FLIP of the
  image clamped at zero, negative fraction and minimum).
- `BenchScene`: a config's `shfit.app.run.RunSetup` with a timing camera and an error
  camera; `reference_at`, `exact_images`.
- `gather_limit`, `bench_transfer`, `bench_dense`: density lookups per second of the
  visibility march and the dense builds against the machine's random-gather rate.
- `equal_error(front, flip)`: a dense front's cost at a field's FLIP, interpolated
  log-log, and whether the field is bracketed by the grids run (`BRACKETS`);
  `spearman`: rank correlation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import importlib.metadata
import io
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from shfit.app.cache import format_bytes as fmt_bytes  # noqa: F401 - the one byte format, for the benches
from shfit.app.cache import to_json
from shfit.app.run import RunSetup
from shfit.app.run import timed as _first_call
from shfit.core import metrics as metrics
from shfit.core.sh import sphere_rule
from shfit.fields import dense as dense
from shfit.fields.base import Exact
from shfit.io.volumes import atomic_write
from shfit.render import image as render
from shfit.sampling import place_samples
from shfit.transport import visibility as vis

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
#: The real Disney cloud (1/16 resolution), never committed; scripts skip it when absent.
WDAS = ROOT / ".." / "shared" / "data" / "wdas_cloud_sixteenth.vdb"
#: OpenVDB's sample smoke plume (Houdini, half floats, 111x222x112), never committed;
#: scripts skip it when absent (`smoke_overrides` loads it through the Disney config).
SMOKE = ROOT / ".." / "shared" / "data" / "smoke1.vdb"
#: Compiled calls timed after the first (compile) call, unless a script says otherwise.
REPEATS = 5
#: The targets of issue 7 (each a measured ratio; bench_paper and bench_speed_error).
TARGETS = dict(storage_ratio=1000.0, precompute_vs_naive=50.0, precompute_vs_sweep=10.0,
               render_vs_dense=4.0, render_vs_bare_max=1.25, flip_vs_exact_max=2.0,
               relight_vs_mitsuba=100.0)
#: Issue 11's targets for fitted fields (bench_paper and bench_speed_error): at FLIP <=
#: ``flip_at``, storage >= ``storage_ratio`` x less than the dense grid of equal FLIP,
#: precompute <= ``precompute_vs_dense_max`` x its swept build, best FLIP <=
#: ``flip_vs_exact_max`` x exact SH's, a Tucker render <= ``render_vs_bare_max`` x the
#: bare march.
FIELD_TARGETS = dict(flip_at=0.010, storage_ratio=20.0, flip_vs_exact_max=1.5,
                     precompute_vs_dense_max=1.5, render_vs_bare_max=1.25)
#: Tucker fields (float16 storage): ranks ``[r_x, r_y, r_z, r_sh]`` and the swept grid
#: they factorise (nodes on the long axis); from samples, the grid of their factors.
TUCKER_DTYPE = "float16"
TUCKER_RANKS = ((8, 8, 8, 6), (12, 12, 12, 8))
TUCKER_RANKS_QUICK = ((6, 6, 6, 4),)
TUCKER_GRID, TUCKER_GRID_QUICK = 64, 16
TUCKER_SAMPLE_GRID, TUCKER_SAMPLE_GRID_QUICK = 32, 12


# --------------------------------------------------------------------------------------
# Machine facts


def _git(*args) -> str:
    return subprocess.run(("git", *args), cwd=ROOT, capture_output=True, text=True,
                          timeout=10).stdout.strip()


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


#: The code a benchmark measures: ``dirty`` is true when any of it differs from the
#: commit ``git`` (tracked changes or untracked files; the results folder excluded).
MEASURED_PATHS = ("shfit", "experiments", "configs", "pyproject.toml",
                  ":(exclude)experiments/results")


def machine_facts() -> dict:
    """Machine, software, source and load facts, taken at the start of a run: ``git`` is
    the commit (HEAD), ``dirty`` whether `MEASURED_PATHS` differ from it (``modified``:
    their ``git status --porcelain`` lines), ``command`` the command line."""
    cpu = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    mem = None
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = round(int(line.split()[1]) / 2**20, 1)
    head, modified = None, None
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        head = _git("rev-parse", "HEAD") or None
        modified = _git("status", "--porcelain", "--", *MEASURED_PATHS).splitlines()
    return dict(platform=platform.platform(), cpu=cpu, cpus=os.cpu_count(), mem_gib=mem,
                git=head, dirty=None if modified is None else bool(modified),
                modified=modified,
                command=" ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
                python=platform.python_version(), jax=jax.__version__,
                numpy=np.__version__, mitsuba=_version("mitsuba"),
                backend=jax.default_backend(), dtype=str(jnp.zeros(()).dtype),
                loadavg_start=list(os.getloadavg()),
                started=datetime.datetime.now().isoformat(timespec="seconds"))


def finish_facts(facts: dict) -> dict:
    """``facts`` with the load average and time at the end (call before each write; the
    last call's figures stand)."""
    facts["loadavg_end"] = list(os.getloadavg())
    facts["finished"] = datetime.datetime.now().isoformat(timespec="seconds")
    return facts


# --------------------------------------------------------------------------------------
# Result files


def device_tag() -> str:
    """``""`` on the CPU; on an accelerator ``_<device kind>`` (``_nvidia_h100_80gb_hbm3``:
    letters, digits and ``_``), so a GPU's results never overwrite the CPU's."""
    if jax.default_backend() == "cpu":
        return ""
    kind = getattr(jax.devices()[0], "device_kind", jax.default_backend())
    return "_" + "".join(c if c.isalnum() else "_" for c in str(kind).lower()).strip("_")


def results_path(name: str, quick: bool, suffix: str = ".json") -> Path:
    """Where a script's results go: ``<name>_quick`` for a smoke run (git-ignored), with
    `device_tag` appended on an accelerator (issue 13: a GPU's results are separate
    files, named by device)."""
    return RESULTS / f"{name}{device_tag()}{'_quick' if quick else ''}{suffix}"


def write_json(path, obj) -> None:
    """Atomic JSON write (arrays as lists, non-finite floats as null)."""
    atomic_write(Path(path), to_json(obj) + "\n")


def write_text(path, text: str) -> None:
    atomic_write(Path(path), text)


def save_figure(fig, path, **savefig_kw) -> Path:
    """A matplotlib figure as PNG, written atomically; the figure is closed."""
    import matplotlib.pyplot as plt  # matplotlib is slow to import; plots only

    buf = io.BytesIO()
    fig.savefig(buf, format="png", **savefig_kw)
    plt.close(fig)
    atomic_write(Path(path), buf.getvalue())
    return Path(path)


def log(*a):
    print(*a, flush=True)


# --------------------------------------------------------------------------------------
# Timing


def _block(x):
    return jax.tree_util.tree_map(
        lambda a: a.block_until_ready() if isinstance(a, jax.Array) else a, x)


@dataclasses.dataclass(frozen=True)
class Timing:
    """A first (compile) call and ``runs``, the seconds of the compiled calls after it.

    ``compile_s`` is JAX's compile events during the first call; ``first_s`` the whole
    first call. With no repeats, the run time is the first call less ``compile_s``.
    """

    result: Any
    compile_s: float
    first_s: float
    runs: tuple[float, ...]

    @property
    def median_s(self) -> float:
        if not self.runs:
            return max(self.first_s - self.compile_s, 0.0)
        return statistics.median(self.runs)

    @property
    def min_s(self) -> float:
        return min(self.runs) if self.runs else self.median_s

    @property
    def max_s(self) -> float:
        return max(self.runs) if self.runs else self.median_s

    def record(self, key: str = "run_s") -> dict:
        """``{key: median, key_min, key_max, compile_s, repeats}`` for a results row."""
        stem = key[:-2] if key.endswith("_s") else key
        return {key: self.median_s, f"{stem}_min_s": self.min_s, f"{stem}_max_s": self.max_s,
                "compile_s": self.compile_s, "repeats": len(self.runs)}


def timed(fn, repeats: int = REPEATS) -> Timing:
    """Call ``fn`` once (compile), then ``repeats`` more times, each blocked until ready."""
    out, run0, compile_s = _first_call(fn, repeat=False)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = _block(fn())
        runs.append(time.perf_counter() - t0)
    return Timing(out, compile_s, run0 + compile_s, tuple(runs))


def interleaved(fns: dict, repeats: int = REPEATS) -> dict[str, Timing]:
    """`timed` for several functions, their repeats round-robin (a burst of load on a
    shared machine then hits every one of them)."""
    first = {k: _first_call(fn, repeat=False) for k, fn in fns.items()}
    runs = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            _block(fn())
            runs[k].append(time.perf_counter() - t0)
    return {k: Timing(first[k][0], first[k][2], first[k][1] + first[k][2], tuple(runs[k]))
            for k in fns}


# --------------------------------------------------------------------------------------
# Errors and formatting


def image_error(img, ref) -> dict:
    """`shfit.core.metrics.image_error` of ``img`` against ``ref`` (without the FLIP map)."""
    return metrics.image_error(img, ref)[0]


def fnum(x, spec=".3g", none="-") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return none
    return format(x, spec)


def ratio(a, b):
    if a is None or b is None or b == 0:
        return None
    return float(a) / float(b)


# --------------------------------------------------------------------------------------
# A config's scene with two cameras (bench_paper, bench_speed_error)


class BenchScene:
    """A config's `RunSetup` (scene, light, steps, occupancy) with a timing camera of
    ``size`` and an error camera of ``error_size`` pixels square (same view)."""

    def __init__(self, cfg, size: int, error_size: int):
        self.setup = setup = RunSetup.from_config(cfg, probes=False)
        self.cfg = cfg
        self.scene = setup.scene
        self.name = setup.scene.name
        self.volume = setup.volume
        self.env = setup.env
        c = setup.camera
        self.cam = render.Camera(c.origin, c.target, fov=c.fov, width=size, height=size)
        self.cam_err = render.Camera(c.origin, c.target, fov=c.fov, width=error_size,
                                     height=error_size)
        self.bands = setup.bands
        self.light_sh = setup.light_sh
        self.vstep = setup.vis_step
        self.rstep = setup.render_step
        self.tkw = setup.transfer_kw
        self.occ = setup.occupancy
        self.rkw = setup.render_kw

    def facts(self) -> dict:
        v = self.volume
        return dict(name=self.name, shape=list(v.shape),
                    occupied_fraction=float(v.occupied_fraction()),
                    sigma_scale=float(v.sigma_scale), bands=self.bands,
                    directions=self.cfg.visibility.directions,
                    reference_directions=self.cfg.render.reference_directions,
                    size=[self.cam.width, self.cam.height],
                    error_size=[self.cam_err.width, self.cam_err.height],
                    lighting="the config's environment map, isotropic phase"
                    + ("; its direct sun and phase_g are not used (the paper's case)"
                       if self.setup.sun is not None or self.setup.phase_g else ""))

    def samples(self, count: int, seed: int = 0, strategy: str | None = None):
        sc = self.cfg.sampling
        strategy = strategy or sc.strategy
        kw = {}
        if strategy == "isosurface":
            kw = dict(threshold=sc.threshold, inside_fraction=sc.inside_fraction,
                      outside_fraction=sc.outside_fraction)
        return place_samples(strategy, self.volume, count, seed=seed, scene=self.scene, **kw)

    def render_timed(self, field, light_sh=None, env=None, repeats: int = REPEATS) -> Timing:
        """`render_image` at the timing size, `timed`."""
        l = self.light_sh if light_sh is None else light_sh
        bg = self.env if env is None else env
        return timed(lambda: render.render_image(self.volume, field, l, self.cam,
                                                 background=bg, **self.rkw), repeats)

    def error_images(self, field):
        """`TransferImages` at the error size (relight them for any light)."""
        return render.transfer_images(self.volume, field, self.cam_err, **self.rkw)


def smoke_overrides(resolution: int) -> list[str]:
    """Overrides of ``configs/wdas_cloud.toml`` (y-up file scene, normalised box, sky and
    direct sun, g = 0.6) that load `SMOKE` instead, resampled to ``resolution`` voxels on
    its long (vertical) axis. The plume's density runs to 5.7; ``sigma_scale`` 16 (the
    Disney cloud's) gives it an optical depth of about 0.4 through the median column seen
    from the front and 11 through the densest (measured at 64 voxels)."""
    return [f"scene.path={json.dumps(str(SMOKE.resolve()))}",
            f"scene.resolution={int(resolution)}", "scene.sigma_scale=16.0"]


def reference_at(sc: BenchScene, env=None, cam=None) -> Timing:
    """The reference render (run once: hundreds of shadow rays per sample)."""
    env = sc.env if env is None else env
    cam = sc.cam_err if cam is None else cam
    return timed(lambda: render.render_reference(
        sc.volume, env, cam, directions=sc.cfg.render.reference_directions,
        shadow_step=sc.vstep, **sc.rkw), repeats=0)


def exact_images(sc: BenchScene, bands: int | None = None, cam=None) -> Timing:
    """Exact-SH transfer images (run once, as `reference_at`)."""
    bands = sc.bands if bands is None else bands
    cam = sc.cam_err if cam is None else cam
    field = Exact(sc.volume, bands, sc.cfg.visibility.directions, sc.vstep)
    return timed(lambda: render.transfer_images(sc.volume, field, cam, **sc.rkw), repeats=0)


# --------------------------------------------------------------------------------------
# Visibility throughput (bench_visibility, bench_speed_error)


def gather_limit(n_elems: int, repeats: int = REPEATS, R: int = 65536, S: int = 64) -> float:
    """Random scalar gathers per second (millions) from a float32 array of ``n_elems``:
    a jitted loop of ``S`` rounds of ``R`` gathers, the median of ``repeats`` calls."""
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.random(n_elems, np.float32))
    idx = jnp.asarray(rng.integers(0, n_elems, R), jnp.int32)

    @jax.jit
    def loop(a, idx):
        def body(j, acc):
            i = (idx + j * 7919) % n_elems
            return acc + a.at[i].get(mode="promise_in_bounds")
        return jax.lax.fori_loop(0, S, body, jnp.zeros(R, jnp.float32))

    return R * S / timed(lambda: loop(a, idx), repeats).median_s / 1e6


def cloud_points(vol, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points uniform in the volume's box."""
    rng = np.random.default_rng(seed)
    return rng.uniform(np.asarray(vol.bbox_min), np.asarray(vol.bbox_max), (n, 3))


def _full_steps(vol, step: float) -> int:
    """Steps of a fixed-trip march across the box diagonal (the naive march's count)."""
    diag = float(np.linalg.norm(np.asarray(vol.bbox_max, float) - np.asarray(vol.bbox_min,
                                                                            float)))
    return max(1, math.ceil(diag / step))


def bench_transfer(vol, n_points: int, dtype: str, repeats: int = REPEATS,
                   directions: int = 256, bands: int = 4) -> dict:
    """`transfer_at` at ``n_points`` box points: lookups per second."""
    if dtype == "float64":
        vol = vol.replace(density=jnp.asarray(vol.density, jnp.float64))
    pts = jnp.asarray(cloud_points(vol, n_points), vol.density.dtype)
    dirs, _ = sphere_rule(directions)
    step = vis.default_step(vol)
    lookups = vis.count_lookups(vol, pts, dirs, step=step)
    full = n_points * directions * _full_steps(vol, step)
    t = timed(lambda: vis.transfer_at(vol, pts, bands, directions=directions), repeats)
    run = t.median_s
    return dict(method="transfer_at", shape=list(vol.shape), dtype=dtype, points=n_points,
                directions=directions, bands=bands, lookups=lookups, full_steps=full,
                **t.record("run_s"), Mlookups_per_s=lookups / run / 1e6,
                full_steps_Mps=full / run / 1e6)


def bench_dense(vol, res, method: str, dtype: str, repeats: int = REPEATS,
                directions: int = 256, bands: int = 4, sample: int | None = None) -> dict:
    """Time one dense-grid build. With ``sample`` (naive only), time `transfer_at` on
    that many random grid nodes and extrapolate to the whole grid by the lookup count
    (the naive build is `transfer_at` over the nodes, so its rate is the same)."""
    if dtype == "float64":
        vol = vol.replace(density=jnp.asarray(vol.density, jnp.float64))
    res = tuple(res)
    dirs, _ = sphere_rule(directions)
    step = vis.default_step(vol)
    g = np.asarray(dense.grid_points(vol, res)).reshape(-1, 3)
    march = vis.count_lookups(vol, g, dirs, step=step)
    extrapolated, scale = False, 1.0
    if method == "naive" and sample is not None and sample < len(g):
        sub = g[np.random.default_rng(5).choice(len(g), sample, replace=False)]
        sub = jnp.asarray(sub, vol.density.dtype)
        t = timed(lambda: vis.transfer_at(vol, sub, bands, directions=directions), repeats)
        scale = march / vis.count_lookups(vol, sub, dirs, step=step)
        lookups, extrapolated = march, True
    elif method == "naive":
        t = timed(lambda: dense.dense_grid_naive(vol, res, bands, directions=directions),
                  repeats)
        lookups = march
    else:
        t = timed(lambda: dense.dense_grid_sweep(vol, res, bands, directions=directions),
                  repeats)
        lookups = dense.sweep_lookups(vol, res, directions=directions, step=step)
    run = t.median_s * scale
    return dict(method=f"dense_{method}", shape=list(vol.shape), grid=list(res), dtype=dtype,
                directions=directions, bands=bands, lookups=lookups, run_s=run,
                run_min_s=t.min_s * scale, run_max_s=t.max_s * scale,
                compile_s=t.compile_s, repeats=len(t.runs),
                Mlookups_per_s=lookups / run / 1e6, march_equiv_Mps=march / run / 1e6,
                extrapolated=extrapolated)


# --------------------------------------------------------------------------------------
# Equal error: log-log interpolation (bench_paper, bench_speed_error, bench_vs_mitsuba)


def loglog_at(x0: float, y0: float, x1: float, y1: float, y: float) -> float:
    """The ``x`` where the line through ``(x0, y0)``, ``(x1, y1)`` in log-log reaches
    ``y`` (all positive; ``y0 != y1``)."""
    t = (math.log(y) - math.log(y0)) / (math.log(y1) - math.log(y0))
    return math.exp(math.log(x0) + t * (math.log(x1) - math.log(x0)))


def first_crossing(points, target: float):
    """``points`` ``[(x, y), ...]`` sorted by ``x`` (cost; ``y`` an error that falls as
    ``x`` grows): the ``x`` where ``y`` first reaches ``target``, interpolated log-log
    between the bracketing pair, and that pair's indices. ``(x0, (None, 0))`` when the
    first point already reaches it; ``(None, None)`` when none does."""
    for i, (x, y) in enumerate(points):
        if y <= target:
            if i == 0:
                return float(x), (None, 0)
            xp, yp = points[i - 1]
            if yp == y:
                return float(x), (i - 1, i)
            return loglog_at(xp, yp, x, y, target), (i - 1, i)
    return None, None


#: Where a field's FLIP sits on a dense front (`equal_error`): between two grids run
#: (``inside``: the equal-error cost is interpolated), no better than the cheapest grid
#: (``coarser``: the cheapest grid's cost is an upper bound on the equal-error one), or
#: better than every grid (``finer``: the best grid's cost is a lower bound).
BRACKETS = ("inside", "coarser", "finer")


def equal_error(front, flip: float) -> dict:
    """The dense front's cost at ``flip``: ``front`` ``[(cost, flip), ...]`` of the dense
    grids run (any order; sorted by cost here), interpolated log-log between the first
    bracketing pair (`first_crossing`). Returns ``dense_at`` (the cost, or the bound),
    ``bracket`` (one of `BRACKETS`) and the bracketing costs ``pair``."""
    pts = sorted((float(c), float(f)) for c, f in front if c is not None and c > 0)
    if not pts:
        return dict(dense_at=None, bracket=None, pair=None)
    x, pair = first_crossing(pts, flip)
    if pair is None:  # better than every grid: the cheapest grid of least error bounds it
        best = min(pts, key=lambda p: (p[1], p[0]))
        return dict(dense_at=best[0], bracket="finer", pair=None)
    if pair[0] is None:  # the cheapest grid already reaches it
        return dict(dense_at=x, bracket="coarser", pair=[pts[0][0], pts[0][0]])
    return dict(dense_at=x, bracket="inside", pair=[pts[pair[0]][0], pts[pair[1]][0]])


def spearman(a, b) -> float | None:
    """Spearman rank correlation (`scipy.stats.spearmanr`), None under 3 points."""
    from scipy.stats import spearmanr

    if len(a) < 3:
        return None
    return float(spearmanr(np.asarray(a, float), np.asarray(b, float)).statistic)


# --------------------------------------------------------------------------------------
# Mitsuba 3 at equal error (bench_vs_mitsuba, bench_speed_error)

#: The Mitsuba 3 samplers measured; the one reaching a FLIP with the fewest samples is
#: timed (`mitsuba_match`).
MITSUBA_SAMPLERS = ("independent", "stratified", "multijitter", "ldsampler")


def mitsuba_variant() -> str:
    from shfit.interop import mitsuba as sm

    return "llvm_ad_rgb" if sm.have_variant("llvm_ad_rgb") else "scalar_rgb"


def _realized_spp(mi, sampler: str, spp: int) -> int:
    """The samples per pixel ``sampler`` renders when asked for ``spp`` (stratified and
    ldsampler round up to a power-of-two square, multijitter to a product of two
    near-equal factors)."""
    s = mi.load_dict({"type": sampler, "sample_count": int(spp)})
    s.set_sample_count(int(spp))
    return int(s.sample_count())


def pixel_reference(volume, env, cam, supersample: int = 2, **kw) -> Timing:
    """`shfit.interop.mitsuba.pixel_average_reference` (our reference averaged over each pixel's
    footprint, Mitsuba's box filter: the truth Mitsuba's images are scored against), run
    once as `reference_at`."""
    from shfit.interop import mitsuba as sm

    return timed(lambda: sm.pixel_average_reference(volume, env, cam,
                                                    supersample=supersample, **kw),
                 repeats=0)


def _finite(img):
    """``img`` with non-finite values set to 0 (Mitsuba's stratified sampler returns a
    few NaN pixels at 1 spp), and how many there were (recorded beside the error)."""
    img = np.asarray(img)
    bad = int(np.sum(~np.isfinite(img)))
    return (np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0) if bad else img), bad


def mitsuba_sweep(volume, env, cam, ref_box, spps, *, variant: str | None = None,
                  samplers=MITSUBA_SAMPLERS, seed0: int = 0, **scene_kw) -> dict:
    """Mitsuba 3 renders of one scene at increasing spp, for each sampler: every image
    scored (`image_error`) against ``ref_box``, the pixel-averaged reference of the same
    camera (Mitsuba's film box-filters each pixel, so its truth is the pixel average; see
    `pixel_reference`). Scene load and a warm-up render (LLVM kernel compilation) are
    timed apart from the renders; each spp is rendered once untimed before the timed
    render (the kernels of the non-independent samplers depend on the sample count).
    ``scene_kw`` go to `shfit.interop.mitsuba.load_scene`."""
    from shfit.interop import mitsuba as sm

    variant = variant or mitsuba_variant()
    mi = sm.set_variant(variant)
    mi.set_log_level(mi.LogLevel.Error)  # the rounding of sample counts is recorded
    out = dict(variant=variant, size=[cam.width, cam.height],
               scored_against="pixel-averaged reference (box filter, as Mitsuba's film)",
               samplers={}, _scenes={})
    for si, sampler in enumerate(samplers):
        t0 = time.perf_counter()
        scene = sm.load_scene(volume, env, cam, spp=1, variant=variant, sampler=sampler,
                              **scene_kw)
        load_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        sm.render_mitsuba(volume, env, cam, spp=1, seed=seed0 + 999, variant=variant,
                          scene=scene)
        warm_s = time.perf_counter() - t0
        rows, seen = [], set()
        for i, spp in enumerate(spps):
            real = _realized_spp(mi, sampler, spp)
            if real in seen:
                continue
            seen.add(real)
            # An untimed render first: the LLVM kernels of all samplers but
            # ``independent`` depend on the sample count and compile on its first use.
            # Its image (another seed) is scored too: ``flip`` is the mean of both.
            img0 = sm.render_mitsuba(volume, env, cam, spp=real,
                                     seed=seed0 + 100 * si + 2 * i + 1, variant=variant,
                                     scene=scene)
            t0 = time.perf_counter()
            img = sm.render_mitsuba(volume, env, cam, spp=real,
                                    seed=seed0 + 100 * si + 2 * i, variant=variant,
                                    scene=scene)
            s = time.perf_counter() - t0
            (img, bad), (img0, bad0) = _finite(img), _finite(img0)
            e, e0 = image_error(img, ref_box), image_error(img0, ref_box)
            rows.append(dict(spp=real, render_s=s, image=e, image_untimed=e0,
                             flip=0.5 * (e["flip"] + e0["flip"]), nonfinite=bad + bad0))
        out["samplers"][sampler] = dict(load_s=load_s, warmup_s=warm_s, sweep=rows)
        out["_scenes"][sampler] = scene
        log(f"  mitsuba {sampler}: load {load_s:.2f} s; " + ", ".join(
            f"{r['spp']} spp {r['render_s']:.2f} s FLIP {r['flip']:.4f}"
            for r in rows))
    return out


def mitsuba_match(sweep: dict, volume, env, cam, ref_box, flip_target: float, *,
                  repeats: int = REPEATS, seed0: int = 5000, **scene_kw) -> dict:
    """Mitsuba at the FLIP ``flip_target`` (against ``ref_box``): for each sampler of
    ``sweep`` (`mitsuba_sweep`) the spp where its FLIP (mean of two seeds) first reaches the target,
    interpolated log-log between the bracketing spp of the sweep; the sampler needing
    the fewest samples (after its own rounding) is then timed at that spp, ``repeats``
    renders with distinct seeds (median, min-max), and the very images timed are scored.
    ``reached`` is whether their median FLIP is at most the target."""
    from shfit.interop import mitsuba as sm

    mi = sm.set_variant(sweep["variant"])
    per = {}
    for name, s in sweep["samplers"].items():
        pts = [(r["spp"], r["flip"]) for r in s["sweep"]]
        need, pair = first_crossing(pts, flip_target)
        entry = dict(spp_interp=need,
                     bracket=None if pair is None else
                     [None if pair[0] is None else pts[pair[0]][0], pts[pair[1]][0]])
        if need is not None:
            entry["spp"] = _realized_spp(mi, name, max(1, math.ceil(need - 1e-9)))
        per[name] = entry
    ok = {k: e for k, e in per.items() if e.get("spp") is not None}
    out = dict(flip_target=flip_target, per_sampler=per, variant=sweep["variant"])
    if not ok:
        top = max(r["spp"] for s in sweep["samplers"].values() for r in s["sweep"])
        out.update(reached=False, note=f"no sampler reached FLIP {flip_target:.4f} within"
                                      f" {top} spp")
        return out
    best = min(ok, key=lambda k: (ok[k]["spp"], ok[k]["spp_interp"]))
    spp = ok[best]["spp"]
    scene = sweep["_scenes"][best]
    sm.render_mitsuba(volume, env, cam, spp=spp, seed=seed0 - 1, variant=sweep["variant"],
                      scene=scene)  # untimed: the sampler's kernel for this spp compiles
    times, flips, nonfinite = [], [], 0
    for i in range(max(1, repeats)):
        t0 = time.perf_counter()
        img = sm.render_mitsuba(volume, env, cam, spp=spp, seed=seed0 + i,
                                variant=sweep["variant"], scene=scene)
        times.append(time.perf_counter() - t0)
        img, bad = _finite(img)
        nonfinite += bad
        flips.append(image_error(img, ref_box)["flip"])
    out.update(sampler=best, spp=spp, spp_interp=ok[best]["spp_interp"],
               render_s=statistics.median(times), render_min_s=min(times),
               render_max_s=max(times), repeats=len(times),
               load_s=sweep["samplers"][best]["load_s"],
               timed_flips=flips, timed_flip=statistics.median(flips),
               nonfinite=nonfinite,
               reached=bool(statistics.median(flips) <= flip_target))
    log(f"  mitsuba at FLIP {flip_target:.4f}: {best} {spp} spp (interp "
        f"{ok[best]['spp_interp']:.1f}), render {out['render_s']:.3f} s, timed FLIP "
        f"{out['timed_flip']:.4f}")
    return out


def public_sweep(sweep: dict) -> dict:
    """``sweep`` without its Mitsuba scene objects (for the JSON)."""
    return {k: v for k, v in sweep.items() if not k.startswith("_")}


# --------------------------------------------------------------------------------------
# Pareto fronts: error against a cost (bench_paper; the style of bench_speed_error's)

#: A colour per model of the front plots.
MODEL_COLORS = dict(global_="tab:blue", local="tab:green", mls="tab:purple",
                    dense="tab:red", tucker="tab:brown", tucker_samples="tab:olive")


def front_panel(ax, points, xkey: str, *, ykey: str = "flip", floor: float | None = None,
                floor_label: str = "exact SH") -> None:
    """Draw error against ``xkey`` on ``ax`` (log-log) for ``points``: dicts with
    ``model`` (``"dense"`` for the dense grids), ``xkey``, the error (``ykey``, or
    ``image.flip``), and optionally ``weights`` (not ``"none"``: drawn hollow) and
    ``paper_placement`` (true: a triangle). The dense grids are joined by a line (the
    dense front, by cost), the Pareto front of every point is a step line
    (`shfit.app.plots.pareto_front`) and ``floor`` a dashed horizontal line. Points without
    a positive cost or an error are left out."""
    from shfit.app.plots import pareto_front

    def err(p):
        return p.get(ykey, (p.get("image") or {}).get("flip"))

    pts = [p for p in points if (p.get(xkey) or 0) > 0 and err(p) is not None]
    for model in dict.fromkeys(p["model"] for p in pts if p["model"] != "dense"):
        c = MODEL_COLORS.get("global_" if model == "global" else model, "tab:gray")
        for weighted in (False, True):
            for iso in (False, True):
                sel = [p for p in pts if p["model"] == model
                       and (p.get("weights", "none") != "none") == weighted
                       and bool(p.get("paper_placement")) == iso]
                if sel:
                    ax.scatter([p[xkey] for p in sel], [err(p) for p in sel], s=24,
                               alpha=0.85, marker="^" if iso else "o",
                               facecolors="none" if weighted else c, edgecolors=c,
                               label=model + (" weighted" if weighted else "")
                               + (" (paper placement)" if iso else ""))
    dense = sorted((p[xkey], err(p)) for p in pts if p["model"] == "dense")
    if dense:
        x, y = zip(*dense, strict=True)
        ax.plot(x, y, "s-", ms=4, lw=1, color=MODEL_COLORS["dense"], label="dense grids")
    if pts:
        xs = np.array([p[xkey] for p in pts], float)
        ys = np.array([err(p) for p in pts], float)
        f = pareto_front(xs, ys)
        ax.step(xs[f], ys[f], where="post", color="orange", lw=1.5,
                label="Pareto front (all fields)")
    if floor is not None:
        ax.axhline(floor, color="k", ls="--", lw=1, label=floor_label)
    from matplotlib.ticker import NullFormatter

    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.xaxis.set_minor_formatter(NullFormatter())  # decades only: minor labels overlap
    ax.grid(True, which="both", alpha=0.3)
