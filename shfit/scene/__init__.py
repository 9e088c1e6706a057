"""What is lit: procedural clouds, environments and their SH projection, the Henyey-Greenstein
phase.

The layer's public surface is `__all__`; docs/design.md has the module map.
"""

from .lighting import Environment as Environment
from .lighting import cell_radiance as cell_radiance
from .lighting import constant as constant
from .lighting import from_exr as from_exr
from .lighting import pixel_directions as pixel_directions
from .lighting import pixel_solid_angles as pixel_solid_angles
from .lighting import project_sh as project_sh
from .lighting import sh_radiance as sh_radiance
from .lighting import sky as sky
from .phase import band_of as band_of
from .phase import check_g as check_g
from .phase import effective_light as effective_light
from .phase import hg as hg
from .phase import hg_sh as hg_sh
from .phase import hg_zonal as hg_zonal
from .phase import phase_light as phase_light
from .phase import triple_product as triple_product
from .scenes import SCENE_KINDS as SCENE_KINDS
from .scenes import Scene as Scene
from .scenes import block_mean as block_mean
from .scenes import box_for_resolution as box_for_resolution
from .scenes import cumulus as cumulus
from .scenes import empty_scene as empty_scene
from .scenes import gaussian_blob as gaussian_blob
from .scenes import gaussian_optical_depth as gaussian_optical_depth
from .scenes import homogeneous_ball as homogeneous_ball
from .scenes import make_scene as make_scene
from .scenes import noise_cloud as noise_cloud
from .scenes import noise_octaves as noise_octaves
from .scenes import sphere_cloud as sphere_cloud
from .scenes import upsample_detail as upsample_detail

__all__ = [
    "Environment",
    "constant",
    "sky",
    "from_exr",
    "project_sh",
    "pixel_directions",
    "pixel_solid_angles",
    "cell_radiance",
    "sh_radiance",
    "hg",
    "hg_zonal",
    "hg_sh",
    "check_g",
    "triple_product",
    "phase_light",
    "effective_light",
    "band_of",
    "Scene",
    "make_scene",
    "SCENE_KINDS",
    "gaussian_blob",
    "homogeneous_ball",
    "sphere_cloud",
    "cumulus",
    "noise_cloud",
    "noise_octaves",
    "upsample_detail",
    "block_mean",
    "empty_scene",
    "gaussian_optical_depth",
    "box_for_resolution",
]
