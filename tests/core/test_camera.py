"""The pinhole camera (shfit.core.camera).

Invariants (docs/design.md, camera): row 0 is the top of the image, column 0 the left,
camera right is ``forward x up``; the rays are unit vectors through the pixel centres
spanning the horizontal field of view; a blob right of and above the target is seen
right of and above the image centre.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from shfit.core.camera import Camera
from shfit.render.image import bare_march
from shfit.scene import scenes as scenes


def test_camera_rays_conventions():
    cam = Camera((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), fov=60.0, width=5, height=3)
    f, r, u = cam.basis()
    np.testing.assert_allclose(f, [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(r, [1, 0, 0], atol=1e-15)  # looking along +y, +x is right
    np.testing.assert_allclose(u, [0, 0, 1], atol=1e-15)
    o, d = (np.asarray(a) for a in cam.rays())
    assert o.shape == d.shape == (3, 5, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1, rtol=1e-6)
    np.testing.assert_allclose(d[1, 2], [0, 1, 0], atol=1e-7)  # centre pixel looks ahead
    assert d[0, 2, 2] > 0 and d[-1, 2, 2] < 0  # row 0 at the top
    assert d[1, 0, 0] < 0 < d[1, -1, 0]  # column 0 at the left
    # horizontal field of view: pixel centres at ±(1 - 1/W) of tan(fov/2)
    tx = math.tan(math.radians(30.0)) * (1 - 1 / 5)
    assert d[1, -1, 0] / d[1, -1, 1] == pytest.approx(tx, rel=1e-6)


def test_blob_to_the_right_and_above_appears_right_and_top():
    cam = Camera((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), fov=40.0, width=32, height=32)
    right = scenes.gaussian_blob(24, width=0.12, centre=(0.5, 0.0, 0.0)).volume
    up = scenes.gaussian_blob(24, width=0.12, centre=(0.0, 0.0, 0.5)).volume
    opacity_r = 1 - np.asarray(bare_march(right, cam))
    opacity_u = 1 - np.asarray(bare_march(up, cam))
    assert opacity_r.max() > 0.3  # the blob is seen at all
    assert opacity_r[:, 16:].sum() > 50 * opacity_r[:, :16].sum()
    assert opacity_u[:16].sum() > 50 * opacity_u[16:].sum()
    # and a camera looking the other way (along -y) sees +x on its left
    back = Camera((0.0, 3.0, 0.0), (0.0, 0.0, 0.0), fov=40.0, width=32, height=32)
    opacity_b = 1 - np.asarray(bare_march(right, back))
    assert opacity_b[:, :16].sum() > 50 * opacity_b[:, 16:].sum()


@pytest.mark.parametrize(
    ("args", "kwargs", "match"),
    [
        (((0.0, 0.0, 3.0), (0.0, 0.0, 0.0)), {}, "parallel"),
        (((0.0, -3.0, 0.0),), dict(fov=180.0), "fov"),
    ],
    ids=["view_parallel_to_up", "fov_180"],
)
def test_bad_arguments(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        Camera(*args, **kwargs)


def test_render_reexports_the_camera():
    """Code written against ``shfit.render.image.Camera`` keeps working."""
    from shfit.render import image as render

    assert render.Camera is Camera
