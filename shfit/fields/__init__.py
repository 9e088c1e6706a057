"""`TransferField`s: exact, dense, the polynomial fits (global, MLS, local), octree, Tucker;
importance weights; multiple-scattering transfer.

The layer's public surface is `__all__`; docs/design.md has the module map.
"""

from .base import FP16_MAX as FP16_MAX
from .base import FP16_SUBNORMAL_ERROR as FP16_SUBNORMAL_ERROR
from .base import FP16_UNIT_ROUNDOFF as FP16_UNIT_ROUNDOFF
from .base import STORAGE_DTYPES as STORAGE_DTYPES
from .base import DenseGrid as DenseGrid
from .base import Exact as Exact
from .base import FoldedGrid as FoldedGrid
from .base import TransferField as TransferField
from .base import check_storage_dtype as check_storage_dtype
from .base import compute_dtype as compute_dtype
from .base import float16_rounding as float16_rounding
from .base import read as read
from .base import storage_dtype_for as storage_dtype_for
from .base import store as store
from .dense import dense_field as dense_field
from .dense import dense_grid_naive as dense_grid_naive
from .multiscatter import Bounces as Bounces
from .multiscatter import SunFittedBounces as SunFittedBounces
from .multiscatter import bounce as bounce
from .multiscatter import bounces_transfer as bounces_transfer
from .multiscatter import ms_fields as ms_fields
from .multiscatter import multiple_scattering as multiple_scattering
from .multiscatter import reduced_medium as reduced_medium
from .multiscatter import scalar_albedo as scalar_albedo
from .octree import BATCH_SLOTS as BATCH_SLOTS
from .octree import DEFAULT_BASE_CELLS as DEFAULT_BASE_CELLS
from .octree import DEFAULT_MARGIN as DEFAULT_MARGIN
from .octree import DEFAULT_MAX_CELLS as DEFAULT_MAX_CELLS
from .octree import DEFAULT_MAX_DEPTH as DEFAULT_MAX_DEPTH
from .octree import ERR_FLOOR as ERR_FLOOR
from .octree import LEVERAGE_MAX as LEVERAGE_MAX
from .octree import MAX_DEPTH as MAX_DEPTH
from .octree import SPLIT_FRACTION as SPLIT_FRACTION
from .octree import SPLIT_GAIN as SPLIT_GAIN
from .octree import TOPK_FRACTION as TOPK_FRACTION
from .octree import OctreePoly as OctreePoly
from .octree import fit_octree as fit_octree
from .octree import restriction as restriction
from .poly import BASES as BASES
from .poly import BORROW_ROUNDS as BORROW_ROUNDS
from .poly import COND_LIMIT_F32 as COND_LIMIT_F32
from .poly import COND_LIMIT_F64 as COND_LIMIT_F64
from .poly import MAX_DEGREE as MAX_DEGREE
from .poly import MLS as MLS
from .poly import GlobalPoly as GlobalPoly
from .poly import GramFactor as GramFactor
from .poly import IllConditionedFitWarning as IllConditionedFitWarning
from .poly import LocalPoly as LocalPoly
from .poly import axis_tables as axis_tables
from .poly import basis_amplification as basis_amplification
from .poly import basis_sup as basis_sup
from .poly import cond_limit as cond_limit
from .poly import factor_batched as factor_batched
from .poly import fit_local as fit_local
from .poly import fit_mls as fit_mls
from .poly import fit_polynomial as fit_polynomial
from .poly import fit_polynomial_in_box as fit_polynomial_in_box
from .poly import fold_cells_light as fold_cells_light
from .poly import gram_solve as gram_solve
from .poly import num_terms as num_terms
from .poly import poly_basis as poly_basis
from .poly import poly_exponents as poly_exponents
from .poly import solve_batched as solve_batched
from .poly import unit_box as unit_box
from .tucker import CORE_CG_ITERATIONS as CORE_CG_ITERATIONS
from .tucker import DEFAULT_ITERATIONS as DEFAULT_ITERATIONS
from .tucker import DEFAULT_SAMPLE_ITERATIONS as DEFAULT_SAMPLE_ITERATIONS
from .tucker import DEFAULT_SMOOTHNESS as DEFAULT_SMOOTHNESS
from .tucker import FOLD_EXPAND_MAX_BYTES as FOLD_EXPAND_MAX_BYTES
from .tucker import PROX_RIDGE as PROX_RIDGE
from .tucker import TuckerField as TuckerField
from .tucker import TuckerGrid as TuckerGrid
from .tucker import check_rank as check_rank
from .tucker import float16_error_bound as float16_error_bound
from .tucker import grid_shape as grid_shape
from .tucker import tucker_from_grid as tucker_from_grid
from .tucker import tucker_from_samples as tucker_from_samples
from .weights import CHANNEL_WEIGHT_FLOOR as CHANNEL_WEIGHT_FLOOR
from .weights import CHANNEL_WEIGHTS as CHANNEL_WEIGHTS
from .weights import DEFAULT_VIEWS as DEFAULT_VIEWS
from .weights import NODE_WEIGHT_FLOOR as NODE_WEIGHT_FLOOR
from .weights import POINT_WEIGHTS as POINT_WEIGHTS
from .weights import WEIGHT_STEP_VOXELS as WEIGHT_STEP_VOXELS
from .weights import channel_weights as channel_weights
from .weights import dilate_nodes as dilate_nodes
from .weights import field_image_rms as field_image_rms
from .weights import node_weights as node_weights
from .weights import point_weights as point_weights
from .weights import transmittance_to as transmittance_to
from .weights import view_origins as view_origins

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
    "dense_grid_naive",
    "dense_field",
    "bounce",
    "Bounces",
    "SunFittedBounces",
    "bounces_transfer",
    "reduced_medium",
    "multiple_scattering",
    "scalar_albedo",
    "ms_fields",
    "OctreePoly",
    "fit_octree",
    "restriction",
    "DEFAULT_BASE_CELLS",
    "DEFAULT_MAX_DEPTH",
    "DEFAULT_MAX_CELLS",
    "DEFAULT_MARGIN",
    "SPLIT_FRACTION",
    "LEVERAGE_MAX",
    "TOPK_FRACTION",
    "SPLIT_GAIN",
    "ERR_FLOOR",
    "BATCH_SLOTS",
    "MAX_DEPTH",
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
    "TuckerField",
    "TuckerGrid",
    "tucker_from_grid",
    "tucker_from_samples",
    "grid_shape",
    "float16_error_bound",
    "check_rank",
    "DEFAULT_ITERATIONS",
    "DEFAULT_SAMPLE_ITERATIONS",
    "PROX_RIDGE",
    "CORE_CG_ITERATIONS",
    "DEFAULT_SMOOTHNESS",
    "FOLD_EXPAND_MAX_BYTES",
    "point_weights",
    "channel_weights",
    "field_image_rms",
    "transmittance_to",
    "view_origins",
    "dilate_nodes",
    "node_weights",
    "NODE_WEIGHT_FLOOR",
    "POINT_WEIGHTS",
    "CHANNEL_WEIGHTS",
    "DEFAULT_VIEWS",
    "CHANNEL_WEIGHT_FLOOR",
    "WEIGHT_STEP_VOXELS",
]
