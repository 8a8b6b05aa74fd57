"""Units of docs/method.md §3: metres and knots expressed in degrees (Eq. 24).

The Earth is a sphere of radius ``EARTH_RADIUS_M``; one degree of longitude is
taken equal to one degree of latitude (the thesis's small-area approximation).

Examples
--------
>>> round(metres_to_degrees(111_194.92664455873), 9)
1.0
>>> round(knots_to_degrees_per_s(1.0) * 3600 / metres_to_degrees(1852.0), 12)
1.0
"""

from __future__ import annotations

import math
from typing import TypeVar, cast

import numpy as np
import numpy.typing as npt

EARTH_RADIUS_M: float = 6_371_000.0
"""Mean Earth radius in metres (docs/method.md §9)."""

METRES_PER_NAUTICAL_MILE: float = 1852.0
SECONDS_PER_HOUR: float = 3600.0

ArrayLike = float | npt.ArrayLike

MINUTE_MS: int = 60_000
"""One minute in milliseconds: the snapshot step and the unit of every stored minute key."""

HOUR_MS: int = 3_600_000
DAY_MS: int = 86_400_000

IntOrArray = TypeVar("IntOrArray", int, "npt.NDArray[np.int64]")


def floor_minute_ms(time_ms: IntOrArray) -> IntOrArray:
    """Start of the UTC minute holding ``time_ms`` (epoch milliseconds, int or int64 array).

    Examples
    --------
    >>> floor_minute_ms(119_999)
    60000
    >>> floor_minute_ms(np.array([-1, 0, 60_000], dtype=np.int64)).tolist()
    [-60000, 0, 60000]
    """
    return time_ms // MINUTE_MS * MINUTE_MS


def metres_to_degrees(length_m: ArrayLike, *, earth_radius_m: float = EARTH_RADIUS_M):
    """Convert a length in metres to degrees of arc, ``L / R * 180 / pi`` (Eq. 24).

    Parameters
    ----------
    length_m : float or array_like
        Length in metres. NaN stays NaN.
    earth_radius_m : float, optional
        Sphere radius in metres, default 6 371 000.

    Returns
    -------
    float or ndarray
        The same length in degrees.

    Examples
    --------
    >>> f"{metres_to_degrees(1.0):.6e}"
    '8.993216e-06'
    >>> metres_to_degrees([0.0, 111_194.92664455873]).round(12).tolist()
    [0.0, 1.0]
    """
    factor = 180.0 / (math.pi * earth_radius_m)
    if np.isscalar(length_m):
        return float(cast(float, length_m)) * factor
    return np.asarray(length_m, dtype=np.float64) * factor


def degrees_to_metres(angle_deg: ArrayLike, *, earth_radius_m: float = EARTH_RADIUS_M):
    """Inverse of :func:`metres_to_degrees`."""
    factor = math.pi * earth_radius_m / 180.0
    if np.isscalar(angle_deg):
        return float(cast(float, angle_deg)) * factor
    return np.asarray(angle_deg, dtype=np.float64) * factor


def knots_to_metres_per_s(speed_knots: ArrayLike):
    """Convert knots to metres per second (1 kn = 1852 m / 3600 s)."""
    factor = METRES_PER_NAUTICAL_MILE / SECONDS_PER_HOUR
    if np.isscalar(speed_knots):
        return float(cast(float, speed_knots)) * factor
    return np.asarray(speed_knots, dtype=np.float64) * factor


def knots_to_degrees_per_s(speed_knots: ArrayLike, *, earth_radius_m: float = EARTH_RADIUS_M):
    """Convert a speed over ground in knots to degrees per second, ``deg(sog * 1852 / 3600)``.

    Parameters
    ----------
    speed_knots : float or array_like
        Speed over ground in knots. NaN (unknown) stays NaN.
    earth_radius_m : float, optional
        Sphere radius in metres, default 6 371 000.

    Returns
    -------
    float or ndarray
        The speed in degrees of arc per second.

    Examples
    --------
    10 kn is 5.144 m/s, or 4.627e-5 degrees per second:

    >>> f"{knots_to_degrees_per_s(10.0):.4e}"
    '4.6265e-05'
    >>> knots_to_degrees_per_s([0.0, float("nan")]).tolist()
    [0.0, nan]
    """
    return metres_to_degrees(knots_to_metres_per_s(speed_knots), earth_radius_m=earth_radius_m)
