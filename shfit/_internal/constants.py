"""Constants every layer shares."""

import math

__all__ = ["FOUR_PI"]

#: The solid angle of the sphere (the isotropic phase function is ``1 / FOUR_PI``).
FOUR_PI = 4.0 * math.pi
