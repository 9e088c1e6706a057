"""Error-driven adaptive placement (shfit.sampling.adaptive): it adds ``batch`` samples per
round until the budget (exactly ``count``) or the target error; the values it keeps
are the exact transfer at its points; it beats the paper's scheme on held-out probes
at the same count (``"adaptive"`` in `place_samples`: tests/sampling/test_sampling.py).
"""

from __future__ import annotations

import helpers as H
import numpy as np
import pytest

import shfit
from shfit.core.metrics import field_rel_rms
from shfit.fields.poly import fit_polynomial
from shfit.sampling import adaptive as A
from shfit.sampling import placement as P


@pytest.fixture(scope="module")
def cloud():
    return H.small_cloud()


def test_adaptive_trajectory_and_values(cloud):
    v = cloud.volume
    kw = H.adaptive_kw()  # rounds of 8 from 8 to 21: the last one cut to the budget
    tkw = kw["transfer_kw"]
    r = A.adaptive_samples(v, H.ADAPTIVE_COUNT, **kw, seed=0)
    assert r.points.shape == (21, 3) and r.values.shape == (21, 4)
    assert [n for n, _ in r.trajectory] == [8, 16, 21]
    assert H.inside_box(r.points, v) and not r.reached_target
    # the last round's 5 values (one batched `transfer_at` call) are the exact transfer
    np.testing.assert_allclose(np.asarray(r.values[-5:]),
                               np.asarray(shfit.transfer_at(v, r.points[-5:], 2, **tkw)),
                               rtol=1e-5, atol=1e-6)
    # a loose target stops after the first fit
    r2 = A.adaptive_samples(v, 50, bands=2, fit_fn=H.standin_fit(1), probes=r.probes,
                            probe_values=r.probe_values, initial=8, transfer_kw=tkw,
                            target_error=10.0)
    assert r2.reached_target and r2.points.shape == (8, 3) and len(r2.trajectory) == 1


def test_adaptive_beats_isosurface_on_held_out(cloud):
    """The done-when check, small: same count, same fit, held-out probes."""
    v = cloud.volume
    tkw = dict(directions=32)
    B = 2
    fit = lambda p, x: fit_polynomial(p, x, 2)
    test = P.density_samples(v, 800, seed=99)
    tv = shfit.transfer_at(v, test, B, **tkw)
    n = 90
    iso = P.isosurface_samples(v, n, seed=0)
    e_iso = field_rel_rms(fit(iso, shfit.transfer_at(v, iso, B, **tkw)).eval(test), tv)
    r = A.adaptive_samples(v, n, bands=B, fit_fn=fit, probes=800, initial=30, batch=30,
                           test_probes=test, test_values=tv, transfer_kw=tkw, seed=0)
    e_ad = r.test_trajectory[-1][1]
    assert r.test_trajectory[-1][0] == n
    assert e_ad < e_iso, (e_ad, e_iso)


def test_bad_input():
    with pytest.raises(ValueError, match="empty"):
        A.adaptive_samples(shfit.make_scene("empty", 8).volume, 40, bands=2)
    with pytest.raises(ValueError, match="basis"):
        A.adaptive_samples(shfit.make_scene("gaussian_blob", 8).volume, 10, bands=2,
                           degree=3)
