"""shfit: scattered spherical-harmonic approximation for environment-lit volumes.

The stable API (docs/design.md) is what this module re-exports: the pipeline the README
shows, from a scene to a measured image,

    scene -> place_samples -> transfer_at -> fit_polynomial / fit_local / ... ->
    render_image (against render_reference) -> image_error

Everything else lives in the submodules (module map in docs/design.md).
"""

from .camera import Camera as Camera
from .dense import dense_field as dense_field
from .fields import DenseGrid as DenseGrid
from .fields import Exact as Exact
from .fields import TransferField as TransferField
from .fit import MLS as MLS
from .fit import GlobalPoly as GlobalPoly
from .fit import GramFactor as GramFactor
from .fit import LocalPoly as LocalPoly
from .fit import fit_local as fit_local
from .fit import fit_mls as fit_mls
from .fit import fit_polynomial as fit_polynomial
from .fit import gram_solve as gram_solve
from .io import load_volume as load_volume
from .io import save_volume as save_volume
from .lighting import Environment as Environment
from .lighting import project_sh as project_sh
from .lighting import sky as sky
from .metrics import image_error as image_error
from .octree import OctreePoly as OctreePoly
from .octree import fit_octree as fit_octree
from .reference import render_reference as render_reference
from .render import render_image as render_image
from .render import transfer_images as transfer_images
from .sampling import place_samples as place_samples
from .scenes import Scene as Scene
from .scenes import make_scene as make_scene
from .sh import sh_basis as sh_basis
from .transfer import TransferImages as TransferImages
from .transfer import relight as relight
from .visibility import transfer_at as transfer_at
from .volume import Volume as Volume

__version__ = "0.1.0"
