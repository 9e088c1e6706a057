"""The reference renderer (shfit.render.reference).

Invariant: a constant environment is band-limited (one coefficient), so `exact_sh` (the
exact SH transfer at every sample) and the reference (direct quadrature of the
visibility) agree to quadrature accuracy; the reference's transfer images hold RGB
radiance (three channels, relightable).
"""

from __future__ import annotations

import numpy as np
from helpers import sky

from shfit.core.camera import Camera
from shfit.render.image import render_exact_sh
from shfit.render.reference import render_reference, render_reference_images
from shfit.scene import lighting as L
from shfit.scene import scenes as scenes

#: exact_sh vs reference under a constant sky, both with the same quadrature directions:
#: they differ by round-off and by the O(1/H^2) leak of the constant map's projection
#: into m=0 bands (test_lighting: < 1.5e-3 at H=128; here H=64, 2 bands).
TOL_CONST_SAME_RULE = 2e-3
#: ... with different rules (128 vs 512 Fibonacci directions): the 128-point rule's
#: quadrature error of sharp-edged visibility, measured 1e-3 to 4e-3 relative RMS.
TOL_CONST_OTHER_RULE = 1.5e-2


def test_constant_sky_exact_sh_matches_reference():
    vol = scenes.sphere_cloud(16, sigma_scale=6.0, albedo=0.8).volume
    env = L.constant((0.5, 1.0, 1.5), height=64, width=128)
    cam = Camera((0.2, -3.0, 0.3), (0.0, 0.0, 0.0), fov=45.0, width=16, height=12)
    ex = np.asarray(render_exact_sh(vol, env, cam, 2, directions=128, background=None))
    ref = np.asarray(render_reference(vol, env, cam, directions=128, background=None,
                                      light="point"))
    assert ref.max() > 0.1
    rel = np.sqrt(np.mean((ex - ref) ** 2) / np.mean(ref**2))
    assert rel < TOL_CONST_SAME_RULE
    ref512 = np.asarray(render_reference(vol, env, cam, directions=512, background=None))
    rel = np.sqrt(np.mean((ex - ref512) ** 2) / np.mean(ref512**2))
    assert rel < TOL_CONST_OTHER_RULE


def test_reference_images_are_rgb():
    vol = scenes.sphere_cloud(16, sigma_scale=6.0, albedo=(0.9, 0.8, 0.7)).volume
    cam = Camera((0.2, -3.0, 0.3), (0.0, 0.0, 0.0), fov=45.0, width=16, height=12)
    # the reference is relightable too (its channels are RGB radiance)
    rt = render_reference_images(vol, sky(32), cam, directions=32)
    assert rt.transfer.shape == (12, 16, 3)


#: Float32 round-off of the two summation orders of the same quadrature (per sample
#: ``Σ_d V w_d L_d`` then over samples, against over samples per direction, then over the
#: directions): 32 directions and ~40 samples of O(1) terms, a few ulps of 1.2e-7 each.
SPLIT_RTOL = 1e-5


def test_visibility_images_shade_to_the_reference():
    """`reference_visibility_images` then `shade_reference` is `render_reference_images`:
    the same numbers under a phase and a sun (the same code path), to round-off at
    g = 0 without a sun (the other summation order); one visibility shades any albedo
    and ignores its sun channel without a sun; bad input names what is wrong."""
    import pytest

    from shfit.render.reference import reference_visibility_images, shade_reference
    from shfit.transport.sun import Sun

    vol = scenes.sphere_cloud(12, sigma_scale=6.0, albedo=0.8).volume
    cam = Camera((0.2, -3.0, 0.3), (0.0, 0.0, 0.0), fov=45.0, width=10, height=8)
    env, sun = sky(32), Sun((0.3, -0.5, 0.8), (2.0, 1.8, 1.5))
    vis = reference_visibility_images(vol, cam, directions=32, sun_dir=sun.direction)
    assert vis.has_sun and vis.transfer.shape == (8, 10, 33)
    want = render_reference_images(vol, env, cam, directions=32, phase_g=0.6, sun=sun)
    got = shade_reference(vis, env, directions=32, phase_g=0.6, sun=sun)
    np.testing.assert_array_equal(np.asarray(got.transfer), np.asarray(want.transfer))
    want0 = render_reference_images(vol, env, cam, directions=32)
    got0 = shade_reference(vis, env, directions=32)  # the sun channel ignored
    np.testing.assert_allclose(got0.transfer, want0.transfer, rtol=SPLIT_RTOL,
                               atol=SPLIT_RTOL * float(np.max(want0.transfer)))
    red = shade_reference(vis, env, directions=32, albedo=(0.5, 0.2, 0.1))
    np.testing.assert_array_equal(np.asarray(red.albedo), np.float32([0.5, 0.2, 0.1]))
    with pytest.raises(ValueError, match="64 directions"):
        shade_reference(vis, env, directions=64)
    nosun = reference_visibility_images(vol, cam, directions=32)
    with pytest.raises(ValueError, match="no sun channel"):
        shade_reference(nosun, env, directions=32, sun=sun)
    with pytest.raises(ValueError, match="light='area'"):
        render_reference_images(vol, env, cam, directions=32, phase_g=0.6, light="area")
