"""The page's orbit mode (`shfit.app.viewer.orbit`, ``viewer_template.html`` with
``?mode=orbit``): its grids, its files, and the page in headless Chromium against
`shfit.render.image.render_image` at the run's camera and at a camera the run never
rendered.

Invariant: at any camera the page shows ``tonemap(Σ_terms render_image(term))``, each
term marched by the same quadrature (`shfit.transport.march`) with its field read from
float16 3D textures. Tolerances:

- `ORBIT_LSB` = 2 (8-bit sRGB levels) for grid fields: float16 storage of the density
  and the transfer (one level, as the relight page's `STORAGE_LSB`) plus the GPU's
  float32 march and trilinear filtering against XLA's (one level at a rounding
  boundary); measured max 1 (dense grid and global polynomial, both cameras).
- `ORBIT_FLIP` = 0.02: the issue's LDR-FLIP bound; `EXACT_FLIP` = 0.005 what this
  page holds itself to for fields it stores exactly (measured 0.0007-0.0031 over the
  dense, global and Tucker cases; clamping the Tucker case's fitted sun at its nodes
  instead of at each sample measures 0.009).
  A global polynomial is evaluated by the shader from its coefficients: the same bounds.
- `RESAMPLED_FLIP` = 0.03: a resampled field (a local partition of unity on a
  `RESAMPLE_RESOLUTION` grid) against the field itself: the resampling's own error
  (stated on the page and in the file; measured 0.0028 here, max 1 level).
The browser tests skip cleanly where Chromium is absent (`helpers.chromium`).
"""

from __future__ import annotations

import base64
import io
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import chromium, fitted_field

from shfit.app import viewer as viewer
from shfit.app.viewer import orbit as ob
from shfit.core.camera import Camera
from shfit.core.metrics import flip_ldr
from shfit.core.sh import sh_basis
from shfit.core.volume import trilinear
from shfit.fields.base import DenseGrid
from shfit.fields.tucker import tucker_from_grid
from shfit.render.image import render_image, transfer_images
from shfit.scene import lighting as lighting
from shfit.scene import scenes as scenes
from shfit.scene.phase import effective_light, phase_light
from shfit.transport.sun import Sun, sun_grid

ORBIT_LSB = 2
ORBIT_FLIP = 0.02
EXACT_FLIP = 0.005
RESAMPLED_FLIP = 0.03
BANDS = 3
PHASE_G = 0.4
SUN = Sun((0.3, -0.5, 0.8), (2.0, 1.8, 1.5))
#: The run's camera and one it never rendered (another side, another size).
RUN_CAM = ((0.0, -3.0, 1.2), (48, 48))
NEW_CAM = ((2.5, 1.0, -0.8), (64, 40))


def _scene():
    """A 16^3 gaussian blob, two made-up smooth dense grids (the single-scattering term
    under HG g and an isotropic 'bounce' term), the direct sun's swept transmittance."""
    vol = scenes.gaussian_blob(16, width=0.25, sigma_scale=4.0, albedo=0.8).volume
    g, K = 8, BANDS * BANDS
    c = (np.arange(g) + 0.5) / g * 2 - 1
    x = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1)
    rng = np.random.default_rng(0)
    vals = 0.3 * np.tanh(x @ rng.normal(size=(3, K))) + rng.normal(size=K) * 0.2
    vals[..., 0] += math.sqrt(4 * math.pi) * 0.6
    lo, hi = jnp.asarray(vol.bbox_min), jnp.asarray(vol.bbox_max)
    single = DenseGrid(jnp.asarray(vals, jnp.float32), lo, hi)
    bounce = DenseGrid(jnp.asarray(0.5 * vals[::-1], jnp.float32), lo, hi)
    env = lighting.sky((0.3, 0.5, 1.0), (1.0, 1.0, 1.0), (0.3, 0.25, 0.2), height=64,
                       width=128)
    sun_T = sun_grid(vol, (g, g, g), SUN.direction)
    return vol, single, bounce, sun_T, env


def _write_run(run, terms_by_method, vol, env, cam):
    light = lighting.project_sh(env, BANDS)
    first = next(iter(terms_by_method.values()))[0]
    ti = transfer_images(vol, first[0], cam, sun=SUN, sun_field=first[1])
    for name in terms_by_method:
        viewer.save_transfer_images(run, name, ti)
    viewer.save_light(run, light, env, phase_g=PHASE_G, sun=SUN)
    (run / "metrics.json").write_text(json.dumps({"scene": {"name": "blob"}, "methods": {}}))
    ob.save_orbit(run, vol, cam, None, terms_by_method)
    return light


def _global_terms(vol, sun_T):
    """A global polynomial (degree 4) of a smooth made-up transfer and its sun field, a
    global polynomial of the swept ``T`` at the same points (so the same box): the
    single-scattering term under HG g; a degree-2 one of other values as the isotropic
    bounce term, its sun's channel the clamped-at-0 kind (`SunFittedBounces`)."""
    from shfit.fields.multiscatter import SunFittedBounces
    from shfit.fields.poly import fit_polynomial
    from shfit.transport.sun import SunFitted

    rng = np.random.default_rng(3)
    lo, hi = np.asarray(vol.bbox_min), np.asarray(vol.bbox_max)
    pts = rng.uniform(lo + 0.1, hi - 0.1, (600, 3))
    K = BANDS * BANDS
    vals = 1.0 + 0.5 * np.sin(2.0 * pts @ rng.normal(size=(3, K)) + rng.uniform(0, 6, K))
    vals[:, 1:] *= 0.3
    pts, vals = jnp.asarray(pts, jnp.float32), jnp.asarray(vals, jnp.float32)
    T = sun_T.eval(pts)[:, None]
    single = (fit_polynomial(pts, vals, 4), SunFitted(fit_polynomial(pts, T, 4)), PHASE_G)
    bounce = (fit_polynomial(pts, 0.4 * vals[:, ::-1], 2),
              SunFittedBounces(fit_polynomial(pts, 0.5 * T, 2)), 0.0)
    return [single, bounce]


def _tucker_terms(vol, single, bounce, sun_T):
    """A Tucker factorisation of the single-scattering grid and a fitted sun whose raw
    values overshoot ``[0, 1]`` (`SunFitted` clamps them per sample: the page must clamp
    after interpolating, as Python does), plus the dense bounce term."""
    from shfit.transport.sun import SunFitted

    box = (vol.bbox_min, vol.bbox_max)
    tf = tucker_from_grid(single.values, box, (6, 6, 6, 6), iterations=2)
    T = 2.0 * np.asarray(sun_T.values) - 0.5  # from -0.5 to 1.5
    ts = tucker_from_grid(jnp.asarray(T[..., None], jnp.float32), box, (8, 8, 8, 1),
                          iterations=0)
    return [(tf, SunFitted(ts), PHASE_G), (bounce, sun_T, 0.0)]


@pytest.fixture(scope="module")
def orbit_run(tmp_path_factory):
    vol, single, bounce, sun_T, env = _scene()
    run = tmp_path_factory.mktemp("orbit_run")
    terms = {"dense": [(single, sun_T, PHASE_G), (bounce, sun_T, 0.0)],
             "tucker": _tucker_terms(vol, single, bounce, sun_T),
             "global": _global_terms(vol, sun_T),
             "local": [(fitted_field("local", vol, bands=BANDS), sun_T, PHASE_G)]}
    o, (w, h) = RUN_CAM
    light = _write_run(run, terms, vol, env, Camera(o, fov=40.0, width=w, height=h))
    return dict(run=run, vol=vol, terms=terms, light=light, env=env,
                page=viewer.write_viewer(run, run / "page.html"))


def _python_image(case, method, origin, size):
    cam = Camera(origin, fov=40.0, width=size[0], height=size[1])
    out = 0.0
    for i, (field, sun_T, g) in enumerate(case["terms"][method]):
        out = out + np.asarray(render_image(
            case["vol"], field, case["light"], cam, background=case["env"] if i == 0 else None,
            phase_g=g, sun=SUN, sun_field=sun_T))
    return viewer.tonemap(out)


# --------------------------------------------------------------------------------------
# Python side


def test_term_grid_is_the_fields_own_grid():
    """A dense grid's values and a Tucker field's decompressed grid are taken as they are
    (their ``eval`` is the trilinear lookup of that grid: equal to float32 round-off)."""
    vol, single, _, sun_T, _ = _scene()
    grid, resampled = ob.term_grid(vol, single, sun_T)
    assert not resampled and grid.shape == single.values.shape[:3] + (BANDS**2 + 1,)
    np.testing.assert_array_equal(grid[..., :-1], np.asarray(single.values))
    np.testing.assert_array_equal(grid[..., -1], np.asarray(sun_T.values))
    tf = tucker_from_grid(single.values, (vol.bbox_min, vol.bbox_max), (4, 4, 4, 5),
                          iterations=2)
    grid, resampled = ob.term_grid(vol, tf)
    assert not resampled
    p = jnp.asarray(np.random.default_rng(1).uniform(-0.9, 0.9, (500, 3)), jnp.float32)
    got = trilinear(jnp.asarray(grid), vol.bbox_min, vol.bbox_max, p)
    np.testing.assert_allclose(got, tf.eval(p), rtol=0, atol=2e-5 * float(np.abs(grid).max()))


def test_resampled_field_states_its_error():
    """A field that is neither a grid nor a global polynomial (a local partition of
    unity) is evaluated at the cell centres of a `RESAMPLE_RESOLUTION` grid, and its
    error is measured (stable across the random points)."""
    vol = _scene()[0]
    field = fitted_field("local", vol, bands=BANDS)
    grid, resampled = ob.term_grid(vol, field)
    assert resampled and max(grid.shape[:3]) == ob.RESAMPLE_RESOLUTION
    err = ob.resample_error(vol, field, grid)
    assert 0 < err < 0.05
    assert ob.resample_error(vol, field, grid, seed=7) == pytest.approx(err, rel=0.5)


def test_poly_term_keeps_the_polynomial():
    """A global polynomial and a global-polynomial sun of the same box become one
    coefficient matrix (sun column last) with the sun's clamp; a sun field that is not
    such a polynomial sends the term to a grid."""
    vol, _, _, sun_T, _ = _scene()
    (f, s, _), (fb, sb, _) = _global_terms(vol, sun_T)
    p = ob.poly_term(f, s)
    assert p["coeffs"].shape == (35, BANDS**2 + 1) and p["degree"] == 4
    np.testing.assert_array_equal(p["coeffs"][:, :-1], np.asarray(f.coeffs, np.float64))
    assert p["sun_clamp"].tolist() == [0.0, 1.0]
    assert ob.poly_term(fb, sb)["sun_clamp"].tolist() == [0.0, 1e30]
    assert ob.poly_term(f, sun_T) is None and ob.poly_term(sun_T.values) is None


def test_phase_tensor_gives_the_effective_light():
    """``A = Σ_i B_kij l_i`` and ``l'(d) = A · Y(d)``: `effective_light` of ``4π
    phase_light`` (float64; round-off)."""
    rng = np.random.default_rng(2)
    L = 4
    light = rng.normal(size=(L * L, 3))
    B = ob.phase_tensor(0.6, L)
    A = np.einsum("kij,ic->kjc", B, light)
    d = rng.normal(size=(20, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    got = np.einsum("kjc,pj->pkc", A, np.asarray(sh_basis(jnp.asarray(d), 2 * L - 1),
                                                 np.float64))
    want = np.asarray(effective_light(4 * np.pi * phase_light(jnp.asarray(light), 0.6, L),
                                      jnp.asarray(d)))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())


def test_budget_halves_the_grids(orbit_run):
    """Grids over the budget are averaged 2x2x2 until they fit, and the page and the
    terminal say so."""
    run = orbit_run["run"]
    vol = ob.load_orbit_volume(run)
    methods = [ob.load_orbit_method(run, "dense", BANDS**2)]
    light = viewer.load_light(run)
    block, notes = ob.orbit_payload(vol, methods, light, budget=15_000)
    assert notes and "downsampled" in notes[0]
    assert block["methods"][0]["terms"][0]["shape"] == [4, 4, 4] and "dense" in notes[0]
    assert block["notes"] == notes
    full, none = ob.orbit_payload(vol, methods, light)
    assert none == [] and full["methods"][0]["terms"][0]["shape"] == [8, 8, 8]


def test_orbit_files_round_trip(orbit_run):
    run = orbit_run["run"]
    assert ob.orbit_methods(run) == ["dense", "global", "local", "tucker"]
    tk_ = ob.load_orbit_method(run, "tucker", BANDS**2)
    assert tk_.resampled == 0 and tk_.terms[0].sun_clamp == (0.0, 1.0)
    m = ob.load_orbit_method(run, "dense", BANDS**2)
    assert [t.phase_g for t in m.terms] == [PHASE_G, 0.0] and m.resampled == 0
    g = ob.load_orbit_method(run, "global", BANDS**2)
    assert g.resampled == 0 and [t.poly["degree"] for t in g.terms] == [4, 2]
    loc = ob.load_orbit_method(run, "local", BANDS**2)
    assert loc.resampled == ob.RESAMPLE_RESOLUTION and 0 < loc.resample_rel_rms < 0.05
    v = ob.load_orbit_volume(run)
    assert v.camera["width"] == RUN_CAM[1][0] and v.step > 0


def test_bad_orbit_files(orbit_run, tmp_path, capsys):
    """A damaged orbit file gives a `ViewerError` naming it; ``shfit view`` exits 2 with
    one line."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(orbit_run["run"], run)
    (run / "orbit" / "dense.npz").write_bytes(b"not a zip")
    with pytest.raises(viewer.ViewerError, match=r"dense\.npz"):
        viewer.write_viewer(run)
    from shfit.app.cli import main

    assert main(["view", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "dense.npz" in err, err
    with pytest.raises(viewer.ViewerError, match="channels|expected"):
        ob.load_orbit_method(orbit_run["run"], "dense", 16)


# --------------------------------------------------------------------------------------
# The page in headless Chromium


@pytest.fixture(scope="module")
def browser():
    with chromium() as drv:
        yield drv


def _open(drv, page, **q):
    url = page.resolve().as_uri() + "?" + "&".join(f"{k}={v}" for k, v in q.items())
    drv.get(url)
    return drv.execute_script("return window.shfitViewer ? {ready: window.shfitViewer.ready,"
                              " error: window.shfitViewer.error} : null")


def _snapshot(drv) -> np.ndarray:
    from PIL import Image

    png = drv.execute_script("return window.shfitViewer.snapshot()")
    assert png.startswith("data:image/png;base64,")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(png.split(",", 1)[1])))
                      .convert("RGB"))


def _view(cam):
    (x, y, z), (w, h) = cam
    return dict(mode="orbit", origin=f"{x},{y},{z}", target="0,0,0", fov=40, size=f"{w}x{h}")


@pytest.mark.parametrize("method", ["dense", "global", "tucker"])
@pytest.mark.parametrize("cam", [RUN_CAM, NEW_CAM], ids=["run_camera", "unseen_camera"])
def test_orbit_page_equals_render_image(orbit_run, browser, cam, method):
    """A dense grid, a global polynomial and a Tucker field with a clamped fitted sun
    (each HG g = 0.4 with the direct sun, plus an isotropic bounce term) at the run's
    camera and at one the run never rendered: the page's snapshot equals the tone-mapped
    `render_image` sum within `ORBIT_LSB` levels and `EXACT_FLIP`."""
    state = _open(browser, orbit_run["page"], method=method, **_view(cam))
    assert state == {"ready": True, "error": None}
    browser.execute_script("window.shfitViewer.set({background: 'env'})")
    got = _snapshot(browser)
    want = _python_image(orbit_run, method, *cam)
    assert got.shape == want.shape == (cam[1][1], cam[1][0], 3)
    assert np.abs(got.astype(int) - want).max() <= ORBIT_LSB
    assert flip_ldr(got, want) <= min(ORBIT_FLIP, EXACT_FLIP)
    assert (want > 30).mean() > 0.2  # the cloud fills the view: not a blank comparison


def test_orbit_phase_table_equals_per_pixel(orbit_run, browser):
    """The rays' effective light interpolated from the per-frame table (every
    `LP_STRIDE` = 4 pixels) against each pixel's own (``phase=pixel``, the fallback
    without float render targets): within one 8-bit level, and both within `ORBIT_LSB`
    of `render_image` at the unseen camera."""
    shots = []
    for extra in ({}, {"phase": "pixel"}):
        state = _open(browser, orbit_run["page"], method="dense", **_view(NEW_CAM), **extra)
        assert state == {"ready": True, "error": None}
        browser.execute_script("window.shfitViewer.set({background: 'env'})")
        shots.append(_snapshot(browser).astype(int))
    assert np.abs(shots[0] - shots[1]).max() <= 1
    want = _python_image(orbit_run, "dense", *NEW_CAM)
    assert np.abs(shots[1] - want).max() <= ORBIT_LSB


def test_orbit_page_resampled_field(orbit_run, browser):
    """A local partition of unity, resampled: within `RESAMPLED_FLIP` of the field's
    own `render_image` at an unseen camera, and the page states the resampling."""
    state = _open(browser, orbit_run["page"], method="local", **_view(NEW_CAM))
    assert state == {"ready": True, "error": None}
    browser.execute_script("window.shfitViewer.set({background: 'env'})")
    got = _snapshot(browser)
    assert flip_ldr(got, _python_image(orbit_run, "local", *NEW_CAM)) <= RESAMPLED_FLIP
    assert "resampled" in browser.find_element("id", "shfit-note").text


def test_orbit_controls_and_mouse(orbit_run, browser):
    """The relight controls change the orbit image (direct sun, added sun lobe), a drag
    turns the camera and the wheel zooms."""
    from selenium.webdriver.common.action_chains import ActionChains

    _open(browser, orbit_run["page"], method="dense", **_view(RUN_CAM))
    base = _snapshot(browser).astype(int)
    # the benchmark's bare march (the floor) leaves the view as it was
    assert browser.execute_script("return window.shfitViewer.benchmark(1, {bare: true})") > 0
    assert np.array_equal(_snapshot(browser).astype(int), base)
    browser.execute_script("window.shfitViewer.set({directSun: 0})")
    assert (np.abs(_snapshot(browser).astype(int) - base) > ORBIT_LSB).mean() > 0.05
    browser.execute_script("window.shfitViewer.set({directSun: 1, sunElevationDeg: 20,"
                           " sunStrength: +document.getElementById('sunStrength').max / 2})")
    assert (np.abs(_snapshot(browser).astype(int) - base) > ORBIT_LSB).mean() > 0.05
    before = browser.execute_script("return window.shfitViewer.camera()")
    canvas = browser.find_element("id", "shfit-canvas")
    ActionChains(browser).click_and_hold(canvas).move_by_offset(40, 10).release().perform()
    after = browser.execute_script("return window.shfitViewer.camera()")
    assert np.linalg.norm(np.subtract(after["origin"], before["origin"])) > 0.1
    assert after["target"] == before["target"]
    r0 = np.linalg.norm(after["origin"])
    browser.execute_script("document.getElementById('shfit-canvas').dispatchEvent("
                           "new WheelEvent('wheel', {deltaY: 500, cancelable: true}))")
    browser.execute_script("return 0")
    r1 = np.linalg.norm(browser.execute_script("return window.shfitViewer.camera()")["origin"])
    assert r1 == pytest.approx(r0 * math.exp(0.5), rel=1e-6)


@pytest.mark.parametrize(("query", "words"), [
    (dict(mode="orbit", size="12"), "size=12"),
    (dict(mode="orbit", origin="1,2"), "origin=1,2"),
    (dict(mode="orbit", method="nope"), "method=nope"),
])
def test_orbit_bad_url(orbit_run, browser, query, words):
    state = _open(browser, orbit_run["page"], **query)
    assert not state["ready"] and words in state["error"]
    assert words in browser.find_element("id", "shfit-error").text


def test_orbit_page_without_grids(orbit_run, browser, tmp_path):
    """A page written from a run with no orbit grids says so in orbit mode; relight mode
    still works."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(orbit_run["run"], run)
    shutil.rmtree(run / "orbit")
    page = viewer.write_viewer(run, run / "page.html")
    state = _open(browser, page, mode="orbit")
    assert not state["ready"] and "no orbit data" in state["error"]
    browser.get(page.resolve().as_uri())
    assert browser.execute_script("return window.shfitState.ready")
