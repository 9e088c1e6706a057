"""Shared test helpers (import as ``import helpers as H``; never ``from conftest``).

Real data
---------
`SHARED_DATA` is the ``../shared/data`` folder beside the checkout; `shared_file` gives a
file in it or skips the test cleanly when it is absent (real volumes are never committed).

Volumes
-------
`random_volume` is a small `Volume` with every field set away from its default, for
round trips through the file formats.

Least-squares zoo
-----------------
A zoo of least-squares fitting problems with an independent float64 reference.

Each case builds sample positions and smooth target values in numpy float64; the
reference is ``numpy.linalg.lstsq`` (SVD, minimum norm) on a Legendre Vandermonde
matrix built by numpy (`numpy.polynomial.legendre.legvander3d`, total degree
selected), over coordinates normalised independently of `shfit.fields.poly` (centred on the
mean, scaled by the largest deviation; flat axes left unscaled). The *fitted values*
of a total-degree-d least-squares fit do not depend on the basis or the affine
normalisation (they are the orthogonal projection onto the same space), so they are
what the tests compare; they are unique even when the coefficients are not.

Render scenes and fields
------------------------
Shared scenes and fields of the render tests (test_camera, test_march, test_shading,
test_reference, test_render, test_fields).

Most renders use the 16^3 sphere cloud seen by a 16x12 (or 16x16) camera, so the
compiled march and shading kernels are shared across tests.

Headless Chromium
-----------------
Headless Chromium for the viewer tests: Debian's ``chromium`` and ``chromium-driver``
driven by selenium through the system chromedriver (``SE_OFFLINE``: selenium-manager
never downloads a driver or a browser). `chromium` skips the calling test cleanly when
any of the three is absent.
"""

from __future__ import annotations

import base64
import dataclasses
import functools
import os
import warnings
from contextlib import contextmanager
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from numpy.polynomial import legendre

from shfit.core.camera import Camera
from shfit.core.volume import Volume
from shfit.fields.base import DenseGrid
from shfit.fields.poly import fit_local, fit_mls, fit_polynomial, fit_polynomial_in_box
from shfit.scene import lighting as L
from shfit.scene.scenes import make_scene

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = (ROOT / ".." / "shared" / "data").resolve()


def shared_file(name: str) -> Path:
    """Path of a file in ``../shared/data``, skipping the test when it is absent."""
    path = SHARED_DATA / name
    if not path.is_file():
        pytest.skip(f"{path} is absent (real volumes live in ../shared/data)")
    return path


def random_volume(rng: np.random.Generator, shape=(4, 5, 6)) -> Volume:
    """A `Volume` of uniform random density with a non-default bbox, sigma_scale, albedo."""
    return Volume(rng.random(shape).astype(np.float32), bbox_min=(-1.0, -2.0, 0.5),
                  bbox_max=(1.0, 3.0, 2.5), sigma_scale=7.5, albedo=(0.9, 0.8, 0.7))


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    points: np.ndarray  # (n, 3) float64
    values: np.ndarray  # (n, K) float64
    degree: int
    rank_deficient: bool = False


def target(points: np.ndarray, K: int = 4) -> np.ndarray:
    """Smooth SH-like targets ``(n, K)`` of positions normalised by their box."""
    lo, hi = points.min(0), points.max(0)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    u = 2 * (points - lo) / span - 1
    cols = [np.exp(-np.sum((u - 0.2) ** 2, 1)),
            np.sin(1.5 * u[:, 0]) * np.cos(u[:, 1]) + 0.3 * u[:, 2],
            1.0 / (1.5 + u[:, 0] + 0.3 * u[:, 1] * u[:, 2]),
            np.cos(2 * u[:, 2]) * u[:, 0] - 0.5]
    return np.stack([cols[k % 4] * (1 + 0.1 * k) for k in range(K)], 1)


def total_degree_columns(degree: int) -> np.ndarray:
    """Column indices of ``legvander3d(..., [d, d, d])`` with ``i + j + k <= d``."""
    d1 = degree + 1
    i, j, k = np.meshgrid(np.arange(d1), np.arange(d1), np.arange(d1), indexing="ij")
    flat = (i * d1 * d1 + j * d1 + k).ravel()
    return flat[(i + j + k).ravel() <= degree]


def reference_design(points: np.ndarray, degree: int) -> np.ndarray:
    """Legendre total-degree design matrix ``(n, m)`` by numpy, float64."""
    p = np.asarray(points, np.float64)
    c = p.mean(0)
    s = np.abs(p - c).max(0)
    s = np.where(s > 1e-12 * max(s.max(), 1e-300), s, 1.0)
    u = (p - c) / s
    V = legendre.legvander3d(u[:, 0], u[:, 1], u[:, 2], [degree] * 3)
    return V[:, total_degree_columns(degree)]


def lstsq_fitted(points, values, degree, weights=None):
    """``(fitted values (n, K), rank, singular values)`` of the float64 SVD fit."""
    X = reference_design(points, degree)
    Y = np.asarray(values, np.float64)
    sw = np.ones(len(X)) if weights is None else np.sqrt(np.asarray(weights, np.float64))
    coef, _, rank, sv = np.linalg.lstsq(X * sw[:, None], Y * sw[:, None], rcond=None)
    return X @ coef, int(rank), sv


def rel_err(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def uniform_case(n=400, degree=3, K=4, seed=0) -> Case:
    p = np.random.default_rng(seed).uniform(-1, 1, (n, 3))
    return Case(f"uniform_d{degree}", p, target(p, K), degree)


def offset_case(n=400, degree=3, offset=1e5, span=1e-4, seed=1) -> Case:
    """A tiny box far from the origin: raw monomials lose every digit here."""
    p = offset + span * np.random.default_rng(seed).uniform(0, 1, (n, 3))
    return Case("offset_1e5_span_1e-4", p, target(p), degree)


def clustered_case(n=400, degree=4, seed=2) -> Case:
    """Five tight clusters (std 0.02) in the unit box; most of the box is empty."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-0.8, 0.8, (5, 3))
    p = centres[rng.integers(0, 5, n)] + 0.02 * rng.normal(size=(n, 3))
    return Case("clustered", p, target(p), degree)


def sphere_case(n=400, degree=3, seed=3) -> Case:
    """Points exactly on the unit sphere: ``x^2+y^2+z^2-1`` times {1, x, y, z} vanish,
    so 4 of the 20 degree-3 directions are in the null space (rank 16)."""
    v = np.random.default_rng(seed).normal(size=(n, 3))
    p = v / np.linalg.norm(v, axis=1, keepdims=True)
    return Case("sphere", p, target(p), degree, rank_deficient=True)


def coplanar_case(n=400, degree=3, seed=4) -> Case:
    """All points on the plane z = 0.3 (10 of 20 degree-3 directions are lost)."""
    p = np.random.default_rng(seed).uniform(-1, 1, (n, 3))
    p[:, 2] = 0.3
    return Case("coplanar", p, target(p), degree, rank_deficient=True)


def duplicated_case(n_distinct=15, repeats=4, degree=3, seed=5) -> Case:
    """15 distinct points, each 4 times: 60 rows but rank 15 < 20 terms."""
    p = np.random.default_rng(seed).uniform(-1, 1, (n_distinct, 3))
    p = np.repeat(p, repeats, axis=0)
    return Case("duplicated", p, target(p), degree, rank_deficient=True)


def high_degree_case(degree, n=800, seed=6) -> Case:
    p = np.random.default_rng(seed + degree).uniform(-1, 1, (n, 3))
    return Case(f"uniform_d{degree}", p, target(p), degree)


def polynomial_values(points, degree, K=3, seed=7) -> np.ndarray:
    """Random polynomials of total degree ``degree`` in raw coordinates ``(n, K)``."""
    rng = np.random.default_rng(seed)
    out = np.zeros((len(points), K))
    for a in range(degree + 1):
        for b in range(degree + 1 - a):
            for c in range(degree + 1 - a - b):
                mono = points[:, 0] ** a * points[:, 1] ** b * points[:, 2] ** c
                out += mono[:, None] * rng.normal(size=K)
    return out


# ---------------------------------------------------------------- sample placement

#: Round-off of float32 coordinates in a [-1, 1] box, for "inside the bbox" checks.
BOX_TOL = 1e-6


def inside_box(points, volume: Volume, tol: float = BOX_TOL) -> bool:
    """Whether every point lies in the volume's bbox (up to ``tol``)."""
    p = np.asarray(points)
    lo, hi = np.asarray(volume.bbox_min), np.asarray(volume.bbox_max)
    return bool(np.all(p >= lo - tol) and np.all(p <= hi + tol))


@functools.cache
def small_cloud():
    """The ``sphere_cloud`` scene at 24^3 (shared by the placement and adaptive tests;
    immutable, so one copy serves them all)."""
    return make_scene("sphere_cloud", 24)


def standin_fit(degree: int, ridge: float = 1e-8):
    """A ``fit_fn`` for adaptive placement: the smooth ridge Legendre fit over the
    samples' box (`shfit.fields.poly.fit_polynomial_in_box`, the refinement's fit), fast in
    eager mode and without validation."""
    def fit(points, values):
        lo, hi = points.min(0) - 1e-3, points.max(0) + 1e-3
        return fit_polynomial_in_box(points, values, degree, 0.5 * (lo + hi),
                                     0.5 * (hi - lo), ridge=ridge)
    return fit


#: The adaptive placement run shared by tests/sampling (test_adaptive, test_sampling):
#: one volume (`small_cloud`), 128 probes, 16 directions, rounds of 8 samples from 8 to
#: `ADAPTIVE_COUNT` (the last round cut to the budget), so every `transfer_at` and fit
#: shape (8, 16, 21 samples, 128 probes) is compiled once per process.
ADAPTIVE_COUNT = 21


def adaptive_kw():
    """Keyword arguments of the shared adaptive run (a fresh dict and fit each call)."""
    return dict(bands=2, fit_fn=standin_fit(1), probes=128, initial=8, batch=8,
                transfer_kw=dict(directions=16))


# --- render scenes and fields --------------------------------------------------

def sky(height=64):
    """A sky with a sun: a light with detail in every band."""
    return L.sky((0.2, 0.4, 1.0), (0.9, 0.9, 1.0), (0.3, 0.25, 0.2), sun_dir=(1, -1, 1.5),
                 sun_size_deg=6.0, sun_strength=8.0, height=height, width=2 * height)


def camera(width=16, height=12):
    """The tests' shared view of a volume in the [-1, 1]^3 box."""
    return Camera((0.2, -3.0, 0.3), (0.0, 0.0, 0.0), fov=45.0, width=width, height=height)


def random_grid(volume, res=6, bands=2, seed=0, dtype=jnp.float32):
    """A `DenseGrid` of uniform random SH vectors (DC term lifted by 1) over the box."""
    rng = np.random.default_rng(seed)
    vals = rng.uniform(0, 1, (res, res, res, bands * bands))
    vals[..., 0] += 1.0
    return DenseGrid(jnp.asarray(vals, dtype), volume.bbox_min, volume.bbox_max)


def fitted_field(name, vol, bands=2):
    """A dense grid, the paper's global polynomial, a local partition of unity or an MLS
    fit of a smooth made-up transfer (these tests compare render paths, not fit
    quality)."""
    if name == "dense":
        return random_grid(vol, bands=bands)
    rng = np.random.default_rng(3)
    lo, hi = np.asarray(vol.bbox_min), np.asarray(vol.bbox_max)
    pts = rng.uniform(lo + 0.1, hi - 0.1, (600, 3))
    K = bands * bands
    phase = rng.uniform(0, 2 * np.pi, K)
    vals = 1.0 + 0.5 * np.sin(2.0 * pts @ rng.normal(size=(3, K)) + phase)
    vals[:, 1:] *= 0.3
    pts, vals = jnp.asarray(pts, jnp.float32), jnp.asarray(vals, jnp.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ill-conditioned cells are regularised: fine here
        if name == "global":
            return fit_polynomial(pts, vals, 4)
        if name == "mls":
            return fit_mls(pts, vals)
        return fit_local(pts, vals, cells=3, degree=1)


def np_trilinear(grid, lo, hi, points, outside_zero=True):
    """Independent float64 numpy reference of `shfit.core.volume.trilinear`: the eight
    corners' weights ``prod((1 - f) or f)`` summed, centres at ``lo + (i + 0.5) h``,
    the coordinate clamped to the outermost centres, zero outside ``[lo, hi]``."""
    grid = np.asarray(grid, np.float64)
    lo, hi, p = (np.asarray(a, np.float64) for a in (lo, hi, points))
    n = np.asarray(grid.shape[:3])
    u = np.clip((p - lo) / ((hi - lo) / n) - 0.5, 0.0, n - 1.0)
    i0 = np.floor(u).astype(int)
    f = u - i0
    i1 = np.minimum(i0 + 1, n - 1)
    extra = (1,) * (grid.ndim - 3)
    out = np.zeros(p.shape[:1] + grid.shape[3:])
    flat = grid.reshape((-1,) + grid.shape[3:])  # one gather per corner (flat index)
    g = 1 - f
    for c in np.ndindex(2, 2, 2):
        i, j, k = (i1[:, a] if c[a] else i0[:, a] for a in range(3))
        wt = (f[:, 0] if c[0] else g[:, 0]) * (f[:, 1] if c[1] else g[:, 1])
        wt = wt * (f[:, 2] if c[2] else g[:, 2])
        out += wt.reshape((-1,) + extra) * flat[(i * n[1] + j) * n[2] + k]
    if outside_zero:
        inside = np.all((p >= lo) & (p <= hi), axis=-1)
        out = np.where(inside.reshape((-1,) + extra), out, 0.0)
    return out


# --- headless Chromium (the viewer tests): shfit.app.viewer.browser, or a skip ------

from shfit.app.viewer.browser import CHROMEDRIVER, CHROMIUM  # noqa: E402
from shfit.app.viewer.browser import available as available  # noqa: E402,F401 - re-exported


@contextmanager
def chromium():
    """A selenium Chrome driver on the system chromium (`shfit.app.viewer.browser`), or
    a pytest skip where chromium, chromedriver or selenium is absent."""
    if not (os.access(CHROMIUM, os.X_OK) and os.access(CHROMEDRIVER, os.X_OK)):
        pytest.skip(f"no {CHROMIUM} / {CHROMEDRIVER} (Debian: apt install chromium"
                    " chromium-driver)")
    pytest.importorskip("selenium.webdriver")
    from shfit.app.viewer.browser import headless_chromium

    with headless_chromium() as drv:
        yield drv


def open_page(drv, path: Path) -> dict:
    """Load a page by its file URL; ``{ready, error}`` of its ``window.shfitState``."""
    drv.get(Path(path).resolve().as_uri())
    state = drv.execute_script("return window.shfitState && {ready: window.shfitState.ready,"
                               " error: window.shfitState.error}")
    assert state is not None, "the page's script did not run"
    return state


def page_pixels(drv) -> np.ndarray:
    """The canvas as ``(H, W, 3)`` uint8, rows top to bottom (`shfitState.readPixels`)."""
    r = drv.execute_script("return window.shfitState.readPixels()")
    a = np.frombuffer(base64.b64decode(r["rgba"]), np.uint8)
    return a.reshape(r["height"], r["width"], 4)[..., :3]
