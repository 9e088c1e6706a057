"""Files: atomic writes, the OpenVDB reader, Mitsuba `.vol`, EXR/PNG, `load_volume`/`save_volume`,
`shfit info`.

The layer's public surface is `__all__`; docs/design.md has the module map.
"""

from .files import ShfitIOError as ShfitIOError
from .files import atomic_path as atomic_path
from .files import atomic_write as atomic_write
from .images import read_exr as read_exr
from .images import srgb_oetf as srgb_oetf
from .images import write_exr as write_exr
from .images import write_png as write_png
from .info import format_info as format_info
from .info import volume_info as volume_info
from .npz import read_npz as read_npz
from .vdb import VDBGrid as VDBGrid
from .vdb import list_vdb_grids as list_vdb_grids
from .vdb import read_vdb as read_vdb
from .vol import read_vol as read_vol
from .vol import write_vol as write_vol
from .volumes import load_volume as load_volume
from .volumes import save_volume as save_volume

__all__ = [
    "ShfitIOError",
    "atomic_path",
    "atomic_write",
    "read_exr",
    "write_exr",
    "write_png",
    "srgb_oetf",
    "volume_info",
    "format_info",
    "read_npz",
    "VDBGrid",
    "list_vdb_grids",
    "read_vdb",
    "read_vol",
    "write_vol",
    "load_volume",
    "save_volume",
]
