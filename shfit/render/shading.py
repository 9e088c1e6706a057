"""Shaders of the fused march: a transfer field's values at the march's samples.

A shader (`Shader`) gives per-sample values ``(C, R)`` inside the fused march
(`shfit.transport.march.march_shaded`): ``R = K`` for transfer images, or ``R = 3`` when the
light is folded into the field first (`shfit.fields.base.TransferField.fold_light`: a field
linear in its values folds ``(K, 3)`` into them, so a step reads 3 channels, not K).

- `GridShader`: a dense grid (`shfit.fields.base.DenseGrid`, or its folded form) by the
  flat-gather `shfit.core.volume.trilinear`.
- `LineShader`: a global polynomial (`shfit.fields.poly.GlobalPoly`) restricted to each ray once
  per chunk: a degree-``D`` polynomial in ``t``, held as ``D + 1`` Chebyshev
  coefficients, so a step costs a Clenshaw sum of ``D`` terms.
- `EvalShader`: any other traceable field, ``field.eval(x)`` (then ``@ light``).

`make_shader` picks one by the field's type (a registry, `register_shader`: a new field
type is one registration beside its shader); `traceable` and `two_pass_by_default` say
whether a field runs inside the fused march at all; `field_evaluator` is the two-pass path's
``points -> values``.

`LitShader` (built by `make_lit_shader`) wraps one of them for a Henyey-Greenstein
phase and a direct sun (docs/design.md, physics): per chunk of rays it computes each
ray's effective light ``4π l'(d)`` (`shfit.scene.phase.effective_light`; a global
polynomial's per-ray Chebyshev coefficients take it in at once, so its steps stay
3-channel Clenshaw sums; a `GridShader` with an SH ``factor`` (`shfit.fields.tucker.TuckerGrid`)
takes it into ``factor^T 4π l'(d)``, so its steps read ``R < K`` channels) and the
sun's ``4π E p(s·d)``; per sample it adds one dot
product ``t · 4π l'(d)`` and one scalar lookup ``T(x → sun)``. The march divides by
``4π`` as for the isotropic light.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from shfit.core.volume import trilinear
from shfit.fields.base import DenseGrid, Exact, FoldedGrid
from shfit.fields.octree import OctreePoly
from shfit.fields.poly import MLS, GlobalPoly, LocalPoly, axis_tables, poly_exponents
from shfit.fields.tucker import TuckerGrid
from shfit.scene.phase import effective_light, hg, phase_light
from shfit.transport.sun import SunGrid

__all__ = [
    "Shader",
    "EvalShader",
    "GridShader",
    "LineShader",
    "poly_eval",
    "make_shader",
    "register_shader",
    "LitShader",
    "make_lit_shader",
    "traceable",
    "two_pass_by_default",
    "field_evaluator",
    "TRACE_ERRORS",
]

#: What a field's ``eval`` raises when it needs concrete values under jit.
TRACE_ERRORS = (jax.errors.ConcretizationTypeError, jax.errors.TracerBoolConversionError,
                jax.errors.TracerIntegerConversionError,
                jax.errors.TracerArrayConversionError)


class Shader(eqx.Module):
    """Per-sample values ``(C, R)`` of a transfer field inside the fused march.

    ``prepare(o, d, t_start, t_end)`` runs once per chunk of rays (``(C, 3)``, ``(C,)``)
    and returns a PyTree the loop carries unchanged; ``__call__(ctx, x, t)`` gives the
    values at the chunk's current sample midpoints ``x (C, 3)`` (ray parameter
    ``t (C,)``). ``R`` is 3 (the field already folded with the light, RGB) or ``K``
    (transfer images).
    """

    def prepare(self, o, d, t_start, t_end):
        return None

    def __call__(self, ctx, x, t):
        raise NotImplementedError


#: Shader builders by field type (`register_shader`): ``type -> (build, folds_light)``.
_SHADERS: dict[type, tuple[Callable[[Any, Any], Shader | None], bool]] = {}


def register_shader(field_type: type, build: Callable[[Any, Any], Shader | None], *,
                    folds_light: bool = False) -> None:
    """Make `make_shader` build ``build(field, light)`` for a field of ``field_type``
    (or a subclass without its own registration).

    With ``folds_light``, ``build`` gets the field as given and the light (or None) and
    returns its shader, or None to fall back to the march form; otherwise it gets the
    field in its march form (`make_shader`: the light already folded in, ``light``
    None, where the field folds) and returns its shader."""
    _SHADERS[field_type] = (build, folds_light)


def _registered(field, *, folds_light: bool):
    """The builder registered for ``field``'s type (nearest along its MRO) if it is of
    the kind ``folds_light``, else None."""
    for cls in type(field).__mro__:
        entry = _SHADERS.get(cls)
        if entry is not None:
            return entry[0] if entry[1] == folds_light else None
    return None


class EvalShader(Shader):
    """Any traceable field: ``field.eval(x)``, then ``@ light`` when a light is given
    (``(C, K) @ (K, 3)``)."""

    field: Any
    light: Any  # (K, 3) or None

    def __call__(self, ctx, x, t):
        v = jnp.asarray(self.field.eval(x), x.dtype)
        return v if self.light is None else v @ self.light


class GridShader(Shader):
    """Dense-grid lookups (`shfit.core.volume.trilinear`) of ``values (gx, gy, gz, R)``; with
    ``factor (K, R)`` (a `shfit.fields.tucker.TuckerGrid`) the values are ``lookup @ factor^T``
    (``K`` channels), and a per-ray light folds into the factor (`LitShader`)."""

    values: Array
    bbox_min: Array
    bbox_max: Array
    factor: Any = None

    def lookup(self, ctx, x, t):
        return trilinear(self.values, self.bbox_min, self.bbox_max, x, one_gather=True)

    def __call__(self, ctx, x, t):
        v = self.lookup(ctx, x, t)
        return v if self.factor is None else v @ self.factor.T


def _grid_shader(field, light):
    """A dense or folded grid: `GridShader` of its values."""
    return GridShader(field.values, field.bbox_min, field.bbox_max)


def _tucker_grid_shader(field, light):
    """A spatially decompressed Tucker grid: `GridShader` of its values and SH factor."""
    return GridShader(field.values, field.bbox_min, field.bbox_max, field.U_sh)


register_shader(DenseGrid, _grid_shader)
register_shader(FoldedGrid, _grid_shader)
register_shader(TuckerGrid, _tucker_grid_shader)


def poly_eval(u, coeffs, degree, basis):
    """``(poly_basis(u.T, degree, basis) @ coeffs).T`` (`shfit.fields.poly`) at ``u (3, P)``
    (points last), ``coeffs (m, R)``: ``(R, P)``, by nested contraction over the axes
    (one matmul over z, then unrolled sums over y and x) instead of the ``m`` gathered
    basis columns, on the per-axis tables of `shfit.fields.poly.axis_tables`; equal to
    round-off (checked against `poly_basis` in the tests)."""
    D1 = degree + 1
    # per-axis tables, elementwise in u: (3, P, D1)
    T = axis_tables(u, degree, basis)
    ex = poly_exponents(degree)
    R = coeffs.shape[-1]
    cd = jnp.zeros((D1, D1, R, D1), coeffs.dtype).at[ex[:, 0], ex[:, 1], :, ex[:, 2]].set(
        coeffs)
    q = (cd.reshape(D1 * D1 * R, D1) @ T[2].T).reshape(D1, D1, R, -1)  # sum over z
    # the sums over y and x unrolled (XLA:CPU's reduce over a middle axis is slow)
    q = sum(q[:, b] * T[1, :, b] for b in range(D1))  # (D1, R, P)
    return sum(q[a] * T[0, :, a] for a in range(D1))  # (R, P)


class LineShader(Shader):
    """A global polynomial of total degree D restricted to each ray's line: a polynomial
    of degree D in t, interpolated exactly (up to round-off) at D + 1 Chebyshev nodes of
    the ray's interval once per chunk; each step costs a Clenshaw sum of D terms per
    channel instead of the m = C(D+3, 3) basis products."""

    coeffs: Array  # (m, R), the light already folded in RGB mode
    centre: Array
    half: Array
    degree: int = eqx.field(static=True)
    basis: str = eqx.field(static=True)

    def prepare(self, o, d, t_start, t_end):
        N = self.degree + 1
        j = np.arange(N) + 0.5
        nodes = np.cos(np.pi * j / N)  # (N,)
        cheb = (2.0 / N) * np.cos(np.pi * np.arange(N)[:, None] * j[None, :] / N)
        cheb[0] *= 0.5  # (N coefficients, N nodes)
        mid = 0.5 * (t_start + t_end)
        rad = 0.5 * (t_end - t_start)
        rad = jnp.where(rad > 0, rad, 1.0)  # empty intervals: never shaded
        tn = mid + rad * jnp.asarray(nodes, o.dtype)[:, None]  # (N, C), node-major
        x = o.T[:, None, :] + tn[None] * d.T[:, None, :]  # (3, N, C)
        u = ((x - self.centre[:, None, None]) / self.half[:, None, None]).reshape(3, -1)
        v = poly_eval(u, self.coeffs, self.degree, self.basis)
        v = v.reshape(-1, N, o.shape[0])  # (R, N, C)
        a = jnp.stack([sum(float(cheb[k, j]) * v[:, j] for j in range(N))
                       for k in range(N)])  # (N, R, C)
        return mid, 1.0 / rad, a

    def __call__(self, ctx, x, t):
        mid, inv_rad, a = ctx
        s = jnp.clip((t - mid) * inv_rad, -1.0, 1.0)
        b1 = jnp.zeros_like(a[0])
        b2 = b1
        for k in range(a.shape[0] - 1, 0, -1):  # Clenshaw: b_k = a_k + 2 s b_{k+1} - b_{k+2}
            b1, b2 = a[k] + 2.0 * s * b1 - b2, b1
        return (a[0] + s * b1 - b2).T


def _line_shader(field, light):
    """A global polynomial of plain SH vectors ``(K,)``: `LineShader`, the light folded
    into its coefficients; None for other value shapes."""
    if field.value_shape != (field.bands ** 2,):
        return None
    g = field if light is None else field.fold_light(light)
    return LineShader(g.coeffs, g.centre, g.half, g.degree, g.basis)


register_shader(GlobalPoly, _line_shader, folds_light=True)


def two_pass_by_default(field) -> bool:
    """Fields that trace but cost more in-line than packed. The fused loop evaluates
    every lane of a chunk at every step with any ``w > 0``, not only the samples with
    ``w > 0``, which pays only when a lookup costs about as much as a march step:
    `shfit.fields.poly.MLS` searches all its samples per query and
    `shfit.fields.poly.LocalPoly` blends 8 cells' polynomials, both slower fused
    (LocalPoly's two paths side by side: experiments/results/bench_render.json, each
    scene's ``local`` against ``local_two_pass``)."""
    return isinstance(field, MLS | LocalPoly | OctreePoly)  # OctreePoly: as LocalPoly


def traceable(field, dtype) -> bool:
    """Whether ``field.eval`` traces under jit (so it can run inside the fused march)."""
    if isinstance(field, Exact):
        return False
    try:
        jax.eval_shape(field.eval, jax.ShapeDtypeStruct((8, 3), dtype))
    except TRACE_ERRORS:
        return False
    return True


def make_shader(field, light) -> Shader:
    """The fused march's shader for ``field``; ``light (K, 3)`` or ``None`` (transfer
    images, ``R = K``). The light is folded into the field where the field can
    (``field.fold_light``), else applied per sample.

    The shader is the one registered for the field's type (`register_shader`, looked up
    along its MRO): first one that folds the light itself, given the field as it is;
    else one given the field in its march form (the light folded in, or a compressed
    field's ``render_grid``); else `EvalShader`."""
    build = _registered(field, folds_light=True)
    shader = None if build is None else build(field, light)
    if shader is not None:
        return shader
    field, light = _march_form(field, light)
    build = _registered(field, folds_light=False)
    return EvalShader(field, light) if build is None else build(field, light)


def _march_form(field, light):
    """``(field, light)`` as the march reads them: the light folded into the field where
    it can be (``light`` then None), or without a light a compressed grid's expanded
    form (`shfit.fields.tucker.TuckerField.render_grid`) where it has one."""
    if light is not None:
        fold = getattr(field, "fold_light", None)
        g = None if fold is None else fold(light)
        if g is not None:
            field, light = g, None
    else:
        grid = getattr(field, "render_grid", None)
        g = None if grid is None else grid()
        if g is not None:
            field = g
    return field, light


class LitShader(Shader):
    """A shader lit by a Henyey-Greenstein phase and/or a direct sun (module docstring).

    ``inner`` gives ``K`` transfer coefficients when ``M`` (``4π`` times
    `shfit.scene.phase.phase_light`, ``(K, K_p, 3)``) is set, else RGB (the isotropic light
    already folded) or ``K`` values (transfer images). With ``sun_T`` (a
    `shfit.transport.sun.SunTransmittance`) the sun adds ``T(x) 4π E p(s·d)`` to RGB
    (``sun_E = 4π E``), or, when ``sun_E`` is None, one more channel ``T(x)``.
    """

    inner: Shader
    M: Any = None
    sun_T: Any = None
    sun_dir: Any = None
    sun_E: Any = None
    g: Any = 0.0

    def prepare(self, o, d, t_start, t_end):
        ci = self.inner.prepare(o, d, t_start, t_end)
        lp = None
        if self.M is not None:
            lp = effective_light(self.M.astype(o.dtype), d)  # (C, K, 3)
            if self._factored:  # fold into the grid's SH factor: (C, R, 3), R < K
                lp = jnp.einsum("ke,ckj->cej", self.inner.factor.astype(o.dtype), lp)
            if isinstance(self.inner, LineShader):  # fold into the per-ray polynomial
                mid, inv_rad, a = ci  # a (N, K, C)
                ci, lp = (mid, inv_rad, jnp.einsum("nkc,ckj->njc", a, lp)), None
        ps = None
        if self.sun_T is not None and self.sun_E is not None:
            p = hg(d @ jnp.asarray(self.sun_dir, d.dtype), jnp.asarray(self.g, d.dtype))
            ps = p[:, None] * jnp.asarray(self.sun_E, d.dtype)  # (C, 3)
        return ci, lp, ps

    @property
    def _factored(self) -> bool:
        """A HG light folded per ray into a `GridShader`'s factor (``prepare``)."""
        return (self.M is not None and isinstance(self.inner, GridShader)
                and self.inner.factor is not None)

    def __call__(self, ctx, x, t):
        ci, lp, ps = ctx
        v = self.inner.lookup(ci, x, t) if self._factored else self.inner(ci, x, t)
        if lp is not None:
            v = jnp.einsum("ck,ckj->cj", v, lp)
        if self.sun_T is None:
            return v
        # a sun grid's corners by one gather, as the transfer grid's (`GridShader`)
        T = self.sun_T.eval(x, one_gather=True) if isinstance(self.sun_T, SunGrid) \
            else self.sun_T.eval(x)
        T = jnp.asarray(T, v.dtype)[:, None]
        return v + T * ps if ps is not None else jnp.concatenate([v, T], axis=1)


def make_lit_shader(field, light, *, phase_g: float = 0.0, sun=None, sun_T=None) -> Shader:
    """`make_shader` lit by a HG phase (``phase_g != 0``) and/or a direct sun.

    Args:
        field: the transfer field; light: ``(K, 3)`` SH light, or ``None`` (transfer
            images: ``K`` channels, plus ``T(x → sun)`` as channel ``K`` with a sun).
        phase_g: HG asymmetry (0: the light is folded into the field as before).
        sun: a `shfit.transport.sun.Sun` or None; sun_T: its `shfit.transport.sun.SunTransmittance`.

    With ``phase_g = 0`` and no sun this is `make_shader` itself (the same shader).
    """
    if sun is not None and sun_T is None:
        raise ValueError("make_lit_shader: a sun needs its transmittance field (sun_T=...)")
    g = float(phase_g)
    if g == 0.0 and sun is None:
        return make_shader(field, light)
    M = None
    if light is not None and g != 0.0:
        M = 4 * math.pi * phase_light(light, g, field.bands)
        inner = make_shader(field, None)
    else:
        inner = make_shader(field, light)
    if sun is None:
        return LitShader(inner, M, g=g)
    E = None if light is None else 4 * math.pi * jnp.asarray(sun.irradiance, jnp.float32)
    return LitShader(inner, M, sun_T, jnp.asarray(sun.direction, jnp.float32), E, g)


@eqx.filter_jit
def _eval_jit(field, points):
    return field.eval(points)


def field_evaluator(field):
    """``points -> values``: jitted when the field traces, else eager (`Exact` marches
    with Python-level step counts and runs its own jitted kernel)."""
    if isinstance(field, Exact) or not hasattr(field, "eval"):
        return field.eval if hasattr(field, "eval") else field
    state = {"jit": True}

    def fn(p):
        if state["jit"]:
            try:
                return _eval_jit(field, p)
            except TRACE_ERRORS:
                state["jit"] = False
        return field.eval(p)

    return fn
