"""Where the multiple-scattering tests' allowances come from: our exact single scattering
plus the dense grid's bounces 2..N against long Mitsuba 3 runs (issue 14).

Run:  python -m experiments.mitsuba_allowances [--quick] [--spp 256] [--seeds 16]
                                              [--g 0,0.6,-0.3] [--scenes ...]
                                              [--bounces 2,8] [--grid N]
Out:  experiments/results/mitsuba_allowances.json (``--quick``: ``_quick.json``) and a
      printed table.

For every case of ``tests/interop/test_mitsuba.py``'s multiple-scattering tests (the
16^3 Gaussian blob, procedural cloud and Disney cloud at albedo 0.99 under the sky and a
direct sun, HG g = 0 and 0.6, N = 2 and 8 bounces; the Disney cloud is skipped without
``../shared/data``) it renders our image the way the tests do, with what they share
(`shfit.testing`: `pixel_image`, the reference plus `bounces_extra`'s bounces on the
volume's own 16^3 grid, 64 directions) and ``volpath`` with ``max_depth = N + 1`` at
``--seeds`` x ``--spp`` (Mitsuba's noise then 16x below the tests' 16 x 16), and
reports, over the pixels the medium covers:

- ``global``: the summed difference, ours minus Mitsuba, as a fraction of our bounces'
  light (the tests' global allowance is the largest ``|global|`` over the scenes a test
  runs on, plus 25%); ``global_se`` its standard error in the same unit;
- ``per_pixel``: the 97th percentile over pixel-channels of the smallest allowance ``a``
  with which the pixel passes the tests' z-test ``|diff| <= Z_PASS sqrt(se^2 + (b_0 +
  a B)^2)``: ``b_0`` the reference's own budget (`REF_REL_BIAS` and the footprint term),
  ``B`` the pixel's bounce light floored at 5% of its mean over the covered pixels;
- ``sensitivity``: the global difference with the bounces left out, in the same unit.

g = -0.3 (``--g``, not in the tests): bounces 2..N with the isotropic phase in the medium
as it is (`shfit.fields.multiscatter`: no negative forward peak), the stated approximation's
measured error.

``--quick``: the blob only, 16 x 64 spp. ``--grid N``: the bounce grid at ``N`` nodes a
side instead of the volume's 16 (its convergence; written to
``mitsuba_allowances_grid<N>.json``, which the tests do not read), e.g. ``--scenes
sphere_cloud --g 0 --bounces 2 --grid 32``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from shfit import testing as T

from . import _common as C

#: The tests' per-pixel pass fraction and the floor of a pixel's bounce light.
PASS_QUANTILE = 97.0
BOUNCE_FLOOR = 0.05


def _wdas():
    """The Disney cloud z-up in the normalised box (as the tests load it); raises
    FileNotFoundError without ``../shared/data``."""
    from shfit.core.volume import normalized_box, y_up_to_z_up
    from shfit.io.volumes import load_volume

    if not C.WDAS.is_file():
        raise FileNotFoundError(f"{C.WDAS} is absent")
    return normalized_box(y_up_to_z_up(load_volume(C.WDAS)))


def measure(scene: str, g: float, bounces, seeds: int, spp: int,
            grid: int | None = None, albedo: float | None = None) -> dict:
    from shfit.core.metrics import image_error
    from shfit.interop import mitsuba as sm
    from shfit.transport.sun import Sun

    vol = T.ms_scene(scene, _wdas)
    if albedo is not None:
        vol = vol.replace(albedo=albedo)
    env, sun = T.agreement_sky(sun=False), Sun(T.SUN_DIR, T.SUN_IRRADIANCE)
    cam = T.agreement_camera(T.MS_SMALL)
    t0 = time.perf_counter()
    ours, fine, bl = T.pixel_image(vol, env, cam,
                                   T.bounces_extra(vol, env, sun, bounces, g, grid),
                                   phase_g=g, sun=sun)
    t1 = time.perf_counter()
    s = np.asarray(sm.render_mitsuba_seeds(vol, env, cam, spp=spp, seeds=range(seeds),
                                           variant=T.VARIANT,
                                           max_depth=-1 if bounces == "all" else bounces + 1,
                                           phase_g=g, sun=sun), np.float64)
    t2 = time.perf_counter()
    mean, se = s.mean(0), s.std(0, ddof=1) / np.sqrt(s.shape[0])
    foot_abs, _ = T.footprint_residual(fine, T.SUPERSAMPLE)
    covered = T.covered_pixels(ours, env, cam)
    diff = ours - mean
    total_bl = float(np.sum(np.abs(bl[covered])))
    B = np.maximum(np.abs(bl), BOUNCE_FLOOR * float(np.mean(np.abs(bl[covered]))))
    b0 = T.reference_budget(ours, foot_abs)
    need = np.sqrt(np.maximum((diff / T.Z_PASS) ** 2 - se**2, 0.0))
    a = np.maximum(need - b0, 0.0) / B
    # the image's own error beside Mitsuba's noise: mean |diff| / mean over the covered
    # pixels against its expectation from the seeds' standard error (sqrt(2/pi) se),
    # HDR-FLIP against Mitsuba's mean, and one half of the seeds against the other
    half = s.shape[0] // 2
    m = float(np.mean(ours[covered]))
    flip = float(image_error(ours, mean)[0]["flip"])
    noise_flip = float(image_error(s[:half].mean(0), s[half:].mean(0))[0]["flip"]) \
        if half else float("nan")
    return {
        "scene": scene, "g": g, "bounces": bounces, "seeds": seeds, "spp": spp,
        "albedo": float(np.asarray(vol.albedo).reshape(-1)[0]),
        "grid": grid or list(vol.shape),
        "mean_abs_rel": float(np.mean(np.abs(diff[covered]))) / m,
        "noise_mean_abs_rel": float(np.sqrt(2 / np.pi) * np.mean(se[covered])) / m,
        "flip": flip, "noise_flip_halves": noise_flip,
        "global": float(np.sum(diff[covered])) / total_bl,
        "global_se": float(np.sqrt(np.sum(se[covered] ** 2))) / total_bl,
        "per_pixel": float(np.percentile(a[covered], PASS_QUANTILE)),
        "sensitivity": float(np.sum((diff - bl)[covered])) / total_bl,
        "of_image": float(np.sum(diff[covered])) / float(np.sum(ours[covered])),
        "ours_s": t1 - t0, "mitsuba_s": t2 - t1,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--spp", type=int, default=None)
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--g", default="0,0.6,-0.3", help="HG g values (comma list)")
    ap.add_argument("--scenes", default=None, help="comma list (default: all three)")
    ap.add_argument("--bounces", default="2,8",
                    help="N values (comma list; \"all\": converged, max_depth = -1)")
    ap.add_argument("--albedo", type=float, default=None,
                    help="the scenes' albedo (default: theirs, 0.99)")
    ap.add_argument("--name", default=None, help="results file name (default: by --grid)")
    ap.add_argument("--grid", type=int, default=None, help="bounce grid nodes a side")
    args = ap.parse_args(argv)
    facts = C.machine_facts()
    spp = args.spp or (64 if args.quick else 256)
    scenes = (args.scenes.split(",") if args.scenes else
              ["gaussian_blob"] if args.quick else list(T.MS_SCENES))
    rows = []
    for scene in scenes:
        try:
            T.ms_scene(scene, _wdas)
        except (OSError, ValueError) as e:  # the Disney cloud is skipped without data
            C.log(f"{scene}: skipped ({type(e).__name__}: {e})")
            continue
        for g in (float(x) for x in args.g.split(",")):
            for n in (x if x == "all" else int(x) for x in args.bounces.split(",")):
                r = measure(scene, g, n, args.seeds, spp, args.grid, args.albedo)
                rows.append(r)
                C.log(f"{scene:14s} g={g:<4} a={r['albedo']} N={n}: global"
                      f" {r['global']:+.4f} (se {r['global_se']:.4f}), per pixel"
                      f" {r['per_pixel']:.3f}, bounces left out {r['sensitivity']:+.3f};"
                      f" mean|diff|/mean {r['mean_abs_rel']:.4f} (noise"
                      f" {r['noise_mean_abs_rel']:.4f}), FLIP {r['flip']:.4f} (halves"
                      f" {r['noise_flip_halves']:.4f})  [{r['ours_s']:.0f} s + Mitsuba"
                      f" {r['mitsuba_s']:.0f} s]")
    out = {"machine": C.finish_facts(facts), "pass_quantile": PASS_QUANTILE,
           "bounce_floor": BOUNCE_FLOOR, "rows": rows}
    name = args.name or "mitsuba_allowances" + (f"_grid{args.grid}" if args.grid else "")
    path = C.results_path(name, args.quick)
    C.write_json(path, out)
    C.log(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
