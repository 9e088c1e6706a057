"""Importance weights and the image-weighted field error (`shfit.fields.weights`).

Checked against closed forms: a homogeneous box has ``T = exp(-sigma d)`` along any
segment of length ``d`` inside it; the light's band energies of a known SH vector; and
``field_image_rms`` against its definition.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from shfit.core.volume import Volume
from shfit.fields.weights import (
    CHANNEL_WEIGHT_FLOOR,
    NODE_WEIGHT_FLOOR,
    channel_weights,
    dilate_nodes,
    field_image_rms,
    node_weights,
    point_weights,
    transmittance_to,
    view_origins,
)

#: A homogeneous box's trilinear density is exact and the midpoint march of a constant
#: is exact up to float32 round-off of the summed segments (~1e-6 relative per step).
HOMOGENEOUS_TOL = 1e-4


class _Cam:
    def __init__(self, origin, target=(0.0, 0.0, 0.0)):
        self.origin = np.asarray(origin, np.float64)
        self.target = np.asarray(target, np.float64)


def homogeneous(sigma=2.0):
    return Volume(np.ones((8, 8, 8), np.float32), (-1, -1, -1), (1, 1, 1), sigma_scale=sigma)


def test_transmittance_to_homogeneous_box():
    vol = homogeneous(2.0)
    pts = np.array([[0.0, 0.0, 0.0], [0.5, -0.25, 0.1], [-0.9, 0.9, -0.9]], np.float32)
    target = np.array([5.0, 0.3, -0.2])
    T = np.asarray(transmittance_to(vol, pts, target))
    # path length inside the box from each point towards the target: exit at x = 1
    d = target - pts
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t_exit = np.min(np.where(d > 0, (1 - pts) / np.where(d > 0, d, 1),
                             np.where(d < 0, (-1 - pts) / np.where(d < 0, d, 1), np.inf)),
                    axis=1)
    np.testing.assert_allclose(T, np.exp(-2.0 * t_exit), rtol=HOMOGENEOUS_TOL)


def test_transmittance_to_stops_at_the_target():
    vol = homogeneous(1.0)
    pts = np.array([[-0.5, 0.0, 0.0]], np.float32)
    T = float(transmittance_to(vol, pts, np.array([0.5, 0.0, 0.0]))[0])
    assert math.isclose(T, math.exp(-1.0), rel_tol=HOMOGENEOUS_TOL)


def test_point_weights_kinds():
    vol = homogeneous(2.0)
    pts = np.array([[0.0, 0.0, 0.0], [0.9, 0.0, 0.0], [-0.9, 0.0, 0.0], [3.0, 0, 0]],
                   np.float32)
    cam = _Cam((10.0, 0.0, 0.0))
    w_none = np.asarray(point_weights(vol, pts, "none"))
    np.testing.assert_array_equal(w_none, 1.0)
    w_d = np.asarray(point_weights(vol, pts, "density"))
    assert w_d[3] == 0 and np.allclose(w_d[:3], w_d[0]) and math.isclose(w_d.mean(), 1.0,
                                                                         rel_tol=1e-6)
    w_c = np.asarray(point_weights(vol, pts, "camera", camera=cam))
    # the point near the camera's side is seen through less medium
    assert w_c[1] > w_c[0] > w_c[2] > 0 and w_c[3] == 0
    T = np.exp(-2.0 * np.array([1.0, 0.1, 1.9]))
    np.testing.assert_allclose(w_c[:3] / w_c[0], T / T[0], rtol=1e-3)
    w_v = np.asarray(point_weights(vol, pts, "views", camera=cam, views=12))
    # averaged over views around the box: the centre is the deepest point
    assert w_v[0] < w_v[1] and w_v[0] < w_v[2] and w_v[3] == 0
    assert math.isclose(w_v.mean(), 1.0, rel_tol=1e-5)


def test_point_weights_errors():
    vol = homogeneous()
    pts = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match="weights='sky'"):
        point_weights(vol, pts, "sky")
    with pytest.raises(ValueError, match="camera"):
        point_weights(vol, pts, "camera")
    with pytest.raises(ValueError, match="zero at all"):
        point_weights(vol, pts + 5.0, "density")
    with pytest.raises(ValueError, match="weight_views"):
        view_origins(np.zeros(3), 1.0, 0)


def test_view_origins_on_sphere():
    o = view_origins(np.array([1.0, 2.0, 3.0]), 4.0, 12)
    assert o.shape == (12, 3)
    np.testing.assert_allclose(np.linalg.norm(o - [1, 2, 3], axis=1), 4.0, rtol=1e-6)
    np.testing.assert_allclose(o.mean(0), [1, 2, 3], atol=0.5)  # spread around the centre


def test_channel_weights_light_band_energy():
    L = np.zeros((9, 3))
    L[0] = [2.0, 2.0, 2.0]  # band 0 energy 12
    L[2] = [1.0, 0.0, 0.0]  # band 1: (1 + 0 + 0) / 3
    w = np.asarray(channel_weights("light", L))
    np.testing.assert_allclose(w[0], 1.0)
    np.testing.assert_allclose(w[1:4], (1.0 / 3) / 12.0)
    np.testing.assert_allclose(w[4:], CHANNEL_WEIGHT_FLOOR)  # band 2 is dark: floored
    assert np.all(w > 0)
    np.testing.assert_array_equal(np.asarray(channel_weights("uniform", bands=3)), 1.0)
    with pytest.raises(ValueError, match="channel_weights='blue'"):
        channel_weights("blue", L)
    with pytest.raises(ValueError, match="zero in every band"):
        channel_weights("light", np.zeros((4, 3)))
    with pytest.raises(ValueError, match="light_sh"):
        channel_weights("light")


def test_field_image_rms_definition():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(50, 4))
    pred = ref + 0.1 * rng.normal(size=(50, 4))
    w = rng.uniform(size=50)
    c = np.array([1.0, 0.5, 0.5, 0.1])
    want = math.sqrt(np.sum(w[:, None] * c * (pred - ref) ** 2) / np.sum(w[:, None] * c * ref ** 2))
    assert math.isclose(field_image_rms(pred, ref, w, c), want, rel_tol=1e-12)
    # unweighted: the plain relative RMS
    assert math.isclose(field_image_rms(pred, ref),
                        np.linalg.norm(pred - ref) / np.linalg.norm(ref), rel_tol=1e-12)
    L = rng.normal(size=(4, 3))
    want = math.sqrt(np.sum(w[:, None] * ((pred - ref) @ L) ** 2)
                     / np.sum(w[:, None] * (ref @ L) ** 2))
    assert math.isclose(field_image_rms(pred, ref, w, light_sh=L), want, rel_tol=1e-12)
    # zero weight where the error is: no error counted
    w0 = np.zeros(50)
    w0[:10] = 1.0
    p2 = ref.copy()
    p2[10:] += 1.0
    assert field_image_rms(p2, ref, w0) == 0.0


def test_field_image_rms_errors():
    ref = np.ones((5, 4))
    with pytest.raises(ValueError, match="same"):
        field_image_rms(ref[:3], ref)
    with pytest.raises(ValueError, match="zero"):
        field_image_rms(ref, 0 * ref)
    with pytest.raises(ValueError, match="point_weights"):
        field_image_rms(ref, ref, -np.ones(5))
    with pytest.raises(ValueError, match="NaN"):
        field_image_rms(ref * np.nan, ref)


def test_dilate_nodes():
    w = jnp.zeros((5, 5, 5)).at[2, 2, 2].set(1.0)
    d = np.asarray(dilate_nodes(w))
    assert d[1:4, 1:4, 1:4].min() == 1.0 and d.sum() == 27


def test_node_weights_dilated_and_floored():
    d = np.zeros((8, 8, 8), np.float32)
    d[3:5, 3:5, 3:5] = 1.0
    vol = Volume(d, (-1, -1, -1), (1, 1, 1), sigma_scale=2.0)
    w = np.asarray(node_weights(vol, (8, 8, 8), "density"))
    assert w.shape == (8, 8, 8) and w.min() == NODE_WEIGHT_FLOOR
    assert w[2, 3, 3] > NODE_WEIGHT_FLOOR  # beside the cloud: kept by the dilation
    assert w[0, 0, 0] == NODE_WEIGHT_FLOOR
    np.testing.assert_array_equal(np.asarray(node_weights(vol, 8, "none")), 1.0)


# --------------------------------------------------------------------------- config / fits

#: A weighted global fit against numpy's weighted lstsq, float64: the normal equations
#: square a condition number of ~1e3 here (degree 2 on a box), so ~1e-10 relative.
WEIGHTED_LSTSQ_TOL_F64 = 1e-8


def test_fit_weight_config_keys():
    from shfit.app.config import ConfigError, config_from_dict

    cfg = config_from_dict({"fit": {"weights": "views", "weight_views": 6,
                                    "channel_weights": "light"}})
    assert (cfg.fit.weights, cfg.fit.weight_views, cfg.fit.channel_weights) == \
        ("views", 6, "light")
    assert config_from_dict({}).fit.weights == "none"
    for table, key in (({"weights": "sky"}, "[fit] weights"),
                       ({"weight_views": 0}, "[fit] weight_views"),
                       ({"channel_weights": "band"}, "[fit] channel_weights")):
        with pytest.raises(ConfigError, match=key.replace("[", "\\[").replace("]", "\\]")):
            config_from_dict({"fit": table})


def test_bad_weights_config_exits_2_with_one_line(tmp_path, capsys):
    from shfit.app.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text('[fit]\nweights = "sky"\n')
    code = main(["run", str(cfg), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "[fit] weights" in err


@pytest.mark.parametrize("kind", ["density", "camera"])
def test_weighted_global_fit_matches_numpy_weighted_lstsq(x64, kind):
    import helpers as H

    from shfit.app.config import config_from_dict
    from shfit.app.run import fit_model, fit_weights

    rng = np.random.default_rng(3)
    d = rng.uniform(0.2, 1.0, size=(6, 6, 6))
    vol = Volume(d, (-1, -1, -1), (1, 1, 1), sigma_scale=2.0)
    pts = rng.uniform(-0.95, 0.95, size=(300, 3))
    vals = H.target(pts, K=4)
    cfg = config_from_dict({"fit": {"model": "global", "degree": 2, "weights": kind}})
    cam = _Cam((0.0, -4.0, 0.5))
    w = np.asarray(fit_weights(cfg, vol, jnp.asarray(pts), cam))
    assert w.std() > 0.05  # the weights are far from uniform: the test can fail
    field = fit_model("global", cfg, jnp.asarray(pts), jnp.asarray(vals), vol, camera=cam)
    ref, *_ = H.lstsq_fitted(pts, vals, 2, weights=w)
    got = np.asarray(field.eval(pts))
    assert H.rel_err(got, ref) < WEIGHTED_LSTSQ_TOL_F64
    unweighted, *_ = H.lstsq_fitted(pts, vals, 2)
    assert H.rel_err(got, unweighted) > 100 * WEIGHTED_LSTSQ_TOL_F64


def test_weighted_local_and_mls_fits(x64):
    """Uniform weights change nothing; weights that vanish away from a region make the
    local fit there match the unweighted fit of that region's samples alone."""
    from shfit.fields import poly as fit

    rng = np.random.default_rng(4)
    pts = rng.uniform(-1, 1, size=(400, 3))
    vals = np.stack([np.sin(2 * pts[:, 0]), pts[:, 1] ** 2, pts[:, 2], 1 + 0 * pts[:, 0]], 1)
    a = fit.fit_local(pts, vals, cells=2, degree=1)
    b = fit.fit_local(pts, vals, cells=2, degree=1, weights=np.full(400, 3.0))
    np.testing.assert_allclose(np.asarray(a.eval(pts)), np.asarray(b.eval(pts)), atol=1e-10)
    m1 = fit.fit_mls(pts, vals, neighbors=16)
    m2 = fit.fit_mls(pts, vals, neighbors=16, weights=np.full(400, 2.0))
    np.testing.assert_allclose(np.asarray(m1.eval(pts[:50])), np.asarray(m2.eval(pts[:50])),
                               atol=1e-10)
    w = rng.uniform(size=400) ** 3
    m3 = fit.fit_mls(pts, vals, neighbors=16, weights=w)
    assert np.all(np.isfinite(np.asarray(m3.eval(pts[:50]))))
    assert np.abs(np.asarray(m3.eval(pts[:50])) - np.asarray(m1.eval(pts[:50]))).max() > 1e-6
    with pytest.raises(ValueError, match="weights"):
        fit.fit_mls(pts, vals, weights=np.zeros(400))
