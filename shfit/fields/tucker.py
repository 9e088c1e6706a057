"""Tucker-compressed SH transfer grids (`TuckerField`), fitted from a dense grid or
straight from scattered samples.

The model (docs/design.md, transfer fields). A cell-centred grid of SH vectors
``G (g_x, g_y, g_z, K)`` over a box is held as a Tucker factorisation

    G[i, j, k, c] = s * Σ_{a,b,d,e} core[a, b, d, e] U_x[i, a] U_y[j, b] U_z[k, d] U_sh[c, e]

with a core ``(r_x, r_y, r_z, r_sh)``, factor matrices over the grid's nodes
``U_x (g_x, r_x)``, ``U_y``, ``U_z`` and over the SH coefficients ``U_sh (K, r_sh)``,
and a scalar ``s`` (a power of two, so that ``|core| <= 1``; all factors have
orthonormal columns, so ``|U| <= 1``: nothing overflows float16). Storage is
``r_x r_y r_z r_sh + g_x r_x + g_y r_y + g_z r_z + K r_sh`` values instead of
``g_x g_y g_z K``.

Evaluation. Trilinear interpolation (the `shfit.fields.base.DenseGrid` convention: nodes at
``bbox_min + (i + 0.5) h``, clamped to the edge values inside the box, zero outside)
is multilinear, and its weights factor per axis, so the trilinear value of the
decompressed grid is ``s * core ×1 u_x ×2 u_y ×3 u_z ×4 U_sh`` with ``u_x`` the
linear interpolation of two rows of ``U_x`` (likewise y, z): three gathers of two rows
and a contraction, ``r_x r_y r_z C`` multiply-adds per point for ``C`` output channels,
never the decompressed grid. `TuckerField.eval` equals ``DenseGrid(decompress()).eval``
to round-off (tests/test_tucker.py).

Folding the light (`TuckerField.fold_light`): an image reads ``eval(x) @ light_sh``
``(K, 3)``, which is the same model with ``U_sh`` replaced by ``light_sh^T U_sh``
``(3, r_sh)``: a 3-channel field. The separable contraction still costs
``r_x r_y r_z * 3`` per sample (5184 at rank 12, measured 20-50x the bare march), so by
default the light is folded into the core (``s * core ×4 light^T U_sh``, ``r_x r_y r_z
3``) and that is expanded once per render into a 3-channel grid
(`shfit.fields.base.FoldedGrid`, what a dense grid folds into too; ``O(g_x g_y g_z r_x 3)``,
0.9 ms CPU at 64^3, rank 12) and the march reads trilinear corners: the stored field is
the Tucker factors, the render's working set that folded grid (3 MB at 64^3 in
float32). A Henyey-Greenstein phase makes the light per ray (``l'(d)``, `shfit.scene.phase`):
the march then reads `TuckerGrid` (`TuckerField.render_grid`: the spatial modes
expanded, ``(g_x, g_y, g_z, r_sh)``, with ``U_sh`` kept), each ray's light is folded
into ``U_sh^T l'(d)`` ``(r_sh, 3)`` once per ray (`shfit.render.shading.LitShader`), and a
sample reads ``r_sh`` channels and contracts ``r_sh * 3`` instead of ``K`` and ``K * 3``.

Measured (experiments/bench_fields.py ``--render-floor`` at ea84fee,
``results/bench_fields_render_floor.json``; median of 9 rounds interleaved with the bare
march, wall time, process CPU time within 2% of it, float32, 2-core CPU at load 3.6-5.3;
the images equal the decompressed grid's to 3e-7 relative): render / bare march of ranks
(8,8,8,6) to (16,16,16,8) on the default scene (HG g = 0.6 and a direct sun), 96^2:
3.7-3.9x (4.9-5.1x before the per-ray fold; the dense 64-node grid 4.5x), 256^2:
2.9-3.0x (3.3-3.4x); the Disney cloud at 96^2: 3.7-3.9x (4.8-4.9x). Isotropic, no
sun: 1.71-1.75x at 96^2 (1.84-1.94x before the one-chain fold) and 1.46-1.52x at 256^2
on the default scene, 1.53-1.55x on the Disney cloud, the dense grid's folded render
(1.73x, 1.50x, 1.55x); the march alone (shader built outside the call) 1.38-1.46x, the
3-channel lookup's own cost, as the dense grid's. The issue's 1.25x is missed: the
folded lookup is a second trilinear gather beside the density's, a render's fixed costs
(the traceability check, the background) weigh at 96^2, and with a sun its 8-gather lookup
(`shfit.transport.sun.SunGrid.eval`) costs more than the field (a one-off measurement of the
default scene's march at 96^2, rank 12, load 5: 3.4x the bare march, 2.35x with that
lookup as one gather, the same image; 2.0x with no sun).

Fitting from a grid (`tucker_from_grid`). HOSVD (sequentially truncated: the leading
left singular vectors of each unfolding, mode by mode, then the core by projection) and
then weighted alternating least squares on the objective

    J = Σ_{ijk} w_{ijk} Σ_c cw_c (G[i,j,k,c] - Ĝ[i,j,k,c])^2

with node weights ``w >= 0`` (e.g. `shfit.fields.weights.point_weights` at the nodes) and
channel weights ``cw > 0`` (`shfit.fields.weights.channel_weights`). The channel weights are
a change of variables (``G' = G sqrt(cw)``, ``U_sh' = diag(sqrt(cw)) U_sh``), so each
sweep works with uniform channel weights. A sweep updates, each with the others fixed:

- each spatial factor: node row ``i`` of ``U_x`` solves an ``(r_x, r_x)`` normal system
  summed over all SH channels (its weights are row ``i``'s), all rows as one batch
  (`shfit.fields.poly.factor_batched` / `shfit.fields.poly.solve_batched`: one factor per row);
- ``U_sh``: ONE ``(r_sh, r_sh)`` normal matrix ``Ñ^T W Ñ`` shared by all ``K`` SH
  channels (``K`` right-hand sides, `shfit.fields.poly.GramFactor`);
- the core: with ``U_sh`` orthonormal the core's ``r_sh`` slices share one normal
  operator ``X -> Σ w (u_x ⊗ u_y ⊗ u_z)(u_x ⊗ u_y ⊗ u_z)^T X`` (``(r_x r_y r_z)^2``,
  4096^2 at rank 16: too big to factor every sweep), applied matrix-free as two
  multilinear products and solved for all ``r_sh`` right-hand sides at once by
  Jacobi-preconditioned conjugate gradients (`CORE_CG_ITERATIONS` per sweep, warm
  started from the last core: CG lowers the quadratic at every step).

After each factor update the factor is re-orthonormalised (QR, ``R`` absorbed into the
core: the model is unchanged). Every solve carries a *proximal ridge*
``mu ||X - X_old||^2`` with ``mu = PROX_RIDGE * trace(A) / dim`` (relative to the
system's mean diagonal): a node row with no weight keeps its value instead of becoming
singular or NaN, and since each step then minimises ``J + mu ||ΔX||^2`` it never
increases ``J``. A sweep whose ``J`` still rose (round-off, or the automatic ridge of
`shfit.fields.poly.GramFactor` on an ill-conditioned system) is rejected: ``objective`` is
non-increasing by construction, and each step is checked.

Fitting from samples (`tucker_from_samples`). The same model over a grid of
``grid_resolution`` nodes, fitted straight to scattered ``(points, values)`` with no
dense grid: each point's value is the trilinear model above, so with the other factors
fixed it is linear in each factor; ``U_x`` as a whole (``g_x r_x`` unknowns, each point
touching two node rows) solves one normal system, ``U_sh`` one ``(r_sh, r_sh)`` system
shared by all SH channels, the core one ``(r_x r_y r_z)^2`` system shared by its
``r_sh`` slices. Nodes far from every sample are pinned by a second-difference
smoothness penalty along each axis (``smoothness``, relative to the system's mean
diagonal) and the proximal ridge. Init: the first ``r`` DCT-II vectors of each axis,
``U_sh`` from the weighted PCA of the values. The sweep with the lowest weighted misfit
is returned.

float16 storage (``storage_dtype="float16"``, `shfit.fields.base`' one mechanism: the
stored attributes are named in ``_stored``, cast by
`shfit.fields.base.TransferField.astype`). Core (scaled by ``s``) and factors are
stored in float16 and evaluated in float32 (``s`` and the box stay float32). Each
stored value ``x`` becomes ``x~`` with ``|x~ - x| <= FP16_UNIT_ROUNDOFF |x| +
FP16_SUBNORMAL_ERROR`` (round to nearest: relative ``2^-11`` for normal numbers,
absolute ``2^-25`` below ``2^-14``). A decompressed value is a sum of products of five
stored values, so its error is at most the same contraction over ``|x| + δ(x)`` minus
that over ``|x|`` (about ``5 * 2^-11`` times the contraction of absolute values):
`float16_error_bound`, checked in tests/test_tucker.py.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from shfit.core.volume import trilinear
from shfit.fields.base import (
    FP16_SUBNORMAL_ERROR,
    FP16_UNIT_ROUNDOFF,
    STORAGE_DTYPES,
    DenseGrid,
    FoldedGrid,
    TransferField,
    check_storage_dtype,
    compute_dtype,
    read,
    storage_dtype_for,
)
from shfit.fields.poly import GramFactor, factor_batched, solve_batched

__all__ = [
    "TuckerField",
    "TuckerGrid",
    "tucker_from_grid",
    "tucker_from_samples",
    "grid_shape",
    "float16_error_bound",
    "check_rank",
    "STORAGE_DTYPES",
    "DEFAULT_ITERATIONS",
    "DEFAULT_SAMPLE_ITERATIONS",
    "PROX_RIDGE",
    "CORE_CG_ITERATIONS",
    "DEFAULT_SMOOTHNESS",
    "FP16_UNIT_ROUNDOFF",
    "FOLD_EXPAND_MAX_BYTES",
    "FP16_SUBNORMAL_ERROR",
]

#: Weighted ALS sweeps after HOSVD (`tucker_from_grid`).
DEFAULT_ITERATIONS = 6
#: ALS sweeps of the fit from scattered samples (`tucker_from_samples`).
DEFAULT_SAMPLE_ITERATIONS = 12
#: Proximal ridge of every ALS solve, relative to the system's mean diagonal: a bias of
#: about 1e-6 of the equilibrated diagonal (like `shfit.fields.poly.LOCAL_RIDGE`), negligible
#: against float32 fit error, and it keeps rows with zero weight at their value.
PROX_RIDGE = 1e-6
#: Second-difference penalty of the sample fit, relative to the mean diagonal of each
#: spatial factor's normal system (a node row with no sample near it follows its
#: neighbours).
DEFAULT_SMOOTHNESS = 1e-2
#: `TuckerField.fold_light` / `render_grid` expand the field into a grid for the march up
#: to this size (64 MB: 3 channels of a 256^3 grid; K = 16 channels of a 64^3 grid are
#: 16.8 MB).
FOLD_EXPAND_MAX_BYTES = 64 * 2 ** 20
#: Points per chunk of `TuckerField.eval` (static): the first contraction holds
#: ``chunk * r_y r_z C`` values.
EVAL_CHUNK = 4096
#: A rejected sweep is one whose objective rose by more than this fraction (float
#: round-off of J's sum; a rise below it is kept as equal).
_RISE_TOL = {"float32": 1e-6, "float64": 1e-13}
#: Conjugate-gradient steps of each sweep's core update (warm-started from the last
#: sweep's core, so the steps accumulate over the sweeps).
CORE_CG_ITERATIONS = 16
#: Normal systems above this size skip the eigenvalue condition estimate (O(m^3)).
_COND_MAX = 256


# --------------------------------------------------------------------------- helpers


def _axis_weights(coord, lo, hi, g):
    """Linear-interpolation rows along one axis (the `shfit.core.volume.trilinear`
    convention): node indices ``i0, i1`` ``(n,)`` and the weight ``f`` of ``i1``."""
    h = (hi - lo) / g
    u = jnp.clip((coord - lo) / h - 0.5, 0.0, g - 1)
    i0f = jnp.floor(u)
    f = u - i0f
    i0 = i0f.astype(jnp.int32)
    i1 = jnp.minimum(i0 + 1, g - 1)
    return i0, i1, f


def _interp_rows(U, i0, i1, f):
    return U[i0] * (1 - f)[:, None] + U[i1] * f[:, None]


def _mode(T, M, axis):
    """Mode-``axis`` product ``T ×_axis M``: ``M (new, old)`` replaces axis ``axis``."""
    T = jnp.moveaxis(T, axis, -1)
    T = T @ M.T
    return jnp.moveaxis(T, -1, axis)


def _multi(core, mats):
    for a, M in enumerate(mats):
        if M is not None:
            core = _mode(core, M, a)
    return core


def _qr_absorb(U, core, axis):
    """``U = Q R``: returns ``Q`` and ``core ×_axis R`` (the model is unchanged)."""
    Q, R = jnp.linalg.qr(U)
    return Q, _mode(core, R, axis)


def _pow2_scale(x):
    m = float(np.max(np.abs(np.asarray(x, np.float64)))) if x.size else 0.0
    if not m > 0 or not math.isfinite(m):
        return 1.0
    return 2.0 ** math.ceil(math.log2(m))


def grid_shape(bbox_min, bbox_max, resolution) -> tuple[int, int, int]:
    """Nodes per axis: ``resolution`` an int (nodes on the box's longest axis, the
    others in proportion, at least 2) or three ints >= 2."""
    if isinstance(resolution, int | np.integer) and not isinstance(resolution, bool):
        res = int(resolution)
        if res < 2:
            raise ValueError(f"grid_resolution={resolution!r}: expected an int >= 2 or"
                             " three ints >= 2")
        ext = np.asarray(bbox_max, np.float64) - np.asarray(bbox_min, np.float64)
        return tuple(max(2, int(round(res * e / ext.max()))) for e in ext)
    try:
        res = tuple(resolution)
    except TypeError:
        res = ()
    if len(res) != 3 or any(isinstance(r, bool) or int(r) != r or int(r) < 2 for r in res):
        raise ValueError(f"grid_resolution={resolution!r}: expected an int >= 2 or three"
                         " ints >= 2")
    return tuple(int(r) for r in res)


def check_rank(rank, shape) -> tuple[int, int, int, int]:
    """Validate a Tucker ``rank = (r_x, r_y, r_z, r_sh)`` against the grid ``shape``
    ``(g_x, g_y, g_z, K)``: four positive ints, ``r_a <= shape[a]``. Raises ValueError
    naming ``rank``."""
    try:
        r = tuple(rank)
    except TypeError:
        raise ValueError(f"rank={rank!r}: expected four positive ints [r_x, r_y, r_z, r_sh]"
                         ) from None
    if len(r) != 4 or any(isinstance(v, bool) or not isinstance(v, int | np.integer)
                          for v in r):
        raise ValueError(f"rank={rank!r}: expected four positive ints [r_x, r_y, r_z, r_sh]")
    r = tuple(int(v) for v in r)
    names = ("r_x", "r_y", "r_z", "r_sh")
    for a in range(4):
        if r[a] < 1:
            raise ValueError(f"rank={list(r)}: {names[a]} = {r[a]} must be positive")
        if r[a] > shape[a]:
            raise ValueError(f"rank={list(r)}: {names[a]} = {r[a]} exceeds the grid's"
                             f" {shape[a]} along that axis (grid shape {tuple(shape)})")
    return r


def _check_storage(storage_dtype, dt):
    """`shfit.fields.base.storage_dtype_for`: float16, or the fit's dtype (float32/64)."""
    check_storage_dtype(storage_dtype)
    return storage_dtype_for(storage_dtype, dt)


# --------------------------------------------------------------------------- the field


class TuckerField(TransferField):
    """A Tucker-compressed dense SH grid (module docstring), trilinear between nodes,
    zero outside the box.

    Attributes:
        core: ``(r_x, r_y, r_z, r_sh)`` in the storage dtype (``|core| <= 1``).
        U_x, U_y, U_z: ``(g, r)`` node factors; U_sh: ``(C, r_sh)`` channel factor
            (``C = K``, or 3 once the light is folded in).
        scale: ``()`` the core's power-of-two multiplier (float32 or float64).
        bbox_min, bbox_max: ``(3,)`` the grid's box.
        n_bands: SH bands of the transfer (static).
        cond: ``()`` largest condition number of the last ALS sweep's normal systems
            (NaN when not fitted by ALS); not stored.
        objective: ``(sweeps + 1,)`` the weighted objective after HOSVD / init and after
            each sweep (None when not fitted); not stored.
    """

    core: Array
    U_x: Array
    U_y: Array
    U_z: Array
    U_sh: Array
    scale: Array
    bbox_min: Array
    bbox_max: Array
    n_bands: int = eqx.field(static=True)
    cond: Array | None = None
    objective: Array | None = None
    _stored: ClassVar[tuple[str, ...]] = ("core", "U_x", "U_y", "U_z", "U_sh")

    def __check_init__(self):
        r = self.core.shape
        if len(r) != 4:
            raise ValueError(f"TuckerField(core=...) must be (r_x, r_y, r_z, r_sh); got {r}")
        for a, (name, U) in enumerate((("U_x", self.U_x), ("U_y", self.U_y),
                                       ("U_z", self.U_z), ("U_sh", self.U_sh))):
            if U.ndim != 2 or U.shape[1] != r[a]:
                raise ValueError(f"TuckerField({name}=...) must have {r[a]} columns (the"
                                 f" core's axis {a}); got shape {U.shape}")

    # -- shape facts
    @property
    def rank(self) -> tuple[int, int, int, int]:
        return tuple(int(v) for v in self.core.shape)

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        return (self.U_x.shape[0], self.U_y.shape[0], self.U_z.shape[0])

    @property
    def channels(self) -> int:
        return int(self.U_sh.shape[0])

    @property
    def compute_dtype(self):
        return compute_dtype(self.core.dtype)

    def float16_error_bound(self) -> float:
        """The largest entry of `float16_error_bound` (trilinear reads of the grid are
        convex, so this bounds ``eval`` too)."""
        return float(np.max(float16_error_bound(self)))

    @property
    def bands(self) -> int:
        return self.n_bands

    @property
    def name(self) -> str:
        return "tucker"

    @property
    def storage_bytes(self) -> int:
        """Core, factors (in their stored dtype), the scale and the box."""
        return int(sum(a.size * a.dtype.itemsize for a in (
            self.core, self.U_x, self.U_y, self.U_z, self.U_sh, self.scale,
            self.bbox_min, self.bbox_max)))

    # -- evaluation
    def _core_channels(self, dt):
        """``s * core ×4 U_sh`` ``(r_x, r_y, r_z, C)`` in ``dt``."""
        return jnp.asarray(self.scale, dt) * jnp.einsum(
            "abde,ce->abdc", self.core.astype(dt), self.U_sh.astype(dt))

    def _eval_chunk(self, p, Cf, dt):
        lo, hi = self.bbox_min.astype(dt), self.bbox_max.astype(dt)
        rows = []
        for a, U in enumerate((self.U_x, self.U_y, self.U_z)):
            i0, i1, f = _axis_weights(p[:, a], lo[a], hi[a], U.shape[0])
            rows.append(_interp_rows(U.astype(dt), i0, i1, f))
        rx, ry, rz, C = Cf.shape
        t = (rows[0] @ Cf.reshape(rx, ry * rz * C)).reshape(-1, ry, rz * C)
        t = jnp.einsum("nb,nbm->nm", rows[1], t).reshape(-1, rz, C)
        out = jnp.einsum("nd,ndc->nc", rows[2], t)
        inside = jnp.all((p >= lo) & (p <= hi), axis=-1)
        return jnp.where(inside[:, None], out, jnp.zeros((), dt))

    def eval(self, points: Float[ArrayLike, "n 3"]) -> Float[Array, "n C"]:
        """Trilinear value of the decompressed grid at ``points`` ``(n, 3)``, by the
        separable contraction: ``(n, C)`` in `compute_dtype` (float32 for float16
        storage; float64 when stored in float64)."""
        dt = self.compute_dtype
        p = jnp.asarray(points, dt)
        lead = p.shape[:-1]
        p = p.reshape(-1, 3)
        Cf = self._core_channels(dt)
        n = p.shape[0]
        if n <= EVAL_CHUNK:
            out = self._eval_chunk(p, Cf, dt)
        else:
            n_ch = -(-n // EVAL_CHUNK)
            pad = n_ch * EVAL_CHUNK - n
            pp = jnp.concatenate([p, jnp.broadcast_to(p[:1], (pad, 3))]) if pad else p
            out = jax.lax.map(lambda q: self._eval_chunk(q, Cf, dt),
                              pp.reshape(n_ch, EVAL_CHUNK, 3))
            out = out.reshape(n_ch * EVAL_CHUNK, -1)[:n]
        return out.reshape(lead + (out.shape[-1],))

    def decompress(self, dtype=None) -> Float[Array, "gx gy gz C"]:
        """The full grid ``(g_x, g_y, g_z, C)`` (in `compute_dtype` unless ``dtype``)."""
        dt = self.compute_dtype if dtype is None else jnp.dtype(dtype)
        U = [u.astype(dt) for u in (self.U_x, self.U_y, self.U_z, self.U_sh)]
        return jnp.asarray(self.scale, dt) * _multi(self.core.astype(dt), U)

    def fold_light(self, light_sh: Float[ArrayLike, "K 3"], *, expand: bool | None = None
                   ) -> TuckerField | FoldedGrid:
        """The field with the light folded in, whose ``eval`` gives RGB
        ``eval(x) @ light_sh`` ``(n, 3)``: ``U_sh`` becomes ``light_sh^T U_sh``
        ``(3, r_sh)`` (in `compute_dtype`). With ``expand`` (the default when the
        3-channel grid takes at most `FOLD_EXPAND_MAX_BYTES`) that 3-channel Tucker field
        is decompressed into a `shfit.fields.base.FoldedGrid` ``(g_x, g_y, g_z, 3)``: the render
        then reads 8 trilinear corners of 3 channels per sample, as a folded dense grid
        does, instead of ``r_x r_y r_z * 3`` multiply-adds (the stored field stays the
        Tucker factors; the expanded grid is a render-time working set, built in
        ``O(g_x g_y g_z r_z 3)``)."""
        dt = self.compute_dtype
        light = jnp.asarray(light_sh, dt)
        if light.ndim != 2 or light.shape[0] != self.U_sh.shape[0]:
            raise ValueError(f"TuckerField.fold_light: light_sh must be ({self.U_sh.shape[0]},"
                             f" 3); got {light.shape}")
        if expand is None:
            expand = 3 * int(np.prod(self.grid_shape)) * jnp.dtype(dt).itemsize \
                <= FOLD_EXPAND_MAX_BYTES
        if not expand:
            return _fold_jit(self, light)
        return FoldedGrid(_fold_expand_jit(self, light), self.bbox_min.astype(dt),
                          self.bbox_max.astype(dt), self.n_bands)

    def render_grid(self) -> TuckerGrid | DenseGrid | None:
        """What the fused march reads when the light cannot be folded in before the march
        (transfer images, a HG phase: `shfit.render.shading.make_shader`): with ``r_sh < C`` the
        spatially decompressed `TuckerGrid` ``(g_x, g_y, g_z, r_sh)`` and ``U_sh`` (a HG
        phase's per-ray light is folded into ``U_sh`` once per ray, so a sample reads
        ``r_sh`` channels, not ``K``), else the decompressed `shfit.fields.base.DenseGrid`
        ``(g_x, g_y, g_z, K)``; None when it would exceed `FOLD_EXPAND_MAX_BYTES` (then
        the march evaluates the factors)."""
        dt = self.compute_dtype
        r_sh = self.rank[3]
        keep_factor = r_sh < self.channels
        if (r_sh if keep_factor else self.channels) * int(np.prod(self.grid_shape)) \
                * jnp.dtype(dt).itemsize > FOLD_EXPAND_MAX_BYTES:
            return None
        lo, hi = self.bbox_min.astype(dt), self.bbox_max.astype(dt)
        if keep_factor:
            return TuckerGrid(_spatial_jit(self), self.U_sh.astype(dt), lo, hi, self.n_bands)
        return DenseGrid(_decompress_jit(self), lo, hi)


class TuckerGrid(TransferField):
    """A `TuckerField` decompressed along its spatial modes only: ``values (g_x, g_y,
    g_z, r_sh) = s * core ×1 U_x ×2 U_y ×3 U_z`` and the SH factor ``U_sh (C, r_sh)``, so
    ``eval(x) = trilinear(values)(x) @ U_sh^T`` (trilinear interpolation is linear in the
    values: equal to the decompressed grid's trilinear value to round-off). A render-time
    working set (`TuckerField.render_grid`), in `compute_dtype`: a light ``l (C, 3)``,
    one per render or one per ray (a HG phase, `shfit.render.shading.LitShader`), folds into
    ``U_sh^T l`` ``(r_sh, 3)``, and a march sample then reads the ``r_sh`` channels of
    8 corners and contracts ``r_sh * 3``, never ``C``."""

    values: Array
    U_sh: Array
    bbox_min: Array
    bbox_max: Array
    n_bands: int = eqx.field(static=True)
    _stored: ClassVar[tuple[str, ...]] = ("values", "U_sh")

    def __check_init__(self):
        if self.values.ndim != 4 or self.U_sh.ndim != 2 \
                or self.U_sh.shape[1] != self.values.shape[3]:
            raise ValueError(f"TuckerGrid: values must be (g_x, g_y, g_z, r_sh) and U_sh"
                             f" (C, r_sh); got {self.values.shape}, {self.U_sh.shape}")

    def lookup(self, points):
        """``(n, r_sh)`` trilinear values of ``values`` at ``points``."""
        points = jnp.asarray(points, compute_dtype(self.values.dtype))
        return trilinear(read(self.values), self.bbox_min.astype(points.dtype),
                         self.bbox_max.astype(points.dtype), points)

    def eval(self, points):
        v = self.lookup(points)
        return v @ read(self.U_sh, v.dtype).T

    def fold_light(self, light_sh: Float[ArrayLike, "C 3"]) -> FoldedGrid:
        """`shfit.fields.base.FoldedGrid` of ``values @ (U_sh^T light_sh)``."""
        v = read(self.values)
        light = jnp.asarray(light_sh, v.dtype)
        if light.ndim != 2 or light.shape[0] != self.U_sh.shape[0]:
            raise ValueError(f"TuckerGrid.fold_light: light_sh must be ({self.U_sh.shape[0]},"
                             f" 3); got {light.shape}")
        return FoldedGrid(v @ (read(self.U_sh, v.dtype).T @ light), self.bbox_min,
                          self.bbox_max, self.n_bands)

    @property
    def bands(self) -> int:
        return self.n_bands

    @property
    def name(self) -> str:
        return "tucker_grid"

    @property
    def storage_bytes(self) -> int:
        return int(sum(a.size * a.dtype.itemsize for a in (self.values, self.U_sh)))


@eqx.filter_jit
def _fold_jit(field: TuckerField, light):
    U_sh = light.T @ field.U_sh.astype(light.dtype)
    return eqx.tree_at(lambda f: f.U_sh, field, U_sh)


@eqx.filter_jit
def _decompress_jit(field: TuckerField):
    return field.decompress()


def _expand_spatial(C, field, dt):
    """``C ×3 U_z ×2 U_y ×1 U_x`` for ``C (r_x, r_y, r_z, c)``, one jitted einsum chain
    (the last, largest product a plain matmul over ``r_x``: about 4x less time than
    `_multi`'s transposes at 64^3, measured on the 2-core CPU)."""
    C = jnp.einsum("abde,kd->abke", C, field.U_z.astype(dt))
    C = jnp.einsum("abke,jb->ajke", C, field.U_y.astype(dt))
    return jnp.einsum("ajke,ia->ijke", C, field.U_x.astype(dt))


@eqx.filter_jit
def _spatial_jit(field: TuckerField):
    """``s * core ×1 U_x ×2 U_y ×3 U_z`` ``(g_x, g_y, g_z, r_sh)`` (`TuckerGrid`)."""
    dt = field.compute_dtype
    return _expand_spatial(jnp.asarray(field.scale, dt) * field.core.astype(dt), field, dt)


@eqx.filter_jit
def _fold_expand_jit(field: TuckerField, light):
    """The light folded into the core first, ``s * core ×4 (light^T U_sh)`` ``(r_x, r_y,
    r_z, 3)``, then expanded to the ``(g_x, g_y, g_z, 3)`` grid: ``O(g_x g_y g_z r_x 3)``."""
    dt = light.dtype
    C = jnp.asarray(field.scale, dt) * jnp.einsum(
        "abde,ke,kc->abdc", field.core.astype(dt), field.U_sh.astype(dt), light)
    return _expand_spatial(C, field, dt)


def float16_error_bound(field: TuckerField) -> np.ndarray:
    """Elementwise bound ``(g_x, g_y, g_z, C)`` (float64 numpy) on
    ``|field.astype("float16").decompress() - field.decompress()|`` in exact arithmetic:
    each stored value moves by at most ``δ(x) = FP16_UNIT_ROUNDOFF |x| +
    FP16_SUBNORMAL_ERROR``, so a sum of products of five stored values moves by at most
    the contraction of ``|x| + δ(x)`` minus that of ``|x|`` (times ``|scale|``)."""
    arrs = [np.asarray(a, np.float64) for a in (field.core, field.U_x, field.U_y, field.U_z,
                                                field.U_sh)]
    absd = [np.abs(a) for a in arrs]
    infl = [a + FP16_UNIT_ROUNDOFF * a + FP16_SUBNORMAL_ERROR for a in absd]

    def contract(c, ux, uy, uz, us):
        return np.einsum("abde,ia,jb,kd,ce->ijkc", c, ux, uy, uz, us, optimize=True)

    s = abs(float(field.scale))
    return s * (contract(*infl) - contract(*absd))


# --------------------------------------------------------------------------- fit from a grid


def _check_grid(grid):
    G = jnp.asarray(grid)
    if not jnp.issubdtype(G.dtype, jnp.floating):
        G = G.astype(jnp.float32)
    if G.ndim != 4:
        raise ValueError(f"tucker_from_grid: grid must be (g_x, g_y, g_z, K); got {G.shape}")
    K = G.shape[-1]
    if int(round(math.sqrt(K))) ** 2 != K:
        raise ValueError(f"tucker_from_grid: grid's last axis must be L*L SH coefficients;"
                         f" got {K}")
    bad = int(jnp.sum(~jnp.isfinite(G)))
    if bad:
        raise ValueError(f"tucker_from_grid: grid holds {bad} NaN/Inf values")
    return G


def _check_box(box, dt, who):
    try:
        lo, hi = box
    except (TypeError, ValueError):
        raise ValueError(f"{who}: box must be (bbox_min, bbox_max); got {box!r}") from None
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo))
                                                    and np.all(np.isfinite(hi))
                                                    and np.all(lo < hi)):
        raise ValueError(f"{who}: box must be two finite 3-vectors with bbox_min < bbox_max;"
                         f" got {lo.tolist()}, {hi.tolist()}")
    return jnp.asarray(lo, dt), jnp.asarray(hi, dt)


def _check_weights(weights, shape, dt, who, name="weights"):
    if weights is None:
        return jnp.ones(shape, dt)
    w = jnp.asarray(weights, dt)
    if w.shape != tuple(shape):
        if w.size == int(np.prod(shape)):
            w = w.reshape(shape)
        else:
            raise ValueError(f"{who}: {name} must have shape {tuple(shape)}; got {w.shape}")
    bad = int(jnp.sum(~jnp.isfinite(w)))
    if bad:
        raise ValueError(f"{who}: {name} holds {bad} NaN/Inf values; expected finite >= 0")
    if float(jnp.min(w)) < 0:
        raise ValueError(f"{who}: {name} must be >= 0; min is {float(jnp.min(w))}")
    if not float(jnp.max(w)) > 0:
        raise ValueError(f"{who}: {name} are all zero: nothing to fit")
    return w / jnp.mean(w)


def _check_channel_weights(cw, K, dt, who):
    if cw is None:
        return jnp.ones((K,), dt)
    c = jnp.asarray(cw, dt)
    if c.shape != (K,):
        raise ValueError(f"{who}: channel_weights must have shape ({K},); got {c.shape}")
    if not bool(jnp.all(jnp.isfinite(c))) or not float(jnp.min(c)) > 0:
        raise ValueError(f"{who}: channel_weights must be finite and > 0 (floor them, as"
                         f" channel_weights does); got min {float(jnp.min(c))}")
    return c / jnp.mean(c)


@functools.partial(jax.jit, static_argnames=("rank",))
def _hosvd(G, rank):
    """Sequentially truncated HOSVD (Vannieuwenhoven, Vandebril & Meerbergen 2012): mode
    by mode, the SH mode first (it compresses most), the leading eigenvectors of the
    unfolding's Gram ``X X^T`` of the tensor already projected on the earlier modes;
    the last projection is the core. Exact on a tensor of multilinear rank <= ``rank``;
    costs ``O(g_x g_y g_z K r_sh)`` for the first mode and less for the rest."""
    Us = [None] * 4
    T = G
    for a in (3, 0, 1, 2):
        X = jnp.moveaxis(T, a, 0).reshape(T.shape[a], -1)
        _, V = jnp.linalg.eigh(X @ X.T)
        U = V[:, ::-1][:, :rank[a]]
        Us[a] = U
        T = _mode(T, U.T, a)
    return T, Us


def _prox_solve(A, B, X_old, ridge):
    """``(A + mu I) X = B + mu X_old`` by one `GramFactor` (``mu = ridge * trace(A)/m``,
    floored at the dtype's tiny): returns ``X`` and ``cond`` of ``A + mu I``."""
    m = A.shape[-1]
    dt = A.dtype
    mu = ridge * jnp.trace(A) / m + jnp.finfo(dt).tiny
    Ar = A + mu * jnp.eye(m, dtype=dt)
    gram = GramFactor.factor(Ar, estimate_cond=m <= _COND_MAX)
    return gram.solve(B + mu * X_old), gram.cond


def _prox_solve_rows(A, B, X_old, ridge):
    """Batched rows: ``A (g, r, r)``, ``B (g, r)``, one factor per row; ``mu`` is
    relative to the mean diagonal over all rows (a row of zero weight keeps its value)."""
    g, r, _ = A.shape
    dt = A.dtype
    mu = ridge * jnp.trace(A, axis1=1, axis2=2).mean() / r + jnp.finfo(dt).tiny
    Ar = A + mu * jnp.eye(r, dtype=dt)[None]
    fac = factor_batched(Ar)
    X = solve_batched(fac, (B + mu * X_old)[..., None])[..., 0]
    return X, jnp.max(fac.cond)


def _pcg(apply, diag, B, X0, iters):
    """Jacobi-preconditioned conjugate gradients on ``A X = B`` for every column of
    ``B`` ``(m, R)`` at once (``A`` SPD, given as ``apply``), from ``X0``, ``iters``
    steps. Each iterate lowers the quadratic ``X^T A X / 2 - B^T X`` (CG minimises it
    over a growing Krylov space), so a warm start never gets worse."""
    dt = B.dtype
    tiny = jnp.finfo(dt).tiny
    R = B - apply(X0)
    Zr = R / diag[:, None]
    P = Zr
    rz = jnp.sum(R * Zr, 0)

    def body(_, st):
        X, R, P, rz = st
        AP = apply(P)
        pap = jnp.sum(P * AP, 0)
        alpha = jnp.where(pap > tiny, rz / jnp.where(pap > tiny, pap, 1.0), 0.0)
        X = X + alpha * P
        R = R - alpha * AP
        Zr = R / diag[:, None]
        rz_new = jnp.sum(R * Zr, 0)
        beta = jnp.where(rz > tiny, rz_new / jnp.where(rz > tiny, rz, 1.0), 0.0)
        return X, R, Zr + beta * P, rz_new

    X, *_ = jax.lax.fori_loop(0, iters, body, (X0, R, P, rz))
    return X


def _objective(G, w, core, Us):
    R = G - _multi(core, Us)
    return jnp.sum(w[..., None] * R * R)


def _core_update(w, Z, Us, core, ridge):
    """The core's proximal weighted least squares (module docstring) by `_pcg`."""
    shape = core.shape
    R = shape[3]
    Ut = [U.T for U in Us]

    def apply_raw(X):
        Y = _multi(X.reshape(shape), Us)
        return _multi(w[..., None] * Y, Ut).reshape(-1, R)

    diag = _multi(w, [U.T * U.T for U in Us]).reshape(-1)
    mu = ridge * jnp.mean(diag) + jnp.finfo(w.dtype).tiny
    B = _multi(w[..., None] * Z, Ut).reshape(-1, R) + mu * core.reshape(-1, R)
    X = _pcg(lambda X: apply_raw(X) + mu * X, diag + mu, B, core.reshape(-1, R),
             CORE_CG_ITERATIONS)
    return X.reshape(shape)


@functools.partial(jax.jit, static_argnames=("iterations",))
def _als_grid_jit(G, w, core, Ux, Uy, Uz, Ush, ridge, iterations):
    """Weighted ALS sweeps (module docstring) on the channel-transformed grid ``G``
    (uniform channel weights). Returns the factors, the objective history and the
    last accepted sweep's largest condition number."""
    dt = G.dtype
    rise = _RISE_TOL.get(jnp.dtype(dt).name, 1e-6)

    def sweep(state, _):
        core, Ux, Uy, Uz, Ush, J_old, cond_old = state
        Us = [Ux, Uy, Uz]
        conds = []
        Z = _mode(G, Ush.T, 3)  # (gx, gy, gz, rsh): G projected on U_sh's columns
        for a in range(3):
            # N: the model with every factor but axis a applied, axis a left on the core
            others = [None if b == a else Us[b] for b in range(3)]
            N = _multi(core, others)  # (.. r_a at axis a .., rsh)
            Na = jnp.moveaxis(N, a, 0)  # (r_a, g.., g.., rsh)
            Za = jnp.moveaxis(Z, a, 0)  # (g_a, g.., g.., rsh)
            wa = jnp.moveaxis(w, a, 0)  # (g_a, g.., g..)
            A = jnp.einsum("ijk,ajke,bjke->iab", wa, Na, Na)
            B = jnp.einsum("ijk,ijke,ajke->ia", wa, Za, Na)
            U_new, c = _prox_solve_rows(A, B, Us[a], ridge)
            conds.append(c)
            Us[a], core = _qr_absorb(U_new, core, a)
        # U_sh: one (rsh, rsh) normal matrix shared by all K channels
        Nt = _multi(core, Us)  # (gx, gy, gz, rsh)
        A = jnp.einsum("ijk,ijke,ijkf->ef", w, Nt, Nt)
        B = jnp.einsum("ijk,ijke,ijkc->ec", w, Nt, G)
        Ush_T, c = _prox_solve(A, B, Ush.T, ridge)
        conds.append(c)
        Ush, core = _qr_absorb(Ush_T.T, core, 3)
        # core: one normal operator shared by its rsh slices (U_sh orthonormal),
        # ``X -> (w ⊙ (X ×123 U)) ×123 U^T``, by warm-started PCG
        Z = _mode(G, Ush.T, 3)
        core = _core_update(w, Z, Us, core, ridge)
        J = _objective(G, w, core, Us + [Ush])
        accept = J <= J_old * (1 + rise)
        cond = jnp.nanmax(jnp.stack(conds))
        new = (core, *Us, Ush, J, cond)
        old = state
        out = jax.tree.map(lambda n, o: jnp.where(accept, n, o), new, old)
        return out, out[5]

    J0 = _objective(G, w, core, [Ux, Uy, Uz, Ush])
    init = (core, Ux, Uy, Uz, Ush, J0, jnp.full((), jnp.nan, dt))
    final, Js = jax.lax.scan(sweep, init, None, length=iterations)
    core, Ux, Uy, Uz, Ush, _, cond = final
    return core, Ux, Uy, Uz, Ush, jnp.concatenate([J0[None], Js]), cond


def _finish(core, Us, cw_sqrt, lo, hi, bands, storage, cond, objective):
    """Undo the channel transform, re-orthonormalise every factor, scale the core to
    ``|core| <= 1`` by a power of two and cast to the storage dtype."""
    Us = list(Us)
    Us[3] = Us[3] / cw_sqrt[:, None]
    for a in range(4):
        Us[a], core = _qr_absorb(Us[a], core, a)
    s = _pow2_scale(core)
    dt = core.dtype
    core = core / s
    st = storage if storage is not None else dt
    return TuckerField(core.astype(st), *(U.astype(st) for U in Us),
                       jnp.asarray(s, compute_dtype(dt)), lo, hi, bands,
                       cond=cond, objective=objective)


def tucker_from_grid(grid: Float[ArrayLike, "gx gy gz K"], box, rank: Sequence[int], *,
                     weights: Float[ArrayLike, "gx gy gz"] | None = None,
                     channel_weights: Float[ArrayLike, " K"] | None = None,
                     iterations: int = DEFAULT_ITERATIONS,
                     storage_dtype: str = "float32",
                     ridge: float = PROX_RIDGE) -> TuckerField:
    """Tucker factorisation of a dense SH grid: HOSVD, then ``iterations`` sweeps of
    weighted ALS (module docstring).

    Args:
        grid: ``(g_x, g_y, g_z, K)`` cell-centred SH grid (e.g.
            `shfit.fields.dense.dense_grid_sweep`); its dtype is the fit's.
        box: ``(bbox_min, bbox_max)`` of the grid.
        rank: ``(r_x, r_y, r_z, r_sh)``, each in ``1..`` the grid's size on that axis.
        weights: ``(g_x, g_y, g_z)`` node weights ``>= 0``, not all zero (default 1);
            normalised to mean 1.
        channel_weights: ``(K,)`` weights ``> 0`` per SH coefficient (default 1).
        iterations: ALS sweeps (0: HOSVD only). With no weights and uniform channel
            weights a sweep is the unweighted refinement (HOOI-like).
        storage_dtype: ``"float32"`` or ``"float16"`` (evaluated in float32). A float64
            grid with ``"float32"`` keeps float64.
        ridge: proximal ridge of every solve, relative (`PROX_RIDGE`).

    Returns:
        A `TuckerField` with ``objective`` (the weighted objective after HOSVD and after
        each sweep, non-increasing) and ``cond``.
    """
    G = _check_grid(grid)
    dt = G.dtype
    st = _check_storage(storage_dtype, dt)
    rank = check_rank(rank, G.shape)
    if not isinstance(iterations, int | np.integer) or iterations < 0:
        raise ValueError(f"tucker_from_grid: iterations={iterations!r}: expected an int >= 0")
    ridge = float(ridge)
    if not (math.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"tucker_from_grid: ridge={ridge}: expected a finite value >= 0")
    lo, hi = _check_box(box, dt, "tucker_from_grid")
    w = _check_weights(weights, G.shape[:3], dt, "tucker_from_grid")
    cw = _check_channel_weights(channel_weights, G.shape[3], dt, "tucker_from_grid")
    cws = jnp.sqrt(cw)
    Gt = G * cws
    core, Us = _hosvd(Gt, tuple(rank))
    if iterations:
        core, Ux, Uy, Uz, Ush, objective, cond = _als_grid_jit(
            Gt, w, core, *Us, jnp.asarray(ridge, dt), iterations=int(iterations))
        Us = [Ux, Uy, Uz, Ush]
    else:
        objective = _objective(Gt, w, core, Us)[None]
        cond = jnp.full((), jnp.nan, dt)
    bands = int(round(math.sqrt(G.shape[3])))
    return _finish(core, Us, cws, lo, hi, bands, st, cond, objective)


# --------------------------------------------------------------------------- fit from samples


def _dct_basis(g, r, dt):
    """First ``r`` orthonormal DCT-II vectors over ``g`` nodes, ``(g, r)``."""
    i = np.arange(g) + 0.5
    k = np.arange(r)
    B = np.cos(np.pi * np.outer(i, k) / g)
    B /= np.linalg.norm(B, axis=0, keepdims=True)
    return jnp.asarray(B, dt)


def _second_difference(g, dt):
    """``D^T D`` ``(g, g)`` of the second-difference operator (zero for g < 3)."""
    if g < 3:
        return jnp.zeros((g, g), dt)
    D = np.zeros((g - 2, g))
    for i in range(g - 2):
        D[i, i:i + 3] = (1.0, -2.0, 1.0)
    return jnp.asarray(D.T @ D, dt)


def _sample_rows(points, lo, hi, shape):
    return [_axis_weights(points[:, a], lo[a], hi[a], shape[a]) for a in range(3)]


def _interp_all(Us, idx):
    return [_interp_rows(Us[a], *idx[a]) for a in range(3)]


def _samples_misfit(Y, w, core, Us, Ush, idx):
    rows = _interp_all(Us, idx)
    pred = jnp.einsum("abde,na,nb,nd,ce->nc", core, *rows, Ush)
    R = Y - pred
    return jnp.sum(w[:, None] * R * R)


@functools.partial(jax.jit, static_argnames=("iterations",))
def _als_samples_jit(Y, w, idx, core, Ux, Uy, Uz, Ush, ridge, smooth, DtD, iterations):
    dt = Y.dtype

    def sweep(state, _):
        core, Ux, Uy, Uz, Ush, best, J_best = state
        Us = [Ux, Uy, Uz]
        Z = Y @ Ush  # (n, rsh): values projected on U_sh's columns (orthonormal)
        for a in range(3):
            rows = _interp_all(Us, idx)
            others = [rows[b] for b in range(3) if b != a]
            # N_p[r_a, e]: the core with the two other axes' interpolated rows applied
            sub = "abde"
            ax = sub[a]
            rest = [sub[b] for b in range(3) if b != a]
            N = jnp.einsum(f"abde,n{rest[0]},n{rest[1]}->n{ax}e", core, *others)
            L = jnp.einsum("n,nae,nbe->nab", w, N, N)  # (n, r, r)
            i0, i1, f = idx[a]
            I = jnp.stack([i0, i1], 1)  # (n, 2)
            c = jnp.stack([1 - f, f], 1)  # (n, 2)
            g, r = Us[a].shape
            A = jnp.zeros((g, g, r, r), dt).at[I[:, :, None], I[:, None, :]].add(
                c[:, :, None, None, None] * c[:, None, :, None, None] * L[:, None, None])
            A = A.transpose(0, 2, 1, 3).reshape(g * r, g * r)
            b = jnp.einsum("n,nae,ne->na", w, N, Z)  # (n, r)
            B = jnp.zeros((g, r), dt).at[I].add(c[:, :, None] * b[:, None, :]).reshape(-1, 1)
            lam = smooth * jnp.trace(A) / (g * r)
            A = A + lam * jnp.kron(DtD[a], jnp.eye(r, dtype=dt))
            U_new, _ = _prox_solve(A, B, Us[a].reshape(-1, 1), ridge)
            Us[a], core = _qr_absorb(U_new.reshape(g, r), core, a)
        rows = _interp_all(Us, idx)
        # U_sh: one (rsh, rsh) matrix shared by all K channels
        Nt = jnp.einsum("abde,na,nb,nd->ne", core, *rows)
        A = jnp.einsum("n,ne,nf->ef", w, Nt, Nt)
        B = jnp.einsum("n,ne,nc->ec", w, Nt, Y)
        Ush_T, _ = _prox_solve(A, B, Ush.T, ridge)
        Ush, core = _qr_absorb(Ush_T.T, core, 3)
        # core: one (rx ry rz)^2 matrix shared by its rsh slices
        core = _core_update_samples(w, Y @ Ush, rows, core, ridge, CORE_CG_ITERATIONS)
        J = _samples_misfit(Y, w, core, Us, Ush, idx)
        better = J < J_best
        new = (core, *Us, Ush)
        best = jax.tree.map(lambda x, y: jnp.where(better, x, y), new, best)
        J_best = jnp.where(better, J, J_best)
        return (core, *Us, Ush, best, J_best), J

    J0 = _samples_misfit(Y, w, core, [Ux, Uy, Uz], Ush, idx)
    st0 = (core, Ux, Uy, Uz, Ush)
    final, Js = jax.lax.scan(sweep, (*st0, st0, J0), None, length=iterations)
    best = final[5]
    return (*best, jnp.concatenate([J0[None], Js]))


def _core_update_samples(w, Z, rows, core, ridge, iters):
    """The core's proximal weighted least squares over the samples by `_pcg`: the
    operator ``X -> Φ^T W Φ X`` with ``Φ`` the rows ``u_x ⊗ u_y ⊗ u_z`` per sample
    (never formed), shared by the core's ``r_sh`` slices."""
    shape = core.shape
    R = shape[3]

    def apply_raw(X):
        pred = jnp.einsum("abde,na,nb,nd->ne", X.reshape(shape), *rows)
        return jnp.einsum("n,ne,na,nb,nd->abde", w, pred, *rows).reshape(-1, R)

    diag = jnp.einsum("n,na,nb,nd->abd", w, *(r * r for r in rows)).reshape(-1)
    mu = ridge * jnp.mean(diag) + jnp.finfo(w.dtype).tiny
    B = jnp.einsum("n,ne,na,nb,nd->abde", w, Z, *rows).reshape(-1, R) + mu * core.reshape(-1, R)
    X = _pcg(lambda X: apply_raw(X) + mu * X, diag + mu, B, core.reshape(-1, R), iters)
    return X.reshape(shape)


@functools.partial(jax.jit, static_argnames=("iters",))
def _init_core_samples(Y, w, idx, Us, Ush, ridge, iters):
    rows = _interp_all(Us, idx)
    core = jnp.zeros(tuple(U.shape[1] for U in Us) + (Ush.shape[1],), Y.dtype)
    return _core_update_samples(w, Y @ Ush, rows, core, ridge, iters)


def tucker_from_samples(points: Float[ArrayLike, "n 3"], values: Float[ArrayLike, "n K"],
                        rank: Sequence[int], grid_resolution, box, *,
                        weights: Float[ArrayLike, " n"] | None = None,
                        channel_weights: Float[ArrayLike, " K"] | None = None,
                        iterations: int = DEFAULT_SAMPLE_ITERATIONS,
                        smoothness: float = DEFAULT_SMOOTHNESS,
                        storage_dtype: str = "float32",
                        ridge: float = PROX_RIDGE) -> TuckerField:
    """A `TuckerField` fitted straight to scattered SH samples (no dense grid): weighted
    ALS over the sample points with trilinear weights (module docstring).

    Args:
        points: ``(n, 3)`` sample positions (those outside ``box`` are ignored: the
            field is zero there). values: ``(n, K)`` SH transfer vectors.
        rank: ``(r_x, r_y, r_z, r_sh)``; grid_resolution: nodes on the box's longest
            axis (int, others in proportion) or ``(g_x, g_y, g_z)`` (`grid_shape`).
        box: ``(bbox_min, bbox_max)``.
        weights: ``(n,)`` point weights ``>= 0`` (default 1); channel_weights: ``(K,)``
            ``> 0`` (default 1).
        iterations: ALS sweeps; smoothness: second-difference penalty, relative
            (`DEFAULT_SMOOTHNESS`); storage_dtype, ridge: as `tucker_from_grid`.

    Returns:
        The sweep with the lowest weighted misfit; ``objective`` holds the misfit after
        init and after each sweep.
    """
    p = jnp.asarray(points)
    if not jnp.issubdtype(p.dtype, jnp.floating):
        p = p.astype(jnp.float32)
    dt = p.dtype
    who = "tucker_from_samples"
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"{who}: points must be (n, 3) with n >= 1; got {p.shape}")
    Y = jnp.asarray(values, dt)
    if Y.ndim != 2 or Y.shape[0] != p.shape[0]:
        raise ValueError(f"{who}: values must be (n, K) with n = {p.shape[0]}; got {Y.shape}")
    K = Y.shape[1]
    if int(round(math.sqrt(K))) ** 2 != K:
        raise ValueError(f"{who}: values' last axis must be L*L SH coefficients; got {K}")
    for name, a in (("points", p), ("values", Y)):
        bad = int(jnp.sum(~jnp.isfinite(a)))
        if bad:
            raise ValueError(f"{who}: {name} holds {bad} NaN/Inf values")
    st = _check_storage(storage_dtype, dt)
    lo, hi = _check_box(box, dt, who)
    shape = grid_shape(np.asarray(lo), np.asarray(hi), grid_resolution)
    rank = check_rank(rank, shape + (K,))
    w = _check_weights(weights, (p.shape[0],), dt, who)
    inside = jnp.all((p >= lo) & (p <= hi), axis=-1)
    w = jnp.where(inside, w, 0.0)
    if not float(jnp.max(w)) > 0:
        raise ValueError(f"{who}: no sample with positive weight lies inside the box")
    cw = _check_channel_weights(channel_weights, K, dt, who)
    for name, v in (("smoothness", smoothness), ("ridge", ridge)):
        if not (math.isfinite(float(v)) and float(v) >= 0):
            raise ValueError(f"{who}: {name}={v}: expected a finite value >= 0")
    if not isinstance(iterations, int | np.integer) or iterations < 0:
        raise ValueError(f"{who}: iterations={iterations!r}: expected an int >= 0")
    cws = jnp.sqrt(cw)
    Yt = Y * cws
    idx = _sample_rows(p, lo, hi, shape)
    Us = [_dct_basis(shape[a], rank[a], dt) for a in range(3)]
    _, _, Vt = jnp.linalg.svd(Yt * jnp.sqrt(w)[:, None], full_matrices=False)
    Ush = Vt[:rank[3]].T  # (K, rsh), orthonormal
    ridge_a = jnp.asarray(float(ridge), dt)
    core = _init_core_samples(Yt, w, idx, Us, Ush, ridge_a, iters=4 * CORE_CG_ITERATIONS)
    DtD = tuple(_second_difference(g, dt) for g in shape)
    if iterations:
        core, Ux, Uy, Uz, Ush, objective = _als_samples_jit(
            Yt, w, idx, core, *Us, Ush, ridge_a, jnp.asarray(float(smoothness), dt), DtD,
            iterations=int(iterations))
        Us = [Ux, Uy, Uz]
    else:
        objective = _samples_misfit(Yt, w, core, Us, Ush, idx)[None]
    bands = int(round(math.sqrt(K)))
    return _finish(core, Us + [Ush], cws, lo, hi, bands, st, jnp.full((), jnp.nan, dt),
                   objective)
