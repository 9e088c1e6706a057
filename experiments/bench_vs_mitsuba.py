"""Speed against error: Mitsuba 3 (volpath, single scattering) next to our methods.

Same machine, same scene (the Disney cloud if ../shared/data has it, else a procedural
cloud; a sky with a sun), same camera, **one image size for every time and every error**
(``--size``; 64x64 in the full run, 32x32 with ``--quick``: the pixel-averaged
reference below costs four references, minutes each on 2 busy cores). Measured:

- **Two references, one per pixel definition.** Our renderer shoots one ray through
  each pixel centre; Mitsuba's film box-filters each pixel (the average over its
  footprint). Our methods are scored against our reference (`render_reference`, pixel
  centres); Mitsuba's images against the *pixel-averaged* reference
  (`shfit.interop.mitsuba.pixel_average_reference`: our reference on a 2x2 sub-pixel grid,
  box-filtered), so neither pays for the other's pixel definition. Mitsuba's own
  high-spp image is scored against both (``pixel_definition``: it agrees with the
  pixel average, not with the centres; tests/interop/test_mitsuba.py pins the agreement).
- **Mitsuba over an spp sweep for each sampler** (`_common.MITSUBA_SAMPLERS`:
  independent, stratified, multijitter, ldsampler), scene load and a warm-up render
  (LLVM kernel compilation) timed apart from the renders (`_common.mitsuba_sweep`).
- **Mitsuba at equal FLIP** (`_common.mitsuba_match`): for a target FLIP, each sampler's
  spp is interpolated log-log between the two spp of its sweep that bracket the target,
  rounded up to a count the sampler renders; the sampler needing the fewest samples is
  timed at that spp (median of `_common.REPEATS` renders, min-max beside), and the
  very images timed are scored (``timed_flip``, ``reached``).
- **Our methods**: exact_sh, the dense SH grid and a local fit (precompute, compile and
  render apart; renders interleaved with the bare march, median of `_common.REPEATS`),
  each against our reference. *New view*: Mitsuba at each method's FLIP / the method's
  render.
- **Relighting**: the method's transfer images once (timed, median of 5), then `relight`
  to a second sky; Mitsuba re-renders the second sky at the relit image's FLIP. Reported:
  the relight ratio (Mitsuba render / relight), the transfer-image pass beside it, and
  the break-even number of relights ``N* = transfer / (Mitsuba - relight)`` after which
  transfer images plus N relights cost less than N Mitsuba renders.

Errors: `shfit.core.metrics.image_error` (relative MSE, PSNR, HDR-FLIP of the image clamped
at zero). Every table row that reports an error records ``timed_size`` and
``error_size`` (equal). Output: ``experiments/results/bench_vs_mitsuba.json`` (atomic)
and ``bench_vs_mitsuba.png`` (error against time, log-log); ``--quick`` writes
``bench_vs_mitsuba_quick.json``/``.png`` instead.

    python -m experiments.bench_vs_mitsuba [--quick] [--size 64] [--variant llvm_ad_rgb]
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import NamedTuple

import numpy as np

from shfit import transfer_at
from shfit.core.volume import normalized_box, resampled, y_up_to_z_up
from shfit.fields.dense import dense_field
from shfit.fields.poly import fit_local
from shfit.interop import mitsuba as sm
from shfit.io.volumes import load_volume
from shfit.render.image import (
    Camera,
    bare_march,
    build_occupancy,
    relight,
    render_exact_sh,
    render_image,
    render_reference,
    transfer_images,
)
from shfit.sampling import density_samples
from shfit.scene.lighting import project_sh, sky
from shfit.scene.scenes import make_scene

from ._common import (
    REPEATS,
    WDAS,
    finish_facts,
    image_error,
    interleaved,
    log,
    machine_facts,
    mitsuba_match,
    mitsuba_sweep,
    mitsuba_variant,
    pixel_reference,
    public_sweep,
    ratio,
    results_path,
    save_figure,
    timed,
    write_json,
)

#: Sub-pixels per axis of the pixel-averaged reference (Mitsuba's box filter); its
#: residual footprint error is O(h^2 / (24 s^2)) of the image's Laplacian.
SUPERSAMPLE = 2


def build_scene(quick: bool, res: int | None):
    if WDAS.is_file():
        vol = normalized_box(y_up_to_z_up(load_volume(WDAS)))
        vol = resampled(vol, res or (32 if quick else 64))
        return "wdas_cloud_sixteenth", vol.replace(sigma_scale=16.0, albedo=0.95)
    return "sphere_cloud", make_scene("sphere_cloud", res or (32 if quick else 64)).volume


def skies(height):
    kw = dict(sun_size_deg=12.0, sun_strength=4.0, height=height, width=2 * height)
    a = sky((0.2, 0.4, 1.0), (0.9, 0.8, 0.7), (0.3, 0.2, 0.1), sun_dir=(0.5, -0.4, 0.75),
            **kw)
    b = sky((0.3, 0.35, 0.8), (1.0, 0.7, 0.5), (0.25, 0.2, 0.15), sun_dir=(-0.6, -0.3, 0.4),
            **kw)
    return a, b


def references(vol, env, cam, ref_dirs, label):
    """Our reference at pixel centres and pixel-averaged, each rendered once."""
    t = timed(lambda: render_reference(vol, env, cam, directions=ref_dirs), 0)
    tb = pixel_reference(vol, env, cam, SUPERSAMPLE, directions=ref_dirs)
    log(f"reference {label}: centres {t.median_s:.1f} s, pixel-averaged ({SUPERSAMPLE}x"
        f"{SUPERSAMPLE}) {tb.median_s:.1f} s")
    return (np.asarray(t.result), np.asarray(tb.result),
            dict(centre_s=t.median_s, centre_compile_s=t.compile_s,
                 pixel_average_s=tb.median_s, supersample=SUPERSAMPLE, directions=ref_dirs))


class Plan(NamedTuple):
    """A run's sizes: the image side, the Mitsuba variant, the reference's directions,
    SH bands, the Mitsuba spp sweep and its converged count, timing repeats."""

    size: int
    variant: str
    ref_dirs: int
    bands: int
    spps: list
    spp_hi: int
    repeats: int


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small smoke run")
    ap.add_argument("--size", type=int, default=None,
                    help="image width = height, timed and scored (default 64; 32 quick)")
    ap.add_argument("--res", type=int, default=None, help="volume voxels, longest axis")
    ap.add_argument("--variant", default=None,
                    help="Mitsuba variant (default llvm_ad_rgb when it works)")
    ap.add_argument("--out", default=None, help="results JSON (default"
                    " results/bench_vs_mitsuba.json; bench_vs_mitsuba_quick.json with --quick)")
    return ap.parse_args(argv)


def make_plan(args) -> Plan:
    quick = args.quick
    return Plan(
        size=args.size or (32 if quick else 64),
        variant=args.variant or mitsuba_variant(),
        ref_dirs=128 if quick else 512,
        bands=4,
        spps=[1, 2, 4, 8, 16, 32, 64] if quick else [1, 2, 4, 8, 16, 32, 64, 128, 256, 512],
        spp_hi=256 if quick else 2048,
        repeats=2 if quick else REPEATS)


def header(name, vol, plan: Plan, machine, quick) -> dict:
    """The results' scene, image and scoring facts (the JSON's first keys)."""
    size = plan.size
    return {"scene": {"name": name, "shape": list(vol.shape),
                      "sigma_scale": float(vol.sigma_scale),
                      "occupied_fraction": vol.occupied_fraction()},
            "image": [size, size], "timed_size": size, "error_size": size,
            "mitsuba_variant": plan.variant, "dtype": "float32", "machine": machine,
            "quick": quick, "reference_directions": plan.ref_dirs, "bands": plan.bands,
            "scoring": ("ours (pixel-centre rays) against our reference at pixel centres; "
                        "Mitsuba (box-filtered film) against our reference averaged over "
                        f"each pixel ({SUPERSAMPLE}x{SUPERSAMPLE} sub-pixels); same size "
                        "for times and errors")}


def pixel_definition(vol, env, cam, plan: Plan, ref, ref_box) -> dict:
    """Mitsuba's own converged image against both pixel definitions."""
    sm.set_variant(plan.variant)
    hi = sm.render_mitsuba(vol, env, cam, spp=plan.spp_hi, seed=12345, variant=plan.variant)
    pdx = {"mitsuba_spp": plan.spp_hi, "vs_pixel_average": image_error(hi, ref_box),
           "vs_pixel_centre": image_error(hi, ref),
           "pixel_average_vs_centre": image_error(ref_box, ref)}
    log(f"Mitsuba {plan.spp_hi} spp: FLIP {pdx['vs_pixel_average']['flip']:.4f} vs the pixel "
        f"average, {pdx['vs_pixel_centre']['flip']:.4f} vs pixel centres")
    return pdx


def precompute_fields(vol, bands, quick):
    """The dense grid and the local fit, each built once: ``(facts, fields)``."""
    facts, fields = {}, {}
    dres = 24 if quick else 40
    t = timed(lambda: dense_field(vol, dres, bands), 0)
    fields["dense"] = t.result
    facts["dense"] = {"precompute_s": t.median_s, "precompute_compile_s": t.compile_s,
                      "resolution": dres, "storage_bytes": int(t.result.storage_bytes)}
    n = 400 if quick else 2000

    def fit():
        pts = density_samples(vol, n)
        return fit_local(pts, transfer_at(vol, pts, bands))

    t = timed(fit, 0)
    fields["local_fit"] = t.result
    facts["local_fit"] = {"precompute_s": t.median_s, "precompute_compile_s": t.compile_s,
                          "samples": n, "storage_bytes": int(t.result.storage_bytes)}
    return facts, fields


def our_methods(vol, env, cam, occ, plan: Plan, rfacts, ref, quick):
    """Our methods against our reference (precompute once each; renders interleaved
    with the bare march): ``(methods, fields)``."""
    bands = plan.bands
    methods = {"reference": {"render_s": rfacts["centre_s"], "repeats": 0,
                             "compile_s": rfacts["centre_compile_s"], "precompute_s": 0.0}}
    t = timed(lambda: render_exact_sh(vol, env, cam, bands, directions=256, occupancy=occ),
              0)
    methods["exact_sh"] = {"precompute_s": 0.0, **t.record("render_s")}
    imgs = {"exact_sh": t.result}
    facts, fields = precompute_fields(vol, bands, quick)
    methods.update(facts)
    l1 = project_sh(env, bands)
    fns = {"bare_march": lambda: bare_march(vol, cam, occupancy=occ)}
    for k, f in fields.items():
        fns[k] = lambda f=f: render_image(vol, f, l1, cam, background=env, occupancy=occ)
    times = interleaved(fns, plan.repeats)
    methods["bare_march"] = times["bare_march"].record("render_s")
    for k in fields:
        methods[k].update(times[k].record("render_s"))
        methods[k]["x_bare"] = ratio(times[k].median_s, times["bare_march"].median_s)
        imgs[k] = times[k].result
    for k, im in imgs.items():
        methods[k]["vs_reference"] = image_error(im, ref)
    for m in methods.values():
        m.update(timed_size=plan.size, error_size=plan.size if "vs_reference" in m else None)
    return methods, fields


def new_view(sweep1, vol, env, cam, ref_box, methods, fields, repeats) -> dict:
    """Mitsuba at each method's FLIP against the method's render."""
    out = {}
    for k in fields:
        target = methods[k]["vs_reference"]["flip"]
        m = mitsuba_match(sweep1, vol, env, cam, ref_box, target, repeats=repeats)
        m["ours_render_s"] = methods[k]["render_s"]
        m["mitsuba_over_ours"] = ratio(m.get("render_s"), methods[k]["render_s"])
        out[k] = m
    for k, m in methods.items():
        log(f"{k:10s} precompute {m.get('precompute_s') or 0:.2f} s render "
            f"{m['render_s']:.3f} s" + (f" FLIP {m['vs_reference']['flip']:.4f}"
                                       if "vs_reference" in m else ""))
    return out


def relight_one(k, f, vol, env2, cam, occ, l2, ref2, ref2_box, sweep2, plan: Plan) -> dict:
    """One field's transfer images, relit to the second sky, against Mitsuba there."""
    repeats = plan.repeats
    tt = timed(lambda f=f: transfer_images(vol, f, cam, occupancy=occ), repeats)
    ti = tt.result
    tr = timed(lambda ti=ti: relight(ti, l2, background=env2), max(repeats, REPEATS))
    e = image_error(tr.result, ref2)
    m = mitsuba_match(sweep2, vol, env2, cam, ref2_box, e["flip"], repeats=repeats)
    ms = m.get("render_s")
    rel = dict(timed_size=plan.size, error_size=plan.size,
               transfer_images=tt.record("transfer_images_s"),
               relight=tr.record("relight_s"), relit_vs_reference=e, mitsuba=m,
               mitsuba_over_relight=ratio(ms, tr.median_s),
               mitsuba_over_transfer_plus_relight=ratio(ms, tt.median_s + tr.median_s))
    if ms is not None and ms > tr.median_s:
        rel["break_even_relights"] = tt.median_s / (ms - tr.median_s)
    log(f"relight {k}: transfer images {tt.median_s:.3f} s, relight "
        f"{tr.median_s * 1e3:.2f} ms, FLIP {e['flip']:.4f}; Mitsuba "
        + (f"{ms:.3f} s (x{rel['mitsuba_over_relight']:.0f} relight; break-even "
           f"{rel.get('break_even_relights', float('nan')):.2f} relights)"
           if ms is not None else m.get("note", "")))
    return rel


def relighting(out, vol, env2, cam, occ, fields, plan: Plan):
    """Relighting to the second sky: its references, Mitsuba's sweep there and each
    field's relight, into ``out``."""
    ref2, ref2_box, rfacts2 = references(vol, env2, cam, plan.ref_dirs, "sky 2")
    out["references"]["sky2"] = rfacts2
    sweep2 = mitsuba_sweep(vol, env2, cam, ref2_box, plan.spps, variant=plan.variant,
                           seed0=50)
    out["relight_mitsuba_sweep"] = public_sweep(sweep2)
    l2 = project_sh(env2, plan.bands)
    out["relight"] = {}
    for k, f in fields.items():
        out["relight"][k] = relight_one(k, f, vol, env2, cam, occ, l2, ref2, ref2_box,
                                        sweep2, plan)


def main(argv=None):
    args = parse_args(argv)
    quick = args.quick
    machine = machine_facts()
    plan = make_plan(args)
    size = plan.size

    name, vol = build_scene(quick, args.res)
    env, env2 = skies(32 if quick else 64)
    cam = Camera((0.0, -4.2, 0.2), (0.0, 0.0, 0.0), fov=40.0, width=size, height=size)
    occ = build_occupancy(vol)
    log(f"scene {name} {vol.shape}, image {size}^2 (timed and scored), Mitsuba "
        f"{plan.variant}")
    out = header(name, vol, plan, machine, quick)

    ref, ref_box, rfacts = references(vol, env, cam, plan.ref_dirs, "sky 1")
    out["references"] = {"sky1": rfacts}
    out["pixel_definition"] = pixel_definition(vol, env, cam, plan, ref, ref_box)
    sweep1 = mitsuba_sweep(vol, env, cam, ref_box, plan.spps, variant=plan.variant)
    out["mitsuba"] = public_sweep(sweep1)
    methods, fields = our_methods(vol, env, cam, occ, plan, rfacts, ref, quick)
    out["methods"] = methods
    out["new_view"] = new_view(sweep1, vol, env, cam, ref_box, methods, fields, plan.repeats)
    relighting(out, vol, env2, cam, occ, fields, plan)

    path = Path(args.out) if args.out else results_path("bench_vs_mitsuba", quick)
    finish_facts(machine)
    write_json(path, out)
    log(f"wrote {path}")
    plot(out, path.with_suffix(".png"))


def plot(out, path):
    # matplotlib is slow to import (a second or more): only when plotting.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.6))
    for name, s in out["mitsuba"]["samplers"].items():
        sw = s["sweep"]
        ax.loglog([r["render_s"] for r in sw], [r["flip"] for r in sw], "o-",
                  ms=4, label=f"Mitsuba {name} (vs pixel-averaged reference)")
    for k, m in out["methods"].items():
        if "vs_reference" in m:
            ax.loglog([m["render_s"]], [max(m["vs_reference"]["flip"], 1e-6)], "*", ms=12,
                      label=f"{k} (vs reference)")
    for k, r in out["relight"].items():
        ax.loglog([r["relight"]["relight_s"]], [r["relit_vs_reference"]["flip"]], "P",
                  ms=10, label=f"relight {k} (second sky)")
    ax.set_xlabel(f"render time s (after compilation), {out['timed_size']}^2")
    ax.set_ylabel(f"FLIP at {out['error_size']}^2")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"{out['scene']['name']}: error against time")
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    log(f"wrote {path}")


if __name__ == "__main__":
    main()
