"""What a fitted field costs on a `BenchScene` (bench_paper, bench_speed_error): its
config (`fit_config`: ``[fit]`` weights, Tucker rank and storage, degree), its inputs
measured once (`FitInputs`: sample sets with their exact SH transfer, the swept SH grid a
Tucker field factorises) and the fit itself, timed (`fit_timed`); and the paper's naive
dense build timed on a node subset (`naive_dense_time`). The scripts build their own rows
from these.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from shfit.app.config import config_from_dict, config_to_dict
from shfit.app.models import MODELS
from shfit.app.run import fit_model
from shfit.core.sh import sphere_rule
from shfit.fields.dense import dense_grid_sweep, grid_points
from shfit.fields.tucker import grid_shape
from shfit.transport.visibility import count_lookups, transfer_at

from ._harness import TUCKER_DTYPE, BenchScene
from ._results import log
from ._timing import REPEATS, Timing, timed

#: The Tucker models (rank, float16 storage, a grid of ``grid_resolution`` nodes).
TUCKER_MODELS = ("tucker", "tucker_samples")


def with_sections(cfg, **sections):
    """``cfg`` with keys of its sections replaced (``fit=dict(...)``), validated again
    (its ``[ablate]`` dropped)."""
    d = config_to_dict(cfg)
    d.pop("ablate", None)
    for sec, kv in sections.items():
        d[sec].update(kv)
    return config_from_dict(d, source=cfg.source, base_dir=cfg.base_dir)


def fit_config(cfg, model: str, weights: str, *, rank=None, grid_nodes=None,
               degree=None):
    """``cfg`` for fitting ``model``: ``[fit] weights`` (with anything but ``"none"``,
    ``channel_weights = "light"``: it changes the octree's refinement and the Tucker
    fields only), a Tucker field's ``rank``, ``grid_resolution`` (``grid_nodes``) and
    float16 storage (`TUCKER_DTYPE`), and ``degree`` as the model's own degree key
    (`shfit.app.models.MODELS`). ``cfg`` itself when nothing changes."""
    fit = dict(weights=weights, channel_weights="uniform" if weights == "none" else "light")
    if degree is not None:
        fit[MODELS[model].degree_key.split(".")[1]] = degree
    if model in TUCKER_MODELS:
        fit.update(rank=list(rank), grid_resolution=grid_nodes, storage_dtype=TUCKER_DTYPE)
    if all(getattr(cfg.fit, k) == v for k, v in fit.items()):
        return cfg
    return with_sections(cfg, fit=fit)


class FitInputs:
    """The inputs of the fits on one `BenchScene`, each measured once and timed (its
    first call, less its compile time): sample sets and swept SH grids."""

    def __init__(self, sc: BenchScene):
        self.sc = sc
        self.sample_sets: dict = {}
        self.grids: dict = {}

    def samples(self, count: int, strategy: str | None = None, bands: int | None = None):
        """``count`` samples placed by ``strategy`` (default: the config's) and their
        exact SH transfer with ``bands`` (default: the scene's): ``(points, values,
        seconds, compile_s)``."""
        sc = self.sc
        strategy = strategy or sc.cfg.sampling.strategy
        bands = sc.bands if bands is None else bands
        key = (count, bands, strategy)
        if key not in self.sample_sets:
            def run():
                pts = sc.samples(count, strategy=strategy)
                pts = getattr(pts, "points", pts)  # adaptive placement returns a result
                return pts, transfer_at(sc.volume, pts, bands, **sc.tkw)

            t = timed(run, repeats=0)
            self.sample_sets[key] = (*t.result, t.median_s, t.compile_s)
        return self.sample_sets[key]

    def swept_grid(self, nodes: int, bands: int | None = None, verbose: bool = False):
        """The swept SH grid with ``nodes`` on the box's long axis (cubic cells,
        `shfit.fields.tucker.grid_shape`) that a Tucker field factorises: ``(grid,
        seconds, compile_s, resolution)``, counted in each Tucker field's precompute;
        ``verbose`` logs its build."""
        sc = self.sc
        bands = sc.bands if bands is None else bands
        key = (nodes, bands)
        if key not in self.grids:
            res = grid_shape(sc.volume.bbox_min, sc.volume.bbox_max, nodes)
            t = timed(lambda: dense_grid_sweep(sc.volume, res, bands, **sc.tkw), repeats=0)
            self.grids[key] = (t.result, t.median_s, t.compile_s, list(res))
            if verbose:
                log(f"tucker grid {res}: swept in {t.median_s:.2f} s "
                    f"(compile {t.compile_s:.1f})")
        return self.grids[key]


def fit_timed(sc: BenchScene, model: str, cfg, points, values, light_sh,
              grid=None) -> Timing:
    """`shfit.app.run.fit_model` of ``model`` on ``sc`` (``grid``: a Tucker field's
    swept grid, no samples), run once and timed."""
    return timed(lambda: fit_model(model, cfg, points, values, sc.volume, camera=sc.cam,
                                   light_sh=light_sh, grid=grid), repeats=0)


def naive_dense_time(sc: BenchScene, res, sample: int, seed: int = 5,
                     repeats: int = REPEATS):
    """Time of the naive build (`transfer_at` at every node) on ``sample`` random nodes,
    extrapolated to all nodes by the lookup count: ``(seconds, compile_s, detail)``."""
    v = sc.volume
    g = np.asarray(grid_points(v, res)).reshape(-1, 3)
    dirs, _ = sphere_rule(sc.cfg.visibility.directions)
    sub = g[np.random.default_rng(seed).choice(len(g), min(sample, len(g)), replace=False)]
    sub = jnp.asarray(sub, v.density.dtype)
    t = timed(lambda: transfer_at(v, sub, sc.bands, **sc.tkw), repeats)
    run_s = t.median_s
    l_all = count_lookups(v, g, dirs, step=sc.vstep)
    l_sub = count_lookups(v, sub, dirs, step=sc.vstep)
    return run_s * l_all / l_sub, t.compile_s, dict(
        timed_nodes=int(sub.shape[0]), nodes=int(len(g)), lookups=int(l_all),
        timed_lookups=int(l_sub), timed_s=run_s, timed_min_s=t.min_s, timed_max_s=t.max_s,
        node_ratio=len(g) / sub.shape[0], lookup_ratio=l_all / l_sub)


def grid_res(volume, longest: int) -> tuple[int, int, int]:
    """bench_paper's dense grid with ``longest`` nodes on the volume's long axis, the
    others in proportion to its voxels (at least 2)."""
    shape = np.asarray(volume.shape, float)
    return tuple(max(2, int(round(s * longest / shape.max()))) for s in shape)
