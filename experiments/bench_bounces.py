"""Multiple scattering (issue 14): what each bounce costs, and the image error each
extra bounce removes, against the fitted fields' own error, on both clouds.

Run:  python -m experiments.bench_bounces [--quick] [--size N] [--bounces 1,2,...]
                                          [--converged M] [--g 0,0.6] [--scenes default,wdas]
Out:  experiments/results/bench_bounces.json and .md (``--quick``: the ``_quick`` files,
      git-ignored) and the Markdown tables printed; ``--merge`` keeps the file's clouds
      (scene, g) this run does not measure (each cloud records its own machine facts).

N is 1, 2, 3, 4, 5, 6, 8, 12, 16 (1..6 with ``--quick``).

Scenes: ``configs/default.toml`` (the 64^3 sphere cloud) and ``configs/wdas_cloud.toml``
(the Disney cloud from ``../shared/data``; skipped, with a line in the JSON and the
table, when absent), each at ``[scene] albedo = 0.99`` under its sky and direct sun,
for each ``--g`` (``phase_g``; g != 0 only where `shfit.fields.multiscatter` takes a
``phase_g``, else recorded as skipped). One camera (the config's view) at ``--size``
pixels square (64; 32 with ``--quick``) for every time and every error.

Per cloud and g (docs/design.md, physics: bounces):

1. **Precompute.** The methods' multiple-scattering grid at the config's ``[render]
   ms_resolution`` ``R`` (what ``shfit run`` gives the dense grid and the fitted models): its
   seed (the dense SH sweep and the sun's transmittance sweep, `_common.timed`; for
   g > 0 also those of the similarity relation's reduced medium,
   `shfit.fields.multiscatter.reduced_medium`, whose isotropic bounces the chain iterates, and
   the forward transfer ``t* - t`` shaded with HG from bounce 2 on), then
   the bounce operator `shfit.fields.multiscatter.bounce` applied ``M - 1`` times
   (``--converged``, 24; 8 with ``--quick``). Each bounce is one call of the same
   compiled operator: its cost is the median (min-max) of the compiled calls of that
   chain (bounces 3..M, at least `_common.REPEATS`), its compile time the first call's
   JAX compile events; each call's own seconds are kept too. With the full run the
   reference's grid (twice ``R`` along each axis, at most the volume's voxels: what
   ``shfit run``'s reference carries) is built up to the largest ``--bounces`` the
   same way, which prices the default run's multiple-scattering stage and gives the
   methods' grid error against it.
2. **Render.** The dense grid rendered with its bounces folded in (one `DenseGrid` plus
   one `SunGrid`: the same shapes as single scattering, so the cost does not grow with
   N; interleaved with the single-scattering dense render) and the image of bounces
   2..N alone (`shfit.render.image.ms_image`, what the reference and exact SH add to
   their exact single scattering); the reference's single scattering once.
3. **Image error of N bounces.** The exact single scattering (`render_reference`:
   quadrature of ``L_env V p``, the exact shadow march to the sun) plus bounces 2..N of
   the grid, against the converged image: ``M`` bounces plus the light after bounce
   ``M`` as the geometric tail ``img_M q / (1 - q)`` (the bounce operator is a power
   iteration: late bounces keep their shape and shrink by its dominant eigenvalue ``q``,
   taken as the ratio of the last two bounces' mean radiance; both last ratios and the
   tail's share are recorded): ``mean |diff| / mean`` over the pixels the cloud covers (as
   tests/interop/test_mitsuba.py) and HDR-FLIP (`_common.image_error`). Beside it the fitted
   fields' own error: the dense grid, the global and the local fit of the config's
   ``[fit]`` (exact SH at the config's ``[sampling]`` samples, the sun's transmittance
   fitted at the same samples, as `shfit.app.run`), single scattering against the
   reference's single scattering, and each with bounces 2..N of the grid against the
   converged image (the fits are linear in their values, so a fit of the samples'
   transfer plus the grid's bounces there renders as the fit's single scattering plus a
   fit of the bounces, close to the grid's). ``bounces_needed``: the smallest N whose
   truncation error is below each field's own single-scattering error, by each metric.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from shfit.app.config import load_config
from shfit.app.run import RunSetup, fit_model
from shfit.app.run import timed as first_call
from shfit.app.run.setup import ms_resolution
from shfit.fields import multiscatter as msc
from shfit.fields.base import DenseGrid
from shfit.fields.dense import dense_grid_sweep
from shfit.render import image as render
from shfit.sampling import place_samples
from shfit.transport.sun import SunFitted, SunGrid, sun_transmittance_at, sun_transmittance_grid
from shfit.transport.visibility import transfer_at

from . import _common as C

#: The albedo of every run here (issue 14: clouds scatter ~99% of what they extinguish).
ALBEDO = 0.99
#: The clouds: name -> config.
SCENES = {"default": "configs/default.toml", "wdas": "configs/wdas_cloud.toml"}
#: A pixel is covered by the cloud when the converged image differs from the background
#: there by more than this fraction of its mean (tests/interop/test_mitsuba.py's definition).
COVERED_REL = 1e-3
#: ``--quick``: fewer directions and samples (a smoke run, not a measurement).
QUICK_OVERRIDES = ["visibility.directions=64", "render.reference_directions=128"]
QUICK_SAMPLES = 400
FITS = ("global", "local")
#: The bounce counts N of the table (``--bounces``), and the reference's grid is built
#: up to `REF_GRID_BOUNCES` (7 calls: at least `_common.REPEATS` compiled ones).
BOUNCES = (1, 2, 3, 4, 5, 6, 8, 12, 16)
QUICK_BOUNCES = (1, 2, 3, 4, 5, 6)
REF_GRID_BOUNCES = 8


def _bounce_medium(volume, g: float):
    """The medium the bounces 2..N iterate in: the volume itself at ``g = 0``, else
    `shfit.fields.multiscatter.reduced_medium` (the similarity relation; the volume itself for
    ``g < 0``), or None when `shfit.fields.multiscatter` has none (g != 0 not implemented)."""
    if g == 0.0:
        return volume
    red = getattr(msc, "reduced_medium", None)
    return None if red is None else red(volume, g)


def _rel_abs(img, ref, mask) -> float:
    """``mean |img - ref| / mean ref`` over ``mask``."""
    img, ref = np.asarray(img, np.float64), np.asarray(ref, np.float64)
    return float(np.mean(np.abs(img - ref)[mask]) / np.mean(ref[mask]))


def _errors(img, ref, mask) -> dict:
    e = C.image_error(np.asarray(img), np.asarray(ref))
    return dict(mean_abs_rel=_rel_abs(img, ref, mask), flip=e["flip"], rel_mse=e["rel_mse"],
                psnr_db=e["psnr_db"])


def _chain(vol, seed, count: int, kw: dict) -> tuple[list, dict]:
    """``count`` bounces of ``seed``: the list of each ``t^{(n)}`` and the timing of the
    calls (the first one's compile time apart; the median over the compiled calls)."""
    per, secs = [], []
    t, run0, comp = first_call(lambda: msc.bounce(vol, seed, **kw), repeat=False)
    per.append(t)
    for _ in range(count - 1):
        t0 = time.perf_counter()
        t = jax.block_until_ready(msc.bounce(vol, t, **kw))
        secs.append(time.perf_counter() - t0)
        per.append(t)
    med = float(np.median(secs)) if secs else run0
    return per, dict(bounce_s=med, bounce_min_s=min(secs, default=run0),
                     bounce_max_s=max(secs, default=run0), compiled_calls=len(secs),
                     compile_s=comp, first_call_s=run0 + comp,
                     per_call_s=[run0] + secs)


def _sweeps(setup, vol, res, repeats):
    """The dense SH sweep and the sun's sweep of ``vol`` at ``res`` (timed):
    ``(gx, gy, gz, K + 1)`` and the timings."""
    kw = setup.transfer_kw
    t_sh = C.timed(lambda: dense_grid_sweep(vol, res, setup.bands, **kw), repeats)
    t_sun = C.timed(lambda: sun_transmittance_grid(vol, res, setup.sun.direction,
                                                   step=setup.vis_step), repeats)
    seed = jnp.concatenate([t_sh.result, t_sun.result[..., None]], axis=-1)
    return seed, dict(dense_sweep=t_sh.record("run_s"), sun_sweep=t_sun.record("run_s"),
                      seed_s=t_sh.median_s + t_sun.median_s)


def _seed(setup, red, res, repeats):
    """The single-scattering transfer ``t`` of the medium (with the sun's ``T``) at
    ``res``, the bounce chain's seed (``t`` itself, or with a reduced medium ``red``
    its ``t*``) and the forward transfer ``t* - t`` (None at g = 0); the timings: the
    seed's cost is every sweep the bounces need."""
    one, t1 = _sweeps(setup, setup.volume, res, repeats)
    if red is setup.volume:
        return one, one, None, t1
    seed, t2 = _sweeps(setup, red, res, repeats)
    return one, seed, seed - one, dict(single=t1, reduced=t2,
                                       seed_s=t1["seed_s"] + t2["seed_s"])


def _fields(setup, grid, K):
    """``grid (gx, gy, gz, K + 1)`` as the renderer's sky field and sun field."""
    vol = setup.volume
    lo, hi = vol.bbox_min, vol.bbox_max
    return DenseGrid(grid[..., :K], lo, hi), SunGrid(grid[..., K], lo, hi)


def _fitted(setup, cfg, quick):
    """The config's ``[fit]`` models fitted to exact SH (and the sun's ``T``) at the
    config's ``[sampling]`` samples, as `shfit.app.run.stage_fit` does."""
    sc, vol = cfg.sampling, setup.volume
    skw = {}
    if sc.strategy == "isosurface":
        skw = dict(threshold=sc.threshold, inside_fraction=sc.inside_fraction,
                   outside_fraction=sc.outside_fraction)
    count = min(sc.count, QUICK_SAMPLES) if quick else sc.count
    pts = place_samples(sc.strategy, vol, count, seed=sc.seed, scene=setup.scene, **skw)
    pts = getattr(pts, "points", pts)
    vals = transfer_at(vol, pts, setup.bands, **setup.transfer_kw)
    T = sun_transmittance_at(vol, pts, setup.sun.direction, step=setup.vis_step)
    out = {}
    for m in FITS:
        f = fit_model(m, cfg, pts, vals, vol, camera=setup.camera, light_sh=setup.light_sh)
        s = SunFitted(fit_model(m, cfg, pts, T[:, None], vol, camera=setup.camera))
        out[m] = (f, s, int(f.storage_bytes) + int(s.storage_bytes))
    return out, dict(strategy=sc.strategy, count=int(pts.shape[0]))


@dataclasses.dataclass(frozen=True, eq=False)
class Cloud:
    """One cloud at one ``g``: its config and run setup, the medium its bounces 2..N
    iterate in (``red``), the converged count ``M``, the table's ``Ns``, the methods'
    grid ``res`` and the reference's ``ref_res``."""

    name: str
    g: float
    cfg: Any
    setup: RunSetup
    red: Any
    M: int
    Ns: list
    res: Any
    ref_res: tuple

    @property
    def lit(self) -> dict:
        return dict(phase_g=self.g, sun=self.setup.sun)


class Series(NamedTuple):
    """The bounces' partial sums and the converged image: ``cum[n-1]`` bounces 2..n
    (the forward part counts from bounce 2), the covered-pixel ``mask``, each bounce's
    mean radiance, the image up to ``M``, the converged image, the tail's share and
    the last two radiance ratios."""

    cum: np.ndarray
    mask: np.ndarray
    means: list
    upto_M: np.ndarray
    conv: np.ndarray
    tail: float
    q: float
    q_prev: float


def make_cloud(name: str, g: float, args) -> Cloud:
    """The config of cloud ``name`` at albedo `ALBEDO` and HG ``g``, and its run setup."""
    quick = args.quick
    over = [f"scene.albedo={ALBEDO}", f"scene.phase_g={g}", f"camera.width={args.size}",
            f"camera.height={args.size}", "render.bounces=1"]
    cfg = load_config(C.ROOT / SCENES[name], over + (QUICK_OVERRIDES if quick else []))
    setup = RunSetup.from_config(cfg, probes=False)
    if setup.sun is None:
        raise SystemExit(f"bench_bounces: {SCENES[name]} has no direct sun")
    vol = setup.volume
    red = _bounce_medium(vol, g)
    M = args.converged
    Ns = [n for n in args.bounces if n <= M]
    res = ms_resolution(cfg, vol)  # what shfit run's methods carry
    ref_res = tuple(min(int(v), 2 * r) for v, r in zip(vol.shape, res, strict=True))
    C.log(f"{name}, g = {g:g}: volume {vol.shape}, grid {res}, reference grid {ref_res},"
          f" {args.size}^2, M = {M}")
    return Cloud(name, g, cfg, setup, red, M, Ns, res, ref_res)


def precompute(c: Cloud, repeats: int):
    """1. Precompute on the methods' grid: the seed, then ``M - 1`` bounces:
    ``(single, fwd, seed timings, per-bounce transfer, chain timings)``."""
    single, seed, fwd, seed_t = _seed(c.setup, c.red, c.res, repeats)
    per, chain_t = _chain(c.red, seed, c.M - 1, c.setup.transfer_kw)
    C.log(f"  seed {seed_t['seed_s']:.2f} s; bounce {chain_t['bounce_s']:.3f} s"
          f" ({chain_t['bounce_min_s']:.3f}-{chain_t['bounce_max_s']:.3f}, compile"
          f" {chain_t['compile_s']:.1f} s)")
    return single, fwd, seed_t, per, chain_t


def render_bounces(c: Cloud, single, fwd, per, repeats: int):
    """2. Renders: the exact single scattering once; each bounce's image (linear in the
    grid: the N-bounce image is their partial sum); the dense grid single and with its
    bounces folded, interleaved. ``(ss, bimg, fimg, one, rt, renders)``."""
    setup, cfg, lit = c.setup, c.cfg, c.lit
    vol, cam, K = setup.volume, setup.camera, setup.bands ** 2
    ref_t = C.timed(lambda: render.render_reference(
        vol, setup.env, cam, directions=cfg.render.reference_directions,
        shadow_step=setup.vis_step, **lit, **setup.render_kw), repeats=0)
    ss = np.asarray(ref_t.result, np.float64)
    mkw = setup.render_kw
    # the diffuse bounces with the isotropic phase; the forward part (g > 0) with HG
    bimg = [np.asarray(render.ms_image(vol, t, setup.light_sh, cam, sun=setup.sun, **mkw),
                       np.float64) for t in per]
    fimg = 0.0 if fwd is None else np.asarray(render.ms_image(
        vol, fwd, setup.light_sh, cam, sun=setup.sun, phase_g=c.g, **mkw), np.float64)
    ms_t = C.timed(lambda: render.ms_image(vol, per[0], setup.light_sh, cam, sun=setup.sun,
                                        **mkw), repeats)
    one = _fields(setup, single, K)
    nmax = max(c.Ns)
    # what shfit run folds into the dense grid: the diffuse bounces (g = 0) or the
    # forward part (g > 0; the diffuse ones are then the separate ms_image)
    if nmax == 1:
        folded = one
    elif fwd is None:
        folded = _fields(setup, single + sum(per[1:nmax - 1], per[0]), K)
    else:
        folded = _fields(setup, single + fwd, K)

    def dense_render(f):
        return lambda: render.render_image(vol, f[0], setup.light_sh, cam,
                                           background=setup.env, sun_field=f[1], **lit,
                                           **setup.render_kw)

    rt = C.interleaved({"dense_single": dense_render(one),
                        f"dense_{nmax}_bounces": dense_render(folded)}, repeats)
    renders = dict(reference_single_s=ref_t.median_s, reference_compile_s=ref_t.compile_s,
                   ms_image=ms_t.record("render_s"),
                   **{k: t.record("render_s") for k, t in rt.items()})
    return ss, bimg, fimg, one, rt, renders


def converged(c: Cloud, ss, bimg, fimg) -> Series:
    """3a. The bounces' partial sums and the converged image: ``M`` bounces plus the
    geometric tail."""
    # cum[n-1]: bounces 2..n (the forward part counts from bounce 2)
    cum = np.cumsum(np.stack([np.zeros_like(ss)] + bimg), axis=0)
    cum[1:] += fimg
    _, d = c.setup.camera.rays()
    bg = np.asarray(c.setup.env.radiance(d), np.float64)
    M = c.M
    upto_M = ss + cum[M - 1]
    mask = np.abs(upto_M - bg) > COVERED_REL * np.mean(upto_M)
    means = [float(np.mean(b[mask])) for b in bimg]
    # the bounce operator's power iteration: late bounces keep their shape and shrink by
    # its dominant eigenvalue q, so the light after bounce M is bimg_M q / (1 - q)
    q = means[-1] / means[-2] if means[-2] > 0 else None
    if q is None or not 0 < q < 1:
        raise SystemExit(f"bench_bounces: {c.name}: bounce {M} / {M - 1} radiance ratio"
                         f" {q}: not a converging series")
    conv = upto_M + bimg[-1] * (q / (1 - q))
    tail = float(np.mean((conv - upto_M)[mask]) / np.mean(conv[mask]))
    q_prev = means[-2] / means[-3]
    return Series(cum, mask, means, upto_M, conv, tail, q, q_prev)


def own_errors(c: Cloud, quick: bool, one, rt, ss, mask):
    """3b. The fields' own error: the dense grid's and the fits' single scattering
    against the reference's. ``(own, dense_ss, fit_ss, sampling)``."""
    setup, vol = c.setup, c.setup.volume
    dense_ss = np.asarray(rt["dense_single"].result, np.float64)
    fits, sampling = _fitted(setup, c.cfg, quick)
    own = {"dense": dict(storage_bytes=int(one[0].storage_bytes + one[1].storage_bytes),
                         **_errors(dense_ss, ss, mask))}
    fit_ss = {}
    for m, (f, s, nbytes) in fits.items():
        fit_ss[m] = np.asarray(render.render_image(vol, f, setup.light_sh, setup.camera,
                                                   background=setup.env, sun_field=s,
                                                   **c.lit, **setup.render_kw), np.float64)
        own[m] = dict(storage_bytes=nbytes, **_errors(fit_ss[m], ss, mask))
    return own, dense_ss, fit_ss, sampling


def error_rows(c: Cloud, s: Series, ss, dense_ss, fit_ss, seed_t, chain_t) -> list:
    """3c. The table: N bounces against ``M`` (converged), per field."""
    rows = []
    conv, mask = s.conv, s.mask
    for N in c.Ns:
        extra = s.cum[N - 1]
        row = dict(N=N, bounce_s=None if N == 1 else chain_t["per_call_s"][N - 2],
                   precompute_s=(seed_t.get("single", seed_t)["seed_s"] if N == 1 else
                                 seed_t["seed_s"] + (N - 1) * chain_t["bounce_s"]),
                   mean_bounce_radiance=None if N == 1 else s.means[N - 2],
                   truncation=_errors(ss + extra, conv, mask),
                   dense=_errors(dense_ss + extra, conv, mask),
                   **{m: _errors(fit_ss[m] + extra, conv, mask) for m in FITS})
        rows.append(row)
        C.log(f"  N = {N}: truncation mean|diff|/mean {row['truncation']['mean_abs_rel']:.4f}"
              f" FLIP {row['truncation']['flip']:.4f}; local FLIP {row['local']['flip']:.4f}")
    return rows


def bounces_needed(own: dict, rows: list) -> dict:
    """The smallest N whose truncation error is below each field's own error, by each
    metric (None: none)."""
    needed = {}
    for m, e in own.items():
        needed[m] = {}
        for key in ("mean_abs_rel", "flip"):
            hit = [r["N"] for r in rows if r["truncation"][key] < e[key]]
            needed[m][key] = hit[0] if hit else None
    return needed


def reference_grid(c: Cloud, ss, cum, mask) -> dict:
    """The reference's grid (full runs): its bounce cost and the methods' grid error."""
    setup, g, red = c.setup, c.g, c.red
    vol, cam, mkw = setup.volume, setup.camera, setup.render_kw
    nr = min(REF_GRID_BOUNCES, c.M)
    C.log(f"  reference grid {c.ref_res}: seed + {nr - 1} bounces ...")
    _, rseed, rfwd, rseed_t = _seed(setup, red, c.ref_res, 1)
    rper, rchain_t = _chain(red, rseed, nr - 1, setup.transfer_kw)
    rimg = np.asarray(render.ms_image(vol, sum(rper[1:], rper[0]), setup.light_sh, cam,
                                   sun=setup.sun, **mkw), np.float64)
    if rfwd is not None:
        rimg = rimg + np.asarray(render.ms_image(vol, rfwd, setup.light_sh, cam,
                                              sun=setup.sun, phase_g=g, **mkw))
    ref_n = ss + rimg
    ref_grid = dict(resolution=list(c.ref_res), bounces=nr, **rseed_t, **rchain_t,
                    methods_grid_vs_reference_grid=_errors(ss + cum[nr - 1], ref_n, mask),
                    single_vs_reference_grid=_errors(ss, ref_n, mask))
    C.log(f"  reference grid: bounce {rchain_t['bounce_s']:.2f} s; methods' grid vs it"
          f" at N = {nr}: FLIP {ref_grid['methods_grid_vs_reference_grid']['flip']:.4f}")
    return ref_grid


def bench_cloud(name: str, g: float, args, repeats: int) -> dict:
    c = make_cloud(name, g, args)
    single, fwd, seed_t, per, chain_t = precompute(c, repeats)
    ss, bimg, fimg, one, rt, renders = render_bounces(c, single, fwd, per, repeats)
    s = converged(c, ss, bimg, fimg)
    own, dense_ss, fit_ss, sampling = own_errors(c, args.quick, one, rt, ss, s.mask)
    rows = error_rows(c, s, ss, dense_ss, fit_ss, seed_t, chain_t)
    needed = bounces_needed(own, rows)
    ref_grid = None if args.no_reference_grid else reference_grid(c, ss, s.cum, s.mask)
    vol, cfg = c.setup.volume, c.cfg
    return dict(scene=name, config=SCENES[name], phase_g=g, albedo=ALBEDO,
                shape=list(vol.shape), grid=list(c.res), size=[args.size, args.size],
                directions=cfg.visibility.directions,
                reference_directions=cfg.render.reference_directions, bands=c.setup.bands,
                converged_bounces=c.M, tail_after_converged=s.tail, tail_ratio=s.q,
                tail_ratio_previous=s.q_prev,
                upto_converged_vs_converged=_errors(s.upto_M, s.conv, s.mask),
                covered_pixels=int(s.mask[..., 0].sum()), seed=seed_t, bounce=chain_t,
                renders=renders, sampling=sampling, own_error=own, rows=rows,
                bounces_needed=needed, reference_grid=ref_grid)


def _md_cloud(r: dict) -> list[str]:
    f = C.fnum
    b, rd, mc = r["bounce"], r["renders"], r.get("machine", {})
    load = (mc.get("loadavg_start") or [None])[0], (mc.get("loadavg_end") or [None])[0]
    out = [f"### {r['scene']}, g = {r['phase_g']:g} ({'x'.join(map(str, r['shape']))} voxels,"
           f" grid {'x'.join(map(str, r['grid']))}, {r['size'][0]}x{r['size'][1]},"
           f" converged = {r['converged_bounces']} bounces)", "",
           f"Measured at `{(mc.get('git') or '?')[:9]}`{' (dirty)' if mc.get('dirty') else ''},"
           f" load {f(load[0], '.1f')} -> {f(load[1], '.1f')}, {f(r.get('wall_s'), '.0f')} s"
           f" wall; {r['directions']} directions, reference {r['reference_directions']};"
           f" samples: {r['sampling']['count']} ({r['sampling']['strategy']}).", "",
           f"Seed (dense SH sweep + sun sweep) {f(r['seed']['seed_s'], '.2f')} s; one bounce"
           f" {f(b['bounce_s'], '.3f')} s (min-max {f(b['bounce_min_s'], '.3f')}-"
           f"{f(b['bounce_max_s'], '.3f')} over {b['compiled_calls']} compiled calls), compile"
           f" {f(b['compile_s'], '.1f')} s. Render: dense single"
           f" {f(rd['dense_single']['render_s'], '.3f')} s, dense with bounces folded"
           f" {f(next(v['render_s'] for k, v in rd.items() if k.endswith('_bounces')), '.3f')}"
           f" s, the bounces' image alone (ms_image) {f(rd['ms_image']['render_s'], '.3f')} s,"
           f" the reference's single scattering {f(rd['reference_single_s'], '.1f')} s."
           f" Converged: bounces 1..{r['converged_bounces']} plus the geometric tail of the"
           f" last bounce (ratio {f(r['tail_ratio'], '.3f')}, the one before"
           f" {f(r['tail_ratio_previous'], '.3f')}): {f(r['tail_after_converged'], '.2g')} of"
           " the mean radiance.", "",
           "| N | bounce s | precompute s | truncation mean\\|diff\\|/mean | truncation FLIP"
           " | dense FLIP | global FLIP | local FLIP |",
           "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in r["rows"]:
        out.append(f"| {row['N']} | {f(row['bounce_s'], '.3f')} | {f(row['precompute_s'], '.2f')}"
                   f" | {f(row['truncation']['mean_abs_rel'], '.4f')}"
                   f" | {f(row['truncation']['flip'], '.4f')} | {f(row['dense']['flip'], '.4f')}"
                   f" | {f(row['global']['flip'], '.4f')} | {f(row['local']['flip'], '.4f')} |")
    out += ["", "Fields' own error (single scattering against the reference's):"
                " " + "; ".join(
                    f"{m} {C.fmt_bytes(e['storage_bytes'])} mean|diff|/mean"
                    f" {f(e['mean_abs_rel'], '.4f')}, FLIP {f(e['flip'], '.4f')} (truncation"
                    f" below it from N = {f(r['bounces_needed'][m]['mean_abs_rel'], 'd')} /"
                    f" {f(r['bounces_needed'][m]['flip'], 'd')})"
                    for m, e in r["own_error"].items()) + "."]
    rg = r.get("reference_grid")
    if rg:
        out += ["", f"Reference grid {'x'.join(map(str, rg['resolution']))}: seed"
                f" {f(rg['seed_s'], '.2f')} s, one bounce {f(rg['bounce_s'], '.2f')} s"
                f" ({f(rg['bounce_min_s'], '.2f')}-{f(rg['bounce_max_s'], '.2f')}, compile"
                f" {f(rg['compile_s'], '.1f')} s); at N = {rg['bounces']} the methods' grid"
                f" against it: mean|diff|/mean"
                f" {f(rg['methods_grid_vs_reference_grid']['mean_abs_rel'], '.4f')}, FLIP"
                f" {f(rg['methods_grid_vs_reference_grid']['flip'], '.4f')} (single"
                f" scattering alone against it: FLIP"
                f" {f(rg['single_vs_reference_grid']['flip'], '.4f')})."]
    return out


def markdown(res: dict) -> str:
    m = res["machine"]
    lines = ["## bench_bounces", "",
             f"Albedo {ALBEDO}, sky + direct sun; {m.get('cpus')}-core CPU, {m.get('dtype')}."
             " Bounce s: that bounce's own call (bounce 2's less its compile time);"
             " precompute s: the seed plus N - 1 times the median bounce."
             " Truncation: exact single scattering + bounces 2..N of the grid against the"
             " same with the converged count; dense/global/local: the field's single"
             " scattering + bounces 2..N of the grid against the converged image.", ""]
    for r in res["clouds"]:
        if "skipped" in r:
            lines += [f"### {r['scene']}, g = {r['phase_g']:g}: skipped ({r['skipped']})", ""]
            continue
        lines += _md_cloud(r) + [""]
    return "\n".join(lines)


def _ints(s: str) -> list[int]:
    return sorted({int(v) for v in s.split(",") if v.strip()})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--size", type=int, default=None)
    ap.add_argument("--bounces", type=_ints, default=None,
                    help=f"N list (default {','.join(map(str, BOUNCES))})")
    ap.add_argument("--converged", type=int, default=None,
                    help="bounces of the converged image (24; 8 with --quick)")
    ap.add_argument("--g", type=lambda s: [float(v) for v in s.split(",")], default=[0.0, 0.6])
    ap.add_argument("--scenes", type=lambda s: s.split(","), default=list(SCENES))
    ap.add_argument("--no-reference-grid", action="store_true",
                    help="skip the reference's grid (on by default without --quick)")
    ap.add_argument("--merge", action="store_true",
                    help="keep the results file's clouds (scene, g) that this run does not"
                         " measure (each cloud records its own machine facts)")
    args = ap.parse_args(argv)
    args.size = args.size or (32 if args.quick else 64)
    args.converged = args.converged or (8 if args.quick else 24)
    args.bounces = args.bounces or list(QUICK_BOUNCES if args.quick else BOUNCES)
    args.no_reference_grid = args.no_reference_grid or args.quick
    if args.converged < 7 or min(args.bounces) < 1:
        raise SystemExit("bench_bounces: --converged must be >= 7 (at least 5 compiled"
                         " bounce calls) and every --bounces >= 1")
    for s in args.scenes:
        if s not in SCENES:
            raise SystemExit(f"bench_bounces: --scenes {s!r}: expected one of"
                             f" {', '.join(SCENES)}")
    repeats = 2 if args.quick else C.REPEATS
    facts = C.machine_facts()
    t0 = time.perf_counter()
    clouds = []
    for name in args.scenes:
        for g in args.g:
            if name == "wdas" and not C.WDAS.is_file():
                clouds.append(dict(scene=name, phase_g=g, skipped=f"{C.WDAS} is absent"))
                continue
            if g != 0 and not hasattr(msc, "reduced_medium"):
                clouds.append(dict(scene=name, phase_g=g, skipped="shfit.fields.multiscatter takes"
                                   " no phase_g (bounces of an anisotropic phase)"))
                continue
            cf, tc = C.machine_facts(), time.perf_counter()
            r = bench_cloud(name, g, args, repeats)
            clouds.append(dict(r, wall_s=time.perf_counter() - tc, machine=C.finish_facts(cf)))
    path = C.results_path("bench_bounces", args.quick)
    if args.merge and path.is_file():
        done = {(c["scene"], c["phase_g"]) for c in clouds}
        old = [c for c in json.loads(path.read_text())["clouds"]
               if (c["scene"], c["phase_g"]) not in done and "skipped" not in c]
        order = {(s, g): i for i, (s, g) in enumerate(
            (s, g) for s in SCENES for g in sorted({c["phase_g"] for c in clouds + old}))}
        clouds = sorted(clouds + old, key=lambda c: order.get((c["scene"], c["phase_g"]), 0))
    out = dict(albedo=ALBEDO, bounces=args.bounces, converged=args.converged,
               size=args.size, quick=args.quick, clouds=clouds,
               wall_s=time.perf_counter() - t0, machine=C.finish_facts(facts))
    md = markdown(out)
    C.write_json(path, out)
    C.write_text(C.results_path("bench_bounces", args.quick, ".md"), md + "\n")
    print(md)
    C.log(f"wrote {path} (.md) in {out['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
