"""Dense SH grids (shfit.fields.dense): the swept grid agrees with the naive one (a
`transfer_at` march from every node), the more closely the finer the grid; an empty
medium gives ``V = 1`` exactly; `dense_field` wraps the values in a `DenseGrid` whose
``eval`` at the nodes returns them."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from shfit.core.sh import project, sphere_rule
from shfit.fields import dense as D
from shfit.fields.base import DenseGrid
from shfit.scene.scenes import gaussian_blob, sphere_cloud

SQRT_4PI = math.sqrt(4 * math.pi)
#: float32 round-off on a sum of ~1e3 terms of order 1.
F32_SUM_TOL = 1e-4


def _blob24():
    """The Gaussian blob of tests/transport/test_visibility.py at 24^3."""
    return gaussian_blob(24, width=0.25, peak=1.0, centre=(0.1, -0.05, 0.0),
                         sigma_scale=4.0).volume


#: Naive vs swept dense grid on the Gaussian blob, relative RMS over all coefficients.
#: The sweep's bilinear re-interpolation per slice errs by O(h^2); over O(1/h) slices
#: that is O(h) (measured 0.65% at 16^3, 0.36% at 32^3 nodes); 1.5% leaves a margin.
SWEEP_REL_RMS_TOL = 0.015


def _rel_rms(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.sqrt(np.mean((a - b) ** 2) / np.mean(b**2)))


def test_dense_sweep_matches_naive_and_converges():
    vol = _blob24()
    kw = dict(directions=64)
    errs = []
    for g in (6, 12):
        naive = D.dense_grid_naive(vol, g, 3, **kw)
        sweep = D.dense_grid_sweep(vol, g, 3, **kw)
        assert sweep.shape == naive.shape == (g, g, g, 9)
        errs.append(_rel_rms(sweep, naive))
    assert errs[1] < SWEEP_REL_RMS_TOL
    assert errs[1] < 0.8 * errs[0]  # shrinks with the grid spacing


def test_dense_sweep_non_cubic_grid_and_empty():
    vol = sphere_cloud((16, 12, 20)).volume
    res = (5, 4, 7)
    a = D.dense_grid_naive(vol, res, 2, directions=32)
    b = D.dense_grid_sweep(vol, res, 2, directions=32)
    assert _rel_rms(b, a) < 0.1  # coarse grid on a sharp cloud: diffusion-limited
    assert float(jnp.min(a[..., 0])) < 0.5 * SQRT_4PI  # real shadowing
    # Empty medium (same shapes, so the compiled sweep is reused): V = 1 exactly.
    t = D.dense_grid_sweep(vol.replace(sigma_scale=0.0), res, 2, directions=32)
    dirs, w = sphere_rule(32)
    np.testing.assert_allclose(t, jnp.broadcast_to(project(jnp.ones(32), dirs, w, 2),
                                                   res + (4,)), atol=F32_SUM_TOL)


def test_dense_field():
    vol = _blob24()
    f = D.dense_field(vol, 6, 3, directions=64, method="sweep")  # as in the test above
    assert isinstance(f, DenseGrid) and f.values.shape == (6, 6, 6, 9)
    nodes = D.grid_points(vol, 6).reshape(-1, 3)
    np.testing.assert_allclose(f.eval(nodes), f.values.reshape(-1, 9), atol=1e-5)
    with pytest.raises(ValueError, match="method"):
        D.dense_field(vol, 6, 2, method="fast")
    # [dense] storage_dtype: the same grid stored in float16, half the bytes, read in float32
    h = D.dense_field(vol, 6, 3, directions=64, method="sweep", storage_dtype="float16")
    assert h.values.dtype == jnp.float16 and 2 * h.storage_bytes == f.storage_bytes
    np.testing.assert_array_equal(np.asarray(h.values), np.asarray(f.values.astype(jnp.float16)))
    assert h.eval(nodes).dtype == jnp.float32
    with pytest.raises(ValueError, match="storage_dtype"):
        D.dense_field(vol, 6, 3, directions=64, storage_dtype="half")


def test_bad_dense_storage_dtype_exits_2_with_one_line(tmp_path, capsys):
    from shfit.app.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text('[dense]\nstorage_dtype = "float8"\n')
    code = main(["run", str(cfg), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "[dense] storage_dtype" in err
