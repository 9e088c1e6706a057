"""Images: the fused march's shaders, transfer images and relighting, the reference, `render_image`.

The layer's public surface is `__all__`; docs/design.md has the module map.
"""

from .image import BRICK as BRICK
from .image import DEFAULT_FIELD_CHUNK as DEFAULT_FIELD_CHUNK
from .image import DEFAULT_RAY_CHUNK as DEFAULT_RAY_CHUNK
from .image import DEFAULT_REFERENCE_DIRECTIONS as DEFAULT_REFERENCE_DIRECTIONS
from .image import DEFAULT_STEP_VOXELS as DEFAULT_STEP_VOXELS
from .image import T_CUTOFF as T_CUTOFF
from .image import bare_march as bare_march
from .image import default_sun_field as default_sun_field
from .image import fused_march as fused_march
from .image import ms_image as ms_image
from .image import render_exact_sh as render_exact_sh
from .image import render_image as render_image
from .image import transfer_images as transfer_images
from .reference import render_reference as render_reference
from .reference import render_reference_images as render_reference_images
from .shading import TRACE_ERRORS as TRACE_ERRORS
from .shading import EvalShader as EvalShader
from .shading import GridShader as GridShader
from .shading import LineShader as LineShader
from .shading import LitShader as LitShader
from .shading import Shader as Shader
from .shading import field_evaluator as field_evaluator
from .shading import make_lit_shader as make_lit_shader
from .shading import make_shader as make_shader
from .shading import poly_eval as poly_eval
from .shading import register_shader as register_shader
from .shading import traceable as traceable
from .shading import two_pass_by_default as two_pass_by_default
from .transfer import TransferImages as TransferImages
from .transfer import background_radiance as background_radiance
from .transfer import compose as compose
from .transfer import compose_lit as compose_lit
from .transfer import light_coefficients as light_coefficients
from .transfer import packed_transfer_images as packed_transfer_images
from .transfer import relight as relight
from .transfer import resolve_background as resolve_background

__all__ = [
    "transfer_images",
    "render_image",
    "ms_image",
    "fused_march",
    "render_exact_sh",
    "bare_march",
    "default_sun_field",
    "BRICK",
    "T_CUTOFF",
    "DEFAULT_RAY_CHUNK",
    "DEFAULT_FIELD_CHUNK",
    "DEFAULT_STEP_VOXELS",
    "DEFAULT_REFERENCE_DIRECTIONS",
    "render_reference",
    "render_reference_images",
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
    "TransferImages",
    "relight",
    "compose",
    "compose_lit",
    "light_coefficients",
    "resolve_background",
    "background_radiance",
    "packed_transfer_images",
]
