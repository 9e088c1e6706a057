"""The Tucker field: `TuckerField` (the factors, their trilinear evaluation without the
decompressed grid, the light folded in) and `TuckerGrid` (its spatial modes expanded for
the march).

Evaluation. Trilinear interpolation (the `shfit.fields.base.DenseGrid` convention: nodes
at ``bbox_min + (i + 0.5) h``, clamped to the edge values inside the box, zero outside)
is multilinear, and its weights factor per axis, so the trilinear value of the
decompressed grid is ``s * core ×1 u_x ×2 u_y ×3 u_z ×4 U_sh`` with ``u_x`` the
linear interpolation of two rows of ``U_x`` (likewise y, z): three gathers of two rows
and a contraction, ``r_x r_y r_z C`` multiply-adds per point for ``C`` output channels,
never the decompressed grid. `TuckerField.eval` equals ``DenseGrid(decompress()).eval``
to round-off (tests/fields/test_tucker.py).

Folding the light (`TuckerField.fold_light`): an image reads ``eval(x) @ light_sh``
``(K, 3)``, which is the same model with ``U_sh`` replaced by ``light_sh^T U_sh``
``(3, r_sh)``: a 3-channel field. The separable contraction still costs
``r_x r_y r_z * 3`` per sample (5184 at rank 12), so by default the light is folded into
the core (``s * core ×4 light^T U_sh``, ``r_x r_y r_z 3``) and that is expanded once per
render into a 3-channel grid (`shfit.fields.base.FoldedGrid`, what a dense grid folds
into too; ``O(g_x g_y g_z r_x 3)``) and the march reads trilinear corners: the stored
field is the Tucker factors, the render's working set that folded grid (3 MB at 64^3 in
float32). A Henyey-Greenstein phase makes the light per ray (``l'(d)``,
`shfit.scene.phase`): the march then reads `TuckerGrid` (`TuckerField.render_grid`: the
spatial modes expanded, ``(g_x, g_y, g_z, r_sh)``, with ``U_sh`` kept), each ray's light
is folded into ``U_sh^T l'(d)`` ``(r_sh, 3)`` once per ray
(`shfit.render.shading.LitShader`), and a sample reads ``r_sh`` channels and contracts
``r_sh * 3`` instead of ``K`` and ``K * 3``.

Render times against the bare march, ranks (8,8,8,6) to (16,16,16,8), on the default
scene and the Disney cloud, under the config's light (a HG phase and a direct sun) and
the isotropic one with no sun, beside the dense grid they factor and with the shader
built outside the call: experiments/results/bench_fields_render_floor.json
(experiments/bench_fields.py ``--render-floor``; the images equal the decompressed
grid's to round-off). The issue's 1.25x is missed: the folded lookup is a second
trilinear gather beside the density's, a render's fixed costs (the traceability check,
the background) weigh at small image sizes, and with a sun its 8-gather lookup
(`shfit.transport.sun.SunGrid.eval`) costs more than the field.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from shfit._internal.chunks import chunked_map
from shfit.core.volume import trilinear
from shfit.fields.base import (
    DenseGrid,
    FoldedGrid,
    TransferField,
    compute_dtype,
    read,
)
from shfit.fields.tucker._float16 import float16_error_bound

#: `TuckerField.fold_light` / `render_grid` expand the field into a grid for the march up
#: to this size (64 MB: 3 channels of a 256^3 grid; K = 16 channels of a 64^3 grid are
#: 16.8 MB).
FOLD_EXPAND_MAX_BYTES = 64 * 2 ** 20
#: Points per chunk of `TuckerField.eval` (static): the first contraction holds
#: ``chunk * r_y r_z C`` values.
EVAL_CHUNK = 4096


def _expand_max_bytes() -> int:
    """`FOLD_EXPAND_MAX_BYTES` as `shfit.fields.tucker` holds it when called (so that
    setting it there, as tests do to force the factors' path, takes effect)."""
    from shfit.fields import tucker

    return tucker.FOLD_EXPAND_MAX_BYTES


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



# --------------------------------------------------------------------------- the field


class TuckerField(TransferField):
    """A Tucker-compressed dense SH grid (`shfit.fields.tucker`), trilinear between nodes,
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
            out = chunked_map(lambda q: self._eval_chunk(q, Cf, dt), p, EVAL_CHUNK)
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
                <= _expand_max_bytes()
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
                * jnp.dtype(dt).itemsize > _expand_max_bytes():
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
    (the last, largest product a plain matmul over ``r_x``: faster than `_multi`'s
    transposes)."""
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
