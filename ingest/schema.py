"""The normalised tables that cross from ``ingest`` to ``service``.

Three columnar shapes, as ``pandas.DataFrame`` with exactly these columns and
dtypes (units in names, times as unix milliseconds UTC):

``POSITION_COLUMNS``
    one valid position report per row (types 1/2/3, 18, 19, 27 or an export row).
``STATIC_COLUMNS``
    one static/voyage report per row (types 5, 19, 24, or an export's static columns).
``SNAPSHOT_COLUMNS``
    one ship of one (area, minute) snapshot per row, with its search radius:
    the input of the engine. The engine adds ``k``, ``entropy`` and ``deci``.

:class:`Snapshot` is one (area, minute) of ``SNAPSHOT_COLUMNS`` rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from typing import cast

import numpy as np
import pandas as pd

POSITION_COLUMNS: dict[str, str] = {
    "time_ms": "int64",        # report time, unix ms UTC (first reception for NMEA)
    "mmsi": "int64",
    "msg_type": "int16",       # AIS message type; 0 for export rows
    "lat": "float64",          # degrees, valid range only
    "lon": "float64",
    "sog_knots": "float64",    # NaN = not available (102.3)
    "cog_deg": "float64",      # NaN = not available (360)
    "heading_deg": "float64",  # NaN = not available (511)
    "nav_status": "int16",     # 0-15 as sent; -1 unknown
    "ship_class": "object",    # "A" or "B"
}

STATIC_COLUMNS: dict[str, str] = {
    "time_ms": "int64",
    "mmsi": "int64",
    "msg_type": "int16",
    "ship_class": "object",
    "name": "object",          # None when unknown
    "ship_type": "float64",    # NaN when unknown
    "to_bow_m": "float64",
    "to_stern_m": "float64",
    "to_port_m": "float64",
    "to_starboard_m": "float64",
    "length_m": "float64",     # to_bow + to_stern; NaN when unknown (0 or not sent)
}

SNAPSHOT_COLUMNS: dict[str, str] = {
    "area": "object",
    "minute": "datetime64[ns, UTC]",  # start of the minute
    "mmsi": "int64",
    "lon": "float64",
    "lat": "float64",
    "x_deg": "float64",        # engine coordinates (degrees mode: lon; local mode: projected, in degrees)
    "y_deg": "float64",
    "sog_knots": "float64",
    "ship_class": "object",
    "length_m": "float64",     # NaN = unknown
    "interval_s": "float64",   # mean report interval t; NaN = unknown
    "d_min_deg": "float64",    # distance to nearest other ship, floored; NaN when alone
    "radius_deg": "float64",   # r of Eq. 25-26
}

RESULT_COLUMNS: dict[str, str] = {"k": "int64", "entropy": "float64", "deci": "float64"}


def empty_frame(columns: dict[str, str]) -> pd.DataFrame:
    """An empty frame with the given columns and dtypes."""
    return pd.DataFrame({name: pd.Series(dtype=dtype) for name, dtype in columns.items()})


def conform(frame: pd.DataFrame, columns: dict[str, str]) -> pd.DataFrame:
    """Select and cast ``frame`` to ``columns`` (a KeyError names a missing column)."""
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise KeyError(f"missing columns: {', '.join(missing)}")
    return frame[list(columns)].astype(columns)


def minute_floor_ms(time_ms: np.ndarray | int) -> np.ndarray | int:
    """Start of the UTC minute of a unix-ms time."""
    return (np.asarray(time_ms) // 60_000) * 60_000 if not np.isscalar(time_ms) else (int(cast(int, time_ms)) // 60_000) * 60_000


def ms_to_datetime(time_ms: int) -> datetime:
    """Unix ms to a timezone-aware UTC datetime."""
    return datetime.fromtimestamp(time_ms / 1000.0, tz=UTC)


@dataclass(frozen=True)
class Snapshot:
    """The ships of one area in one minute: the one type that crosses into ``service``.

    Attributes
    ----------
    area : str
        Area name.
    minute : datetime
        Start of the minute, timezone-aware UTC.
    coord_mode : str
        ``"degrees"`` or ``"local"``: how ``x_deg``/``y_deg`` were made.
    ships : DataFrame
        One row per ship with the ``SNAPSHOT_COLUMNS`` (``area`` and
        ``minute`` repeated on every row).
    """

    area: str
    minute: datetime
    coord_mode: str
    ships: pd.DataFrame

    @property
    def n_ships(self) -> int:
        return int(len(self.ships))
