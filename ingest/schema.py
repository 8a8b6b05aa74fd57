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

Rows sharing ``area`` and ``minute`` form one snapshot.
"""

from __future__ import annotations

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


def with_dtypes(frame: pd.DataFrame, columns: dict[str, str]) -> pd.DataFrame:
    """``frame.astype(columns)`` casting only the columns not of their dtype yet: ``frame`` itself
    when every one is (pandas' ``astype`` copies and reassembles every column either way)."""
    differ = {name: dtype for name, dtype in columns.items() if str(frame[name].dtype) != dtype}
    return frame.astype(differ) if differ else frame


def empty_frame(columns: dict[str, str]) -> pd.DataFrame:
    """An empty frame with the given columns and dtypes."""
    return pd.DataFrame({name: pd.Series(dtype=dtype) for name, dtype in columns.items()})

