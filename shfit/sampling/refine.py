"""Refinement of sample positions with optimistix: move a fixed set of samples to lower
the fit error on validation probes (`refine_samples`), differentiating through
`shfit.transport.visibility.transfer_at` and the smooth, ridge-regularised global fit
`shfit.fields.poly.fit_polynomial_in_box` (the one basis and Gram solver of
`shfit.fields.poly`, over
the volume's fixed box, so the fit is a smooth function of the positions), with
``optx.least_squares`` (Levenberg-Marquardt, Gauss-Newton) or ``optx.minimise``
(BFGS). `probe_residuals` is the residual function itself.

With ``objective="image"`` the same fit is instead scored by the image it renders
(`image_residuals`; docs/design.md, module map "samples"): the in-scattered image of a
global polynomial is linear in its coefficients ``C`` ``(m, K)``, pixel ``p`` being
``albedo * A_img[p] @ C @ l`` with ``A_img = 1/(4π) Σ_n w_n basis(u(x_n))`` (the camera
march weights ``w_n`` and sample points ``x_n``; `image_design`), so ``A_img`` is
marched once per camera and the residual is a matrix product of the fit.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from shfit._internal.optx import result_name
from shfit.core.volume import Volume
from shfit.fields.base import Exact
from shfit.fields.poly import fit_polynomial_in_box, num_terms, poly_basis
from shfit.render.transfer import packed_transfer_images
from shfit.sampling.placement import check_count, check_volume
from shfit.scene.phase import effective_light, phase_light
from shfit.transport.visibility import (
    DEFAULT_DIRECTIONS,
    default_step,
    transfer_at,
    transfer_forward,
)

__all__ = [
    "REFINE_METHODS",
    "REFINE_OBJECTIVES",
    "ImageTarget",
    "image_design",
    "image_target",
    "image_residuals",
    "REFINE_RIDGE",
    "RefineResult",
    "refine_samples",
    "probe_residuals",
    "poly_basis_size",
    "pointwise",
]


def poly_basis_size(degree: int) -> int:
    """Number of trivariate polynomials of total degree ``<= degree``: C(d+3, 3)
    (`shfit.fields.poly.num_terms`)."""
    return num_terms(int(degree))


def _box(volume: Volume) -> tuple[np.ndarray, np.ndarray]:
    return (np.asarray(volume.bbox_min, np.float64), np.asarray(volume.bbox_max, np.float64))


REFINE_METHODS = ("lm", "gauss_newton", "bfgs")
#: What the refinement minimises: the fit's field error at the probes, or the error of
#: the image it renders.
REFINE_OBJECTIVES = ("probes", "image")
#: Tikhonov weight of the refinement's fit, relative to the equilibrated Gram's unit
#: diagonal (`shfit.fields.poly.GramFactor`): small enough not to bias a well-posed fit (it
#: agrees with plain least squares to ~1e-6 relative), large enough that the solve
#: stays regular while samples move.
REFINE_RIDGE = 1e-6
#: Fraction of the extent kept between the initial points and the bbox faces before
#: the logit reparametrisation (a point on a face would have an infinite logit).
_FACE_MARGIN = 1e-4


def pointwise(f, forward=None):
    """``f`` (``points (n, 3) -> (n, ...)``, row ``i`` a function of ``points[i]`` alone,
    as the transfer at a sample is of that sample's position) with a forward-mode rule
    that uses it: the Jacobian is block-diagonal, ``n`` blocks of ``(..., 3)``, so
    three tangents (every point moved along one axis at once, `jax.linearize` and a
    `jax.vmap` of its linear map) give all of it, and any tangent ``dp`` maps to
    ``Σ_a J_a dp[:, a]``. A dense Jacobian of the positions (``optx.least_squares``'
    ``jacfwd``) then costs 3 linearised evaluations of ``f``, not ``3n``; reverse mode
    transposes the same linear map. ``forward`` (default ``f``): a function of the same
    values whose ``jax.jvp`` gives the tangents (`shfit.transport.visibility.
    transfer_forward`: the fast march's own forward mode). Values ``f`` closes over (the
    volume, traced under ``jit``) keep their own derivative (a plain JVP of ``f``, only
    where their tangent is not zero). Wrong (silently) for an ``f`` whose rows couple
    points."""

    def g(points):
        fc, c1 = jax.closure_convert(f, points)
        if forward is None:
            return _pointwise(fc, None, len(c1), points, *c1)
        gc, c2 = jax.closure_convert(forward, points)
        return _pointwise(fc, gc, len(c1), points, *c1, *c2)

    return g


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _pointwise(f, forward, n_f, points, *consts):
    return f(points, *consts[:n_f])


def _pointwise_jvp(f_conv, forward, n_f, primals, tangents):
    from jax.custom_derivatives import SymbolicZero

    p, *all_consts = primals
    consts, fconsts = all_consts[:n_f], all_consts[n_f:]
    dp, *dall = tangents
    dconsts = dall[:n_f]  # the forward function's own constants: no derivative of theirs

    def f(q, *cs):
        return f_conv(q, *cs)

    def tangent_fn(q):
        return f(q, *consts) if forward is None else forward(q, *fconsts)

    out = f(p, *consts)
    t = jnp.zeros_like(out)
    if not isinstance(dp, SymbolicZero):
        axes = jnp.eye(3, dtype=p.dtype)[:, None, :] * jnp.ones_like(p)[None]  # (3, n, 3)
        # d row_i / d p_i along each axis: (3, n, ...), by the forward function's JVP
        jac = jax.vmap(lambda a: jax.jvp(tangent_fn, (p,), (a,))[1])(axes)
        lead = (p.shape[0],) + (1,) * (jac.ndim - 2)
        t = sum(jac[a] * dp[:, a].reshape(lead) for a in range(3))
    moved = [i for i, dc in enumerate(dconsts) if not isinstance(dc, SymbolicZero)]
    if moved:
        def of_consts(*cs):
            full = list(consts)
            for i, c in zip(moved, cs, strict=True):
                full[i] = c
            return f(p, *full)

        _, tc = jax.jvp(of_consts, [consts[i] for i in moved], [dconsts[i] for i in moved])
        t = t + tc
    return out, t


_pointwise.defjvp(_pointwise_jvp, symbolic_zeros=True)


def _to_unit(points, lo, hi):
    f = (np.asarray(points, np.float64) - lo) / (hi - lo)
    f = np.clip(f, _FACE_MARGIN, 1 - _FACE_MARGIN)
    return np.log(f) - np.log1p(-f)


class _RefineProblem(eqx.Module):
    """The refinement's residuals as a PyTree: arrays are leaves, every static quantity
    (march length, band count, degree, directions, chunking) a static field.
    optimistix traces the whole residual function, volume included, so the march's
    static trip count ``max_steps`` of `transfer_at` (which a traced box cannot give)
    is fixed up front from the concrete volume. Two problems of the same shapes and
    statics share one compilation."""

    volume: Volume
    probes: Array  # (P, 3)
    probe_values: Array  # (P, K)
    scale: Array  # 1 / |probe_values|
    step: Array
    lo: Array
    hi: Array
    bands: int = eqx.field(static=True)
    degree: int = eqx.field(static=True)
    directions: int = eqx.field(static=True)
    rule: str = eqx.field(static=True)
    n_steps: int = eqx.field(static=True)
    ridge: float = eqx.field(static=True)
    march_kw: tuple = eqx.field(static=True)
    #: the transfer differentiated point by point (`pointwise`), or by plain forward mode
    pointwise_jacobian: bool = eqx.field(static=True, default=True)
    # image objective (None for "probes"): A_img (pixels, m), light (K, 3), albedo (3,),
    # target (pixels, 3)
    a_img: Array | None = None
    light: Array | None = None
    albedo: Array | None = None
    target: Array | None = None

    def transfer(self, points):
        """The exact SH at ``points`` (`transfer_at`), differentiated point by point
        (`pointwise`): its Jacobian in the positions is block-diagonal."""

        def exact(p):
            return transfer_at(self.volume, p, self.bands, directions=self.directions,
                               rule=self.rule, step=self.step, max_steps=self.n_steps,
                               **dict(self.march_kw))

        def fast(p):  # the tangents: forward mode of the fast march itself
            return transfer_forward(self.volume, p, self.bands, directions=self.directions,
                                    rule=self.rule, step=self.step, **dict(self.march_kw))

        return pointwise(exact, fast)(points) if self.pointwise_jacobian else exact(points)

    def residuals(self, points):
        """``(P*K,)`` scaled residuals at sample positions ``points`` ``(n, 3)``: the
        smooth fixed-box fit (`shfit.fields.poly.fit_polynomial_in_box`, the one basis and Gram
        solver) of the exact SH at ``points``, at the probes."""
        values = self.transfer(points)
        field = fit_polynomial_in_box(points, values, self.degree, 0.5 * (self.lo + self.hi),
                                      0.5 * (self.hi - self.lo), ridge=self.ridge)
        if self.a_img is not None:
            t = self.a_img @ field.coeffs
            img = self.albedo * (t @ self.light if self.light.ndim == 2
                                 else jnp.einsum("pk,pkc->pc", t, self.light))
            return ((img - self.target) * self.scale).reshape(-1)
        return ((field.eval(self.probes) - self.probe_values) * self.scale).reshape(-1)

    def to_points(self, u):
        return self.lo + (self.hi - self.lo) * jax.nn.sigmoid(u)

    def __call__(self, u, args):
        """Residuals of the unconstrained parameters ``u`` ``(n, 3)``."""
        return self.residuals(self.to_points(u))


class _HalfSquared(eqx.Module):
    problem: _RefineProblem

    def __call__(self, u, args):
        return 0.5 * jnp.sum(self.problem(u, args) ** 2)


@dataclasses.dataclass(frozen=True)
class ImageTarget:
    """One camera's image objective (`image_target`).

    Attributes:
        a_img: ``(H*W, m)`` the design ``1/(4π) Σ_n w_n basis(u(x_n))`` per pixel
            (`image_design`), ``u`` the volume bbox mapped onto ``[-1, 1]^3``.
        light: ``(K, 3)`` the SH light the image is lit by, or ``(H*W, K, 3)`` each
            pixel's effective light (a phase ``g != 0``, `shfit.scene.phase.effective_light`).
        albedo: ``(3,)`` the volume's RGB single-scattering albedo.
        target: ``(H*W, 3)`` the in-scattered image to match.
        shape: ``(H, W)``.
        degree: the polynomial degree of ``a_img``.
    """

    a_img: Array
    light: Array
    albedo: Array
    target: Array
    shape: tuple
    degree: int


def image_design(volume: Volume, camera, degree: int, *, step: float | None = None
                 ) -> Float[Array, "HW m"]:
    """``A_img`` ``(H*W, m)``: each pixel's ``1/(4π) Σ_n w_n basis(u(x_n))`` over the
    camera's march samples (`shfit.render.transfer.packed_transfer_images` of the Legendre
    basis `shfit.fields.poly.poly_basis` in the volume bbox's unit box, the box of
    `fit_polynomial_in_box` here), so a global fit ``C`` ``(m, K)`` has transfer image
    ``A_img @ C`` exactly. ``step`` is the camera-ray step (default
    `shfit.core.volume.default_step`)."""
    volume = check_volume(volume)
    lo, hi = _box(volume)
    dt = volume.density.dtype
    centre = jnp.asarray(0.5 * (lo + hi), dt)
    half = jnp.asarray(0.5 * (hi - lo), dt)
    m = num_terms(int(degree))
    imgs = packed_transfer_images(volume, lambda x: poly_basis((x - centre) / half,
                                                               int(degree)), m, camera,
                                  step=step)
    return imgs.transfer.reshape(-1, m)


def image_target(volume: Volume, camera, light_sh: Float[Array, "K 3"], *, bands: int,
                 degree: int, step: float | None = None, phase_g: float = 0.0,
                 transfer_kw: dict | None = None) -> ImageTarget:
    """The image objective of one camera: `image_design` and, as target, the exact-SH
    in-scattered image ``albedo * P @ l`` with ``P`` the transfer images of
    `shfit.fields.base.Exact` (`shfit.render.image.transfer_images`; the same march as the
    design, ``transfer_kw``'s ``directions`` and ``step`` for the exact transfer). The
    target carries no background (it does not depend on the fit) and no per-pixel
    clamp at zero (the render's `shfit.render.transfer.compose` clamps; the residual is the
    linear image). ``light_sh`` ``(bands**2, 3)``; with a Henyey-Greenstein
    ``phase_g != 0`` each pixel is lit by its effective light
    ``effective_light(4π phase_light(l, g, bands), d)`` (as `shfit.render.transfer.relight`).
    A direct sun is not part of the objective (its transmittance is a field of its own,
    not of the SH fit)."""
    from shfit.render.image import transfer_images  # render imports the fit stack; keep it local

    volume = check_volume(volume)
    dt = volume.density.dtype
    tkw = dict(transfer_kw or {})
    l = jnp.asarray(light_sh, dt)
    if l.shape != (bands * bands, 3):
        raise ValueError(f"light_sh: expected shape {(bands * bands, 3)}; got {l.shape}")
    exact = Exact(volume, int(bands), int(tkw.get("directions", DEFAULT_DIRECTIONS)),
                  tkw.get("step"))
    ti = transfer_images(volume, exact, camera, step=step)
    P = ti.transfer
    H, W = int(P.shape[0]), int(P.shape[1])
    albedo = jnp.asarray(volume.albedo_rgb, dt)
    P = P.reshape(H * W, -1)
    if float(phase_g) != 0.0:
        M = 4 * math.pi * phase_light(l, float(phase_g), int(bands))
        l = effective_light(M, ti.dirs).reshape(H * W, bands * bands, 3).astype(dt)
        target = albedo * jnp.einsum("pk,pkc->pc", P, l)
    else:
        target = albedo * (P @ l)
    return ImageTarget(image_design(volume, camera, degree, step=step), l, albedo, target,
                       (H, W), int(degree))


@eqx.filter_jit
def _eval_residuals(problem: _RefineProblem, points):
    return problem.residuals(points)


def _make_problem(volume: Volume, probes, probe_values, *, bands: int, degree: int,
                  ridge: float, transfer_kw: dict | None, dtype,
                  image: ImageTarget | None = None,
                  pointwise_jacobian: bool = True) -> _RefineProblem:
    tkw = dict(transfer_kw or {})
    unknown = set(tkw) - {"directions", "step", "rule", "chunk", "block"}
    if unknown:
        raise ValueError(f"transfer_kw: unknown keys {sorted(unknown)}; expected"
                         " directions, step, rule, chunk, block")
    lo, hi = _box(volume)
    step = tkw.get("step")
    step = default_step(volume) if step is None else step
    step = float(step)
    if not (np.isfinite(step) and step > 0):
        raise ValueError(f"transfer_kw['step']={step}: expected a positive step")
    # the step as the march sees it (in ``dtype``; numpy, so this also runs while
    # `probe_residuals` is traced), so the trip count is the one `transfer_at` requires
    # of ``max_steps``
    step = float(np.asarray(step, np.dtype(dtype)))
    n_steps = max(1, int(math.ceil(float(np.linalg.norm(hi - lo)) / step)))
    march_kw = tuple((k, int(tkw[k])) for k in ("chunk", "block") if k in tkw)
    img_kw = {}
    if image is not None:
        if image.degree != int(degree):
            raise ValueError(f"image target of degree {image.degree}; the fit has degree"
                             f" {degree}")
        probes = jnp.zeros((1, 3), dtype)  # unused by the image objective
        probe_values = jnp.zeros((1, bands * bands), dtype)
        norm = float(np.sqrt(np.sum(np.asarray(image.target, np.float64) ** 2)))
        if not norm > 0:
            raise ValueError("the image target is all zero; the relative error is"
                             " undefined")
        img_kw = dict(a_img=jnp.asarray(image.a_img, dtype),
                      light=jnp.asarray(image.light, dtype),
                      albedo=jnp.asarray(image.albedo, dtype),
                      target=jnp.asarray(image.target, dtype))
    else:
        norm = float(np.sqrt(np.sum(np.asarray(probe_values, np.float64) ** 2)))
        if not norm > 0:
            raise ValueError("probe_values are all zero; the relative error is undefined")
    pv = jnp.asarray(probe_values, dtype)
    return _RefineProblem(**img_kw,
        volume=volume, probes=jnp.asarray(probes, dtype), probe_values=pv,
        scale=jnp.asarray(1.0 / norm, dtype), step=jnp.asarray(step, dtype),
        lo=jnp.asarray(lo, dtype), hi=jnp.asarray(hi, dtype), bands=int(bands),
        degree=int(degree), directions=int(tkw.get("directions", DEFAULT_DIRECTIONS)),
        rule=str(tkw.get("rule", "fibonacci")), n_steps=n_steps, ridge=float(ridge),
        march_kw=march_kw, pointwise_jacobian=bool(pointwise_jacobian))


def probe_residuals(points: Float[Array, "n 3"], volume: Volume,
                    probes: Float[Array, "P 3"], probe_values: Float[Array, "P K"], *,
                    bands: int, degree: int, ridge: float = REFINE_RIDGE,
                    transfer_kw: dict | None = None) -> Float[Array, " PK"]:
    """Residuals of the refinement problem, differentiable in ``points``.

    Exact SH at ``points`` (the march of `transfer_at`), a ridge-regularised global
    Legendre fit of ``degree`` over the volume's bbox (`shfit.fields.poly.fit_polynomial_in_box`:
    one `shfit.fields.poly.GramFactor` for all K columns), evaluated at the probes:
    ``(f(probes) - probe_values).ravel() / |probe_values|``, so that ``|r|`` is the
    probe field rel. RMS error.

    Args:
        points: ``(n, 3)`` sample positions.
        volume: the medium (concrete).
        probes: ``(P, 3)``; probe_values: ``(P, K)`` exact SH there, ``K = bands**2``.
        bands, degree: SH bands and polynomial degree (static).
        ridge: relative Tikhonov weight (`REFINE_RIDGE`).
        transfer_kw: `transfer_at` keywords (``directions``, ``step``, ``rule``).

    Returns:
        ``(P * K,)``.
    """
    points = jnp.asarray(points)
    problem = _make_problem(volume, probes, probe_values, bands=bands, degree=degree,
                            ridge=ridge, transfer_kw=transfer_kw, dtype=points.dtype)
    return problem.residuals(points)


def image_residuals(points: Float[Array, "n 3"], volume: Volume, image: ImageTarget, *,
                    bands: int, ridge: float = REFINE_RIDGE,
                    transfer_kw: dict | None = None) -> Float[Array, " HW3"]:
    """Residuals of the image objective, differentiable in ``points``.

    The fit of `probe_residuals` (exact SH at ``points``, ridge-regularised global
    Legendre fit ``C`` of ``image.degree`` over the volume's bbox), rendered through the
    precomputed design: ``(albedo * A_img @ C @ l - target).ravel() / |target|``, so
    ``|r|`` is the in-scattered image's rel. RMS error. Every pixel and channel weighs
    the same (nothing else weights it); no background, no clamp at zero.
    """
    points = jnp.asarray(points)
    problem = _make_problem(volume, None, None, bands=bands, degree=image.degree,
                            ridge=ridge, transfer_kw=transfer_kw, dtype=points.dtype,
                            image=image)
    return problem.residuals(points)


@dataclasses.dataclass(frozen=True)
class RefineResult:
    """What `refine_samples` did.

    Attributes:
        points: ``(n, 3)`` refined positions (the initial ones when ``reverted``).
        initial_points: ``(n, 3)`` the positions it started from.
        error_before, error_after: the objective (probe field rel. RMS, or image rel.
            RMS for ``objective="image"``) of the refinement's fit at the initial and
            returned points (``error_after <= error_before`` always).
        reverted: the solver's end point was not better, so the initial points came back.
        method: ``"lm"``, ``"gauss_newton"`` or ``"bfgs"``.
        result: the optimistix result name (``"successful"``,
            ``"nonlinear_max_steps_reached"``, ...).
        num_steps: solver steps taken.
        wall_s: wall seconds of the solve, compilation included.
        solver_error: rel. RMS at the solver's own end point (before the revert check).
    """

    points: Array
    initial_points: Array
    error_before: float
    error_after: float
    reverted: bool
    method: str
    result: str
    num_steps: int
    wall_s: float
    solver_error: float
    objective: str = "probes"


def refine_samples(volume: Volume, points: Float[Array, "n 3"],
                   probes: Float[Array, "P 3"] | None,
                   probe_values: Float[Array, "P K"] | None, *, bands: int, degree: int = 3,
                   method: str = "lm", max_steps: int = 20, rtol: float = 1e-4,
                   atol: float = 1e-6, ridge: float = REFINE_RIDGE,
                   transfer_kw: dict | None = None, objective: str = "probes",
                   image: ImageTarget | None = None,
                   pointwise_jacobian: bool = True) -> RefineResult:
    """Move samples to lower the fit error on the probes (optimistix).

    Parameters are ``u`` ``(n, 3)`` with ``points = bbox_min + extent * sigmoid(u)``,
    so every iterate stays inside the bbox. The residuals are `probe_residuals`
    (gradients flow through `transfer_at` and the LU solve of the ridge-regularised
    normal equations). ``method="lm"`` runs ``optx.least_squares`` with
    ``optx.LevenbergMarquardt``, ``"gauss_newton"`` with ``optx.GaussNewton``,
    ``"bfgs"`` runs ``optx.minimise`` of ``0.5 |r|^2`` with ``optx.BFGS``; all with
    ``throw=False``. The Jacobian is ``(P*K) x (3n)``, formed by forward mode; the
    transfer's part of it is block-diagonal (`pointwise`: 3 linearised marches, not
    ``3n``), the fit's and the residual's are small dense products.

    Refinement never makes the error worse: when the solver's end point has a larger
    error than the start (or is not finite), the initial points are returned with
    ``reverted=True``.

    Args:
        volume: the medium.
        points: ``(n, 3)`` initial samples (``n >= C(degree+3, 3)``).
        probes: ``(P, 3)`` probes; probe_values: ``(P, bands**2)`` exact SH there.
        bands, degree: SH bands and global polynomial degree.
        method: one of `REFINE_METHODS`.
        max_steps: solver step limit (> 0).
        rtol, atol: solver tolerances.
        ridge: relative Tikhonov weight of the fit.
        transfer_kw: `transfer_at` keywords (``directions``, ``step``).
        objective: ``"probes"`` (`probe_residuals`) or ``"image"`` (`image_residuals`
            against ``image``, an `image_target` of the fit's ``degree``; ``probes``
            and ``probe_values`` are then ignored and may be None).
        image: the `ImageTarget` of ``objective="image"``.
        pointwise_jacobian: differentiate the transfer point by point (`pointwise`, the
            default: 3 linearised marches per Jacobian); False forms it by plain
            forward mode (``3n``: the comparison of ``experiments/bench_refine_speed.py``).

    Returns:
        `RefineResult`.
    """
    volume = check_volume(volume)
    if method not in REFINE_METHODS:
        raise ValueError(f"method={method!r}: expected one of {REFINE_METHODS}")
    if objective not in REFINE_OBJECTIVES:
        raise ValueError(f"objective={objective!r}: expected one of {REFINE_OBJECTIVES}")
    if (objective == "image") != (image is not None):
        raise ValueError("refine_samples: objective='image' needs image=image_target(...),"
                         " and only it")
    max_steps = check_count(max_steps, "max_steps")
    points = jnp.asarray(points)
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = points.astype(volume.density.dtype)
    dt = points.dtype
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape (n, 3); got {points.shape}")
    need = num_terms(degree)
    if points.shape[0] < need:
        raise ValueError(
            f"refine_samples: {points.shape[0]} samples are fewer than the {need}"
            f" coefficients of a degree-{degree} polynomial basis"
        )
    if image is None:
        probes = jnp.asarray(probes, dt)
        probe_values = jnp.asarray(probe_values, dt)
        if probes.ndim != 2 or probes.shape[1] != 3:
            raise ValueError(f"probes: expected shape (P, 3); got {probes.shape}")
        if probe_values.shape != (probes.shape[0], bands * bands):
            raise ValueError("probe_values: expected shape"
                             f" {(probes.shape[0], bands * bands)}; got {probe_values.shape}")
    lo, hi = _box(volume)
    problem = _make_problem(volume, probes, probe_values, bands=bands, degree=degree,
                            ridge=ridge, transfer_kw=transfer_kw, dtype=dt, image=image,
                            pointwise_jacobian=pointwise_jacobian)

    def err(x):
        r = np.asarray(_eval_residuals(problem, x), np.float64)
        return float(np.sqrt(np.sum(r**2)))

    e0 = err(points)
    u0 = jnp.asarray(_to_unit(points, lo, hi), dt)
    t0 = time.perf_counter()
    if method == "bfgs":
        solver = optx.BFGS(rtol=rtol, atol=atol)
        sol = optx.minimise(_HalfSquared(problem), solver, u0, max_steps=max_steps,
                            throw=False)
    else:
        solver = (optx.LevenbergMarquardt(rtol=rtol, atol=atol) if method == "lm"
                  else optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=lx.SVD()))
        sol = optx.least_squares(problem, solver, u0, max_steps=max_steps, throw=False)
    u = jax.block_until_ready(sol.value)
    wall = time.perf_counter() - t0
    x1 = problem.to_points(u)
    e1 = err(x1) if bool(jnp.all(jnp.isfinite(x1))) else float("inf")
    reverted = not (np.isfinite(e1) and e1 < e0)
    return RefineResult(
        points=points if reverted else x1,
        initial_points=points,
        error_before=e0,
        error_after=e0 if reverted else e1,
        reverted=reverted,
        method=method,
        result=result_name(sol.result),
        num_steps=int(sol.stats["num_steps"]),
        wall_s=wall,
        solver_error=e1,
        objective=objective,
    )
