"""Light and density recovered from images.

The layer's public surface is `__all__`; docs/design.md has the module map.
"""

from .density import ADAM_BETAS as ADAM_BETAS
from .density import ADAM_EPS as ADAM_EPS
from .density import DEFAULT_TRANSFER_DIRECTIONS as DEFAULT_TRANSFER_DIRECTIONS
from .density import DEFAULT_TRANSFER_RESOLUTION as DEFAULT_TRANSFER_RESOLUTION
from .density import MIN_LEVEL_RESOLUTION as MIN_LEVEL_RESOLUTION
from .density import TRANSFER_MODES as TRANSFER_MODES
from .density import DensityFit as DensityFit
from .density import DensityState as DensityState
from .density import default_schedule as default_schedule
from .density import fit_density as fit_density
from .density import image_loss as image_loss
from .density import transfer_grid as transfer_grid
from .density import volume_mass as volume_mass
from .light import RIDGE_ULPS as RIDGE_ULPS
from .light import SUN_MAX_STEPS as SUN_MAX_STEPS
from .light import SUN_SCAN_DIRECTIONS as SUN_SCAN_DIRECTIONS
from .light import SUN_TOL as SUN_TOL
from .light import LightFit as LightFit
from .light import SunDirFit as SunDirFit
from .light import bounce_images as bounce_images
from .light import fit_light as fit_light
from .light import forward_image as forward_image
from .light import phase_columns as phase_columns
from .light import sun_channel_image as sun_channel_image
from .light import with_sun_channel as with_sun_channel

__all__ = [
    "DensityFit",
    "DensityState",
    "fit_density",
    "image_loss",
    "transfer_grid",
    "default_schedule",
    "volume_mass",
    "MIN_LEVEL_RESOLUTION",
    "TRANSFER_MODES",
    "DEFAULT_TRANSFER_RESOLUTION",
    "DEFAULT_TRANSFER_DIRECTIONS",
    "ADAM_BETAS",
    "ADAM_EPS",
    "LightFit",
    "SunDirFit",
    "bounce_images",
    "fit_light",
    "forward_image",
    "phase_columns",
    "sun_channel_image",
    "with_sun_channel",
    "RIDGE_ULPS",
    "SUN_SCAN_DIRECTIONS",
    "SUN_MAX_STEPS",
    "SUN_TOL",
]
