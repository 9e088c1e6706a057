"""One experiment, ablation sweeps, and the resumable results store.

`run_experiment(cfg, out_dir)` builds the scene, light and camera of a `Config`, then
for each method renders an image and measures it:

- ``reference``: direct quadrature of ``∫ L_env V dω`` at every camera sample (truth);
- ``exact_sh``: exact SH transfer at every camera sample (the SH truncation floor);
- ``dense``: the paper's baseline, an SH grid with trilinear lookups;
- each fitted model of ``[fit] model`` (``global``, ``mls``, ``local``): SH computed at
  scattered samples (``[sampling]``), fitted by least squares.

It writes ``metrics.json`` (DESIGN.md's schema), the resolved ``config.toml`` and
``images/<method>.exr``/``.png`` (plus ``<method>_flip.png``, FLIP error maps) into the
run folder. ``metrics.json`` is written last and atomically, so a folder with one is a
finished run and a folder without one is not.

Timing: ``compile_s`` sums JAX's own compile events (tracing, lowering, backend
compile) during the method's first call (`jax.monitoring`); ``render_s`` is a second,
compiled call for the cheap methods and the first call less its compile time for the
expensive ones (``reference``, ``exact_sh``), which are run once. ``precompute_s`` is
what building the field took (dense grid; or sampling + SH at the samples + fit).

`run_ablation(cfg, sweeps, out_dir)` runs the product of ``sweeps`` (each run in
``out_dir/runs/<id>/``), appends one line per finished run to ``results.jsonl``
(rewritten atomically), skips finished runs when rerun, and shares the work that does
not depend on the swept keys (reference, exact SH, dense grid, probes) through a cache
in ``out_dir/cache/``. Then it draws the plots (`shfit.plots`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .config import (
    Config,
    ConfigError,
    config_from_dict,
    config_to_dict,
    config_to_toml,
    sweep_product,
)

__all__ = [
    "ExperimentError",
    "build_scene",
    "build_light",
    "build_camera",
    "run_experiment",
    "run_ablation",
    "parse_sweeps",
    "read_results",
    "summary_table",
]

#: Fitted-model names (the ``[fit] model`` values) are also their method names.
FITTED = ("global", "mls", "local")


class ExperimentError(ValueError):
    """Bad input found while running (an output folder in use, an unusable scene)."""


# --------------------------------------------------------------------------------------
# Atomic files


def _atomic_write(path: Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` atomically (`shfit.io`'s temp-file-then-rename)."""
    from .io import _atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with _atomic_path(path) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)


def _json_default(o):
    if isinstance(o, np.generic | jax.Array):
        return np.asarray(o).item() if np.ndim(o) == 0 else np.asarray(o).tolist()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(x):
    """Replace non-finite floats by None (JSON has no inf/NaN)."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _dumps(obj) -> str:
    return json.dumps(_clean(json.loads(json.dumps(obj, default=_json_default))), indent=2)


# --------------------------------------------------------------------------------------
# Scene, light, camera


def build_scene(cfg: Config):
    """The `shfit.scenes.Scene` a config describes (procedural, or a file on disk)."""
    from .scenes import Scene, make_scene
    from .volume import normalized_box, resampled, y_up_to_z_up

    sc = cfg.scene
    if sc.kind == "file":
        from .io import load_volume

        path = cfg.resolve_path(sc.path)
        if not path.is_file():
            raise ExperimentError(f"{cfg.source}: [scene] path {sc.path!r}: no such file"
                                  f" ({path})")
        vol = load_volume(path, sc.grid)
        if sc.up == "y":
            vol = y_up_to_z_up(vol)
        if sc.normalize:
            vol = normalized_box(vol)
        res = sc.resolution
        if isinstance(res, int) and res > 0:
            vol = resampled(vol, res)
        elif isinstance(res, tuple):
            raise ConfigError(f"{cfg.source}: [scene] resolution for a file must be one"
                              " int (voxels along the longest axis) or 0 (keep)")
        # sigma_scale is per unit of the (normalised) scene; a file's density units are
        # its own, so sigma_scale multiplies them directly.
        vol = vol.replace(sigma_scale=sc.sigma_scale, albedo=sc.albedo)
        return Scene(Path(sc.path).stem, vol, params=dict(path=str(path)))
    kw = dict(sigma_scale=sc.sigma_scale, albedo=sc.albedo, seed=sc.seed)
    if sc.kind in ("sphere_cloud", "cumulus"):
        kw["n_spheres"] = sc.n_spheres
    res = sc.resolution
    if isinstance(res, int) and res < 2:
        raise ConfigError(f"{cfg.source}: [scene] resolution must be >= 2 for a"
                          f" procedural scene; got {res}")
    return make_scene(sc.kind, res, **kw)


def build_light(cfg: Config):
    """The `shfit.lighting.Environment` of ``[light]``."""
    from . import lighting

    lc = cfg.light
    if lc.kind == "constant":
        env = lighting.constant(np.asarray(lc.color) * lc.intensity)
    elif lc.kind == "envmap":
        path = cfg.resolve_path(lc.path)
        if not path.is_file():
            raise ExperimentError(f"{cfg.source}: [light] path {lc.path!r}: no such file"
                                  f" ({path})")
        env = lighting.from_exr(path)
        if lc.intensity != 1.0:
            env = lighting.Environment(env.map * lc.intensity)
    else:
        sun = {}
        if lc.sun_size_deg > 0 and lc.sun_strength > 0:
            sun = dict(sun_dir=lc.sun_dir, sun_size_deg=lc.sun_size_deg,
                       sun_strength=lc.sun_strength)
        env = lighting.sky(lc.zenith, lc.horizon, lc.ground, height=lc.map_height,
                           width=2 * lc.map_height, **sun)
        if lc.intensity != 1.0:
            env = lighting.Environment(env.map * lc.intensity)
    return env


def build_camera(cfg: Config):
    from .render import Camera

    c = cfg.camera
    return Camera(c.origin, c.target, fov=c.fov, width=c.width, height=c.height)


# --------------------------------------------------------------------------------------
# Timing


class _CompileClock:
    """Sums JAX's compile-event durations while active."""

    def __init__(self):
        self.total = 0.0
        self.active = False
        jax.monitoring.register_event_duration_secs_listener(self._on_event)

    def _on_event(self, name, duration, **_):
        if self.active and name.startswith("/jax/core/compile/"):
            self.total += duration

    @contextlib.contextmanager
    def measure(self):
        self.total, self.active = 0.0, True
        try:
            yield self
        finally:
            self.active = False


_CLOCK: _CompileClock | None = None


def _clock() -> _CompileClock:
    global _CLOCK
    if _CLOCK is None:
        _CLOCK = _CompileClock()
    return _CLOCK


def _block(x):
    return jax.tree_util.tree_map(
        lambda a: a.block_until_ready() if isinstance(a, jax.Array) else a, x)


def timed(fn, *, repeat: bool):
    """Run ``fn()``; return ``(result, run_s, compile_s)`` (see the module docstring)."""
    clock = _clock()
    with clock.measure():
        t0 = time.perf_counter()
        out = _block(fn())
        first = time.perf_counter() - t0
    compile_s = min(clock.total, first)
    if repeat:
        t0 = time.perf_counter()
        out = _block(fn())
        return out, time.perf_counter() - t0, compile_s
    return out, max(first - compile_s, 0.0), compile_s


# --------------------------------------------------------------------------------------
# Cache (shared work between the runs of an ablation)


def _key(cfg: Config, sections: dict[str, tuple[str, ...] | None]) -> str:
    d = config_to_dict(cfg)
    sel = {}
    for sec, keys in sections.items():
        sel[sec] = d[sec] if keys is None else {k: d[sec][k] for k in keys}
    if cfg.scene.kind == "file":
        p = cfg.resolve_path(cfg.scene.path)
        with contextlib.suppress(OSError):
            st = p.stat()
            sel["_file"] = [str(p.resolve()), st.st_size, st.st_mtime_ns]
    blob = json.dumps(sel, sort_keys=True, default=_json_default)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class _Cache:
    def __init__(self, root: Path | None):
        self.root = Path(root) if root else None

    def get(self, name: str, key: str):
        if self.root is None:
            return None
        meta = self.root / f"{name}-{key}.json"
        arr = self.root / f"{name}-{key}.npz"
        if not (meta.is_file() and arr.is_file()):
            return None
        try:
            with np.load(arr) as z:
                arrays = {k: z[k] for k in z.files}
            return json.loads(meta.read_text()), arrays
        except (OSError, ValueError):
            return None

    def put(self, name: str, key: str, info: dict, arrays: dict):
        if self.root is None:
            return
        import io as _io

        buf = _io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
        _atomic_write(self.root / f"{name}-{key}.npz", buf.getvalue())
        _atomic_write(self.root / f"{name}-{key}.json", _dumps(info))


# --------------------------------------------------------------------------------------
# One experiment


def _check_out_dir(out: Path, toml_text: str):
    """Refuse a folder that holds another experiment (or anything else)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ExperimentError(f"--out {out}: exists and is not a folder")
    existing = out / "config.toml"
    if existing.is_file():
        def strip(t):
            return "\n".join(ln for ln in t.splitlines() if not ln.startswith("# resolved"))

        if strip(existing.read_text()) != strip(toml_text):
            raise ExperimentError(
                f"--out {out}: holds another experiment (its config.toml differs);"
                " choose another folder or remove it")
        return
    if any(p for p in out.iterdir() if not p.name.startswith(".")):
        raise ExperimentError(f"--out {out}: folder is not empty and holds no shfit run;"
                              " choose another folder")


class _Stages:
    """A progress bar over the run's stages (tqdm, on stderr)."""

    def __init__(self, names, enabled):
        from tqdm.auto import tqdm

        self.bar = tqdm(total=len(names), disable=not enabled, file=sys.stderr,
                        bar_format="{desc:<32} {bar:20} {n_fmt}/{total_fmt} [{elapsed}]",
                        leave=False)

    @contextlib.contextmanager
    def stage(self, name):
        self.bar.set_description_str(name)
        try:
            yield
        finally:
            self.bar.update(1)

    def close(self):
        self.bar.close()


def _write_images(images_dir: Path, name: str, img: np.ndarray, flip_map=None):
    from .io import write_exr, write_png

    write_exr(images_dir / f"{name}.exr", img)
    write_png(images_dir / f"{name}.png", img)
    if flip_map is not None:
        _write_flip_png(images_dir / f"{name}_flip.png", flip_map)


def _write_flip_png(path: Path, flip_map: np.ndarray):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import colormaps

    rgb = colormaps["magma"](np.clip(np.asarray(flip_map), 0, 1))[..., :3]
    from io import BytesIO

    from PIL import Image

    buf = BytesIO()
    Image.fromarray((rgb * 255 + 0.5).astype(np.uint8)).save(buf, format="PNG")
    _atomic_write(path, buf.getvalue())


def _image_metrics(img, ref):
    """rel. MSE and PSNR of the raw image; FLIP of the image as a display shows it.

    A fitted polynomial can overshoot below zero (negative radiance). rel. MSE and PSNR
    count that error in full; HDR-FLIP needs non-negative input, so it sees the image
    clamped at zero, and the fraction of negative pixel-channels and the minimum are
    recorded beside it (``negative_fraction``, ``min_value``) so nothing is hidden.
    """
    from . import metrics

    img = np.asarray(img, np.float32)
    rel = metrics.rel_mse(img, ref)
    psnr = metrics.psnr(img, ref)
    neg = img < 0
    flip_mean, flip_map = metrics.flip(np.maximum(img, 0.0), ref)
    out = dict(rel_mse=float(rel), psnr_db=float(psnr), flip=float(flip_mean),
               negative_fraction=float(np.mean(neg)), min_value=float(img.min()))
    return out, flip_map


def _fit_model(model: str, cfg: Config, points, values, volume):
    from . import fit

    fc = cfg.fit
    ridge = fc.ridge if fc.ridge > 0 else None
    if model == "global":
        return fit.fit_polynomial(points, values, fc.degree, basis=fc.basis, ridge=ridge)
    if model == "mls":
        kw = dict(degree=fc.mls_degree, neighbors=fc.neighbors)
        if ridge is not None:
            kw["ridge"] = ridge
        return fit.fit_mls(points, values, **kw)
    if model == "local":
        kw = dict(cells=fc.cells, degree=fc.local_degree, basis=fc.basis, occupancy=volume)
        if ridge is not None:
            kw["ridge"] = ridge
        return fit.fit_local(points, values, **kw)
    raise ConfigError(f"[fit] model {model!r} is not one of {', '.join(FITTED)}")


def _field_degree(model: str, cfg: Config) -> int:
    return {"global": cfg.fit.degree, "mls": cfg.fit.mls_degree,
            "local": cfg.fit.local_degree}[model]


def run_experiment(cfg: Config, out_dir, *, progress: bool = False, echo: bool = False,
                   cache_dir=None) -> dict:
    """Run one experiment into ``out_dir``; returns the metrics dict (see module doc)."""
    from . import render
    from .fields import Exact
    from .lighting import project_sh
    from .sampling import density_samples, place_samples
    from .visibility import default_step, dense_field, transfer_at

    out = Path(out_dir)
    toml_text = config_to_toml(cfg)
    _check_out_dir(out, toml_text)
    cache = _Cache(cache_dir)
    methods = [m for m in cfg.render.methods if m != "fitted"]
    if "reference" not in methods:
        methods.insert(0, "reference")
    fitted = list(cfg.fit.models) if "fitted" in cfg.render.methods else []
    if not cfg.dense.enabled and "dense" in methods:
        methods.remove("dense")
    stage_names = ["scene", "probes"] + methods + [f"fit {m}" for m in fitted] + ["write"]
    stages = _Stages(stage_names, progress)
    t_start = time.perf_counter()
    try:
        with stages.stage("scene"):
            scene = build_scene(cfg)
            volume = scene.volume
            env = build_light(cfg)
            camera = build_camera(cfg)
            bands = cfg.sh.bands
            light_sh = project_sh(env, bands)
            vstep = cfg.visibility.step * default_step(volume) / 0.5
            rstep = cfg.render.step * default_step(volume) / 0.5
            tkw = dict(directions=cfg.visibility.directions, step=vstep)
            occ = render.build_occupancy(volume)
            rkw = dict(step=rstep, occupancy=occ)
        out.mkdir(parents=True, exist_ok=True)
        (out / "images").mkdir(exist_ok=True)
        _atomic_write(out / "config.toml", toml_text)

        with stages.stage("probes"):
            pkey = _key(cfg, {"scene": None, "probes": None, "sh": None, "visibility": None})
            hit = cache.get("probes", pkey)
            if hit:
                probes, probe_t = hit[1]["points"], hit[1]["values"]
            else:
                probes = density_samples(volume, cfg.probes.count, seed=cfg.probes.seed)
                probe_t = np.asarray(transfer_at(volume, probes, bands, **tkw))
                cache.put("probes", pkey, {}, {"points": probes, "values": probe_t})
            probes = jnp.asarray(probes, volume.density.dtype)
            probe_t = jnp.asarray(probe_t)

        from .metrics import field_rel_rms

        density_bytes = int(volume.density.size * volume.density.dtype.itemsize)
        results: dict[str, dict[str, Any]] = {}
        images: dict[str, np.ndarray] = {}
        base = {"scene": None, "light": None, "camera": None, "render": ("step",)}

        def cached_method(name, sections, compute):
            key = _key(cfg, {**base, **sections})
            hit = cache.get(name, key)
            if hit:
                info, arrays = hit
                info = dict(info, cached=True)
                return info, arrays["image"]
            info, img = compute()
            cache.put(name, key, info, {"image": img})
            return info, img

        with stages.stage("reference"):
            def compute_ref():
                img, run_s, comp_s = timed(lambda: render.render_reference(
                    volume, env, camera, directions=cfg.render.reference_directions,
                    shadow_step=vstep, **rkw), repeat=False)
                return dict(storage_bytes=density_bytes, precompute_s=0.0, render_s=run_s,
                            compile_s=comp_s, field_rel_rms=None,
                            directions=cfg.render.reference_directions), np.asarray(img)

            info, ref_img = cached_method(
                "reference", {"render": ("step", "reference_directions"),
                              "visibility": ("step",)}, compute_ref)
            results["reference"], images["reference"] = info, ref_img

        if "exact_sh" in methods:
            with stages.stage("exact_sh"):
                def compute_exact():
                    field = Exact(volume, bands, cfg.visibility.directions, vstep)
                    img, run_s, comp_s = timed(lambda: render.render_image(
                        volume, field, light_sh, camera, background=env, **rkw),
                        repeat=False)
                    return dict(storage_bytes=density_bytes, precompute_s=0.0,
                                render_s=run_s, compile_s=comp_s, field_rel_rms=0.0,
                                directions=cfg.visibility.directions), np.asarray(img)

                info, img = cached_method("exact_sh", {"sh": None, "visibility": None},
                                          compute_exact)
                results["exact_sh"], images["exact_sh"] = info, img

        if "dense" in methods:
            with stages.stage("dense"):
                def compute_dense():
                    res = _dense_resolution(cfg, volume)
                    field, pre_s, pre_comp = timed(lambda: dense_field(
                        volume, res, bands, method=cfg.dense.method, **tkw), repeat=False)
                    err = float(field_rel_rms(field.eval(probes), probe_t))
                    img, run_s, comp_s = timed(lambda: render.render_image(
                        volume, field, light_sh, camera, background=env, **rkw),
                        repeat=True)
                    return dict(storage_bytes=int(field.storage_bytes), precompute_s=pre_s,
                                render_s=run_s, compile_s=comp_s + pre_comp,
                                field_rel_rms=err, precompute_compile_s=pre_comp,
                                resolution=list(res), method=cfg.dense.method), np.asarray(img)

                info, img = cached_method("dense", {"sh": None, "visibility": None,
                                                    "dense": None, "probes": None},
                                          compute_dense)
                results["dense"], images["dense"] = info, img

        if fitted:
            sc = cfg.sampling
            skw = {}
            if sc.strategy == "isosurface":
                skw = dict(threshold=sc.threshold, inside_fraction=sc.inside_fraction,
                           outside_fraction=sc.outside_fraction)
            if sc.strategy == "adaptive":
                skw = dict(bands=bands, transfer_kw=tkw)

            def sample_and_integrate():
                pts = place_samples(sc.strategy, volume, sc.count, seed=sc.seed, scene=scene,
                                    **skw)
                pts = getattr(pts, "points", pts)  # adaptive returns a result object
                return pts, transfer_at(volume, pts, bands, **tkw)

            (points, values), sample_s, sample_comp = timed(sample_and_integrate,
                                                            repeat=False)
        for model in fitted:
            with stages.stage(f"fit {model}"):
                field, fit_s, fit_comp = timed(
                    lambda m=model: _fit_model(m, cfg, points, values, volume), repeat=False)
                err = float(field_rel_rms(field.eval(probes), probe_t))
                img, run_s, comp_s = timed(lambda f=field: render.render_image(
                    volume, f, light_sh, camera, background=env, **rkw), repeat=True)
                cond = getattr(field, "cond", None)
                results[model] = dict(
                    storage_bytes=int(field.storage_bytes), precompute_s=sample_s + fit_s,
                    render_s=run_s, compile_s=comp_s + fit_comp + sample_comp,
                    field_rel_rms=err,
                    samples=int(points.shape[0]), degree=_field_degree(model, cfg),
                    model=model, strategy=sc.strategy,
                    cond=None if cond is None else float(np.max(np.asarray(cond))),
                    sampling_s=sample_s, fit_s=fit_s)
                images[model] = np.asarray(img)

        with stages.stage("write"):
            for name, img in images.items():
                m, fmap = _image_metrics(img, images["reference"])
                results[name]["image"] = m
                _write_images(out / "images", name, img, None if name == "reference" else fmap)
            from .plots import gallery

            gallery(out / "images", out / "images" / "gallery.png",
                    title=f"{scene.name}: renders and FLIP error against the reference")
            metrics = dict(
                scene=dict(name=scene.name, shape=list(volume.shape),
                           occupied_fraction=volume.occupied_fraction(),
                           bbox_min=np.asarray(volume.bbox_min).tolist(),
                           bbox_max=np.asarray(volume.bbox_max).tolist(),
                           sigma_scale=float(volume.sigma_scale)),
                sh_bands=bands,
                image=dict(width=camera.width, height=camera.height),
                probes=int(probes.shape[0]),
                methods=results,
                machine=_machine(),
                wall_s=time.perf_counter() - t_start,
            )
            _atomic_write(out / "metrics.json", _dumps(metrics))
    finally:
        stages.close()
    if echo:
        print(summary_table(metrics))
        print(f"\nwrote {out}/metrics.json, config.toml, images/ in {metrics['wall_s']:.1f} s")
    return json.loads(_dumps(metrics))


def _dense_resolution(cfg: Config, volume) -> tuple[int, int, int]:
    res = cfg.dense.resolution
    if isinstance(res, tuple):
        return res
    shape = np.asarray(volume.shape, float)
    return tuple(max(2, int(round(s * res / shape.max()))) for s in shape)


def _machine() -> dict:
    import platform

    return dict(platform=platform.platform(), processor=platform.machine(),
                cpus=os.cpu_count(), jax=jax.__version__,
                backend=jax.default_backend(), dtype=str(jnp.zeros(()).dtype))


def _fmt_bytes(n) -> str:
    if n is None:
        return "-"
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def summary_table(metrics: dict) -> str:
    """A Markdown table: method, storage, precompute, render, field error, PSNR, FLIP."""
    rows = ["| method | storage | precompute s | render s | compile s | field rel RMS |"
            " PSNR dB | FLIP |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, m in metrics["methods"].items():
        im = m.get("image", {})
        rows.append(
            f"| {name} | {_fmt_bytes(m.get('storage_bytes'))}"
            f" | {_fmt(m.get('precompute_s'), '.2f')} | {_fmt(m.get('render_s'), '.3f')}"
            f" | {_fmt(m.get('compile_s'), '.2f')}"
            f" | {_fmt(m.get('field_rel_rms'), '.4f')} | {_fmt(im.get('psnr_db'), '.2f')}"
            f" | {_fmt(im.get('flip'), '.4f')} |")
    return "\n".join(rows)


# --------------------------------------------------------------------------------------
# Ablation


def parse_sweeps(texts) -> dict[str, list]:
    """``["sampling.count=100,200", "fit.degree=1,3"]`` to ``{"sampling.count": [100, 200],
    ...}``; each value is parsed as TOML (numbers, strings, booleans), else kept as text."""
    import tomllib

    from .config import _split_key

    sweeps = {}
    for text in texts:
        if "=" not in text:
            raise ConfigError(f"--sweep {text!r}: expected section.key=v1,v2,...")
        key, raw = text.split("=", 1)
        key = key.strip()
        _split_key(key, f"--sweep {text!r}")
        vals = []
        for tok in raw.split(","):
            tok = tok.strip()
            if not tok:
                raise ConfigError(f"--sweep {text!r}: empty value")
            try:
                vals.append(tomllib.loads(f"v = {tok}")["v"])
            except tomllib.TOMLDecodeError:
                vals.append(tok)
        sweeps[key] = vals
    return sweeps


def _run_id(params: dict) -> str:
    parts = [f"{k.split('.')[-1]}={v}" for k, v in params.items()]
    h = hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:8]
    safe = "_".join(parts).replace("/", "-").replace(" ", "")
    return (safe[:80] + "_" + h) if safe else h


def read_results(path) -> list[dict]:
    """The finished runs in a ``results.jsonl`` (a torn last line is ignored)."""
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def run_ablation(cfg: Config, sweeps: dict[str, list], out_dir, *, progress: bool = False,
                 echo: bool = False, plots: bool = True) -> list[dict]:
    """Run the product of ``sweeps`` over ``cfg``; resumable (see the module docstring)."""
    if not sweeps:
        raise ConfigError(f"{cfg.source}: nothing to sweep; give --sweep section.key=v1,v2"
                          " or an [ablate] sweep table in the config")
    out = Path(out_dir)
    base_doc = config_to_dict(cfg)
    base_doc["ablate"] = {"sweep": sweeps}
    plan_text = _dumps({"base": base_doc, "sweeps": sweeps})
    plan = out / "ablate.json"
    if out.exists():
        if plan.is_file():
            if json.loads(plan.read_text()) != json.loads(plan_text):
                raise ExperimentError(f"--out {out}: holds another ablation (its ablate.json"
                                      " differs); choose another folder or remove it")
        elif any(p for p in out.iterdir() if not p.name.startswith(".")):
            raise ExperimentError(f"--out {out}: folder is not empty and holds no shfit"
                                  " ablation; choose another folder")
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write(plan, plan_text)
    combos = sweep_product(sweeps)
    # Validate every combination before running any.
    configs = []
    for params in combos:
        doc = config_to_dict(cfg)
        doc.pop("ablate")
        for k, v in params.items():
            sec, key = k.split(".")
            doc[sec][key] = v
        configs.append(config_from_dict(doc, source=f"{cfg.source} ({_run_id(params)})",
                                        base_dir=cfg.base_dir))
    results_path = out / "results.jsonl"
    done = {r["run_id"] for r in read_results(results_path)}
    from tqdm.auto import tqdm

    bar = tqdm(total=len(combos), disable=not progress, file=sys.stderr, desc="ablation",
               initial=sum(_run_id(p) in done for p in combos))
    try:
        for params, rcfg in zip(combos, configs, strict=True):
            rid = _run_id(params)
            if rid in done:
                continue
            run_dir = out / "runs" / rid
            m = run_experiment(rcfg, run_dir, progress=False, cache_dir=out / "cache")
            line = json.dumps(_clean(json.loads(_dumps(
                {"run_id": rid, "params": params, "metrics": m}))), sort_keys=True)
            previous = results_path.read_text() if results_path.is_file() else ""
            if previous and not previous.endswith("\n"):
                previous = "\n".join(previous.splitlines()[:-1]) + "\n" if "\n" in previous \
                    else ""
            _atomic_write(results_path, previous + line + "\n")
            done.add(rid)
            bar.update(1)
            if echo:
                fm = {k: v for k, v in m["methods"].items() if k in FITTED}
                desc = ", ".join(f"{k}: field {v['field_rel_rms']:.3g} FLIP "
                                 f"{v['image']['flip']:.3g}" for k, v in fm.items())
                tqdm.write(f"{rid}: {desc}", file=sys.stderr)
    finally:
        bar.close()
    rows = read_results(results_path)
    if plots:
        from .plots import ablation_plots

        ablation_plots(rows, sweeps, out / "plots", runs_dir=out / "runs")
    if echo:
        print(f"{len(rows)} runs in {results_path}; plots in {out / 'plots'}")
    return rows

