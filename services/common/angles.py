"""Angles: the one wrap convention of the project, [-pi, pi).

Every planar heading difference and interpolation goes through `wrap`, so that two modules never disagree at
+-pi (a heading of exactly pi is reported as -pi everywhere).
"""

from __future__ import annotations

import math
from typing import overload

import numpy as np

TWO_PI = 2.0 * math.pi


@overload
def wrap(a: float) -> float: ...
@overload
def wrap(a: np.ndarray) -> np.ndarray: ...
def wrap(a):  # type: ignore[no-untyped-def]
    """Angle(s) in radians to [-pi, pi). Works on floats and arrays (elementwise)."""
    return (a + math.pi) % TWO_PI - math.pi


def lerp_angle(a0: float | np.ndarray, a1: float | np.ndarray, f: float | np.ndarray) -> float | np.ndarray:
    """The angle a fraction f of the way from a0 to a1 along the shorter arc, wrapped to [-pi, pi)."""
    return wrap(a0 + f * wrap(a1 - a0))
