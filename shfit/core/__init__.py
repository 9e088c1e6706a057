"""The base layer: `Volume` and the one trilinear lookup, real SH and sphere rules, the pinhole
camera, field and image error.

The layer's public surface is `__all__`; docs/design.md has the module map.
"""

from .camera import Camera as Camera
from .metrics import FLIP_NEGATIVE_TOL as FLIP_NEGATIVE_TOL
from .metrics import field_rel_rms as field_rel_rms
from .metrics import flip as flip
from .metrics import image_error as image_error
from .metrics import image_metrics as image_metrics
from .metrics import psnr as psnr
from .metrics import rel_mse as rel_mse
from .sh import clamped_cosine_zonal as clamped_cosine_zonal
from .sh import fibonacci_rule as fibonacci_rule
from .sh import gauss_product_rule as gauss_product_rule
from .sh import project as project
from .sh import rotate_zonal as rotate_zonal
from .sh import sh_basis as sh_basis
from .sh import sh_index as sh_index
from .sh import sphere_rule as sphere_rule
from .volume import DEFAULT_STEP_VOXELS as DEFAULT_STEP_VOXELS
from .volume import Volume as Volume
from .volume import default_step as default_step
from .volume import is_concrete as is_concrete
from .volume import normalized_box as normalized_box
from .volume import ray_box as ray_box
from .volume import resampled as resampled
from .volume import sample_density as sample_density
from .volume import trilinear as trilinear
from .volume import y_up_to_z_up as y_up_to_z_up

__all__ = [
    "Camera",
    "field_rel_rms",
    "rel_mse",
    "psnr",
    "flip",
    "image_error",
    "image_metrics",
    "FLIP_NEGATIVE_TOL",
    "sh_basis",
    "sh_index",
    "gauss_product_rule",
    "fibonacci_rule",
    "sphere_rule",
    "project",
    "clamped_cosine_zonal",
    "rotate_zonal",
    "Volume",
    "sample_density",
    "trilinear",
    "ray_box",
    "is_concrete",
    "y_up_to_z_up",
    "normalized_box",
    "resampled",
    "default_step",
    "DEFAULT_STEP_VOXELS",
]
