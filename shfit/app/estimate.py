"""A run's peak memory and time, estimated before its work (`estimate_run`), and the
refusal of a run that cannot fit (`check_memory`).

`shfit.app.run.run_experiment` estimates twice: before the first stage from the config
alone (a procedural scene's shape is its ``[scene] resolution``; the occupied voxels
are not known yet and count as none, so this estimate is a lower bound of the second
and refuses only what cannot fit at any occupancy: a 1024^3 cloud's density and its
generator's temporaries, say), and again right after the scene stage, before the
probes, from the volume itself (its shape and occupied voxels; a file's shape is known
only once it is loaded: OpenVDB has no dense shape without decoding its leaves). Either
estimate above the memory available raises `shfit.app.run.ExperimentError` (the CLI
exits 2 with one line naming the estimate, the memory available and the config keys
that lower it). ``metrics.json`` ``estimate`` records the second beside the measured
``stages``.

The model (docs/design.md, "metrics.json"), per stage in the order the run runs them:
``peak_i = base + sum_{j<i} (fixed_j + kept_j) + fixed_i + transient_i`` where

- ``base`` is the resident memory when the run starts (the Python process with JAX
  imported: 190 MB measured; the RSS now where it can be read);
- ``fixed_j`` is what a stage adds whatever the scene's size and stays resident: JAX's
  compiled programs and runtime buffers, 15-310 MB a stage (`FIXED_BYTES`, the largest
  increment measured over the calibration runs, module constants below);
- ``transient_i`` the stage's own arrays at their largest and ``kept_j`` what a stage
  leaves resident (its output), both sums of the arrays the stage allocates: the
  density and its float32 copies (``D = 4 x voxels`` bytes), the probability table of
  density-proportional sampling (float64, ``8 D``), the camera samples a march packs
  (``bytes per sample x pixels x steps``), the dense and multiple-scattering grids
  (``nodes x K x 4 x`` the sweep's accumulators), the Tucker grid
  (``grid_resolution^3 x K x 4 x`` its HOSVD copies), the local and octree cells'
  occupancy marks (bytes per occupied voxel), the transfer images of the viewer.

The estimate is the model times `MARGIN` (an upper bound: checked against the measured
peaks of the calibration runs in tests/app/test_estimate.py, and at most 3x above them).
Seconds are rough (a factor of 2 either way): a compile constant per stage plus its
trilinear lookups (march steps x directions x points) at the rate measured on the
2-core CPU of the calibration runs (`LOOKUPS_PER_S`).

Calibration (2-core AMD EPYC, float32, ``shfit run configs/default.toml`` with the
procedural sphere cloud at 32, 64 and 96 voxels with the default methods and three
bounces, and at 32, 64, 96, 128, 192 and 256 voxels with the reference, dense, global,
local and Tucker at 64x64 pixels, 128 reference directions, single scattering): see the
constants' comments. Other stages' arrays (exact SH's, the octree's, MLS's) follow the
same rules, with ``FIXED_BYTES["fit"]`` for a fitted model not measured.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from shfit.app.cache import format_bytes
from shfit.app.config import Config
from shfit.app.memory import available_bytes, rss_bytes
from shfit.app.models import MODELS
from shfit.fields.multiscatter import OD_CACHE_BYTES

__all__ = ["StageEstimate", "Estimate", "estimate_run", "check_memory", "MARGIN"]

MB = 1_000_000

#: The estimate is the modelled peak times this: the calibration runs' measured stage
#: peaks were 0.69-0.97 of the model (the highest: the scene stage at 32^3-256^3), and
#: the size terms are fitted to a few sizes only; 1.25 puts every measured stage peak
#: at 0.55-0.78 of the estimate (estimate 1.3-1.8x the measured peak).
MARGIN = 1.25

#: The resident memory of a process with shfit and JAX imported, before any stage (the
#: scene stage's start RSS in every calibration run: 186 MB), where ``/proc`` is absent.
BASE_BYTES = 200 * MB

#: What each stage adds whatever the scene's size (compiled programs, JAX runtime): the
#: largest increment (peak less the RSS at the stage's start) measured at 32^3 and 64^3,
#: where the arrays are a few MB, rounded up. A fitted model not measured takes
#: ``"fit"``.
FIXED_BYTES = {"scene": 60 * MB, "probes": 250 * MB, "multiple scattering": 240 * MB,
               "reference": 190 * MB, "exact_sh": 100 * MB, "dense": 190 * MB,
               "samples": 10 * MB, "fit global": 140 * MB, "fit local": 170 * MB,
               "fit tucker": 310 * MB, "fit": 250 * MB, "write": 25 * MB,
               "viewer": 60 * MB}

#: What each stage leaves resident whatever the size (``fixed_j`` less the part freed
#: when the stage ends: the compiler's own working memory); measured as the next stage's
#: start RSS less this stage's start, largest over the calibration runs.
KEPT_FIXED_BYTES = {"samples": 5 * MB, "fit global": 110 * MB}

#: Bytes per camera sample a march packs (positions, weights, pixel index, in float32
#: and int32, and the shading's per-sample values): 64 B measured, 60 B at 128^3.
BYTES_PER_CAMERA_SAMPLE = 96

#: Copies of the density a stage holds while it runs (float32, ``D`` bytes each): the
#: padded flat copy the march and sweep read, the device copy, a stage's own resample.
DENSITY_COPIES = {"scene": 4, "probes": 3, "multiple scattering": 2, "reference": 2,
                  "exact_sh": 2, "dense": 2, "samples": 2, "fit": 2, "viewer": 1}

#: Density-proportional sampling's table (`shfit.sampling.density_samples`, the probes
#: and ``[sampling] strategy = "density"``): one bool per voxel and, per occupied
#: voxel, its int64 index and float64 weight / CDF (24 B), with the density's own
#: float64 read of them: 40 B per occupied voxel.
SAMPLING_BYTES_PER_VOXEL = 1
SAMPLING_BYTES_PER_OCCUPIED = 40

#: Bytes per occupied voxel of the local and octree fits' cell marking (2.6-2.8 B
#: measured in tests/fields/test_memory.py, here with the occupancy mask and the
#: voxel-level reads of the fit's weights).
LOCAL_BYTES_PER_OCCUPIED = 16

#: The dense sweep's and the bounces' working copies of a node grid (the SH grid being
#: accumulated, one direction's optical depth and transmittance, the output).
GRID_COPIES = 4

#: The Tucker fit's copies of its swept grid (the grid, the HOSVD's Gram matrices'
#: unfoldings and the ALS residual).
TUCKER_GRID_COPIES = 6

#: Trilinear lookups a second on the 2-core CPU of the calibration runs (the reference
#: and dense stages at 128^3-192^3: 2-4e8 /s; the lower is used), and the slower
#: stages' own rates: the bounce sweeps (2.5e8 lookups in 30 s at 64^3) and the Tucker
#: grid's sweep and ALS (1.4e8 in 11 s at 128^3).
LOOKUPS_PER_S = 2.0e8
STAGE_LOOKUPS_PER_S = {"multiple scattering": 1.0e7, "fit tucker": 1.0e7}

#: The local and octree fits' seconds per occupied voxel (cell marking, weights):
#: 20.8 s at 256^3 (3.1 M occupied voxels, 6.7e-6 s each, the compile included).
SECONDS_PER_OCCUPIED = {"fit local": 8e-6, "fit octree": 8e-6}

#: Compile and fixed seconds per stage (the 32^3 calibration runs' stage times, the
#: persistent compilation cache cold), rough.
FIXED_SECONDS = {"scene": 0.2, "probes": 3.0, "multiple scattering": 6.0,
                 "reference": 5.0, "exact_sh": 5.0, "dense": 6.0, "samples": 0.3,
                 "fit global": 4.0, "fit local": 10.0, "fit tucker": 15.0, "fit": 10.0,
                 "write": 1.0, "viewer": 2.0}

#: ``bounces = "all"``: the Krylov basis held at most (`shfit.fields.msolve`'s GMRES
#: restart) and the sweeps a converged solve takes per grid, about (measured on the
#: default scene: 8 to the residual 1e-3, experiments/results/bench_bounces.md).
GMRES_RESTART = 20
MS_SWEEPS_ALL = 12

#: Which config keys lower each stage's size-dependent memory (the refusal names those
#: of the stages that dominate).
_KEYS = {"scene": ("[scene] resolution",),
         "probes": ("[scene] resolution",),
         "multiple scattering": ("[render] ms_resolution", "[render] bounces"),
         "reference": ("[camera] width/height", "[render] step",
                       "[render] reference_directions"),
         "exact_sh": ("[camera] width/height", "[render] step"),
         "dense": ("[dense] resolution",),
         "samples": ("[scene] resolution", "[sampling] strategy"),
         "fit tucker": ("[fit] grid_resolution",),
         "fit local": ("[scene] resolution", "[fit] cells"),
         "fit octree": ("[scene] resolution", "[fit] octree_max_cells"),
         "write": ("[camera] width/height",),
         "viewer": ("[camera] width/height", "[output] viewer")}


@dataclasses.dataclass(frozen=True)
class StageEstimate:
    """One stage: its estimated ``peak_rss_bytes`` (the process's, margin included),
    ``seconds``, and ``own_bytes`` (its size-dependent arrays, transient and kept)."""

    name: str
    peak_rss_bytes: int
    seconds: float
    own_bytes: int


@dataclasses.dataclass(frozen=True)
class Estimate:
    """A run's estimate (`estimate_run`): ``stages`` in run order, ``peak_rss_bytes``
    (their maximum), ``seconds`` (their sum), ``occupied_voxels`` (None: not known yet,
    counted as none), ``shape`` the volume's voxels and ``base_bytes`` the RSS it
    starts from."""

    stages: tuple[StageEstimate, ...]
    shape: tuple[int, int, int]
    occupied_voxels: int | None
    base_bytes: int

    @property
    def peak_rss_bytes(self) -> int:
        return max((s.peak_rss_bytes for s in self.stages), default=self.base_bytes)

    @property
    def seconds(self) -> float:
        return float(sum(s.seconds for s in self.stages))

    def dominant(self, n: int = 3) -> list[StageEstimate]:
        """The ``n`` stages with the largest size-dependent arrays (largest first)."""
        return sorted(self.stages, key=lambda s: -s.own_bytes)[:n]

    def keys(self) -> list[str]:
        """The config keys that lower the dominant stages' memory, most effective first."""
        out: list[str] = []
        for s in self.dominant():
            for k in _KEYS.get(s.name, ("[scene] resolution",)):
                if k not in out:
                    out.append(k)
        # the scene's voxels size every stage's density copies
        return out if "[scene] resolution" in out else out + ["[scene] resolution"]

    def to_json(self) -> dict:
        """``metrics.json`` ``estimate``: ``peak_rss_bytes``, ``seconds``, ``margin``
        and ``stages.<name>`` ``{peak_rss_bytes, seconds}``."""
        return dict(peak_rss_bytes=self.peak_rss_bytes, seconds=self.seconds,
                    margin=MARGIN, base_bytes=self.base_bytes,
                    occupied_voxels=self.occupied_voxels,
                    stages={s.name: dict(peak_rss_bytes=s.peak_rss_bytes,
                                         seconds=s.seconds) for s in self.stages})

    def summary(self) -> str:
        """One line: the estimated peak, the largest stages' and the time."""
        top = ", ".join(f"{s.name} {format_bytes(s.own_bytes)}" for s in self.dominant()
                        if s.own_bytes >= MB)
        return (f"estimated peak {format_bytes(self.peak_rss_bytes)}"
                + (f" (largest arrays: {top})" if top else "")
                + f", about {_fmt_seconds(self.seconds)}: "
                + ", ".join(f"{s.name} {_fmt_seconds(s.seconds)}" for s in self.stages
                            if s.seconds >= 1.0))


def _fmt_seconds(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def _shape_of(cfg: Config, volume) -> tuple[int, int, int] | None:
    if volume is not None:
        return tuple(int(v) for v in volume.shape)
    res = cfg.scene.resolution
    if cfg.scene.kind == "file":
        return None
    return (int(res),) * 3 if isinstance(res, int) else tuple(int(r) for r in res)


def _scaled(res, shape) -> tuple[int, int, int]:
    """An int resolution along the longest axis scaled to ``shape`` (>= 2 per axis), as
    `shfit.app.run.dense_resolution` and the Tucker grid do; a triple as given."""
    if isinstance(res, tuple):
        return tuple(int(r) for r in res)
    s = np.asarray(shape, float)
    return tuple(max(2, int(round(v * res / s.max()))) for v in s)


def _stage_model(name: str, cfg: Config, shape, occupied: int) -> tuple[int, int, float]:
    """``(transient, kept, lookups)`` of one stage: its size-dependent bytes at their
    largest, what it leaves resident, and its trilinear lookups (for the time)."""
    N = int(np.prod(shape))
    D = 4 * N
    n_long = max(shape)
    K = cfg.sh.bands ** 2
    P = cfg.camera.width * cfg.camera.height
    vis_dirs = cfg.visibility.directions
    # steps of one march across the box (its diagonal), in the march's own step
    shadow_steps = math.sqrt(3) * n_long / cfg.visibility.step
    cam_steps = math.sqrt(3) * n_long / cfg.render.step
    occ = occupied / N if N else 0.0
    # camera samples with weight > 0 (the occupied bricks): at most every step of every
    # pixel; the occupied fraction (bricks dilated by one: twice it, at most 1) of them
    cam_samples = P * cam_steps * min(1.0, 2 * occ + 0.05)
    dense = _scaled(cfg.dense.resolution, shape)
    G = int(np.prod(dense))
    sub = max(1.0, n_long / max(dense) / cfg.visibility.step)
    copies = DENSITY_COPIES
    if name == "scene":
        return copies["scene"] * D, 2 * D, 0.0
    table = SAMPLING_BYTES_PER_VOXEL * N + SAMPLING_BYTES_PER_OCCUPIED * occupied
    if name == "probes":
        return copies["probes"] * D + table, 0, \
            cfg.probes.count * vis_dirs * shadow_steps * 13  # 12 views + the exact transfer
    if name == "multiple scattering":
        ms = tuple(min(int(v), r) for v, r in zip(shape, _scaled(cfg.render.ms_resolution,
                                                                   shape), strict=True))
        Gm = int(np.prod(ms))
        ref = tuple(min(v, 2 * r) for v, r in zip(shape, ms, strict=True))
        Gr = int(np.prod(ref))
        grids = (Gr + Gm) * K * 4
        sub_m = max(1.0, n_long / max(ms) / cfg.visibility.step)
        sub_r = max(1.0, n_long / max(ref) / cfg.visibility.step)
        # each bounce's grid, the diffuse and forward sums, the sweep's copies: the
        # stage measured (bounces + 9) reference grids at its peak and left (bounces + 7)
        # resident (at 32^3 and 64^3, bounces = 3). For "all", the solver's Krylov basis
        # (GMRES_RESTART copies of the reference grid at most) replaces the bounces'
        # grids, and its sweeps are about MS_SWEEPS_ALL.
        if cfg.render.bounces == "all":
            held, kept, sweeps = GMRES_RESTART, 9, MS_SWEEPS_ALL
        else:
            held = sweeps = cfg.render.bounces
            kept = held + 7
        # and the reference operator's kept optical depths (`OD_CACHE_BYTES` at most)
        od = vis_dirs * Gr * 4
        od = od if od <= OD_CACHE_BYTES else 0
        return (copies["multiple scattering"] * D + (held + 9) * grids + od), \
            kept * grids, \
            sweeps * vis_dirs * (Gr * sub_r + Gm * sub_m)
    if name == "reference":
        dirs = cfg.render.reference_directions
        return (copies["reference"] * D + BYTES_PER_CAMERA_SAMPLE * cam_samples
                + 2048 * dirs * 4 * 8), 0, cam_samples * dirs * shadow_steps * occ
    if name == "exact_sh":
        return (copies["exact_sh"] * D + BYTES_PER_CAMERA_SAMPLE * cam_samples
                + 2048 * vis_dirs * 4 * 8), 0, cam_samples * vis_dirs * shadow_steps * occ
    if name == "dense":
        return copies["dense"] * D + GRID_COPIES * G * K * 4, G * K * 4, \
            G * vis_dirs * sub + cam_samples
    if name == "samples":
        table = table if cfg.sampling.strategy == "density" else D
        return copies["samples"] * D + table, 0, cfg.sampling.count * vis_dirs * shadow_steps
    if name.startswith("fit "):
        model = name[4:]
        base = copies["fit"] * D + BYTES_PER_CAMERA_SAMPLE * cam_samples / 4
        look = cam_samples  # the render
        if model in ("local", "octree"):
            base += LOCAL_BYTES_PER_OCCUPIED * occupied
        if MODELS.get(model) is not None and MODELS[model].from_grid:
            T = int(np.prod(_scaled(cfg.fit.grid_resolution, shape)))
            base += TUCKER_GRID_COPIES * T * K * 4
            look += T * vis_dirs * max(1.0, n_long / cfg.fit.grid_resolution
                                       / cfg.visibility.step)
        return int(base), 0, look
    if name == "write":
        return P * 3 * 4 * 16, 0, 0.0
    if name == "viewer":
        methods = len(cfg.render.methods) + len(cfg.fit.models)
        return copies["viewer"] * D + P * (K + 1) * 3 * 4 * methods * 2, 0, \
            cam_samples * methods
    return 0, 0, 0.0


def estimate_run(cfg: Config, names, volume=None, *, base_bytes: int | None = None
                 ) -> Estimate | None:
    """The estimate of a run of ``cfg`` over the stages ``names`` (the progress bar's, in
    order; module docstring); ``volume``: the scene's volume once built (its shape and
    occupied voxels), else the shape from ``[scene] resolution`` (a procedural scene)
    and no occupied voxels. None for a file scene before it is loaded. ``base_bytes``:
    the RSS the run starts from (default: this process's now)."""
    shape = _shape_of(cfg, volume)
    if shape is None:
        return None
    occupied = None
    if volume is not None:
        occupied = int(np.count_nonzero(np.asarray(volume.density) > 0))
    if base_bytes is None:
        base_bytes = rss_bytes() or BASE_BYTES
    resident = float(base_bytes)
    out = []
    for name in names:
        transient, kept, lookups = _stage_model(name, cfg, shape, occupied or 0)
        fixed = FIXED_BYTES.get(name, FIXED_BYTES["fit"] if name.startswith("fit ") else 0)
        peak = resident + fixed + transient
        seconds = (FIXED_SECONDS.get(name, FIXED_SECONDS["fit"])
                   + lookups / STAGE_LOOKUPS_PER_S.get(name, LOOKUPS_PER_S)
                   + SECONDS_PER_OCCUPIED.get(name, 0.0) * (occupied or 0))
        out.append(StageEstimate(name, int(MARGIN * peak), seconds, int(transient + kept)))
        resident += KEPT_FIXED_BYTES.get(name, fixed) + kept
    return Estimate(tuple(out), shape, occupied, int(base_bytes))


def memory_limit(cfg: Config, base_bytes: int | None = None) -> tuple[int | None, str]:
    """The most the run's RSS may reach, and where that figure comes from: ``[run]
    max_memory_gb`` when > 0, else the RSS now plus `shfit.app.memory.available_bytes`
    (None where neither can be read)."""
    if cfg.run.max_memory_gb > 0:
        return int(cfg.run.max_memory_gb * 1e9), "[run] max_memory_gb"
    free = available_bytes()
    if free is None:
        return None, "unknown"
    now = rss_bytes() if base_bytes is None else base_bytes
    return int(free + (now or 0)), "available on this machine"


def check_memory(est: Estimate | None, cfg: Config) -> None:
    """Raise `shfit.app.run.ExperimentError` (one line) when ``est`` exceeds the memory
    limit (`memory_limit`), naming the estimate, the limit and the keys that lower it."""
    if est is None:
        return
    limit, source = memory_limit(cfg, est.base_bytes)
    if limit is None or est.peak_rss_bytes <= limit:
        return
    from shfit.app.run.setup import ExperimentError

    top = ", ".join(f"{s.name} {format_bytes(s.own_bytes)}" for s in est.dominant()
                    if s.own_bytes >= MB)
    occ = ("" if est.occupied_voxels is not None
           else " (before the scene is built, counting no occupied voxels)")
    raise ExperimentError(
        f"{cfg.source}: the run's estimated peak memory {format_bytes(est.peak_rss_bytes)}"
        f" for {'x'.join(map(str, est.shape))} voxels{occ} exceeds the"
        f" {format_bytes(limit)} {source}"
        + (f" (largest: {top})" if top else "")
        + f"; lower {', '.join(est.keys())}"
        + ("" if source.startswith("[run]") else ", or set [run] max_memory_gb"))
