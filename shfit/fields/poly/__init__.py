"""Least-squares SH transfer fields: polynomial bases, normal equations with one shared
LU, the paper's global polynomial, moving least squares and a local partition of unity.

- `shfit.fields.poly.bases`: the bases (`poly_exponents`, `poly_basis`, `axis_tables`),
  their sup bounds (`basis_amplification`, `basis_sup`) and the unit box (`unit_box`).
- `shfit.fields.poly.gram`: the solver of every fit, `GramFactor` (equilibrate, estimate
  the condition number, ridge, LU once, solve many), `factor_batched`, `solve_batched`,
  `gram_solve`, the condition limits and `IllConditionedFitWarning`.
- `shfit.fields.poly.global_fit`: `GlobalPoly`, one polynomial over the sample box
  (`fit_polynomial`, stable API; `fit_polynomial_in_box`, the smooth fixed-box form).
- `shfit.fields.poly.mls`: `MLS`, moving least squares; per query a weighted local fit
  over its ``k`` nearest samples with a Wendland C2 kernel (`fit_mls`).
- `shfit.fields.poly.local` and `shfit.fields.poly.local_fit`: `LocalPoly`, a partition of
  unity of local fits on a coarse sparse grid of cells that exist only where samples (or
  density) are (`fit_local`), and `fold_cells_light`.

All fields are `shfit.fields.base.TransferField`s with a jittable ``eval`` chunked over
points. Storage (``storage_dtype``, `shfit.fields.base`' one mechanism): the
coefficients (MLS: the normalised samples, their values and weights) are stored in
float16 or float32 and cast to float32 on read inside the jitted ``eval``; the error
bound is `shfit.fields.base.TransferField.float16_error_bound` with the basis'
amplification `basis_amplification` (global, local) or the local fits' Lebesgue constant
(`MLS.lebesgue`).
"""

from .bases import BASES as BASES
from .bases import FLAT_AXIS_FRACTION as FLAT_AXIS_FRACTION
from .bases import MAX_DEGREE as MAX_DEGREE
from .bases import axis_tables as axis_tables
from .bases import basis_amplification as basis_amplification
from .bases import basis_sup as basis_sup
from .bases import num_terms as num_terms
from .bases import poly_basis as poly_basis
from .bases import poly_exponents as poly_exponents
from .bases import unit_box as unit_box
from .global_fit import DEFAULT_POINTS_PER_CHUNK as DEFAULT_POINTS_PER_CHUNK
from .global_fit import GlobalPoly as GlobalPoly
from .global_fit import fit_polynomial as fit_polynomial
from .global_fit import fit_polynomial_in_box as fit_polynomial_in_box
from .gram import COND_LIMIT_F32 as COND_LIMIT_F32
from .gram import COND_LIMIT_F64 as COND_LIMIT_F64
from .gram import LOCAL_RIDGE as LOCAL_RIDGE
from .gram import GramFactor as GramFactor
from .gram import IllConditionedFitWarning as IllConditionedFitWarning
from .gram import cond_limit as cond_limit
from .gram import factor_batched as factor_batched
from .gram import gram_solve as gram_solve
from .gram import solve_batched as solve_batched
from .local import LocalPoly as LocalPoly
from .local import fold_cells_light as fold_cells_light
from .local_fit import BORROW_ROUNDS as BORROW_ROUNDS
from .local_fit import fit_local as fit_local
from .mls import MLS as MLS
from .mls import fit_mls as fit_mls

__all__ = [
    "GlobalPoly",
    "MLS",
    "LocalPoly",
    "BORROW_ROUNDS",
    "fit_polynomial",
    "fit_polynomial_in_box",
    "fit_mls",
    "fit_local",
    "fold_cells_light",
    "poly_exponents",
    "poly_basis",
    "basis_amplification",
    "basis_sup",
    "axis_tables",
    "num_terms",
    "unit_box",
    "gram_solve",
    "GramFactor",
    "factor_batched",
    "solve_batched",
    "IllConditionedFitWarning",
    "COND_LIMIT_F32",
    "COND_LIMIT_F64",
    "cond_limit",
    "BASES",
    "MAX_DEGREE",
]
