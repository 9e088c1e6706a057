"""Moving least squares: per query a weighted local fit over its ``k`` nearest samples
with a Wendland C2 kernel (`fit_mls`, `MLS`), one small LU per query shared by all K.

Storage (``storage_dtype``, `shfit.fields.base`' one mechanism): the normalised samples,
their values and weights are stored in float16 or float32 and cast to float32 on read
inside the jitted ``eval``; the float16 bound is the local fits' Lebesgue constant
(`MLS.lebesgue`).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from shfit._internal.checks import check_chunk
from shfit._internal.chunks import chunked_map
from shfit.fields.base import TransferField, check_storage_dtype, compute_dtype, read
from shfit.fields.poly.bases import num_terms, poly_basis, unit_box
from shfit.fields.poly.checks import _check_inputs, _check_ridge
from shfit.fields.poly.common import _bands_of, _eval_jit, _fold, _nbytes
from shfit.fields.poly.gram import LOCAL_RIDGE, cond_limit, factor_batched, solve_batched

__all__ = ["MLS", "fit_mls"]


def _wendland_c2(r):
    """Wendland C2 kernel ``(1 - r)^4 (4 r + 1)`` for ``r < 1``, else 0."""
    s = jnp.clip(1.0 - r, 0.0, None)
    return s**4 * (4.0 * r + 1.0)


def _mls_chunk(q, samples, values, k, degree, margin, ridge, limit, with_cond=False,
               sample_weights=None):
    """MLS at normalised queries ``q`` ``(Q, 3)``: returns ``(values (Q, R), cond (Q,))``
    (``cond`` only when ``with_cond``; else zeros). ``sample_weights`` ``(n,)`` multiply
    the kernel weights (importance-weighted least squares)."""
    d2 = (jnp.sum(q * q, -1)[:, None] - 2.0 * q @ samples.T
          + jnp.sum(samples * samples, -1)[None, :])
    # The barrier stops XLA:CPU from fusing the (Q, n) distance computation into the
    # consumers of top_k's outputs (far slower without it; timed by hand, not committed).
    neg, idx = jax.lax.optimization_barrier(jax.lax.top_k(-d2, k))  # (Q, k), nearest first
    h = margin * jnp.sqrt(jnp.maximum(-neg[:, -1], 0.0))
    h = jnp.maximum(h, jnp.finfo(q.dtype).eps)
    local = (samples[idx] - q[:, None, :]) / h[:, None, None]  # (Q, k, 3)
    w = _wendland_c2(jnp.linalg.norm(local, axis=-1))  # (Q, k)
    if sample_weights is not None:
        w = w * sample_weights[idx]
    P = poly_basis(local, degree, "monomial")  # (Q, k, m)
    Pw = P * w[..., None]
    # broadcast-and-sum: XLA:CPU runs tiny batched dot_generals far slower
    A = jnp.sum(Pw[..., :, None] * P[..., None, :], 1)
    B = jnp.sum(Pw[..., :, None] * values[idx][..., None, :], 1)
    # with_cond: one eigensolve per query for the estimate; else a plain ridged LU (a
    # batched eigensolve would cost more than the fit).
    gram = factor_batched(A, ridge, limit=limit, estimate_cond=with_cond)
    c = solve_batched(gram, B)
    cond = gram.cond if with_cond else jnp.zeros(q.shape[0], q.dtype)
    return c[:, 0, :], cond  # monomial basis: p(0) = e_0


class MLS(TransferField):
    """Moving least squares: at each query a local polynomial (degree 1 or 2, monomials
    in coordinates centred on the query and scaled by the support radius) fitted to the
    ``neighbors`` nearest samples with Wendland C2 weights, radius ``margin`` times the
    distance to the farthest of them; one small LU per query shared by all K.

    Neighbours are found by brute force over all samples, in query chunks (``O(n)``
    per query; fine up to ~1e4 samples). Distances are measured in the sample box's
    normalised coordinates.

    Attributes:
        samples: ``(n, 3)`` normalised sample positions; values ``(n, K * C)``.
        centre, half: ``(3,)`` normalisation.
    """

    samples: Float[Array, "n 3"]
    values: Float[Array, "n R"]
    centre: Float[Array, "3"]
    half: Float[Array, "3"]
    value_shape: tuple = eqx.field(static=True)
    degree: int = eqx.field(static=True, default=1)
    neighbors: int = eqx.field(static=True, default=32)
    margin: float = eqx.field(static=True, default=1.2)
    ridge: float = eqx.field(static=True, default=LOCAL_RIDGE)
    chunk: int = eqx.field(static=True, default=256)
    sample_weights: Float[Array, " n"] | None = None
    _stored: ClassVar[tuple[str, ...]] = ("samples", "values", "sample_weights")

    @property
    def _compute_dtype(self):
        return compute_dtype(self.values.dtype)

    def _eval_with_cond(self, points, with_cond=True, values=None):
        dt = self._compute_dtype
        points = jnp.asarray(points, dt)
        q = (points - self.centre.astype(dt)) / self.half.astype(dt)
        limit = cond_limit(dt)
        samples, sw = read(self.samples, dt), read(self.sample_weights, dt)
        values = read(self.values, dt) if values is None else values
        return chunked_map(lambda x: _mls_chunk(x, samples, values, self.neighbors,
                                                self.degree, self.margin, self.ridge, limit,
                                                with_cond, sw),
                           q, min(self.chunk, max(points.shape[0], 1)))

    def eval(self, points: Float[ArrayLike, "n 3"]) -> Float[Array, "n ..."]:
        """Field at ``points`` ``(n, 3)``: ``(n, K)`` (or ``(n, K, C)``), in the compute
        dtype (float32 for float16 storage). Jitted."""
        return _eval_jit(self, jnp.asarray(points, self._compute_dtype))

    @property
    def float16_amplification(self) -> float:
        """MLS has no one amplification: its float16 bound is the local fits'
        Lebesgue constant at each query (`lebesgue`) times the rounding of the values
        and of the positions (``|∇y|``), `shfit.fields.base`."""
        raise NotImplementedError("MLS: the float16 bound is MLS.lebesgue(q) * (δ(y) +"
                                  " |∇_u y|_1 δ(u)) at each query (shfit.fields.base)")

    def lebesgue(self, points: Float[ArrayLike, "q 3"]) -> Float[Array, " q"]:
        """The local fits' Lebesgue constant ``Λ(q) = Σ_i |a_i(q)|`` at ``points``
        ``(q, 3)``, with ``eval(q) = Σ_i a_i(q) y_i`` (the fit is linear in the sample
        values ``y``): how much a change in the stored values can move the field
        (`shfit.fields.base`, float16 storage). Evaluates the fit of the identity, so
        ``O(q n^2)``: a diagnostic for small ``n``."""
        n = self.samples.shape[0]
        a, _ = self._eval_with_cond(points, with_cond=False,
                                    values=jnp.eye(n, dtype=self._compute_dtype))
        return jnp.sum(jnp.abs(a), -1)

    def _eval(self, points):
        v, _ = self._eval_with_cond(points, with_cond=False)
        return v.reshape((v.shape[0],) + self.value_shape)

    @property
    def cond(self) -> float:
        """Largest local condition number over (up to 256 of) the sample positions."""
        n = self.samples.shape[0]
        sel = read(self.samples[:: max(1, n // 256)])
        _, c = self._eval_with_cond(sel * self.half + self.centre)
        return float(jnp.max(c))

    @property
    def storage_bytes(self) -> int:
        extra = () if self.sample_weights is None else (self.sample_weights,)
        return _nbytes(self.samples, self.values, self.centre, self.half, *extra)

    @property
    def bands(self) -> int:
        return _bands_of(self.value_shape)

    @property
    def name(self) -> str:
        return f"mls{self.degree}"

    def fold_light(self, light_sh: Float[ArrayLike, "K 3"]) -> MLS | None:
        """The MLS fit of ``t @ light_sh`` (the fit is linear in the sample values), or
        None unless the values are plain SH vectors ``(K,)``."""
        light_sh = jnp.asarray(light_sh)
        if self.value_shape != (light_sh.shape[0],):
            return None
        return dataclasses.replace(self, values=_fold(self.values, light_sh), value_shape=(3,))


def fit_mls(points: ArrayLike, values: ArrayLike, *,
            degree: int = 1, neighbors: int = 32, margin: float = 1.2,
            ridge: float = LOCAL_RIDGE, chunk: int = 256,
            weights: ArrayLike | None = None, storage_dtype: str = "float32") -> MLS:
    """A moving-least-squares field over the samples (nothing is solved until ``eval``).

    Args:
        points: ``(n, 3)`` sample positions; values ``(n, K)`` or ``(n, K, C)``.
        degree: local degree, 1 or 2 (static).
        neighbors: samples per local fit (static), at least the local basis size
            (4 for degree 1, 10 for degree 2) and at most ``n``.
        margin: support radius over the distance to the ``neighbors``-th sample (> 1,
            so every neighbour has positive weight).
        ridge: relative ridge of each local equilibrated Gram (`LOCAL_RIDGE`).
        chunk: queries per chunk at evaluation (memory ``~ chunk * n``).
        weights: ``(n,)`` sample weights ``>= 0`` (not all zero) multiplying each local
            fit's kernel weights; stored with the samples (default: none).
        storage_dtype: ``"float32"`` or ``"float16"``: the stored normalised samples,
            values and weights (as `fit_polynomial`).
    """
    fn = "fit_mls"
    check_storage_dtype(storage_dtype, f"{fn}: storage_dtype")
    if degree not in (1, 2):
        raise ValueError(f"{fn}: degree={degree!r}: expected 1 or 2")
    points, values, sw, value_shape = _check_inputs(fn, points, values, weights)
    n, m = points.shape[0], num_terms(degree)
    if not isinstance(neighbors, int | np.integer) or not m <= neighbors <= n:
        raise ValueError(f"{fn}: neighbors={neighbors!r}: expected an int in {m}..{n}"
                         f" (local basis size .. number of samples)")
    if not (np.isfinite(margin) and margin > 1):
        raise ValueError(f"{fn}: margin={margin!r}: expected a finite value > 1")
    ridge = _check_ridge(fn, ridge)
    centre, half = unit_box(points)
    return MLS((points - centre) / half, values, centre, half, value_shape, int(degree),
               int(neighbors), float(margin), float(ridge), check_chunk("chunk", chunk),
               None if weights is None else sw / jnp.mean(sw)).with_storage(storage_dtype)
