"""Transfer fields: anything that maps positions to SH transfer vectors.

A `TransferField` has ``eval(points (n, 3)) -> (n, K)``, ``storage_bytes`` (the bytes
needed to evaluate it at render time), ``bands`` and ``name``. Every field is an
``eqx.Module`` (a PyTree), so a field can be passed into jitted code, and
``eval`` is traceable.

This module holds the interface and the two reference fields; the fitted models
(global polynomial, moving least squares, local partition of unity) live in
`shfit.fields.poly`, the Tucker-compressed grid in `shfit.fields.tucker`.

Storage dtype (docs/design.md, transfer fields; ``[fit] storage_dtype`` and
``[dense] storage_dtype``). Every field names the attributes that hold its stored
values in ``_stored`` (a dense grid's ``values``, a polynomial's ``coeffs``, MLS's
samples and values, Tucker's core and factors); `TransferField.astype` casts those
(`store`: float16 refuses values beyond its range) and nothing else: geometry (boxes,
centres, half-spans, per-cell scales) stays float32 and indices int32, a few bytes
that would cost position accuracy in float16. ``storage_bytes`` counts every array
at its dtype. Evaluation casts on read (`read`, `compute_dtype`: float32 for float16
storage, float64 when stored in float64), inside the jitted ``eval``, after the
gather where there is one: no float16 arithmetic. Folding a light
(``fold_light``) reads the stored values and returns the folded field in the compute
dtype (a working set per light; rounding it again would add a second rounding).

The bound. Round to nearest moves each stored value ``x`` by at most
``δ(x) = FP16_UNIT_ROUNDOFF |x| + FP16_SUBNORMAL_ERROR`` (``2^-11`` relative for
normal numbers, ``2^-25`` absolute below ``2^-14``). A field linear in its stored
values, ``f(x) = Σ_j φ_j(x) c_j``, then moves by at most ``Σ_j |φ_j(x)| δ(c_j) <=
A (FP16_UNIT_ROUNDOFF max|c| + FP16_SUBNORMAL_ERROR)`` with the basis' amplification
``A = sup_x Σ_j |φ_j(x)|`` (`TransferField.float16_error_bound`):

- dense / folded / sun grids: ``A = 1`` (trilinear weights are convex);
- global polynomial on its sample box ``[-1, 1]^3``: scaled Legendre
  ``A = Σ_{a+b+c<=d} sqrt((2a+1)(2b+1)(2c+1))`` (``|P_k| <= 1``; 58.3 at degree 3,
  `shfit.fields.poly.basis_amplification`), monomial ``A = m``; the polynomials state the
  sharper per-coefficient form ``max_r Σ_j sup|φ_j| δ(c_jr)``. Either is relative to
  the coefficients, so a basis whose coefficients dwarf the field (monomials at high
  degree) loses digits of the field there (measured in tests/fields/test_poly.py);
- local partition of unity: the cells' bound (the blend is convex and every cell
  is evaluated at ``|u| <= 1``) or the background's;
- MLS: linear in its stored values with the local fits' Lebesgue constant
  ``Λ(q) = Σ_i |a_i(q)|`` (`shfit.fields.poly.MLS.lebesgue`), and its sample positions are
  stored too: for data that the local degree reproduces, exactly
  ``|Δ| <= Λ (max|δ(y)| + |∇y|_1 max|δ(u)|)`` (tests/fields/test_poly.py);
- Tucker: a sum of products of five stored values (`shfit.fields.tucker.float16_error_bound`).
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from shfit.core.volume import Volume, trilinear
from shfit.transport.visibility import transfer_at

__all__ = [
    "TransferField",
    "Exact",
    "DenseGrid",
    "FoldedGrid",
    "STORAGE_DTYPES",
    "FP16_UNIT_ROUNDOFF",
    "FP16_SUBNORMAL_ERROR",
    "FP16_MAX",
    "check_storage_dtype",
    "storage_dtype_for",
    "compute_dtype",
    "read",
    "store",
    "float16_rounding",
]

#: What ``storage_dtype`` (``[fit]``, ``[dense]``, the fitters' argument) accepts.
STORAGE_DTYPES = ("float32", "float16")
#: Unit round-off of float16 (11-bit significand, round to nearest).
FP16_UNIT_ROUNDOFF = 2.0 ** -11
#: Largest rounding error of a float16 subnormal (half its spacing 2^-24).
FP16_SUBNORMAL_ERROR = 2.0 ** -25
#: Largest finite float16.
FP16_MAX = 65504.0


def check_storage_dtype(storage_dtype, who: str = "storage_dtype") -> str:
    """``storage_dtype`` if it is one of `STORAGE_DTYPES`, else a ValueError naming
    ``who``."""
    if storage_dtype not in STORAGE_DTYPES:
        raise ValueError(f"{who}={storage_dtype!r}: expected one of {STORAGE_DTYPES}")
    return storage_dtype


def storage_dtype_for(storage_dtype: str, dtype) -> np.dtype:
    """The dtype a field fitted in ``dtype`` is stored in for ``storage_dtype``:
    float16 for ``"float16"``; for ``"float32"`` the fit's own dtype when that is
    float64 (float64 on request stays float64), else float32."""
    check_storage_dtype(storage_dtype)
    if storage_dtype == "float16":
        return jnp.dtype(jnp.float16)
    return jnp.dtype(jnp.float64) if jnp.dtype(dtype) == jnp.float64 else \
        jnp.dtype(jnp.float32)


def compute_dtype(dtype) -> np.dtype:
    """The dtype a field stored in ``dtype`` is evaluated in: at least float32."""
    return jnp.dtype(jnp.promote_types(dtype, jnp.float32))


def read(a, dtype=None):
    """A stored array cast on read to ``dtype`` (default `compute_dtype` of its own);
    None stays None."""
    if a is None:
        return None
    return a.astype(compute_dtype(a.dtype) if dtype is None else dtype)


def store(a, dtype, who: str = "field"):
    """``a`` cast to the storage ``dtype``; float16 refuses finite values beyond
    `FP16_MAX` (a ValueError naming ``who``, instead of storing inf)."""
    if a is None:
        return None
    dtype = jnp.dtype(dtype)
    if dtype == jnp.float16 and not isinstance(a, jax.core.Tracer):
        big = float(jnp.max(jnp.abs(a))) if a.size else 0.0
        if big > FP16_MAX:
            raise ValueError(
                f"storage_dtype='float16': {who} holds values up to {big:.4g}, beyond"
                f" float16's {FP16_MAX:g}; store it in float32 (a Legendre basis on"
                " normalised coordinates keeps coefficients O(1))")
    return a.astype(dtype)


def float16_rounding(x) -> np.ndarray:
    """Elementwise bound ``FP16_UNIT_ROUNDOFF |x| + FP16_SUBNORMAL_ERROR`` on
    ``|float16(x) - x|`` (float64 numpy)."""
    return FP16_UNIT_ROUNDOFF * np.abs(np.asarray(x, np.float64)) + FP16_SUBNORMAL_ERROR


class TransferField(eqx.Module):
    """Abstract base: a function of position with values in SH coefficient space.

    ``_stored`` names the attributes holding the stored values (arrays, or nested
    fields), the ones `astype` casts (module docstring)."""

    _stored: ClassVar[tuple[str, ...]] = ()

    @abc.abstractmethod
    def eval(self, points: Float[Array, "n 3"]) -> Float[Array, "n K"]:
        """Transfer vectors at ``points`` ``(n, 3)``: ``(n, K)``."""

    @property
    @abc.abstractmethod
    def storage_bytes(self) -> int:
        """Bytes read at render time to evaluate the field."""

    @property
    @abc.abstractmethod
    def bands(self) -> int:
        """Number of SH bands."""

    @property
    def name(self) -> str:
        return type(self).__name__.lower()

    def fold_light(self, light_sh: Float[Array, "K 3"]) -> TransferField | None:
        """The field with the light folded into its values: a field whose ``eval``
        gives RGB ``eval(points) @ light_sh`` ``(n, 3)`` directly (for fields linear in
        their values: a renderer then reads 3 channels per sample, not ``K``), or
        ``None`` when this field cannot be folded (the default)."""
        return None

    def _stored_arrays(self) -> list:
        out = []
        for name in self._stored:
            a = getattr(self, name)
            if isinstance(a, TransferField):
                out.extend(a._stored_arrays())
            elif a is not None:
                out.append(a)
        return out

    @property
    def storage_dtype(self) -> str | None:
        """Dtype name of the stored values (None for a field that stores none of its
        own, `Exact`)."""
        arrays = self._stored_arrays()
        return jnp.dtype(arrays[0].dtype).name if arrays else None

    def astype(self, storage_dtype) -> TransferField:
        """The same field with its stored values (``_stored``) in ``storage_dtype``
        (``"float16"``, ``"float32"`` or ``"float64"``); geometry and indices keep their
        dtype (`store`: float16 refuses values beyond its range)."""
        dt = jnp.dtype(storage_dtype)
        if dt not in (jnp.float16, jnp.float32, jnp.float64):
            raise ValueError(f"{type(self).__name__}.astype({storage_dtype!r}): expected"
                             " float16, float32 or float64")
        out = self
        for name in self._stored:
            a = getattr(self, name)
            if a is None:
                continue
            new = (a.astype(dt) if isinstance(a, TransferField)
                   else store(a, dt, f"{type(self).__name__}.{name}"))
            out = eqx.tree_at(lambda f, name=name: getattr(f, name), out, new)
        return out

    def with_storage(self, storage_dtype: str) -> TransferField:
        """`astype` by a config's ``storage_dtype`` (`STORAGE_DTYPES`; `storage_dtype_for`:
        ``"float32"`` keeps a float64 field in float64)."""
        arrays = self._stored_arrays()
        if not arrays:
            check_storage_dtype(storage_dtype)
            return self
        return self.astype(storage_dtype_for(storage_dtype, compute_dtype(arrays[0].dtype)))

    def float16_error_bound(self) -> float:
        """Bound on ``max |astype("float16").eval - eval|`` over the field's domain, in
        exact arithmetic (module docstring): ``A (FP16_UNIT_ROUNDOFF max|c| +
        FP16_SUBNORMAL_ERROR)`` with ``A`` `float16_amplification`."""
        arrays = self._stored_arrays()
        if not arrays:
            return 0.0
        c = max(float(np.max(np.abs(np.asarray(a, np.float64)))) if a.size else 0.0
                for a in arrays)
        return float(self.float16_amplification * (FP16_UNIT_ROUNDOFF * c
                                                   + FP16_SUBNORMAL_ERROR))

    @property
    def float16_amplification(self) -> float:
        """``A = sup_x Σ_j |φ_j(x)|`` of the field's basis (module docstring); fields
        without one raise NotImplementedError."""
        raise NotImplementedError(f"{type(self).__name__} states no float16 amplification")


class Exact(TransferField):
    """On-the-fly exact transfer (`shfit.transport.visibility.transfer_at`) at every query.

    Its storage is the density grid it marches through.
    """

    volume: Volume
    n_bands: int = eqx.field(static=True)
    directions: int = eqx.field(static=True, default=256)
    step: float | None = eqx.field(static=True, default=None)

    def eval(self, points):
        return transfer_at(self.volume, points, self.n_bands, directions=self.directions,
                           step=self.step)

    @property
    def storage_bytes(self) -> int:
        d = self.volume.density
        return int(d.size * d.dtype.itemsize)

    @property
    def bands(self) -> int:
        return self.n_bands

    @property
    def name(self) -> str:
        return "exact_sh"


class _TrilinearGrid(TransferField):
    """What `DenseGrid` and `FoldedGrid` share: ``values`` ``(gx, gy, gz, C)`` over the
    box ``bbox_min``..``bbox_max``, trilinearly interpolated, zero outside it."""

    def eval(self, points):
        """Trilinear lookup in `compute_dtype`: the eight corners are gathered in the
        storage dtype and weighted in the points' (float32: cast on read)."""
        points = jnp.asarray(points, compute_dtype(self.values.dtype))
        return trilinear(self.values, self.bbox_min.astype(points.dtype),
                         self.bbox_max.astype(points.dtype), points)

    @property
    def float16_amplification(self) -> float:
        """1: trilinear weights are convex."""
        return 1.0

    @property
    def storage_bytes(self) -> int:
        return int(self.values.size * self.values.dtype.itemsize)


class DenseGrid(_TrilinearGrid):
    """A cell-centred grid of SH vectors over a box, trilinearly interpolated (the
    paper's baseline). ``values`` ``(gx, gy, gz, K)``; zero outside the box (no light
    is gathered outside the medium's box anyway)."""

    values: Float[Array, "gx gy gz K"]
    bbox_min: Float[Array, "3"]
    bbox_max: Float[Array, "3"]
    _stored: ClassVar[tuple[str, ...]] = ("values",)

    def __check_init__(self):
        if self.values.ndim != 4:
            raise ValueError(
                f"DenseGrid(values=...) must be (gx, gy, gz, K); got {self.values.shape}")
        K = self.values.shape[-1]
        if int(round(np.sqrt(K))) ** 2 != K:
            raise ValueError(f"DenseGrid values' last axis must be a square (L*L); got {K}")

    @property
    def bands(self) -> int:
        return int(round(np.sqrt(self.values.shape[-1])))

    @property
    def name(self) -> str:
        return "dense"

    def fold_light(self, light_sh: Float[Array, "K 3"]) -> FoldedGrid:
        """`FoldedGrid` of ``values @ light_sh`` (trilinear interpolation is linear in
        the values, so its ``eval`` is ``eval(points) @ light_sh``), in `compute_dtype`
        (module docstring)."""
        v = read(self.values)
        v = jnp.einsum("...k,kc->...c", v, jnp.asarray(light_sh).astype(v.dtype))
        return FoldedGrid(v, self.bbox_min, self.bbox_max, self.bands)


class FoldedGrid(_TrilinearGrid):
    """A `DenseGrid` with a light folded in (`DenseGrid.fold_light`): RGB ``values``
    ``(gx, gy, gz, 3)``, trilinearly interpolated, zero outside the box; ``bands`` is
    that of the grid it came from."""

    values: Float[Array, "gx gy gz 3"]
    bbox_min: Float[Array, "3"]
    bbox_max: Float[Array, "3"]
    n_bands: int = eqx.field(static=True)
    _stored: ClassVar[tuple[str, ...]] = ("values",)

    def __check_init__(self):
        if self.values.ndim != 4 or self.values.shape[-1] != 3:
            raise ValueError(
                f"FoldedGrid(values=...) must be (gx, gy, gz, 3); got {self.values.shape}")

    @property
    def bands(self) -> int:
        return self.n_bands

    @property
    def name(self) -> str:
        return "dense_folded"
