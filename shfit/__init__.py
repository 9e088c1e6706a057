"""shfit: scattered spherical-harmonic approximation for environment-lit volumes.

The stable API (DESIGN.md) is what this module re-exports.
"""

from .fields import DenseGrid as DenseGrid
from .fields import Exact as Exact
from .fields import TransferField as TransferField
from .scenes import Scene as Scene
from .scenes import make_scene as make_scene
from .sh import sh_basis as sh_basis
from .visibility import transfer_at as transfer_at
from .volume import Volume as Volume

__version__ = "0.1.0"
