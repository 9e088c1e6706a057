"""shfit: scattered spherical-harmonic approximation for environment-lit volumes.

The stable API (DESIGN.md) is what this module re-exports; everything else lives in
the submodules (`shfit.sh`, `shfit.volume`, `shfit.scenes`, `shfit.visibility`,
`shfit.fit`, `shfit.sampling`, `shfit.lighting`, `shfit.render`, `shfit.metrics`,
`shfit.io`, `shfit.config`, `shfit.experiment`, `shfit.plots`).
"""

from .fields import DenseGrid as DenseGrid
from .fields import Exact as Exact
from .fields import TransferField as TransferField
from .fit import MLS as MLS
from .fit import GlobalPoly as GlobalPoly
from .fit import LocalPoly as LocalPoly
from .fit import fit_local as fit_local
from .fit import fit_mls as fit_mls
from .fit import fit_polynomial as fit_polynomial
from .io import load_volume as load_volume
from .io import save_volume as save_volume
from .scenes import Scene as Scene
from .scenes import make_scene as make_scene
from .sh import sh_basis as sh_basis
from .visibility import transfer_at as transfer_at
from .volume import Volume as Volume

__version__ = "0.1.0"
