"""Relighting against rendering anew (bench_speed_error): transfer images once, then
`relight` under a new environment, against a fresh `render_image` of the same view and,
when `mitsuba` imports, against Mitsuba 3 rendering the new environment from scratch at
the relit image's FLIP (`experiments._mitsuba`).
"""

from __future__ import annotations

import numpy as np

from shfit.render import image as render
from shfit.scene import lighting as lighting

from ._harness import BenchScene, image_error
from ._mitsuba import mitsuba_match, mitsuba_sweep, pixel_reference, public_sweep
from ._results import log, ratio
from ._timing import timed

#: The relighting pair: transfer images rendered once, relit from the first to the second.
RELIGHT_FROM, RELIGHT_TO = "soft_sky", "sun12"


def relighting(sc: BenchScene, field, bands, envs, refs, a) -> dict:
    env_a, env_b = envs[RELIGHT_FROM], envs[RELIGHT_TO]
    lb = lighting.project_sh(env_b, bands)
    cam = render.Camera(sc.cam.origin, sc.cam.target, fov=sc.cam.fov, width=a.relight_size,
                        height=a.relight_size)
    t = timed(lambda: render.transfer_images(sc.volume, field, cam, **sc.rkw))
    ti, ti_s, ti_c = t.result, t.median_s, t.compile_s
    t_relight = timed(lambda: render.relight(ti, lb, background=env_b))
    best = t_relight.median_s
    t = timed(lambda: render.render_image(sc.volume, field, lb, cam, background=env_b,
                                          **sc.rkw))
    fresh_s, fresh_c = t.median_s, t.compile_s
    # The relit image scored is the one timed (a.relight_size = the error size).
    relit_err = image_error(t_relight.result, refs[RELIGHT_TO])
    out = dict(size=cam.width, timed_size=cam.width, error_size=sc.cam_err.width,
               pair=[RELIGHT_FROM, RELIGHT_TO],
               field=getattr(field, "name", type(field).__name__), bands=bands,
               transfer_images_s=ti_s, transfer_images_compile_s=ti_c, relight_s=best,
               relight_min_s=t_relight.min_s, relight_max_s=t_relight.max_s,
               fresh_render_s=fresh_s, fresh_compile_s=fresh_c,
               fresh_over_relight=ratio(fresh_s, best), relit_image=relit_err)
    log(f"relight {best * 1e3:.2f} ms vs fresh render {fresh_s:.3f} s "
        f"(x{out['fresh_over_relight']:.0f}); relit FLIP {relit_err['flip']:.4f}")
    del env_a
    out["mitsuba"] = mitsuba_compare(sc, cam, env_b, relit_err["flip"], best, fresh_s,
                                     ti_s, a)
    return out


def mitsuba_compare(sc, cam, env, flip_target, relight_s, fresh_s, ti_s, a) -> dict:
    """Mitsuba 3 rendering ``env`` from scratch at the relit image's FLIP: scored against
    the pixel-averaged reference (its box filter), the spp interpolated log-log on each
    sampler's sweep, the best sampler timed apart from its scene load
    (`_common.mitsuba_sweep`, `mitsuba_match`)."""
    try:  # Mitsuba is optional: the comparison is reported as unavailable without it
        import mitsuba  # noqa: F401

        from shfit.interop import mitsuba as sm  # noqa: F401
    except ImportError as e:
        return dict(available=False, reason=f"mitsuba does not import: {e}")
    try:
        tb = pixel_reference(sc.volume, env, cam, directions=sc.cfg.render.reference_directions,
                             shadow_step=sc.vstep)
        ref_box = np.asarray(tb.result)
        sweep = mitsuba_sweep(sc.volume, env, cam, ref_box, a.spps, seed0=0)
        m = mitsuba_match(sweep, sc.volume, env, cam, ref_box, flip_target,
                          repeats=a.repeats)
        ms = m.get("render_s")
        out = dict(available=True, variant=sweep["variant"], size=cam.width,
                   pixel_reference_s=tb.median_s, sweep=public_sweep(sweep), match=m,
                   flip_target=flip_target, reached_flip=bool(m.get("reached")),
                   mitsuba_over_relight=ratio(ms, relight_s),
                   mitsuba_over_fresh=ratio(ms, fresh_s),
                   break_even_relights=(ti_s / (ms - relight_s)
                                        if ms is not None and ms > relight_s else None))
        if ms is not None:
            log(f"mitsuba at FLIP {flip_target:.4f}: {m['sampler']} {m['spp']} spp, "
                f"{ms:.3f} s; x{out['mitsuba_over_relight']:.0f} relight, "
                f"x{out['mitsuba_over_fresh']:.2f} fresh render")
        return out
    except Exception as e:  # noqa: BLE001 - report and carry on
        return dict(available=False, reason=f"{type(e).__name__}: {e}")
