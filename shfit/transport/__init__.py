"""Light through the medium: SH transfer at points, the camera-ray march, the direct sun's
transmittance, the one-direction sweep.

The layer's public surface is `__all__`; docs/design.md has the module map.
"""

from .march import BRICK as BRICK
from .march import DEFAULT_RAY_CHUNK as DEFAULT_RAY_CHUNK
from .march import T_CUTOFF as T_CUTOFF
from .march import Occupancy as Occupancy
from .march import Rays as Rays
from .march import build_occupancy as build_occupancy
from .march import full_occupancy as full_occupancy
from .march import march_dense as march_dense
from .march import march_record as march_record
from .march import march_shaded as march_shaded
from .march import march_while as march_while
from .march import segment as segment
from .march import setup_rays as setup_rays
from .march import sigma_at as sigma_at
from .march import step_weights as step_weights
from .sun import Sun as Sun
from .sun import SunExact as SunExact
from .sun import SunFitted as SunFitted
from .sun import SunGrid as SunGrid
from .sun import SunTransmittance as SunTransmittance
from .sun import sun_grid as sun_grid
from .sun import sun_inscatter as sun_inscatter
from .sun import sun_phase as sun_phase
from .sun import sun_transmittance_at as sun_transmittance_at
from .sun import sun_transmittance_grid as sun_transmittance_grid
from .sweep import check_resolution as check_resolution
from .sweep import dense_grid_sweep as dense_grid_sweep
from .sweep import grid_points as grid_points
from .sweep import sweep_lookups as sweep_lookups
from .sweep import transmittance_grid_sweep as transmittance_grid_sweep
from .visibility import DEFAULT_DIRECTIONS as DEFAULT_DIRECTIONS
from .visibility import DEFAULT_STEP_VOXELS as DEFAULT_STEP_VOXELS
from .visibility import TAU_CUTOFF as TAU_CUTOFF
from .visibility import count_lookups as count_lookups
from .visibility import march_lookups as march_lookups
from .visibility import num_steps as num_steps
from .visibility import occupied_box as occupied_box
from .visibility import plain_transmittance as plain_transmittance
from .visibility import transfer_at as transfer_at
from .visibility import transmittance as transmittance

__all__ = [
    "Occupancy",
    "Rays",
    "build_occupancy",
    "full_occupancy",
    "setup_rays",
    "segment",
    "step_weights",
    "sigma_at",
    "march_while",
    "march_record",
    "march_shaded",
    "march_dense",
    "BRICK",
    "T_CUTOFF",
    "DEFAULT_RAY_CHUNK",
    "Sun",
    "SunTransmittance",
    "SunGrid",
    "SunExact",
    "SunFitted",
    "sun_transmittance_at",
    "sun_transmittance_grid",
    "sun_grid",
    "sun_phase",
    "sun_inscatter",
    "grid_points",
    "check_resolution",
    "dense_grid_sweep",
    "transmittance_grid_sweep",
    "sweep_lookups",
    "transfer_at",
    "transmittance",
    "plain_transmittance",
    "num_steps",
    "count_lookups",
    "march_lookups",
    "occupied_box",
    "DEFAULT_DIRECTIONS",
    "DEFAULT_STEP_VOXELS",
    "TAU_CUTOFF",
]
