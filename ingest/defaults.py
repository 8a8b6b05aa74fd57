"""Default parameters of the snapshot and the search radius, in one place (docs/method.md §9).

The keyword defaults of :func:`ingest.radius.search_radii` and its batch
form and the fields of :class:`ingest.snapshots.SnapshotParams` all come from
here; the earth radius is :data:`ingest.units.EARTH_RADIUS_M`. The settings
(``[engine]`` and ``[snapshot]``) default to the same values.
"""

from __future__ import annotations

COEFF: float = 1000.0
"""The heuristic factor of ``c_m`` (Eq. 26)."""

MIN_DISTANCE_M: float = 1.0
"""Floor of ``d_min`` in metres, so two ships at one spot do not get an infinite radius."""

INTERVAL_WINDOW_S: float = 600.0
"""Trailing window of the mean report interval ``t``, in seconds."""

MAX_GAP_S: float = 600.0
"""Gaps between reports longer than this (seconds) are coverage holes, left out of ``t``."""

HOLD_S: float = 0.0
"""How long a silent ship is kept at its last position, in seconds (0: the thesis's choice)."""

DEFAULT_LENGTH_M: float = 0.0
"""Length given to ships of unknown length, in metres (0: off, such ships get ``r = 0``)."""
