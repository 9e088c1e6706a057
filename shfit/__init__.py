"""shfit: scattered spherical-harmonic approximation for environment-lit volumes.

The stable API (docs/design.md) is what this module re-exports: the pipeline the README
shows, from a scene to a measured image,

    scene -> place_samples -> transfer_at -> fit_polynomial / fit_local / ... ->
    render_image (against render_reference) -> image_error

Everything else lives in the submodules (module map in docs/design.md).
"""

from shfit.core.camera import Camera as Camera
from shfit.core.metrics import image_error as image_error
from shfit.core.sh import sh_basis as sh_basis
from shfit.core.volume import Volume as Volume
from shfit.fields.base import DenseGrid as DenseGrid
from shfit.fields.base import Exact as Exact
from shfit.fields.base import TransferField as TransferField
from shfit.fields.dense import dense_field as dense_field
from shfit.fields.octree import OctreePoly as OctreePoly
from shfit.fields.octree import fit_octree as fit_octree
from shfit.fields.poly import MLS as MLS
from shfit.fields.poly import GlobalPoly as GlobalPoly
from shfit.fields.poly import GramFactor as GramFactor
from shfit.fields.poly import LocalPoly as LocalPoly
from shfit.fields.poly import fit_local as fit_local
from shfit.fields.poly import fit_mls as fit_mls
from shfit.fields.poly import fit_polynomial as fit_polynomial
from shfit.fields.poly import gram_solve as gram_solve
from shfit.io.volumes import load_volume as load_volume
from shfit.io.volumes import save_volume as save_volume
from shfit.render.image import render_image as render_image
from shfit.render.image import transfer_images as transfer_images
from shfit.render.reference import render_reference as render_reference
from shfit.render.transfer import TransferImages as TransferImages
from shfit.render.transfer import relight as relight
from shfit.sampling import place_samples as place_samples
from shfit.scene.lighting import Environment as Environment
from shfit.scene.lighting import project_sh as project_sh
from shfit.scene.lighting import sky as sky
from shfit.scene.scenes import Scene as Scene
from shfit.scene.scenes import make_scene as make_scene
from shfit.transport.visibility import transfer_at as transfer_at

__version__ = "0.1.0"
