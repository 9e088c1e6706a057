"""The page's orbit mode: a run's density and each method's transfer field as 3D grids,
saved beside its transfer images and packed into the page, where a fragment shader
marches every camera ray of any view (`viewer_template.html`, ``mode=orbit``).

What a method renders is a list of *terms*, each ``(field, sun_field, phase_g)``: the
image is ``albedo · Σ_terms max(Σ_n w_n (t(x_n) · l'(d) + T_sun(x_n) E p_g(s·d)), 0) / 4π
+ T_far L_env(d)``, the sum `shfit.render.image.render_image` makes for each term (the
run adds the diffuse bounces of ``phase_g != 0`` as a second, isotropic term,
`shfit.app.run.bounces`). Each term's field and sun transmittance become one
cell-centred grid ``(gx, gy, gz, K[+1])`` over the volume's box (`term_grid`):

- a `shfit.fields.base.DenseGrid` on the volume's box: its own values (exact);
- a `shfit.fields.tucker.TuckerField`: decompressed to its grid (exact: its ``eval`` is
  the trilinear lookup of that grid);
- a `shfit.fields.poly.GlobalPoly` (the paper's global polynomial; with its sun's
  transmittance a global polynomial of the same basis and box, or none): its
  coefficients, evaluated by the shader itself (exact; `poly_term`);
- any other field (local polynomials, octree, MLS): evaluated at the cell
  centres of a grid of `RESAMPLE_RESOLUTION` nodes on the longest axis, trilinear
  between them (*resampled*: the relative RMS of the difference over points of the
  medium is measured and stated, `resample_error`);
- the sun's transmittance: a `shfit.transport.sun.SunGrid` of the same shape its own
  values; a fitted one (`shfit.transport.sun.SunFitted`, clamped to ``[0, 1]`` at each
  sample; `shfit.fields.multiscatter.SunFittedBounces`, clamped at 0) its raw field's
  grid (a Tucker field's own, decompressed) with the clamp kept for the shader to apply
  per sample, as those classes do (`sun_clamp`); anything else evaluated at the term
  grid's centres.

The march in the shader is `shfit.transport.march`'s: steps ``h`` from the box entry
(the lattice that `setup_rays` snaps its occupied interval to, so the samples are the
same), the density at each segment's midpoint, ``w_n = T_n (1 - exp(-σ seg))``, early
termination at `shfit.transport.march.T_CUTOFF`. `exact_sh` has no grid (its field is
the exact transfer at every sample) and is not in orbit mode.

Files (written by ``shfit run`` with ``[output] viewer = true``)::

    RUN_DIR/orbit/volume.npz     density (nx, ny, nz), bbox_min, bbox_max, sigma_scale,
                                 albedo (3,), step (world units), camera (origin,
                                 target, fov, width, height)
    RUN_DIR/orbit/<method>.npz   term<i>_grid (gx, gy, gz, C) or, for a polynomial,
                                 term<i>_coeffs (m, C), term<i>_degree, term<i>_basis,
                                 term<i>_centre, term<i>_half, term<i>_sun_clamp (2,);
                                 term<i>_g, term<i>_sun, resampled (0 or the nodes on
                                 the longest axis), resample_rel_rms
"""

from __future__ import annotations

import dataclasses
import io as _io
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from shfit.fields.base import DenseGrid
from shfit.io.volumes import atomic_write

from .store import ViewerError, _read_npz

__all__ = [
    "ORBIT_DIR",
    "ORBIT_KEY",
    "RESAMPLE_RESOLUTION",
    "OrbitTerm",
    "OrbitMethod",
    "OrbitVolume",
    "orbit_terms",
    "term_grid",
    "resample_error",
    "save_orbit",
    "load_orbit_volume",
    "load_orbit_method",
    "orbit_methods",
]

#: Folder of a run directory that holds the orbit grids.
ORBIT_DIR = "orbit"
#: The key under which a run's stages keep each method's terms (``keep[ORBIT_KEY][name]``).
ORBIT_KEY = "__orbit__"
#: Nodes on the longest axis of the grid a non-grid field is resampled to.
RESAMPLE_RESOLUTION = 32
#: "No clamp" in a sun range (float32-safe).
NO_CLAMP = 1e30
#: Highest polynomial degree the page evaluates itself (its basis table is baked into
#: the shader; a higher one is resampled to a grid).
MAX_PAGE_DEGREE = 6
#: Points of the medium at which a resampled field's error is measured (fixed seed).
ERROR_POINTS = 4096
_EVAL_CHUNK = 8192


@dataclasses.dataclass(frozen=True)
class OrbitTerm:
    """One term of a method's image: ``grid (gx, gy, gz, C)`` float32 (``C = K``, or
    ``K + 1`` with the sun's transmittance last), or for a global polynomial ``poly``
    (`poly_term`: ``coeffs (m, C)``, ``degree``, ``basis``, ``centre``, ``half``,
    ``sun_clamp``) and ``grid`` None; the HG ``phase_g`` it is shaded with."""

    grid: np.ndarray | None
    phase_g: float
    has_sun: bool
    poly: dict | None = None
    #: the range the sun's channel is clamped to at each sample (`sun_clamp`)
    sun_clamp: tuple = (-NO_CLAMP, NO_CLAMP)

    @property
    def channels(self) -> int:
        return int(self.grid.shape[-1] if self.poly is None else self.poly["coeffs"].shape[1])


@dataclasses.dataclass(frozen=True)
class OrbitMethod:
    """A method's terms and, when its field was resampled, the grid's nodes on the
    longest axis and the resampling's relative RMS error (0 and 0.0 when exact)."""

    name: str
    terms: tuple
    resampled: int = 0
    resample_rel_rms: float = 0.0


@dataclasses.dataclass(frozen=True)
class OrbitVolume:
    """The run's medium, march step and camera as the page needs them."""

    density: np.ndarray
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    sigma_scale: float
    albedo: np.ndarray
    step: float
    camera: dict


def orbit_terms(setup, field, sun_field, ms_field=None, ms_sun=None) -> list:
    """A method's terms ``[(field, sun_field, g), ...]`` as the run renders it: the
    field under the run's phase, plus (``phase_g != 0`` with bounces) the diffuse
    bounces under the isotropic phase: ``ms_field`` (a fitted model's own fit) or the
    dense grid's (`shfit.fields.multiscatter.ms_fields` of the methods' grid)."""
    from shfit.fields.multiscatter import ms_fields

    terms = [(field, sun_field, float(setup.phase_g))]
    if setup.ms is not None and setup.ms.separate is not None:
        if ms_field is None:
            ms_field, ms_sun = ms_fields(setup.volume, setup.ms.separate, setup.bands,
                                         sun=setup.sun)
        terms.append((ms_field, ms_sun, 0.0))
    return terms


def _centres(lo, hi, shape) -> np.ndarray:
    """Cell centres ``(gx, gy, gz, 3)`` of a grid of ``shape`` over ``[lo, hi]``."""
    ax = [lo[a] + (np.arange(shape[a]) + 0.5) * (hi[a] - lo[a]) / shape[a] for a in range(3)]
    return np.stack(np.meshgrid(*ax, indexing="ij"), -1)


def _eval(fn, points: np.ndarray, dtype) -> np.ndarray:
    flat = points.reshape(-1, 3)
    out = [np.asarray(fn(jnp.asarray(flat[i:i + _EVAL_CHUNK], dtype)), np.float32)
           for i in range(0, flat.shape[0], _EVAL_CHUNK)]
    v = np.concatenate(out)
    return v.reshape(points.shape[:-1] + v.shape[1:])


def _resample_shape(volume, res: int) -> tuple[int, int, int]:
    ext = np.asarray(volume.extent, np.float64)
    return tuple(max(2, int(round(res * e / ext.max()))) for e in ext)


def _same_box(obj, volume) -> bool:
    return (np.allclose(np.asarray(obj.bbox_min), np.asarray(volume.bbox_min), rtol=0,
                        atol=1e-6 * float(np.max(np.asarray(volume.extent))))
            and np.allclose(np.asarray(obj.bbox_max), np.asarray(volume.bbox_max), rtol=0,
                            atol=1e-6 * float(np.max(np.asarray(volume.extent)))))


def poly_term(field, sun_field=None) -> dict | None:
    """A global polynomial's page form, or None when ``field`` is not one (or its sun's
    field is not a global polynomial of the same degree, basis and box): ``coeffs (m,
    K[+1])`` float64 (the sun's column last), ``degree``, ``basis``, ``centre``,
    ``half`` and ``sun_clamp``, the range the sun's value is clamped to at each sample
    (`shfit.transport.sun.SunFitted`: ``[0, 1]``;
    `shfit.fields.multiscatter.SunFittedBounces`: ``[0, ∞)``, written as 1e30)."""
    from shfit.fields.multiscatter import SunFittedBounces
    from shfit.fields.poly import GlobalPoly
    from shfit.transport.sun import SunFitted

    if not isinstance(field, GlobalPoly) or len(field.value_shape) != 1:
        return None
    C = np.asarray(field.coeffs, np.float64)
    clamp = [0.0, 1.0]
    if sun_field is not None:
        sp = getattr(sun_field, "field", None)
        if not (isinstance(sun_field, SunFitted | SunFittedBounces)
                and isinstance(sp, GlobalPoly) and sp.value_shape == (1,)
                and sp.degree == field.degree and sp.basis == field.basis
                and np.array_equal(np.asarray(sp.centre), np.asarray(field.centre))
                and np.array_equal(np.asarray(sp.half), np.asarray(field.half))):
            return None
        C = np.concatenate([C, np.asarray(sp.coeffs, np.float64)], axis=1)
        clamp = [0.0, 1.0] if isinstance(sun_field, SunFitted) else [0.0, NO_CLAMP]
    return dict(coeffs=C, degree=int(field.degree), basis=str(field.basis),
                centre=np.asarray(field.centre, np.float64),
                half=np.asarray(field.half, np.float64), sun_clamp=np.asarray(clamp))


def sun_clamp(sun_field) -> tuple:
    """The sun field's raw field and the range its values are clamped to at each
    sample: ``(field.field, (0, 1))`` for `shfit.transport.sun.SunFitted`, ``(field.field,
    (0, NO_CLAMP))`` for `shfit.fields.multiscatter.SunFittedBounces`, else ``(sun_field,
    (-NO_CLAMP, NO_CLAMP))``."""
    from shfit.fields.multiscatter import SunFittedBounces
    from shfit.transport.sun import SunFitted

    if isinstance(sun_field, SunFitted):
        return sun_field.field, (0.0, 1.0)
    if isinstance(sun_field, SunFittedBounces):
        return sun_field.field, (0.0, NO_CLAMP)
    return sun_field, (-NO_CLAMP, NO_CLAMP)


def term_grid(volume, field, sun_field=None, *, resolution: int = RESAMPLE_RESOLUTION
              ) -> tuple[np.ndarray, bool]:
    """A term's cell-centred grid ``(gx, gy, gz, K[+1])`` float32 over the volume's box
    (module docstring) and whether it was resampled (False: the field's own grid). A
    fitted sun's channel is its raw field's (`sun_clamp`: the clamp is the shader's)."""
    from shfit.fields.tucker import TuckerField
    from shfit.transport.sun import SunGrid

    dt = volume.density.dtype
    lo, hi = np.asarray(volume.bbox_min, np.float64), np.asarray(volume.bbox_max, np.float64)
    if isinstance(field, DenseGrid) and _same_box(field, volume):
        grid, resampled = np.asarray(field.values, np.float32), False
    elif isinstance(field, TuckerField) and _same_box(field, volume):
        grid, resampled = np.asarray(field.decompress(jnp.float32), np.float32), False
    else:
        shape = _resample_shape(volume, resolution)
        grid, resampled = _eval(field.eval, _centres(lo, hi, shape), dt), True
    if sun_field is None:
        return grid, resampled
    raw, _ = sun_clamp(sun_field)
    if isinstance(raw, SunGrid) and raw.values.shape == grid.shape[:3] \
            and _same_box(raw, volume):
        T = np.asarray(raw.values, np.float32)
    elif isinstance(raw, TuckerField) and tuple(raw.grid_shape) == grid.shape[:3] \
            and _same_box(raw, volume):
        T = np.asarray(raw.decompress(jnp.float32), np.float32)[..., 0]
    else:
        T = _eval(raw.eval, _centres(lo, hi, grid.shape[:3]), dt).reshape(grid.shape[:3])
    return np.concatenate([grid, T[..., None]], -1), resampled


def resample_error(volume, field, grid: np.ndarray, *, n: int = ERROR_POINTS,
                   seed: int = 0) -> float:
    """Relative RMS ``|trilinear(grid) - field| / |field|`` over the SH channels at ``n``
    random points of the medium (density > 0; fixed ``seed``)."""
    from shfit.core.volume import sample_density, trilinear

    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(volume.bbox_min, np.float64), np.asarray(volume.bbox_max, np.float64)
    p = lo + rng.random((4 * n, 3)) * (hi - lo)
    dt = volume.density.dtype
    rho = np.asarray(sample_density(volume, jnp.asarray(p, dt)))
    p = p[rho > 0][:n]
    if p.shape[0] == 0:
        return 0.0
    K = int(field.bands) ** 2
    want = _eval(field.eval, p, dt)[:, :K].astype(np.float64)
    got = np.asarray(trilinear(jnp.asarray(grid[..., :K]), jnp.asarray(lo, jnp.float32),
                               jnp.asarray(hi, jnp.float32), jnp.asarray(p, jnp.float32)),
                     np.float64)
    den = math.sqrt(float(np.mean(want ** 2)))
    return 0.0 if den == 0 else math.sqrt(float(np.mean((got - want) ** 2))) / den


def _npz_bytes(arrays: dict) -> bytes:
    buf = _io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def save_orbit(run_dir, volume, camera, step, terms_by_method: dict, *,
               resolution: int = RESAMPLE_RESOLUTION) -> list[Path]:
    """Write ``RUN_DIR/orbit/volume.npz`` (the medium, the march ``step``, None for
    the default, and the run's ``camera``) and one ``<method>.npz`` per entry of
    ``terms_by_method`` (``{name: [(field, sun_field, g), ...]}``, `orbit_terms`),
    atomically. Returns the files written."""
    from shfit.core.volume import default_step

    d = Path(run_dir) / ORBIT_DIR
    d.mkdir(parents=True, exist_ok=True)
    vol, cam = volume, camera
    paths = []
    h = float(default_step(vol, step))
    atomic_write(d / "volume.npz", _npz_bytes(dict(
        density=np.asarray(vol.density, np.float32),
        bbox_min=np.asarray(vol.bbox_min, np.float64),
        bbox_max=np.asarray(vol.bbox_max, np.float64),
        sigma_scale=np.float64(vol.sigma_scale), albedo=np.asarray(vol.albedo_rgb, np.float64),
        step=np.float64(h), cam_origin=np.asarray(cam.origin, np.float64),
        cam_target=np.asarray(cam.target, np.float64), cam_fov=np.float64(cam.fov),
        cam_size=np.asarray([cam.width, cam.height], np.int64))))
    paths.append(d / "volume.npz")
    for name, terms in terms_by_method.items():
        arrays, res, err = {}, 0, 0.0
        for i, (field, sun_field, g) in enumerate(terms):
            poly = poly_term(field, sun_field)
            if poly is not None and poly["degree"] <= MAX_PAGE_DEGREE:
                arrays.update({f"term{i}_{k}": np.asarray(v) for k, v in poly.items()})
            else:
                grid, resampled = term_grid(vol, field, sun_field, resolution=resolution)
                if resampled:
                    res = resolution
                    err = max(err, resample_error(vol, field, grid))
                arrays[f"term{i}_grid"] = grid
                arrays[f"term{i}_sun_clamp"] = np.asarray(
                    sun_clamp(sun_field)[1] if sun_field is not None else (-NO_CLAMP, NO_CLAMP))
            arrays[f"term{i}_g"] = np.float64(g)
            arrays[f"term{i}_sun"] = np.bool_(sun_field is not None)
        arrays["resampled"] = np.int64(res)
        arrays["resample_rel_rms"] = np.float64(err)
        atomic_write(d / f"{name}.npz", _npz_bytes(arrays))
        paths.append(d / f"{name}.npz")
    return paths


def _read(path: Path, keys) -> dict:
    a = _read_npz(path, keys)
    for k, v in a.items():
        if np.asarray(v).dtype.kind == "f" and not np.all(np.isfinite(v)):
            raise ViewerError(f"{path}: {k} holds NaN/Inf values")
    return a


def load_orbit_volume(run_dir) -> OrbitVolume:
    """``RUN_DIR/orbit/volume.npz`` (`save_orbit`)."""
    path = Path(run_dir) / ORBIT_DIR / "volume.npz"
    a = _read(path, ("density", "bbox_min", "bbox_max", "sigma_scale", "albedo", "step",
                     "cam_origin", "cam_target", "cam_fov", "cam_size"))
    if a["density"].ndim != 3 or a["bbox_min"].shape != (3,) or a["bbox_max"].shape != (3,):
        raise ViewerError(f"{path}: expected density (nx, ny, nz) and (3,) box corners")
    if not float(a["step"]) > 0 or np.any(a["bbox_max"] <= a["bbox_min"]):
        raise ViewerError(f"{path}: the step must be > 0 and the box non-empty")
    w, h = (int(v) for v in a["cam_size"])
    camera = dict(origin=a["cam_origin"].tolist(), target=a["cam_target"].tolist(),
                  fov=float(a["cam_fov"]), width=w, height=h)
    return OrbitVolume(np.asarray(a["density"], np.float32), a["bbox_min"], a["bbox_max"],
                       float(a["sigma_scale"]), np.asarray(a["albedo"], np.float64),
                       float(a["step"]), camera)


def load_orbit_method(run_dir, name: str, K: int) -> OrbitMethod:
    """``RUN_DIR/orbit/<name>.npz``, checked against the light's ``K`` coefficients."""
    path = Path(run_dir) / ORBIT_DIR / f"{name}.npz"
    a = _read(path, ("resampled", "resample_rel_rms"))
    terms, i = [], 0
    while f"term{i}_grid" in a or f"term{i}_coeffs" in a:
        has_sun = bool(a.get(f"term{i}_sun", False))
        C = K + int(has_sun)
        g = float(a.get(f"term{i}_g", 0.0))
        if not -1 < g < 1:
            raise ViewerError(f"{path}: term{i}_g = {g}: expected a HG g in (-1, 1)")
        if f"term{i}_coeffs" in a:
            poly = _read_poly(a, i, C, path)
            terms.append(OrbitTerm(None, g, has_sun, poly, tuple(poly["sun_clamp"])))
        else:
            grid = np.asarray(a[f"term{i}_grid"], np.float32)
            if grid.ndim != 4 or grid.shape[-1] != C or min(grid.shape[:3]) < 1:
                raise ViewerError(f"{path}: term{i}_grid {grid.shape}: expected (gx, gy,"
                                  f" gz, {C})")
            sc = np.asarray(a.get(f"term{i}_sun_clamp", (-NO_CLAMP, NO_CLAMP)), np.float64)
            if sc.shape != (2,) or not sc[0] <= sc[1]:
                raise ViewerError(f"{path}: term{i}_sun_clamp {sc.tolist()}: expected (lo, hi)")
            terms.append(OrbitTerm(grid, g, has_sun, None, (float(sc[0]), float(sc[1]))))
        i += 1
    if not terms:
        raise ViewerError(f"{path}: no terms (term0_grid or term0_coeffs)")
    return OrbitMethod(name, tuple(terms), int(a["resampled"]), float(a["resample_rel_rms"]))


def _read_poly(a: dict, i: int, C: int, path) -> dict:
    from shfit.fields.poly.bases import BASES, num_terms

    keys = ("coeffs", "degree", "basis", "centre", "half", "sun_clamp")
    missing = [f"term{i}_{k}" for k in keys if f"term{i}_{k}" not in a]
    if missing:
        raise ViewerError(f"{path}: missing {', '.join(missing)}")
    p = {k: a[f"term{i}_{k}"] for k in keys}
    deg, basis = int(p["degree"]), str(p["basis"])
    if basis not in BASES or not 0 <= deg <= MAX_PAGE_DEGREE:
        raise ViewerError(f"{path}: term{i}: basis {basis!r}, degree {deg}: expected one of"
                          f" {BASES}, degree 0..{MAX_PAGE_DEGREE}")
    if p["coeffs"].shape != (num_terms(deg), C) or p["centre"].shape != (3,) \
            or p["half"].shape != (3,) or np.any(p["half"] <= 0):
        raise ViewerError(f"{path}: term{i}_coeffs {p['coeffs'].shape}: expected"
                          f" ({num_terms(deg)}, {C}) with (3,) centre and half > 0")
    return dict(coeffs=np.asarray(p["coeffs"], np.float64), degree=deg, basis=basis,
                centre=np.asarray(p["centre"], np.float64),
                half=np.asarray(p["half"], np.float64),
                sun_clamp=np.asarray(p["sun_clamp"], np.float64))


def orbit_methods(run_dir) -> list[str]:
    """Methods with an orbit file, sorted (empty when the run has no orbit data)."""
    d = Path(run_dir) / ORBIT_DIR
    if not (d / "volume.npz").is_file():
        return []
    return sorted(p.stem for p in d.glob("*.npz") if p.stem != "volume")


# --------------------------------------------------------------------------------------
# The page's part


#: The orbit data's share of the page: grids whose float16 base64 would take more are
#: halved (2x2x2 cell averages) until they fit, with a notice on the page and the terminal.
ORBIT_BUDGET_BYTES = 12 * 2**20


def _halve(grid: np.ndarray) -> np.ndarray:
    """A cell-centred grid's 2x2x2 cell averages (an odd last cell kept alone)."""
    out = grid
    for a in range(3):
        n = out.shape[a]
        if n < 2:
            continue
        even = np.take(out, np.arange(0, n - n % 2), axis=a)
        sh = list(even.shape)
        sh[a:a + 1] = [n // 2, 2]
        half = even.reshape(sh).mean(axis=a + 1)
        if n % 2:
            half = np.concatenate([half, np.take(out, [n - 1], axis=a)], axis=a)
        out = half
    return out


def _term_layers(grid: np.ndarray) -> np.ndarray:
    """``(gx, gy, gz, C)`` -> ``(L * gz, gy, gx, 4)``: 4-channel layers stacked along
    the texture's depth, x fastest (WebGL's ``texImage3D`` order)."""
    gx, gy, gz, C = grid.shape
    L = -(-C // 4)
    p = np.zeros((gx, gy, gz, 4 * L), np.float32)
    p[..., :C] = grid
    return p.reshape(gx, gy, gz, L, 4).transpose(3, 2, 1, 0, 4).reshape(L * gz, gy, gx, 4)


def _b64_size(n_values: int) -> int:
    return 4 * -(-2 * n_values // 3)


def phase_tensor(g: float, bands: int) -> np.ndarray:
    """``B_{kij} = 4π G_{kij} g^{l_j}`` ``(K, K, K_p)`` (``K_p = (2L-1)²``): with the
    light ``l (K, 3)``, ``A_{kjc} = Σ_i B_{kij} l_{ic}`` is ``4π`` times
    `shfit.scene.phase.phase_light`, and a ray's effective light is ``l'(d) = A ·
    Y(d)`` (`shfit.scene.phase.effective_light`); the page forms ``A`` per light."""
    from shfit.scene.phase import band_of, triple_product

    Lp = 2 * bands - 1
    G = np.asarray(triple_product(bands, bands, Lp), np.float64)
    gp = float(g) ** band_of(Lp * Lp).astype(np.float64)
    return 4 * math.pi * G * gp[None, None, :]


def orbit_payload(volume: OrbitVolume, methods: list, light, *,
                  budget: int = ORBIT_BUDGET_BYTES) -> tuple[dict, list[str]]:
    """The page's ``orbit`` block and the notices it raised (grids downsampled to fit
    ``budget``), encoded as the page's other data (float16 base64, each array scaled by
    a power of two)."""
    from .page import _f16_b64 as f16_b64

    notes = []
    rho = np.asarray(volume.density, np.float32)
    terms = [[t.grid for t in m.terms] for m in methods]  # None for a polynomial

    def values(g) -> int:
        return 0 if g is None else 4 * -(-g.shape[3] // 4) * g[..., 0].size

    def size():
        return _b64_size(rho.size) + sum(_b64_size(values(g)) for ts in terms for g in ts)

    halved: dict[str, int] = {}
    while size() > budget:
        # the method of the largest grid, all its grids together, until it fits
        i = max(range(len(terms)), key=lambda j: max(values(g) for g in terms[j]))
        grids = [g for g in terms[i] if g is not None]
        if not grids or max(max(g.shape[:3]) for g in grids) <= 4:
            break
        terms[i] = [None if g is None else _halve(g) for g in terms[i]]
        halved[methods[i].name] = halved.get(methods[i].name, 0) + 1
    for name, n in halved.items():
        g0 = next(g for g in terms[[m.name for m in methods].index(name)] if g is not None)
        notes.append(f"orbit mode: {name}'s grids were downsampled {2 ** n}x per axis (to"
                     f" {'x'.join(map(str, g0.shape[:3]))}) to fit the page's"
                     f" {budget / 2**20:.0f} MiB budget for them, so its march no longer"
                     " equals the run's field")
    while size() > budget and max(rho.shape) > 8:
        rho = _halve(rho[..., None])[..., 0]
        notes.append(f"orbit mode: the density was downsampled to {'x'.join(map(str, rho.shape))}"
                     " to fit the page's budget (its march no longer equals the run's)")
    den_b64, den_scale = f16_b64(rho.transpose(2, 1, 0), "orbit density", scale=True)
    K = int(np.asarray(light.sh).shape[0])
    bands = int(round(math.sqrt(K)))
    g_run = float(light.phase_g)
    entries = []
    for m, grids in zip(methods, terms, strict=True):
        ts = []
        for t, grid in zip(m.terms, grids, strict=True):
            if t.phase_g not in (0.0, g_run):
                raise ViewerError(f"orbit method {m.name!r}: a term with g = {t.phase_g},"
                                  f" neither 0 nor the run's {g_run}")
            if grid is None:  # a global polynomial: its coefficients, for the shader
                p = t.poly
                ts.append(dict(kind="poly", channels=t.channels, phase_g=t.phase_g,
                               has_sun=t.has_sun, degree=p["degree"], basis=p["basis"],
                               centre=p["centre"].tolist(), half=p["half"].tolist(),
                               coeffs=p["coeffs"].ravel().tolist(),
                               sun_clamp=p["sun_clamp"].tolist()))
                continue
            b64, f = f16_b64(_term_layers(grid), f"orbit method {m.name!r}", scale=True)
            ts.append(dict(kind="grid", shape=[int(s) for s in grid.shape[:3]],
                           channels=int(grid.shape[3]), layers=-(-int(grid.shape[3]) // 4),
                           data=b64, scale=f, phase_g=t.phase_g, has_sun=t.has_sun,
                           sun_clamp=list(t.sun_clamp)))
        entries.append(dict(name=m.name, terms=ts, resampled=m.resampled,
                            resample_rel_rms=m.resample_rel_rms))
    block = dict(
        shape=[int(s) for s in rho.shape], density=den_b64, density_scale=den_scale,
        bbox_min=np.asarray(volume.bbox_min, np.float64).tolist(),
        bbox_max=np.asarray(volume.bbox_max, np.float64).tolist(),
        sigma_scale=volume.sigma_scale, albedo=np.asarray(volume.albedo).tolist(),
        step=volume.step, camera=volume.camera, methods=entries, notes=notes,
        phase_tensor=(phase_tensor(g_run, bands).ravel().tolist() if g_run != 0 else None))
    return block, notes
