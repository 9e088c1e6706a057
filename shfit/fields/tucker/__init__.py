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

The rooms:

- ``_field``: `TuckerField` (trilinear evaluation by the separable contraction, the
  light folded in, the grid the march reads) and `TuckerGrid`;
- ``_float16``: float16 storage and `float16_error_bound`;
- ``_from_grid``: `tucker_from_grid`, HOSVD and weighted ALS on a dense grid;
- ``_from_samples``: `tucker_from_samples`, weighted ALS on scattered samples;
- ``_als``: what both fits share (proximal solves, conjugate gradients for the core,
  the orthonormalising QR, the finished field); ``_checks``: `grid_shape`,
  `check_rank` and the argument checks.
"""

from shfit.fields.base import FP16_SUBNORMAL_ERROR as FP16_SUBNORMAL_ERROR
from shfit.fields.base import FP16_UNIT_ROUNDOFF as FP16_UNIT_ROUNDOFF
from shfit.fields.base import STORAGE_DTYPES as STORAGE_DTYPES
from shfit.fields.tucker._als import CORE_CG_ITERATIONS as CORE_CG_ITERATIONS
from shfit.fields.tucker._als import PROX_RIDGE as PROX_RIDGE
from shfit.fields.tucker._checks import check_rank as check_rank
from shfit.fields.tucker._checks import grid_shape as grid_shape
from shfit.fields.tucker._field import FOLD_EXPAND_MAX_BYTES as FOLD_EXPAND_MAX_BYTES
from shfit.fields.tucker._field import TuckerField as TuckerField
from shfit.fields.tucker._field import TuckerGrid as TuckerGrid
from shfit.fields.tucker._float16 import float16_error_bound as float16_error_bound
from shfit.fields.tucker._from_grid import DEFAULT_ITERATIONS as DEFAULT_ITERATIONS
from shfit.fields.tucker._from_grid import tucker_from_grid as tucker_from_grid
from shfit.fields.tucker._from_samples import (
    DEFAULT_SAMPLE_ITERATIONS as DEFAULT_SAMPLE_ITERATIONS,
)
from shfit.fields.tucker._from_samples import DEFAULT_SMOOTHNESS as DEFAULT_SMOOTHNESS
from shfit.fields.tucker._from_samples import tucker_from_samples as tucker_from_samples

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
