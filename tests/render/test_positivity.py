"""The positivity rule (shfit.render.transfer, shfit.render.image): every render with a light
clamps each pixel's in-scattered radiance (sky plus sun) at 0 before the background,
so a fitted field that rings negative gives no negative pixel; the transfer images
themselves stay unclamped (linear in the light).

- a step in the DC coefficient fitted by a global polynomial and by the local
  partition of unity rings below zero: the unclamped ``albedo * P @ l`` has negative
  pixels, every render path (fused, two-pass, differentiable; isotropic, HG phase,
  direct sun) and `relight` has none, and the clamped image is exactly
  ``max(0, albedo * P @ l)`` (unchanged where that is positive);
- the Disney cloud (``../shared/data/wdas_cloud_sixteenth.vdb``) with the local model
  at 48x48: no negative pixel (skipped when the file is absent).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from shfit.core.camera import Camera
from shfit.core.volume import Volume
from shfit.fields.poly import fit_local, fit_polynomial
from shfit.render.image import default_sun_field, relight, render_image, transfer_images
from shfit.scene import lighting as L
from shfit.transport.sun import Sun

#: The data file of the Disney-cloud check, relative to the repository root.
WDAS = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / \
    "wdas_cloud_sixteenth.vdb"
#: float32 round-off of a pixel's sum of O(100) weighted samples (render paths against
#: the transfer images' ``P @ l``), relative to the image's largest value.
TOL_ROUND_F32 = 2e-5


def _box(n=16):
    """A homogeneous cube of density in [-0.8, 0.8]^3 inside the [-1, 1]^3 box."""
    x = (np.arange(n) + 0.5) / n * 2 - 1
    inside = np.all(np.abs(np.stack(np.meshgrid(x, x, x, indexing="ij"))) < 0.8, 0)
    return Volume(jnp.asarray(inside * 2.0, jnp.float32), (-1, -1, -1), (1, 1, 1),
                  albedo=0.9)


def _ringing_fields(vol, bands=2):
    """Fits of a transfer whose DC coefficient steps from 0 (x < 0.2) to 1: the
    least-squares fits overshoot below zero on the dark side."""
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.8, 0.8, (1500, 3))
    vals = np.zeros((pts.shape[0], bands * bands))
    vals[:, 0] = pts[:, 0] > 0.2
    pts, vals = jnp.asarray(pts, jnp.float32), jnp.asarray(vals, jnp.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {"global": fit_polynomial(pts, vals, 6),
                "local": fit_local(pts, vals, cells=3, degree=2)}


@pytest.mark.parametrize("name", ["global", "local"])
def test_ringing_field_renders_non_negative(name):
    vol = _box()
    field = _ringing_fields(vol)[name]
    cam = Camera((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), fov=40.0, width=16, height=12)
    l = L.project_sh(L.constant(1.0), 2)  # l_0 > 0 only: t·l has the sign of t_0
    ti = transfer_images(vol, field, cam)
    unclamped = np.asarray(ti.albedo * (ti.transfer @ l))
    scale = np.abs(unclamped).max()
    assert unclamped.min() < -1e-3 * scale  # the field rings: the test has teeth
    clamped = np.maximum(unclamped, 0.0)
    np.testing.assert_allclose(np.asarray(relight(ti, l, background=None)), clamped,
                               atol=TOL_ROUND_F32 * scale)
    sun = Sun((0.6, -0.6, 0.5), (2.0, 2.0, 2.0))
    sun_T = default_sun_field(vol, field, sun)
    for kw in (dict(fused=True), dict(fused=False), dict(differentiable=True),
               dict(fused=False, phase_g=0.6), dict(fused=True, phase_g=0.6),
               dict(differentiable=True, phase_g=0.6),
               dict(fused=False, sun=sun, sun_field=sun_T, phase_g=0.6),
               dict(fused=True, sun=sun, sun_field=sun_T)):
        if name == "local" and kw.get("fused"):
            continue  # the local partition of unity takes the two-pass path
        img = np.asarray(render_image(vol, field, l, cam, background=None, **kw))
        assert img.min() >= 0.0, kw
        if "sun" not in kw and "phase_g" not in kw:  # isotropic: exactly the clamp
            np.testing.assert_allclose(img, clamped, atol=TOL_ROUND_F32 * scale)


@pytest.mark.slow
@pytest.mark.data
@pytest.mark.skipif(not WDAS.is_file(), reason=f"{WDAS} is absent")
def test_disney_cloud_local_model_has_no_negative_pixel():
    from shfit.app import run as E
    from shfit.app.config import load_config

    cfg = load_config(Path(__file__).resolve().parents[2] / "configs" / "wdas_cloud.toml",
                      overrides=["camera.width=48", "camera.height=48",
                                 "visibility.directions=64", "sampling.count=400",
                                 'fit.model="local"'])
    setup = E.RunSetup.from_config(cfg, probes=False)
    samples = E.stage_samples(setup)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        field = E.fit_model("local", cfg, samples.points, samples.values, setup.volume)
        sun_T, _, _ = E.stage_sun(setup, field, "local", samples)
    img = np.asarray(setup.render(field, sun_T))
    assert img.shape == (48, 48, 3)
    assert np.isfinite(img).all() and img.min() >= 0.0
