"""Fields against the dense grid at equal image error (issue 11): FLIP against storage,
precompute and render time for dense grids (5..64 nodes on the long axis), Tucker
fields (from the swept 64-node grid, and straight from scattered samples), the local
partition of unity and the global polynomial, each unweighted and importance-weighted,
in float32 and float16 storage.

    python -m experiments.bench_fields            # default scene + Disney cloud (~10+ min)
    python -m experiments.bench_fields --quick    # default scene at 32^3, small (< 3 min)
    python -m experiments.bench_fields --render-floor [--label after]   # Tucker renders only

Writes ``experiments/results/bench_fields.json`` and ``.md`` (``--quick``:
``bench_fields_quick.*``, git-ignored). ``--render-floor`` times only the Tucker fields'
renders against the bare march (`Bench.render_floor`, also part of a full run) and merges
them under ``--label`` into ``bench_fields_render_floor.json`` / ``.md`` with the shfit it
imported (run it with ``PYTHONPATH`` at a worktree of an older commit for a before/after).

Every image (error and timing) is rendered at the same size (96^2, quick 48^2) with the
config's camera, light, sun and phase; at small sizes a render's fixed costs (ray set-
up, tracing) weigh against the bare march, so the render ratio is an upper bound. FLIP
is against `shfit.render.image.render_reference`; the floor is the exact-SH render. Render
times are the median of `REPEATS` compiled calls (`_common.timed`), against the bare
march (the fused march with no field) timed the same way. Precompute excludes
compilation: a dense grid's is its sweep; a Tucker field from a grid adds its fit to the
64-node sweep it factors; a fit from samples adds the fit to placing the samples and
their exact transfer. With a direct sun (the Disney config) every method shares one sun
transmittance grid over the volume's voxels, counted in none of them.

Weights (`shfit.fields.weights`): ``views`` = sigma * T averaged over `DEFAULT_VIEWS` cameras
around the volume at the config camera's distance, at the samples (fits from samples)
or at the grid nodes, dilated by one node and floored at `NODE_WEIGHT_FLOOR` (Tucker
from a grid); channel weights from the light's band energy (``light``).

Equal error: the dense front (storage, FLIP) sorted by storage, interpolated log-log at
each field's FLIP (`_common.equal_error`); ``bracket`` says whether the grids run bracket
the field: one better than every grid gets ``storage_ratio`` None and its ratio against
the best grid as a lower bound (``storage_ratio_lower``), one no better than the
coarsest (5-node) grid an upper bound (``storage_ratio_upper``).

`field_image_rms` (views- and light-weighted, on the probes) and `field_rel_rms` are
reported for every field, with their Spearman rank correlation with FLIP over all runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import time
from pathlib import Path

import jax
import numpy as np

import shfit
from shfit.app.config import load_config
from shfit.app.run import RunSetup
from shfit.fields import poly as fit
from shfit.fields.base import DenseGrid, Exact
from shfit.fields.dense import dense_grid_sweep, grid_points
from shfit.fields.tucker import grid_shape, tucker_from_grid, tucker_from_samples
from shfit.fields.weights import (
    DEFAULT_VIEWS,
    channel_weights,
    dilate_nodes,
    field_image_rms,
    point_weights,
)
from shfit.render import image as render
from shfit.render.shading import make_lit_shader
from shfit.sampling import place_samples
from shfit.transport.march import check_chunk, setup_rays
from shfit.transport.visibility import transfer_at

from ._common import (
    REPEATS,
    ROOT,
    equal_error,
    finish_facts,
    fmt_bytes,
    fnum,
    image_error,
    interleaved,
    log,
    machine_facts,
    results_path,
    spearman,
    timed,
    write_json,
    write_text,
)

SCENES = {"default": "configs/default.toml", "wdas": "configs/wdas_cloud.toml"}
#: Floor of the dilated node weights (relative to their mean): empty space still pins
#: the field weakly.
NODE_WEIGHT_FLOOR = 1e-3
#: The issue's targets.
TARGETS = dict(flip_at=0.010, storage_ratio=20.0, flip_vs_floor=1.5, render_vs_bare=1.25,
               precompute_vs_dense=1.5)
#: Interleaved rounds of the render floor (`Bench.render_floor`).
FLOOR_REPEATS = 9


@dataclasses.dataclass(frozen=True)
class Plan:
    size: int
    dense_nodes: tuple[int, ...]
    grid_nodes: int
    ranks: tuple[tuple[int, int, int, int], ...]
    fp32_rank: tuple[int, int, int, int]
    sample_counts: tuple[int, ...]
    sample_ranks: tuple[tuple[int, int, int, int], ...]
    sample_grid: int
    local_samples: int
    iterations: int
    #: Config overrides (``section.key=value``) of the run: the quick plan's smaller scene.
    overrides: tuple[str, ...] = ()


FULL = Plan(size=96, dense_nodes=(5, 8, 12, 16, 24, 32, 48, 64), grid_nodes=64,
            ranks=((8, 8, 8, 6), (12, 12, 12, 8), (16, 16, 16, 8)),
            fp32_rank=(12, 12, 12, 8), sample_counts=(4000,),
            sample_ranks=((8, 8, 8, 6), (12, 12, 12, 8)), sample_grid=32,
            local_samples=4000, iterations=6)
#: A smoke run (< 3 min on 2 cores): the default scene at 32^3 with 128 directions,
#: 32^2 images, 500 probes; the same methods at small sizes, no float32 Tucker twin
#: (``fp32_rank`` matches no rank).
QUICK = Plan(size=32, dense_nodes=(5, 8, 16), grid_nodes=16, ranks=((6, 6, 6, 4),),
             fp32_rank=(0, 0, 0, 0), sample_counts=(800,), sample_ranks=((6, 6, 6, 4),),
             sample_grid=12, local_samples=800, iterations=2,
             overrides=("scene.resolution=32", "visibility.directions=128",
                        "render.reference_directions=128", "probes.count=500"))


def _interleaved_cpu(fns: dict, repeats: int):
    """`_common.interleaved` (wall seconds) that also records each call's process CPU
    seconds (all threads): on a machine shared with other jobs the CPU time a call
    spends varies far less than its wall time."""
    first = interleaved(fns, 0)  # the compile calls
    runs = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    out = {}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            out[k] = fn()
            jax.block_until_ready(out[k])
            cpu[k].append(time.process_time() - c0)
            runs[k].append(time.perf_counter() - t0)
    return {k: dataclasses.replace(first[k], result=out[k], runs=tuple(runs[k]))
            for k in fns}, cpu


def _res(volume, longest):
    """Nodes per axis of a grid with ``longest`` on the box's long axis (cubic cells)."""
    return grid_shape(volume.bbox_min, volume.bbox_max, longest)


class Bench:
    def __init__(self, cfg, plan: Plan, probes: bool = True):
        self.plan = plan
        cam = cfg.camera
        cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cam, width=plan.size,
                                                                  height=plan.size))
        self.cfg = cfg
        self.setup = setup = RunSetup.from_config(cfg, probes=probes)
        self.volume = setup.volume
        self.box = (self.volume.bbox_min, self.volume.bbox_max)
        self.sun_field = None
        if setup.sun is not None:  # one sun grid over the voxels, shared by every method
            self.sun_field = render.default_sun_field(self.volume, None, setup.sun)
        self.rows: dict[str, dict] = {}
        self.w_probe = None if not probes else np.asarray(point_weights(
            self.volume, setup.probes, "views", camera=setup.camera, views=DEFAULT_VIEWS))
        self.cw = channel_weights("light", setup.light_sh)
        self.ref = None

    def render(self, field):
        return self.setup.render(field, sun_field=self.sun_field)

    def reference(self):
        s = self.setup
        t0 = time.perf_counter()
        self.ref = np.asarray(render.render_reference(
            self.volume, s.env, s.camera, directions=self.cfg.render.reference_directions,
            shadow_step=s.vis_step, **s.lit_kw, **s.render_kw))
        self.reference_s = time.perf_counter() - t0
        log(f"  reference {self.reference_s:.1f} s")
        bare = timed(lambda: render.bare_march(self.volume, s.camera, step=s.render_step,
                                               occupancy=s.occupancy), REPEATS)
        self.bare = bare.record("render_s")
        ex = Exact(self.volume, s.bands, self.cfg.visibility.directions, s.vis_step)
        img = np.asarray(self.render(ex))
        self.floor = image_error(img, self.ref)
        log(f"  exact_sh FLIP {self.floor['flip']:.4f}; bare march {bare.median_s * 1e3:.1f} ms")

    def measure(self, name, field, precompute_s, **info):
        s = self.setup
        t = timed(lambda: self.render(field), REPEATS)
        img = np.asarray(t.result)
        pred = np.asarray(field.eval(s.probes))
        ref = np.asarray(s.probe_values)
        row = dict(info, storage_bytes=int(field.storage_bytes), precompute_s=precompute_s,
                   **t.record("render_s"), image=image_error(img, self.ref),
                   field_rel_rms=float(np.linalg.norm(pred - ref) / np.linalg.norm(ref)),
                   field_image_rms=field_image_rms(pred, ref, self.w_probe, self.cw))
        row["render_vs_bare"] = row["render_s"] / self.bare["render_s"]
        self.rows[name] = row
        log(f"  {name:<34} {fmt_bytes(row['storage_bytes']):>9}  FLIP {row['image']['flip']:.4f}"
            f"  pre {precompute_s:7.2f} s  render {row['render_s'] * 1e3:6.1f} ms"
            f"  img_rms {row['field_image_rms']:.4f}  min {row['image'].get('min', 0):.3g}")
        return row

    # -- methods
    def dense(self):
        s = self.setup
        self.grid = None
        for n in self.plan.dense_nodes:
            res = _res(self.volume, n)
            t = timed(lambda res=res: dense_grid_sweep(self.volume, res, s.bands,
                                                       **s.transfer_kw), 1)
            field = DenseGrid(t.result, *self.box)
            self.measure(f"dense@{n}", field, t.median_s, kind="dense", nodes=n,
                         resolution=list(res))
            if n == self.plan.grid_nodes:
                self.grid, self.grid_s = t.result, t.median_s
        if self.grid is None:
            res = _res(self.volume, self.plan.grid_nodes)
            t = timed(lambda: dense_grid_sweep(self.volume, res, s.bands, **s.transfer_kw), 1)
            self.grid, self.grid_s = t.result, t.median_s

    def tucker_grid(self):
        s, p = self.setup, self.plan
        G = self.grid
        nodes = grid_points(self.volume, G.shape[:3]).reshape(-1, 3)
        # timed as every precompute here: one compiled call after the first
        tw = timed(lambda: dilate_nodes(point_weights(self.volume, nodes, "views",
                                                      camera=s.camera).reshape(G.shape[:3]))
                   + NODE_WEIGHT_FLOOR, 1)
        w, w_s = tw.result, tw.median_s
        variants = [("unweighted", {}, "float16"),
                    ("weighted", dict(weights=w, channel_weights=self.cw), "float16")]
        for rank in p.ranks:
            for label, kw, st in variants + ([(lbl, k, "float32") for lbl, k, _ in variants]
                                             if rank == p.fp32_rank else []):
                t = timed(lambda rank=rank, kw=kw, st=st: tucker_from_grid(
                    G, self.box, rank, iterations=p.iterations, storage_dtype=st, **kw), 1)
                pre = self.grid_s + t.median_s + (w_s if kw else 0.0)
                tag = "x".join(map(str, rank))
                self.measure(f"tucker@{tag}/{label}/{st[-2:]}", t.result, pre, kind="tucker",
                             source="grid", rank=list(rank), weighted=bool(kw),
                             storage_dtype=st, fit_s=t.median_s, grid_nodes=p.grid_nodes,
                             objective=[float(x) for x in np.asarray(t.result.objective)])

    def sweep_grid(self):
        """The swept ``grid_nodes`` grid alone (the render floor's, without the dense
        front)."""
        s = self.setup
        res = _res(self.volume, self.plan.grid_nodes)
        t = timed(lambda: dense_grid_sweep(self.volume, res, s.bands, **s.transfer_kw), 1)
        self.grid, self.grid_s = t.result, t.median_s

    def _march_only(self, field, kw):
        """The fused march with ``field``'s shader built once outside the timed call
        (`shfit.render.shading.make_lit_shader`: the light folded in): the per-sample cost on
        top of the bare march, without `render_image`'s per-render work (the fold, the
        traceability check, the background and compose)."""
        s = self.setup
        shader = make_lit_shader(field, s.light_sh, phase_g=kw["phase_g"], sun=kw["sun"],
                                 sun_T=kw["sun_field"])
        cam = s.camera
        chunk = check_chunk("chunk", render.DEFAULT_RAY_CHUNK, cam.width * cam.height)

        def go():
            rays = setup_rays(self.volume, cam, s.render_step, s.occupancy, chunk)
            return render.fused_march(self.volume, rays, s.render_step, chunk, shader, 3)[1]
        return go

    def render_floor(self, repeats: int = FLOOR_REPEATS) -> dict:
        """Tucker renders (each rank of the plan, float16, HOSVD of the swept grid: the
        render's cost does not depend on the fit) and the dense grid they factor, against
        the bare march, their calls interleaved round by round at the error size; under
        the config's light (phase and sun) and, where that has a phase or a sun, the
        isotropic one with no sun (the light folded into the field once per render).
        Each field also as ``(march only)`` (`_march_only`: its shader built once, outside
        the timed call). ``ratio_rounds`` are each round's render / bare march; ``cpu_s``
        the median process CPU seconds (`_interleaved_cpu`); ``max_rel_diff`` the image
        against that of the decompressed grid (`shfit.fields.base.DenseGrid`)."""
        s, p = self.setup, self.plan
        fields = {f"dense@{p.grid_nodes}": DenseGrid(self.grid, *self.box)}
        for rank in p.ranks:
            fields[f"tucker@{'x'.join(map(str, rank))}/16"] = tucker_from_grid(
                self.grid, self.box, rank, iterations=0, storage_dtype="float16")
        lights = {"config": dict(phase_g=s.phase_g, sun=s.sun, sun_field=self.sun_field)}
        if s.phase_g != 0.0 or s.sun is not None:
            lights["isotropic"] = dict(phase_g=0.0, sun=None, sun_field=None)
        out = {}
        for lname, kw in lights.items():
            def rend(f, kw=kw):
                return render.render_image(self.volume, f, s.light_sh, s.camera,
                                           background=s.env, **kw, **s.render_kw)
            fns = {"bare_march": lambda: render.bare_march(self.volume, s.camera,
                                                           step=s.render_step,
                                                           occupancy=s.occupancy)}
            fns.update({k: (lambda f=f: rend(f)) for k, f in fields.items()})
            fns.update({f"{k} (march only)": self._march_only(f, kw) for k, f in fields.items()})
            load0 = list(os.getloadavg())
            times, cpu = _interleaved_cpu(fns, repeats)
            load1 = list(os.getloadavg())
            bare = times["bare_march"]
            cb = statistics.median(cpu["bare_march"])
            rows = {}
            for k, t in times.items():
                rr = [a / b for a, b in zip(t.runs, bare.runs, strict=True)]
                c = statistics.median(cpu[k])
                row = dict(t.record("render_s"), runs=list(t.runs),
                           render_vs_bare=t.median_s / bare.median_s, ratio_rounds=rr,
                           ratio_rounds_median=statistics.median(rr),
                           ratio_rounds_min=min(rr), ratio_rounds_max=max(rr),
                           cpu_s=c, cpu_runs=cpu[k], cpu_vs_bare=c / cb)
                if k.startswith("tucker") and k in fields:
                    f = fields[k]
                    img = np.asarray(t.result)
                    ref = np.asarray(rend(DenseGrid(f.decompress(), f.bbox_min, f.bbox_max)))
                    row.update(rank=list(f.rank), storage_bytes=int(f.storage_bytes),
                               max_rel_diff=float(np.abs(img - ref).max() / np.abs(ref).max()))
                rows[k] = row
            out[lname] = dict(phase_g=kw["phase_g"], sun=kw["sun"] is not None, rows=rows,
                              loadavg_start=load0, loadavg_end=load1,
                              note=f"median of {repeats} interleaved rounds, {p.size}^2")
            log(f"  render floor ({lname}): " + ", ".join(
                f"{k} {r['render_s'] * 1e3:.1f} ms x{r['render_vs_bare']:.2f}"
                for k, r in rows.items()))
        return out

    def samples(self, count):
        s = self.setup
        t = timed(lambda: (lambda pts: (pts, transfer_at(self.volume, pts, s.bands,
                                                         **s.transfer_kw)))(
            place_samples("density", self.volume, count, seed=0)), 1)
        pts, vals = t.result
        tw = timed(lambda: point_weights(self.volume, pts, "views", camera=s.camera), 1)
        return pts, vals, t.median_s, tw.result, tw.median_s

    def fitted(self):
        p = self.plan
        for count in p.sample_counts:
            pts, vals, samp_s, w, w_s = self.samples(count)
            for rank in p.sample_ranks:
                for label, kw in (("unweighted", {}),
                                  ("weighted", dict(weights=w, channel_weights=self.cw))):
                    t = timed(lambda rank=rank, kw=kw, pts=pts, vals=vals: tucker_from_samples(
                        pts, vals, rank, p.sample_grid, self.box, storage_dtype="float16",
                        **kw), 1)
                    tag = "x".join(map(str, rank))
                    self.measure(f"tucker_samples@{tag}/{count}/{label}", t.result,
                                 samp_s + t.median_s + (w_s if kw else 0.0), kind="tucker",
                                 source="samples", rank=list(rank), samples=count,
                                 weighted=bool(kw), storage_dtype="float16",
                                 fit_s=t.median_s, grid_nodes=p.sample_grid)
            if count != p.local_samples:
                continue
            for label, kw in (("unweighted", {}), ("weighted", dict(weights=w))):
                t = timed(lambda kw=kw, pts=pts, vals=vals: fit.fit_local(
                    pts, vals, cells=8, degree=2, occupancy=self.volume, **kw), 1)
                self.measure(f"local@{count}/{label}", t.result,
                             samp_s + t.median_s + (w_s if kw else 0.0), kind="local",
                             samples=count, weighted=bool(kw), fit_s=t.median_s)
                t = timed(lambda kw=kw, pts=pts, vals=vals: fit.fit_polynomial(
                    pts, vals, 3, **kw), 1)
                self.measure(f"global@{count}/{label}", t.result,
                             samp_s + t.median_s + (w_s if kw else 0.0), kind="global",
                             samples=count, weighted=bool(kw), fit_s=t.median_s)
        # the same local model at local_samples if no sample count matched
        if p.local_samples not in p.sample_counts:
            pts, vals, samp_s, w, w_s = self.samples(p.local_samples)
            for label, kw in (("unweighted", {}), ("weighted", dict(weights=w))):
                t = timed(lambda kw=kw: fit.fit_local(pts, vals, cells=8, degree=2,
                                                      occupancy=self.volume, **kw), 1)
                self.measure(f"local@{p.local_samples}/{label}", t.result,
                             samp_s + t.median_s + (w_s if kw else 0.0), kind="local",
                             samples=p.local_samples, weighted=bool(kw), fit_s=t.median_s)

    # -- summary
    def summary(self):
        dense = [r for r in self.rows.values() if r["kind"] == "dense"]
        front_storage = [(r["storage_bytes"], r["image"]["flip"]) for r in dense]
        front_pre = [(r["precompute_s"], r["image"]["flip"]) for r in dense]
        for r in self.rows.values():
            if r["kind"] == "dense":
                continue
            f = r["image"]["flip"]
            st, pre = equal_error(front_storage, f), equal_error(front_pre, f)
            inside = st["bracket"] == "inside"
            # bracket: inside (interpolated), coarser / finer (a bound; _common.BRACKETS)
            r["bracket"] = st["bracket"]
            r["dense_storage_at_flip"] = st["dense_at"] if inside else None
            r["storage_ratio"] = st["dense_at"] / r["storage_bytes"] if inside else None
            r["storage_ratio_lower"] = (st["dense_at"] / r["storage_bytes"]
                                        if st["bracket"] == "finer" else None)
            r["storage_ratio_upper"] = (st["dense_at"] / r["storage_bytes"]
                                        if st["bracket"] == "coarser" else None)
            r["dense_precompute_at_flip"] = pre["dense_at"]
            r["precompute_bracket"] = pre["bracket"]
            r["precompute_vs_dense"] = (None if not pre["dense_at"] else
                                        r["precompute_s"] / pre["dense_at"])
        fields = [r for r in self.rows.values()]
        flips = [r["image"]["flip"] for r in fields]
        corr = dict(field_image_rms=spearman([r["field_image_rms"] for r in fields], flips),
                    field_rel_rms=spearman([r["field_rel_rms"] for r in fields], flips),
                    runs=len(fields))
        fitted = {k: r for k, r in self.rows.items() if r["kind"] != "dense"}
        best = min(fitted, key=lambda k: fitted[k]["image"]["flip"])
        ok = {k: r for k, r in fitted.items() if r["image"]["flip"] <= TARGETS["flip_at"]}
        best_ratio = max(ok, key=lambda k: ok[k]["storage_ratio"] or 0) if ok else None
        with_ratio = {k: r for k, r in fitted.items() if r.get("storage_ratio")}
        top_ratio = max(with_ratio, key=lambda k: with_ratio[k]["storage_ratio"]) \
            if with_ratio else None
        fastest = min(fitted, key=lambda k: fitted[k]["render_vs_bare"])
        tucker = {k: r for k, r in fitted.items() if r["kind"] == "tucker"}
        best_t = min(tucker, key=lambda k: tucker[k]["image"]["flip"]) if tucker else None
        targets = dict(
            flip_floor=self.floor["flip"],
            best_field=best, best_flip=fitted[best]["image"]["flip"],
            best_flip_vs_floor=fitted[best]["image"]["flip"] / self.floor["flip"],
            fields_at_flip_target=sorted(ok), best_ratio_at_flip_target=best_ratio,
            storage_ratio_at_flip_target=ok[best_ratio]["storage_ratio"] if best_ratio else None,
            best_storage_ratio=top_ratio,
            best_storage_ratio_value=with_ratio[top_ratio]["storage_ratio"] if top_ratio else None,
            best_storage_ratio_flip=with_ratio[top_ratio]["image"]["flip"] if top_ratio else None,
            best_tucker=best_t,
            best_tucker_render_vs_bare=tucker[best_t]["render_vs_bare"] if best_t else None,
            fastest_field=fastest, fastest_render_vs_bare=fitted[fastest]["render_vs_bare"],
            targets=TARGETS)
        return dict(rank_correlation_with_flip=corr, targets=targets)


def scene_markdown(name, res) -> str:
    rows = res["rows"]
    lines = [f"## {name}: {res['facts']['shape']} voxels, {res['facts']['size']}^2 px", "",
             f"Reference {res['reference_s']:.1f} s; exact-SH floor FLIP "
             f"{res['floor']['flip']:.4f}; bare march {res['bare']['render_s'] * 1e3:.1f} ms.",
             "", "| method | storage | FLIP | precompute s | render ms | x bare | field rel RMS"
             " | field image RMS | dense storage at FLIP | storage ratio | min pixel |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for k, r in rows.items():
        ratio = fnum(r.get("storage_ratio"), ".1f")
        if r.get("storage_ratio_lower"):
            ratio = f">= {r['storage_ratio_lower']:.1f}"
        if r.get("storage_ratio_upper"):
            ratio = f"<= {r['storage_ratio_upper']:.1f}"
        lines.append(
            f"| {k} | {fmt_bytes(r['storage_bytes'])} | {r['image']['flip']:.4f} | "
            f"{r['precompute_s']:.2f} | {r['render_s'] * 1e3:.1f} | {r['render_vs_bare']:.2f} | "
            f"{r['field_rel_rms']:.4f} | {r['field_image_rms']:.4f} | "
            f"{fmt_bytes(r.get('dense_storage_at_flip'))} | {ratio} | "
            f"{fnum(r['image']['min_value'], '.3g')} |")
    s = res["summary"]
    c = s["rank_correlation_with_flip"]
    t = s["targets"]
    lines += ["", f"Spearman rank correlation with FLIP over {c['runs']} runs: "
              f"field_image_rms {fnum(c['field_image_rms'], '.3f')}, "
              f"field_rel_rms {fnum(c['field_rel_rms'], '.3f')}.",
              "", f"Targets: best field {t['best_field']} FLIP {t['best_flip']:.4f} = "
              f"{t['best_flip_vs_floor']:.2f}x the floor (target <= 1.5x); fields at FLIP <= 0.010:"
              f" {t['fields_at_flip_target'] or 'none'}; best equal-FLIP storage ratio "
              f"{fnum(t['best_storage_ratio_value'], '.1f')}x ({t['best_storage_ratio']}, FLIP "
              f"{fnum(t['best_storage_ratio_flip'], '.4f')}; target >= 20x at FLIP <= 0.010); "
              f"best Tucker render {fnum(t['best_tucker_render_vs_bare'], '.2f')}x the bare march,"
              f" fastest field {t['fastest_field']} {t['fastest_render_vs_bare']:.2f}x "
              "(target <= 1.25x).", ""]
    return "\n".join(lines)


def floor_markdown(res) -> str:
    lines = ["# bench_fields --render-floor: Tucker renders against the bare march", "",
             Bench.render_floor.__doc__.replace("\n        ", " ").strip(), ""]
    for label, run in res["runs"].items():
        lines += [f"## {label}: shfit at {run['shfit_git'] or '?'} ({run['shfit_path']})", ""]
        for scene, sc in run["scenes"].items():
            m = sc["machine"]
            lines += [f"Scene {scene} at {sc['size']}^2: benchmark at {m['git']} (dirty "
                      f"{m['dirty']}), {m['started']}, load {m['loadavg_start'][0]:.1f} -> "
                      f"{m['loadavg_end'][0]:.1f}; {m['cpu']}, {m['cpus']} cores, "
                      f"{m['dtype']}.", ""]
            for lname, fl in sc["lights"].items():
                lines += [f"### {label}: {scene}, {lname} light (phase g = {fl['phase_g']}, sun "
                          f"{'yes' if fl['sun'] else 'no'}; {fl['note']}; load "
                          f"{fl['loadavg_start'][0]:.1f} -> {fl['loadavg_end'][0]:.1f})", "",
                          "| method | render ms (min-max) | x bare march | per-round ratio"
                          " median (min-max) | CPU s, x bare march | image vs decompressed |",
                          "|---|---|---|---|---|---|"]
                for k, r in fl["rows"].items():
                    lines.append(
                        f"| {k} | {r['render_s'] * 1e3:.1f} ({r['render_min_s'] * 1e3:.1f}-"
                        f"{r['render_max_s'] * 1e3:.1f}) | {r['render_vs_bare']:.2f} | "
                        f"{r['ratio_rounds_median']:.2f} ({r['ratio_rounds_min']:.2f}-"
                        f"{r['ratio_rounds_max']:.2f}) | {r['cpu_s']:.3f}, "
                        f"{r['cpu_vs_bare']:.2f} | {fnum(r.get('max_rel_diff'), '.1e')} |")
                lines.append("")
    return "\n".join(lines)


def render_floor_main(a, scenes):
    """``--render-floor``: `Bench.render_floor` per scene, merged under ``a.label``."""
    facts = machine_facts()
    shfit_dir = Path(shfit.__file__).resolve().parent
    try:
        head = subprocess.run(("git", "rev-parse", "HEAD"), cwd=shfit_dir, capture_output=True,
                              text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        head = None
    path = results_path("bench_fields_render_floor", a.quick)
    res = json.loads(path.read_text()) if path.exists() else dict(runs={})
    # a label's scenes accumulate over runs (each with its own machine facts)
    run = res["runs"].setdefault(a.label, dict(scenes={}))
    run.update(shfit_path=str(shfit_dir), shfit_git=head)
    plan = QUICK if a.quick else FULL
    if a.size:
        plan = dataclasses.replace(plan, size=int(a.size))
    for name in scenes:
        if name == "wdas" and not (ROOT / ".." / "shared" / "data").is_dir():
            log(f"{name}: ../shared/data is absent, skipped")
            continue
        log(f"{name} ({SCENES[name]}) render floor at {plan.size}^2, shfit at {shfit_dir}")
        b = Bench(load_config(ROOT / SCENES[name], list(plan.overrides)), plan, probes=False)
        b.sweep_grid()
        lights = b.render_floor()
        run["scenes"][name] = dict(size=plan.size, lights=lights,
                                   machine=finish_facts(dict(facts)))
        res["machine"] = run["scenes"][name]["machine"]  # the last run's (provenance)
        write_json(path, res)
        write_text(path.with_suffix(".md"), floor_markdown(res))
    log("wrote", path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scenes", default=None, help="comma-separated: default,wdas")
    ap.add_argument("--render-floor", action="store_true",
                    help="time only the Tucker renders against the bare march")
    ap.add_argument("--label", default="current", help="--render-floor: the run's name")
    ap.add_argument("--size", type=int, default=None,
                    help="--render-floor: image size (default: the plan's error size)")
    a = ap.parse_args(argv)
    plan = QUICK if a.quick else FULL
    scenes = (a.scenes or ("default" if a.quick else "default,wdas")).split(",")
    if a.render_floor:
        return render_floor_main(a, scenes)
    facts = machine_facts()
    out = dict(machine=facts, plan=dataclasses.asdict(plan), scenes={})
    md = ["# bench_fields: fields against the dense grid at equal FLIP (issue 11)", "",
          __doc__.split("\n\n")[2].replace("\n", " "), ""]
    for name in scenes:
        path = ROOT / SCENES[name]
        if name == "wdas" and not (ROOT / ".." / "shared" / "data").is_dir():
            log(f"{name}: ../shared/data is absent, skipped")
            continue
        log(f"{name} ({path.name})")
        t0 = time.perf_counter()
        b = Bench(load_config(path, list(plan.overrides)), plan)
        b.reference()
        b.dense()
        b.tucker_grid()
        b.fitted()
        res = dict(facts=dict(config=SCENES[name], shape=list(b.volume.shape),
                              size=plan.size, bands=b.setup.bands),
                   reference_s=b.reference_s, floor=b.floor, bare=b.bare,
                   rows=b.rows, summary=b.summary(), render_floor=b.render_floor(),
                   wall_s=time.perf_counter() - t0)
        out["scenes"][name] = res
        md.append(scene_markdown(name, res))
        # written after every scene (a long run keeps what it finished)
        out["machine"] = finish_facts(dict(facts))
        write_json(results_path("bench_fields", a.quick), out)
        write_text(results_path("bench_fields", a.quick, ".md"), "\n".join(md))
    log("wrote", results_path("bench_fields", a.quick))


if __name__ == "__main__":
    main()
