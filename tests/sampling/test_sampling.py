"""`shfit.sampling`: `place_samples` dispatches every named strategy, returning exactly
``count`` points inside the bbox, identically for the same seed (``"adaptive"``
included); unknown strategies and bad counts raise; the namespace re-exports
`shfit.sampling.placement`, `shfit.sampling.adaptive` and `shfit.sampling.refine`.
"""

from __future__ import annotations

import helpers as H
import numpy as np
import pytest

import shfit
from shfit import sampling as S
from shfit.sampling import adaptive as adaptive
from shfit.sampling import placement as placement
from shfit.sampling import refine as refine


@pytest.fixture(scope="module")
def cloud():
    return H.small_cloud()


@pytest.mark.parametrize("strategy", ["isosurface", "primitives", "uniform", "density",
                                      "jittered_grid"])
@pytest.mark.parametrize("count", [1, 37, 300])
def test_count_bbox_determinism(cloud, strategy, count):
    v = cloud.volume
    a = S.place_samples(strategy, v, count, seed=3, scene=cloud)
    b = S.place_samples(strategy, v, count, seed=3, scene=cloud)
    assert a.shape == (count, 3) and a.dtype == v.density.dtype
    assert H.inside_box(a, v)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    if count > 1 and not (strategy == "primitives" and count <= len(cloud.centres)):
        c = S.place_samples(strategy, v, count, seed=4, scene=cloud)
        assert not np.array_equal(np.asarray(a), np.asarray(c))


def test_strategies_tuple_and_unknown():
    assert set(S.STRATEGIES) == {"isosurface", "primitives", "uniform", "density",
                                 "jittered_grid", "adaptive"}
    v = shfit.make_scene("gaussian_blob", 8).volume
    with pytest.raises(ValueError, match="strategy='grid'"):
        S.place_samples("grid", v, 10)


def test_adaptive_dispatch_count(cloud):
    # test_adaptive's run (the same compiled shapes), through the dispatcher
    kw, n = H.adaptive_kw(), H.ADAPTIVE_COUNT
    a = S.place_samples("adaptive", cloud.volume, n, seed=1, **kw)
    b = S.place_samples("adaptive", cloud.volume, n, seed=1, **kw)
    assert a.shape == (n, 3) and H.inside_box(a, cloud.volume)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("bad", [0, -3, 2.5, True])
def test_bad_count_raises(bad):
    blob = shfit.make_scene("gaussian_blob", 8).volume
    with pytest.raises(ValueError, match="count"):
        S.place_samples("isosurface", blob, bad)


def test_sampling_namespace_re_exports():
    """`shfit.sampling` (configs and experiments import it) holds the dispatcher and the
    three modules' public names, the same objects."""
    own = {"STRATEGIES", "place_samples"}
    for name in set(S.__all__) - own:
        src = next(m for m in (placement, adaptive, refine, shfit.core.metrics) if hasattr(m, name))
        assert getattr(S, name) is getattr(src, name), name
    assert own <= set(S.__all__)
