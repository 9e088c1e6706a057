"""Shaders of the fused march (shfit.render.shading).

Invariants: the nested polynomial evaluation equals ``poly_basis @ coeffs`` (both
bases; degrees 0, 1 and 6; points outside the fit box, where the polynomial grows) to
round-off; every field type gets the shader that folds its light (the render-level
agreement of the fused and two-pass paths is in test_render).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import fitted_field

from shfit.fields.poly import num_terms, poly_basis
from shfit.render.shading import EvalShader, GridShader, LineShader, make_shader, poly_eval
from shfit.scene import lighting as L
from shfit.scene import scenes as scenes

#: float32 round-off of sums of O(100) terms.
TOL_ROUND_F32 = 2e-5


def test_polynomial_kernel_matches_the_basis():
    rng = np.random.default_rng(0)
    u = jnp.asarray(rng.uniform(-1.3, 1.3, (300, 3)), jnp.float32)
    for degree, basis in [(0, "legendre"), (1, "monomial"), (6, "legendre")]:
        c = jnp.asarray(rng.normal(size=(num_terms(degree), 3)), jnp.float32)
        a = np.asarray(jax.jit(lambda u, c, d=degree, b=basis: poly_basis(u, d, b) @ c)(u, c))
        b = np.asarray(jax.jit(lambda u, c, d=degree, b=basis: poly_eval(u.T, c, d, b).T)(u, c))
        np.testing.assert_allclose(b, a, atol=TOL_ROUND_F32 * np.abs(a).max())


@pytest.mark.parametrize(("name", "kind", "rgb_kind"),
                         [("dense", GridShader, GridShader), ("global", LineShader, LineShader),
                          ("local", EvalShader, EvalShader), ("mls", EvalShader, EvalShader)])
def test_shader_choice_folds_the_light(name, kind, rgb_kind):
    vol = scenes.sphere_cloud(16, sigma_scale=8.0).volume
    field = fitted_field(name, vol)
    l = L.project_sh(L.constant(1.0), 2)
    assert type(make_shader(field, None)) is kind
    sh = make_shader(field, l)
    assert type(sh) is rgb_kind
    if isinstance(sh, EvalShader):  # folded: the light is in the field's values
        assert sh.light is None
    if isinstance(sh, GridShader | LineShader):
        assert (sh.values if isinstance(sh, GridShader) else sh.coeffs).shape[-1] == 3
