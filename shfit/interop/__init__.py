"""Mitsuba 3: scene export and agreement with its renders.

The layer's public surface is `__all__`; docs/design.md has the module map.
"""

from .mitsuba import DEFAULT_VARIANT as DEFAULT_VARIANT
from .mitsuba import ENV_TO_WORLD as ENV_TO_WORLD
from .mitsuba import agreement as agreement
from .mitsuba import envmap_bitmap as envmap_bitmap
from .mitsuba import envmap_texel_directions as envmap_texel_directions
from .mitsuba import have_mitsuba as have_mitsuba
from .mitsuba import have_variant as have_variant
from .mitsuba import load_scene as load_scene
from .mitsuba import pixel_average_reference as pixel_average_reference
from .mitsuba import render_mitsuba as render_mitsuba
from .mitsuba import render_mitsuba_seeds as render_mitsuba_seeds
from .mitsuba import set_variant as set_variant
from .mitsuba import to_mitsuba_dict as to_mitsuba_dict

__all__ = [
    "ENV_TO_WORLD",
    "DEFAULT_VARIANT",
    "have_mitsuba",
    "have_variant",
    "set_variant",
    "to_mitsuba_dict",
    "load_scene",
    "render_mitsuba",
    "render_mitsuba_seeds",
    "envmap_bitmap",
    "envmap_texel_directions",
    "pixel_average_reference",
    "agreement",
]
