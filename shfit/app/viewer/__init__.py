"""A run's transfer images and fields on disk, and a self-contained WebGL2 page that
relights its view and marches any other.

Five rooms: `shfit.app.viewer.store` (the run directory's transfer images and light:
save, load, which methods), `shfit.app.viewer.light` (the page's SH light maths in
Python: light basis images, the turned light, the added sun's lobe, the background),
`shfit.app.viewer.orbit` (orbit mode's data: the density and each method's transfer
field as grids or polynomial coefficients, `RUN_DIR/orbit/`),
`shfit.app.viewer.page` (the page: `write_viewer`, the template fill, the tone map) and
`shfit.app.viewer.browser` (headless Chromium to open it: tests, benchmarks, scripts). The
public surface is `__all__`; docs/design.md has the command line and outputs.
"""

from shfit.io.images import srgb_oetf as srgb_oetf

from .light import light_basis as light_basis
from .light import page_background as page_background
from .light import page_light as page_light
from .light import rotate_sh_z as rotate_sh_z
from .light import sun_lobe_radiance as sun_lobe_radiance
from .light import sun_sh as sun_sh
from .light import vmf_legendre as vmf_legendre
from .orbit import ORBIT_DIR as ORBIT_DIR
from .orbit import load_orbit_method as load_orbit_method
from .orbit import load_orbit_volume as load_orbit_volume
from .orbit import orbit_methods as orbit_methods
from .orbit import save_orbit as save_orbit
from .page import ENV_MAX_HEIGHT as ENV_MAX_HEIGHT
from .page import VIEWER_FILE as VIEWER_FILE
from .page import tonemap as tonemap
from .page import viewer_html as viewer_html
from .page import write_run_viewer as write_run_viewer
from .page import write_viewer as write_viewer
from .store import LIGHT_FILE as LIGHT_FILE
from .store import REFERENCE as REFERENCE
from .store import TRANSFER_DIR as TRANSFER_DIR
from .store import RunLight as RunLight
from .store import ViewerError as ViewerError
from .store import best_method as best_method
from .store import load_light as load_light
from .store import load_transfer_images as load_transfer_images
from .store import run_methods as run_methods
from .store import run_transfer_images as run_transfer_images
from .store import save_light as save_light
from .store import save_run_transfer as save_run_transfer
from .store import save_transfer_images as save_transfer_images

__all__ = [
    "TRANSFER_DIR",
    "LIGHT_FILE",
    "REFERENCE",
    "VIEWER_FILE",
    "ViewerError",
    "save_transfer_images",
    "load_transfer_images",
    "save_light",
    "save_run_transfer",
    "run_transfer_images",
    "write_run_viewer",
    "load_light",
    "RunLight",
    "light_basis",
    "run_methods",
    "best_method",
    "tonemap",
    "srgb_oetf",
    "rotate_sh_z",
    "vmf_legendre",
    "sun_sh",
    "page_light",
    "page_background",
    "sun_lobe_radiance",
    "ENV_MAX_HEIGHT",
    "viewer_html",
    "write_viewer",
    "ORBIT_DIR",
    "save_orbit",
    "load_orbit_volume",
    "load_orbit_method",
    "orbit_methods",
]
