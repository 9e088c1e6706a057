"""Mitsuba 3 at equal error (bench_vs_mitsuba, bench_speed_error, bench_sun): an spp
sweep per sampler scored against our pixel-averaged reference (`mitsuba_sweep`), and
the fewest samples reaching a FLIP, timed (`mitsuba_match`).
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np

from ._fronts import first_crossing
from ._harness import image_error
from ._results import log
from ._timing import REPEATS, Timing, timed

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
