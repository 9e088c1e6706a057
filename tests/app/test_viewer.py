"""The relighting page (`shfit.app.viewer`): its Python twins, its files, and the page itself in
headless Chromium.

Invariant: the page shows ``tonemap(relight(images, light))`` for the light its controls
(or ``shfitSetLight``) give, where ``images`` are the run's transfer images as stored in
the page (float16). The browser tests skip cleanly where Chromium, chromedriver or
selenium is absent; selenium is pointed at the system chromedriver and never downloads
one (``SE_OFFLINE``).

Tolerances (8-bit sRGB levels):

- `PAGE_LSB` = 1: the page against `shfit.render.image.relight` on the *same* float16 data.
  The GPU's float32 sum and ``pow`` differ from numpy by round-off, which moves a value
  lying near a rounding boundary by one level; nothing else differs.
- `STORAGE_LSB` = 1: float16 storage (relative error ``2^-11`` per stored value, each
  array scaled by a power of two so none is subnormal) against the float32 images,
  through the tone map (largest slope 12.92 near black): measured below, max 1 level.
- Page against the float32 images: `PAGE_LSB + STORAGE_LSB`.
"""

from __future__ import annotations

import base64
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import chromium, open_page, page_pixels

from shfit.app import viewer as viewer
from shfit.fields.base import DenseGrid
from shfit.render.image import Camera, TransferImages, relight, transfer_images
from shfit.scene import lighting as lighting
from shfit.scene import scenes as scenes
from shfit.transport.sun import Sun

#: Page vs `relight` on the page's own float16 data: float32 GPU round-off at a
#: rounding boundary (one 8-bit level).
PAGE_LSB = 1
#: float16 storage vs float32 images, after the 8-bit tone map.
STORAGE_LSB = 1
#: Python twin vs the page's JS light (float64 in both; the sun's Y_lm is float32 here).
LIGHT_RTOL = 2e-6
BANDS = 3
SIZE = 32



# --------------------------------------------------------------------------------------
# A tiny run: a 16^3 gaussian blob, a 32x32 camera, 3 bands.


def _scene():
    """A 16^3 gaussian blob, a 32x32 camera, a dense field of a smooth made-up transfer
    (the page does not care where the coefficients come from; `shfit.transport.visibility` is
    tested elsewhere), and a sky with a sun lobe."""
    vol = scenes.gaussian_blob(16, width=0.25, sigma_scale=4.0, albedo=0.8).volume
    cam = Camera((0.0, -3.0, 1.2), fov=40.0, width=SIZE, height=SIZE)
    g, K = 8, BANDS * BANDS
    c = (np.arange(g) + 0.5) / g * 2 - 1
    x = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1)  # (g, g, g, 3)
    rng = np.random.default_rng(0)
    vals = 0.3 * np.tanh(x @ rng.normal(size=(3, K))) + rng.normal(size=K) * 0.2
    vals[..., 0] += math.sqrt(4 * math.pi) * 0.6
    dense = DenseGrid(jnp.asarray(vals, jnp.float32), jnp.asarray(vol.bbox_min),
                      jnp.asarray(vol.bbox_max))
    env = lighting.sky((0.3, 0.5, 1.0), (1.0, 1.0, 1.0), (0.3, 0.25, 0.2),
                       sun_dir=(0.4, -0.3, 0.85), sun_size_deg=8.0, sun_strength=3.0,
                       height=64, width=128)
    return vol, cam, dense, env


def _metrics(dense):
    return {"scene": {"name": "gaussian_blob"}, "sh_bands": BANDS,
            "methods": {"dense": {"storage_bytes": int(dense.storage_bytes),
                                  "precompute_s": 0.5, "image": {"flip": 0.1}},
                        "reference": {"render_s": 1.0}}}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run directory as the experiment writes it, made cheaply (`_scene`).

    The "reference" is an RGB transfer image as `render_reference_images` returns one
    (``C = 3``); here the dense transfer under a brighter, bluer run light, so that the
    difference view has something to show.
    """
    vol, cam, dense, env = _scene()
    light = lighting.project_sh(env, BANDS)
    run = tmp_path_factory.mktemp("run")
    ti = transfer_images(vol, dense, cam)
    viewer.save_transfer_images(run, "dense", ti)
    ref = TransferImages(ti.transfer @ (light * jnp.asarray([1.1, 1.2, 1.4])), ti.t_far,
                         ti.dirs, ti.albedo, ti.samples)
    viewer.save_transfer_images(run, "reference", ref)
    viewer.save_light(run, light, env)
    (run / "metrics.json").write_text(json.dumps(_metrics(dense)))
    return run


#: The lit run's phase and direct sun (towards the sun; RGB irradiance).
PHASE_G = 0.4
SUN = Sun((0.3, -0.5, 0.8), (2.0, 1.8, 1.5))


@pytest.fixture(scope="module")
def lit_run_dir(tmp_path_factory):
    """The same scene with a HG phase and a direct sun. The sun channel
    (``1/(4π) Σ_n w_n T(x_n → sun)``, at most ``(1 - T_far)/(4π)``) is made up too:
    ``0.7 (1 - T_far)/(4π)`` (`shfit.transport.sun`'s transmittance is tested elsewhere)."""
    vol, cam, dense, env = _scene()
    run = tmp_path_factory.mktemp("lit_run")
    ti = transfer_images(vol, dense, cam)
    sun_channel = 0.7 * (1 - ti.t_far[..., None]) / (4 * math.pi)
    ti = TransferImages(jnp.concatenate([ti.transfer, sun_channel], -1), ti.t_far, ti.dirs,
                        ti.albedo, ti.samples, has_sun=True)
    viewer.save_transfer_images(run, "dense", ti)
    viewer.save_light(run, lighting.project_sh(env, BANDS), phase_g=PHASE_G, sun=SUN)
    (run / "metrics.json").write_text(json.dumps(_metrics(dense)))
    return run


def _payload(page: str) -> dict:
    start = page.index('id="shfit-data">') + len('id="shfit-data">')
    return json.loads(page[start:page.index("</script>", start)])


def _decode(b64: str, shape, scale=1.0) -> np.ndarray:
    return np.frombuffer(base64.b64decode(b64), "<f2").astype(np.float32).reshape(shape) / scale


def _page_images(payload: dict, name: str) -> TransferImages:
    """The TransferImages the page holds for ``name`` (decoded float16)."""
    H, W = payload["height"], payload["width"]
    m = next(m for m in payload["methods"] if m["name"] == name)
    t = _decode(m["transfer"], (m["layers"], H, W, 4), m["transfer_scale"])
    t = t.transpose(1, 2, 0, 3).reshape(H, W, -1)[..., : m["channels"]]
    t_far = _decode(m["t_far"], (H, W, 4))[..., 0]
    dirs = _decode(payload["dirs"], (H, W, 4))[..., :3]
    return TransferImages(jnp.asarray(t), jnp.asarray(t_far), jnp.asarray(dirs),
                          jnp.asarray(m["albedo"], jnp.float32))


def _page_basis_image(payload, name, light, sun_scale=1.0):
    """What the shader computes for an SH method (image view, SH background), in numpy
    from the page's own float16 data: ``albedo (Σ_i l_i B_i + E U) + T_far Σ l Y(d)``."""
    H, W = payload["height"], payload["width"]
    m = next(m for m in payload["methods"] if m["name"] == name)
    B = _decode(m["transfer"], (m["layers"], H, W, 4), m["transfer_scale"])
    B = B.transpose(1, 2, 0, 3).reshape(H, W, -1)[..., : m["channels"]].astype(np.float64)
    rad = B @ np.asarray(light, np.float64)
    if m["sun"] is not None:
        U = _decode(m["sun"]["data"], (H, W, 4), m["sun"]["scale"])[..., :3]
        rad = rad + U * sun_scale * np.asarray(payload["direct_sun"]["irradiance"])
    rad = np.maximum(rad, 0.0)  # the page clamps a pixel's in-scattered light at zero
    dirs = _decode(payload["dirs"], (H, W, 4))[..., :3]
    bg = np.asarray(lighting.sh_radiance(jnp.asarray(light, jnp.float32), jnp.asarray(dirs)))
    t_far = _decode(m["t_far"], (H, W, 4))[..., 0]
    return np.asarray(m["albedo"]) * rad + t_far[..., None] * bg


def _shown(images, light, exposure=0.0):
    return viewer.tonemap(np.asarray(relight(images, jnp.asarray(light, jnp.float32))),
                          exposure)


# --------------------------------------------------------------------------------------
# Python twins of the page's maths


def test_tonemap_levels():
    x = np.array([[0.0, 0.0031308, 0.5], [1.0, 2.0, -1.0]])[..., None].repeat(3, -1)
    got = viewer.tonemap(x)[..., 0]
    # sRGB: 0.0031308 -> 12.92 * 0.0031308 = 0.04045 -> 10.3; 0.5 -> 0.7354 -> 187.5
    assert got.tolist() == [[0, 10, 188], [255, 255, 0]]
    assert viewer.tonemap(np.full((1, 3), 0.25), exposure=1.0)[0, 0] == 188


def test_vmf_legendre_matches_bessel_ratio():
    special = pytest.importorskip("scipy.special")
    for kappa in (0.3, 2.0, 40.0, 1.0 / math.radians(3.0) ** 2, 2e4):
        want = special.ive(np.arange(12) + 0.5, kappa) / special.ive(0.5, kappa)
        np.testing.assert_allclose(viewer.vmf_legendre(12, kappa), want, rtol=1e-10,
                                   err_msg=f"kappa={kappa}")


def test_sun_sh_matches_projected_sky_lobe():
    """The closed-form sun equals `project_sh` of `sky`'s rasterised lobe (no sky).

    Tolerance: the map's pixel quadrature (512 x 1024 pixels, 0.35°, 1/23 of the 8°
    lobe) and float32 projection: 1e-3 of the largest coefficient."""
    d = np.array([0.3, -0.5, 0.6])
    env = lighting.sky(0.0, 0.0, 0.0, sun_dir=d, sun_size_deg=8.0, sun_strength=2.0,
                       height=512, width=1024)
    want = np.asarray(lighting.project_sh(env, 4), np.float64)
    got = viewer.sun_sh(4, d, 8.0, 2.0)
    np.testing.assert_allclose(got, want, atol=1e-3 * np.abs(want).max())
    assert got[0, 0] == pytest.approx(2.0 / math.sqrt(4 * math.pi), rel=1e-6)


def test_rotate_sh_z_matches_rolled_map():
    """Rolling a lat-long map by ``s`` columns turns it by ``2π s / W`` about ``+z``
    exactly; its projection must equal the rotated coefficients (float32 round-off)."""
    env = lighting.sky((0.2, 0.4, 0.9), (1.0, 0.9, 0.8), (0.3, 0.2, 0.1),
                       sun_dir=(0.5, 0.2, 0.4), sun_size_deg=10.0, sun_strength=4.0,
                       height=64, width=128)
    s = 19
    rolled = lighting.Environment(jnp.roll(env.map, s, axis=1))
    want = np.asarray(lighting.project_sh(rolled, 4))
    got = viewer.rotate_sh_z(lighting.project_sh(env, 4), 2 * math.pi * s / 128)
    np.testing.assert_allclose(got, want, atol=2e-6 * np.abs(want).max())


def test_float16_storage_error(run_dir):
    """What float16 storage costs after the tone map (the `STORAGE_LSB` budget)."""
    page = _payload(viewer.viewer_html({"dense": viewer.load_transfer_images(run_dir,
                                                                             "dense")},
                                       viewer.load_light(run_dir).sh))
    full = viewer.load_transfer_images(run_dir, "dense")
    half = _page_images(page, "dense")
    sh = viewer.load_light(run_dir).sh
    for light in (sh, viewer.page_light(sh, azimuth_deg=90.0, sun_strength=4.0)):
        d = np.abs(_shown(full, light).astype(int) - _shown(half, light))
        assert d.max() <= STORAGE_LSB


# --------------------------------------------------------------------------------------
# Files and errors


def test_transfer_images_round_trip(run_dir, tmp_path):
    ti = viewer.load_transfer_images(run_dir, "dense")
    assert ti.transfer.shape == (SIZE, SIZE, BANDS * BANDS) and ti.samples > 0
    viewer.save_transfer_images(tmp_path, "copy", ti)
    back = viewer.load_transfer_images(tmp_path, "copy")
    for a, b in ((ti.transfer, back.transfer), (ti.t_far, back.t_far), (ti.dirs, back.dirs)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert viewer.run_methods(run_dir) == ["dense", "reference"]


def test_bad_transfer_files(run_dir, tmp_path):
    with pytest.raises(viewer.ViewerError, match="no such file"):
        viewer.load_transfer_images(tmp_path, "dense")
    (tmp_path / "transfer").mkdir()
    (tmp_path / "transfer" / "dense.npz").write_bytes(b"not a zip")
    with pytest.raises(viewer.ViewerError, match=r"dense\.npz: not a readable \.npz"):
        viewer.load_transfer_images(tmp_path, "dense")
    np.savez(tmp_path / "transfer" / "dense.npz", transfer=np.zeros((2, 2, 4)))
    with pytest.raises(viewer.ViewerError, match="missing key.*t_far"):
        viewer.load_transfer_images(tmp_path, "dense")
    np.savez(tmp_path / "transfer" / "dense.npz", transfer=np.zeros((2, 2, 4)),
             t_far=np.zeros((3, 2)), dirs=np.zeros((2, 2, 3)), albedo=np.ones(3))
    with pytest.raises(viewer.ViewerError, match=r"t_far must have shape \(2, 2\)"):
        viewer.load_transfer_images(tmp_path, "dense")
    with pytest.raises(viewer.ViewerError, match="plain method name"):
        viewer.save_transfer_images(tmp_path, "light", viewer.load_transfer_images(
            run_dir, "dense"))


def test_write_viewer_bad_runs(run_dir, tmp_path):
    with pytest.raises(viewer.ViewerError, match="not a run directory"):
        viewer.write_viewer(tmp_path)
    (tmp_path / "metrics.json").write_text("{}")
    with pytest.raises(viewer.ViewerError, match="no transfer images"):
        viewer.write_viewer(tmp_path)
    with pytest.raises(viewer.ViewerError, match="relightable methods are dense"):
        viewer.write_viewer(run_dir, tmp_path / "v.html", method="global")
    with pytest.raises(viewer.ViewerError, match="does not exist|not a directory"):
        viewer.write_viewer(tmp_path / "nope")


def test_write_viewer_page(run_dir, tmp_path):
    out = viewer.write_viewer(run_dir, tmp_path / "v.html")
    page = out.read_text()
    assert "http://" not in page and "https://" not in page  # nothing to fetch
    p = _payload(page)
    assert p["initial"] == "dense" and [m["name"] for m in p["methods"]] == ["dense",
                                                                              "reference"]
    assert p["methods"][0]["info"]["flip"] == 0.1
    assert (p["env_map"]["height"], p["env_map"]["width"]) == (64, 128)
    default = viewer.write_viewer(run_dir)
    assert default == run_dir / "images" / viewer.VIEWER_FILE and default.is_file()


# --------------------------------------------------------------------------------------
# The page in headless Chromium


@pytest.fixture(scope="module")
def browser():
    with chromium() as drv:
        yield drv


_open = open_page
_pixels = page_pixels


@pytest.fixture(scope="module")
def page_file(run_dir):
    return viewer.write_viewer(run_dir, run_dir / "page.html")


@pytest.fixture
def page(page_file, browser):
    """The run's page, freshly loaded (another test may have navigated away)."""
    out = page_file
    state = _open(browser, out)
    assert state["ready"] and state["error"] is None, state
    return browser, _payload(out.read_text())


def test_page_matches_relight(page, run_dir):
    drv, payload = page
    half = _page_images(payload, "dense")
    full = viewer.load_transfer_images(run_dir, "dense")
    sh = viewer.load_light(run_dir).sh
    lights = [viewer.page_light(sh, azimuth_deg=30.0),
              viewer.page_light(sh, env_scale=0.5, sun_azimuth_deg=-120.0,
                                sun_elevation_deg=10.0, sun_size_deg=6.0, sun_strength=6.0)]
    drv.execute_script("window.shfitState.set({method: 'dense', view: 'image',"
                       " background: 'sh', exposure: 0})")
    shots = []
    for light in lights:
        drv.execute_script("window.shfitSetLight(arguments[0])", light.tolist())
        got = _pixels(drv).astype(int)
        assert np.abs(got - _shown(half, light)).max() <= PAGE_LSB
        assert np.abs(got - _shown(full, light)).max() <= PAGE_LSB + STORAGE_LSB
        shots.append(got)
    drv.execute_script("window.shfitSetLight(null)")
    # the second light is a different image, well beyond the tolerance
    moved = np.abs(shots[0] - shots[1]) > PAGE_LSB + STORAGE_LSB
    assert moved.mean() > 0.3


def test_page_controls_light(page, run_dir):
    """The controls' light (env scale, azimuth, sun) equals `page_light`, and the image
    under it equals `relight`."""
    drv, payload = page
    sh = viewer.load_light(run_dir).sh
    ctl = dict(envScale=1.5, azimuthDeg=-75.0, sunAzimuthDeg=60.0, sunElevationDeg=30.0,
               sunSizeDeg=4.5, sunStrength=5.0)
    drv.execute_script("window.shfitState.set(arguments[0])",
                       dict(ctl, method="dense", view="image", background="sh",
                            exposure=0.5))
    got = np.asarray(drv.execute_script("return window.shfitState.lightSH()"))
    want = viewer.page_light(sh, env_scale=1.5, azimuth_deg=-75.0, sun_azimuth_deg=60.0,
                             sun_elevation_deg=30.0, sun_size_deg=4.5, sun_strength=5.0)
    np.testing.assert_allclose(got, want, rtol=LIGHT_RTOL, atol=LIGHT_RTOL * np.abs(want).max())
    d = np.abs(_pixels(drv).astype(int) - _shown(_page_images(payload, "dense"), want, 0.5))
    assert d.max() <= PAGE_LSB
    drv.execute_script("window.shfitState.set({envScale: 1, azimuthDeg: 0, sunStrength: 0,"
                       " exposure: 0})")


def test_page_environment_background(page, run_dir):
    """Background "env": the run's map along each ray, turned and scaled with the light,
    plus the added sun's lobe (`page_background`), under the controls' light."""
    drv, payload = page
    ctl = dict(env_scale=1.5, azimuth_deg=-75.0, sun_azimuth_deg=60.0,
               sun_elevation_deg=5.0, sun_size_deg=6.0, sun_strength=5.0)
    drv.execute_script("window.shfitState.set(arguments[0])", dict(
        method="dense", view="image", background="env", exposure=0, envScale=1.5,
        azimuthDeg=-75.0, sunAzimuthDeg=60.0, sunElevationDeg=5.0, sunSizeDeg=6.0,
        sunStrength=5.0))
    H, W = payload["height"], payload["width"]
    e = payload["env_map"]
    env = _decode(e["data"], (e["height"], e["width"], 4), e["scale"])[..., :3]
    dirs = _decode(payload["dirs"], (H, W, 4))[..., :3]
    light = viewer.page_light(viewer.load_light(run_dir).sh, **ctl)
    im = _page_images(payload, "dense")
    img = np.asarray(relight(im, jnp.asarray(light, jnp.float32), background=None)) \
        + np.asarray(im.t_far)[..., None] * viewer.page_background(dirs, env, **ctl)
    got = _pixels(drv).astype(int)
    assert np.abs(got - viewer.tonemap(img)).max() <= PAGE_LSB
    drv.execute_script("window.shfitState.set({envScale: 1, azimuthDeg: 0, sunStrength: 0,"
                       " background: 'sh'})")


def test_page_reference_and_difference(page, run_dir):
    """Reference: ``albedo * T_rgb + T_far * bg`` under the run's light; difference:
    ``|method - reference| * 2^gain`` under the run's light, whatever the controls say."""
    drv, payload = page
    sh = viewer.load_light(run_dir).sh
    ref = _page_images(payload, "reference")
    bg = np.asarray(lighting.sh_radiance(jnp.asarray(sh, jnp.float32), ref.dirs))
    ref_img = np.asarray(ref.albedo) * np.asarray(ref.transfer) \
        + np.asarray(ref.t_far)[..., None] * bg
    drv.execute_script("window.shfitState.set({method: 'reference', background: 'sh',"
                       " azimuthDeg: 90, exposure: 0})")
    assert np.abs(_pixels(drv).astype(int) - viewer.tonemap(ref_img)).max() <= PAGE_LSB
    note = drv.find_element("id", "shfit-note").text
    assert "run's own light" in note
    drv.execute_script("window.shfitState.set({method: 'dense', view: 'difference',"
                       " diffGain: 3})")
    dense_img = np.asarray(relight(_page_images(payload, "dense"), jnp.asarray(sh, jnp.float32)))
    want = viewer.tonemap(np.abs(dense_img - ref_img) * 8.0)
    got = _pixels(drv).astype(int)
    assert np.abs(got - want).max() <= PAGE_LSB and got.max() > 0
    drv.execute_script("window.shfitState.set({view: 'image', azimuthDeg: 0, diffGain: 2})")


def test_page_frame_time(page):
    drv, _ = page
    ms = drv.execute_script("return window.shfitState.benchmark(20)")
    assert 0 < ms < 1e4
    assert "fps" in drv.find_element("id", "fps").text


@pytest.mark.parametrize("damage, words", [
    (lambda m: m.update(transfer=m["transfer"][:-8]), "is corrupt"),
    (lambda m: m.update(transfer="%%%not base64%%%"), "not base64"),
    (lambda m: m.pop("transfer"), "is missing"),
])
def test_page_bad_transfer_data(run_dir, browser, tmp_path, damage, words):
    """A damaged payload shows a readable message (and no canvas), never a blank page."""
    page = viewer.viewer_html({"dense": viewer.load_transfer_images(run_dir, "dense")},
                              viewer.load_light(run_dir).sh)
    payload = _payload(page)
    damage(payload["methods"][0])
    start = page.index('id="shfit-data">') + len('id="shfit-data">')
    end = page.index("</script>", start)
    bad = tmp_path / "bad.html"
    bad.write_text(page[:start] + json.dumps(payload) + page[end:])
    state = _open(browser, bad)
    assert not state["ready"]
    text = browser.find_element("id", "shfit-error").text
    assert "method 'dense'" in text and words in text, text
    assert not browser.find_element("id", "shfit-canvas").is_displayed()


def test_page_phase_and_direct_sun(lit_run_dir, browser, tmp_path):
    """With a HG phase and a direct sun the page shows ``relight(images, l, phase_g,
    sun)``: the phase folded into its light basis, the sun's strength scaled."""
    out = viewer.write_viewer(lit_run_dir, tmp_path / "lit.html")
    payload = _payload(out.read_text())
    assert payload["phase_g"] == PHASE_G and payload["direct_sun"] is not None
    state = _open(browser, out)
    assert state["ready"] and state["error"] is None, state
    full = viewer.load_transfer_images(lit_run_dir, "dense")
    sh = viewer.load_light(lit_run_dir).sh
    light = viewer.page_light(sh, azimuth_deg=40.0)
    browser.execute_script("window.shfitState.set({background: 'sh', directSun: 1.5})")
    browser.execute_script("window.shfitSetLight(arguments[0])", light.tolist())
    got = _pixels(browser).astype(int)
    twin = viewer.tonemap(_page_basis_image(payload, "dense", light, 1.5))
    assert np.abs(got - twin).max() <= PAGE_LSB
    want = viewer.tonemap(np.asarray(relight(
        full, jnp.asarray(light, jnp.float32), phase_g=PHASE_G,
        sun=Sun(SUN.direction, 1.5 * np.asarray(SUN.irradiance)))))
    assert np.abs(got - want).max() <= PAGE_LSB + STORAGE_LSB
    # the sun is visible: without it the image differs
    browser.execute_script("window.shfitState.set({directSun: 0})")
    assert (np.abs(_pixels(browser).astype(int) - got) > PAGE_LSB + STORAGE_LSB).mean() > 0.05
    assert "g = 0.4" in browser.find_element("id", "shfit-note").text
