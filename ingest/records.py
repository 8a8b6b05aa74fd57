"""Validation of position reports and the counting of everything rejected (docs/method.md §6).

One vocabulary of reject reasons serves every input (NMEA lines, CSV and
Parquet rows): :class:`Reason`. Nothing is dropped silently: whatever is not
turned into a record goes through a :class:`RejectCounter`, which counts it by
reason and, when given a file, writes it there with its reason (one JSON object
per line: ``{"reason", "source", "input"}``).

"Not available" values of ITU-R M.1371 become nulls: ``sog 102.3``,
``cog 360``, ``heading 511``. A position of ``lat 91`` / ``lon 181`` is "not
available" too, and a report without a usable position is rejected as
``no_position`` (it cannot be a point of a snapshot).

Field warnings: a COG or heading outside ``[0, 360)`` (other than its "not
available" value) does not reject the report. The position is kept, the field
becomes null, and the case is counted under its own reason
(``cog_out_of_range``, ``heading_out_of_range``: :data:`FIELD_WARNINGS`) as a
*warning*: :meth:`RejectCounter.warn`, ``MinuteCounts.warnings`` and the
``ingest_stats.warnings_json`` column, never in ``rejected``. Neither field
is used by the index, and rejecting the report would take the ship out of its
minute. A SOG out of range still rejects the report (the radius needs it).
"""

from __future__ import annotations

import json
import math
import threading
from collections import Counter
from enum import StrEnum
from pathlib import Path
from typing import IO, Any

import numpy as np
import pandas as pd

MMSI_MIN = 100_000_000
MMSI_MAX = 999_999_999
LAT_NOT_AVAILABLE = 91.0
LON_NOT_AVAILABLE = 181.0
SOG_NOT_AVAILABLE = 102.3
COG_NOT_AVAILABLE = 360.0
HEADING_NOT_AVAILABLE = 511.0
MIN_TIME_MS = -62_135_596_800_000
"""The first millisecond of the year 1 (unix ms): earlier "times" are not times."""
MAX_TIME_MS = 253_402_300_799_999
"""The last millisecond of the year 9999: later "times" are not times (and cannot be printed)."""


class Reason(StrEnum):
    """Why an input line, message or row was not turned into a record."""

    # framing (NMEA)
    BAD_CHECKSUM = "bad_checksum"
    MALFORMED_SENTENCE = "malformed_sentence"
    BAD_TAG_BLOCK = "bad_tag_block"
    NOT_AIS = "not_ais"                      # another NMEA sentence ($GPRMC, $PFOO, ...) or text
    ORPHAN_FRAGMENT = "orphan_fragment"      # a multipart fragment whose message never completed
    DECODE_ERROR = "decode_error"            # pyais could not decode the payload
    LINE_TOO_LONG = "line_too_long"          # a line longer than ingest.max_line_bytes, dropped by the source
    # content (NMEA and exports)
    BAD_MMSI = "bad_mmsi"                    # not a 9-digit MMSI
    NO_POSITION = "no_position"              # lat 91 / lon 181 or missing
    LAT_OUT_OF_RANGE = "lat_out_of_range"
    LON_OUT_OF_RANGE = "lon_out_of_range"
    SOG_OUT_OF_RANGE = "sog_out_of_range"
    COG_OUT_OF_RANGE = "cog_out_of_range"
    HEADING_OUT_OF_RANGE = "heading_out_of_range"
    BAD_TIME = "bad_time"                    # unparseable or missing timestamp
    MALFORMED_ROW = "malformed_row"          # a CSV row with wrong fields or non-numeric values
    NOT_A_VESSEL = "not_a_vessel"            # an export row of a base station, AtoN or SAR aircraft
    # pipeline
    NO_TIME = "no_time"                      # decodable, but the input carries no time: cannot be put in a minute
    LATE = "late"                            # live: arrived after its minute was closed
    FUTURE_TIME = "future_time"              # live: stamped minutes after the wall clock (a bad clock)


FIELD_WARNINGS: frozenset[Reason] = frozenset({Reason.COG_OUT_OF_RANGE, Reason.HEADING_OUT_OF_RANGE})
"""Reasons that null one field of a report and keep the report (counted as warnings, not rejects)."""


class RejectCounter:
    """Counts rejects by reason and optionally keeps them in a JSON-lines file.

    Thread-safe, so a source thread and the worker may share one.

    Parameters
    ----------
    path : path-like, optional
        When given, every reject is appended there as
        ``{"reason": ..., "source": ..., "input": ...}``.
    """

    def __init__(self, path: str | Path | None = None) -> None:
        self.counts: Counter[str] = Counter()
        self.warnings: Counter[str] = Counter()
        """Field warnings by reason (:data:`FIELD_WARNINGS`): reports kept with a field set to null."""
        self._lock = threading.Lock()
        self._file: IO[str] | None = None
        if path:
            p = Path(path)
            p.parent.mkdir(parents=True, exist_ok=True)
            self._file = p.open("a", encoding="utf-8")

    def add(self, reason: Reason | str, raw: Any = None, *, source: str = "", n: int = 1) -> None:
        """Count ``n`` rejects for ``reason``; keep ``raw`` (a line or a row dict) when keeping."""
        key = str(reason)
        with self._lock:
            self.counts[key] += n
            if self._file is not None:
                self._file.write(json.dumps({"reason": key, "source": source, "input": raw}, default=str) + "\n")

    def add_frame(self, reasons: pd.Series, rows: pd.DataFrame | None = None, *, source: str = "") -> None:
        """Count a vector of reasons (one per rejected row), keeping the rows when keeping."""
        if reasons.empty:
            return
        with self._lock:
            for key, n in reasons.astype(str).value_counts().items():
                self.counts[str(key)] += int(n)
            if self._file is not None:
                records = rows.to_dict(orient="records") if rows is not None else [None] * len(reasons)
                for reason, row in zip(reasons.astype(str), records, strict=True):
                    self._file.write(json.dumps({"reason": reason, "source": source, "input": row}, default=str) + "\n")

    def warn(self, reason: Reason | str, raw: Any = None, *, source: str = "", n: int = 1) -> None:
        """Count ``n`` field warnings for ``reason`` (the report was kept); kept in the file with ``"kept": true``."""
        key = str(reason)
        with self._lock:
            self.warnings[key] += n
            if self._file is not None:
                self._file.write(json.dumps({"reason": key, "source": source, "input": raw, "kept": True},
                                            default=str) + "\n")

    def warn_frame(self, reasons: pd.Series, rows: pd.DataFrame | None = None, *, source: str = "") -> None:
        """Count a vector of field warnings (one per warning; ``rows`` aligned with it when keeping)."""
        if reasons.empty:
            return
        with self._lock:
            for key, n in reasons.astype(str).value_counts().items():
                self.warnings[str(key)] += int(n)
            if self._file is not None:
                records = rows.to_dict(orient="records") if rows is not None else [None] * len(reasons)
                for reason, row in zip(reasons.astype(str), records, strict=True):
                    self._file.write(json.dumps({"reason": reason, "source": source, "input": row, "kept": True},
                                                default=str) + "\n")

    def warnings_dict(self) -> dict[str, int]:
        """The field warnings by reason, in name order."""
        with self._lock:
            return dict(sorted(self.warnings.items()))

    @property
    def total(self) -> int:
        with self._lock:
            return int(sum(self.counts.values()))

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self.counts.items()))

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> RejectCounter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _nan_if(value: float | None, sentinel: float) -> float:
    if value is None:
        return math.nan
    v = float(value)
    return math.nan if v == sentinel else v


def check_position(
    mmsi: int, lat: float | None, lon: float | None, sog: float | None, cog: float | None, heading: float | None
) -> tuple[Reason | None, float, float, float, float, float, tuple[Reason, ...]]:
    """Validate one decoded position report.

    Returns
    -------
    (reason, lat, lon, sog_knots, cog_deg, heading_deg, warnings)
        ``reason`` is ``None`` for a valid report; values have "not
        available" mapped to NaN. ``warnings`` are the field warnings of a
        valid report (:data:`FIELD_WARNINGS`): a COG or heading out of range,
        returned as NaN.

    Examples
    --------
    >>> check_position(211000001, 50.8, -1.3, 5.0, 90.0, 360.0)
    (None, 50.8, -1.3, 5.0, 90.0, nan, (<Reason.HEADING_OUT_OF_RANGE: 'heading_out_of_range'>,))
    """
    nan = math.nan
    if not (MMSI_MIN <= int(mmsi) <= MMSI_MAX):
        return Reason.BAD_MMSI, nan, nan, nan, nan, nan, ()
    if lat is None or lon is None:
        return Reason.NO_POSITION, nan, nan, nan, nan, nan, ()
    lat_f, lon_f = float(lat), float(lon)
    if lat_f == LAT_NOT_AVAILABLE or lon_f == LON_NOT_AVAILABLE or math.isnan(lat_f) or math.isnan(lon_f):
        return Reason.NO_POSITION, nan, nan, nan, nan, nan, ()
    if not -90.0 <= lat_f <= 90.0:
        return Reason.LAT_OUT_OF_RANGE, nan, nan, nan, nan, nan, ()
    if not -180.0 <= lon_f <= 180.0:
        return Reason.LON_OUT_OF_RANGE, nan, nan, nan, nan, nan, ()
    sog_f = _nan_if(sog, SOG_NOT_AVAILABLE)
    if not math.isnan(sog_f) and not 0.0 <= sog_f < SOG_NOT_AVAILABLE:
        return Reason.SOG_OUT_OF_RANGE, nan, nan, nan, nan, nan, ()
    warnings: tuple[Reason, ...] = ()
    cog_f = _nan_if(cog, COG_NOT_AVAILABLE)
    if not math.isnan(cog_f) and not 0.0 <= cog_f < 360.0:
        cog_f, warnings = nan, (Reason.COG_OUT_OF_RANGE,)
    hdg_f = _nan_if(heading, HEADING_NOT_AVAILABLE)
    if not math.isnan(hdg_f) and not 0.0 <= hdg_f < 360.0:
        hdg_f, warnings = nan, (*warnings, Reason.HEADING_OUT_OF_RANGE)
    return None, lat_f, lon_f, sog_f, cog_f, hdg_f, warnings


def validate_position_frame(frame: pd.DataFrame) -> tuple[pd.DataFrame, pd.Series, pd.Series]:
    """Vectorised :func:`check_position` for export rows.

    ``frame`` has at least ``time_ms`` (nullable), ``mmsi`` (nullable), ``lat``,
    ``lon``, ``sog_knots``, ``cog_deg``, ``heading_deg`` as floats (NaN where
    missing). Returns the valid rows (sentinels mapped to NaN, ``mmsi`` and
    ``time_ms`` as int64), for the rejected rows a Series of reasons
    indexed like ``frame``, and the field warnings of the valid rows (a COG
    or heading out of range, returned as NaN): a Series of reasons, one per
    warning, indexed by the row's label in ``frame``. The first failing rule
    names the reason, in the order of :func:`check_position`. A time outside
    the years 1-9999 (:data:`MIN_TIME_MS`, :data:`MAX_TIME_MS`) is a
    ``bad_time``, like a missing one.
    """
    n = len(frame)
    reason = np.full(n, "", dtype=object)

    def mark(mask: np.ndarray, why: Reason) -> None:
        free = (reason == "") & mask
        reason[free] = str(why)

    time_ms = pd.to_numeric(frame["time_ms"], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    mmsi = pd.to_numeric(frame["mmsi"], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    lat = pd.to_numeric(frame["lat"], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    lon = pd.to_numeric(frame["lon"], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    sog = pd.to_numeric(frame["sog_knots"], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    cog = pd.to_numeric(frame["cog_deg"], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    hdg = pd.to_numeric(frame["heading_deg"], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)

    with np.errstate(invalid="ignore"):
        mark(~((time_ms >= MIN_TIME_MS) & (time_ms <= MAX_TIME_MS)), Reason.BAD_TIME)  # also NaN
        mark(~(np.isfinite(mmsi) & (mmsi >= MMSI_MIN) & (mmsi <= MMSI_MAX) & (mmsi == np.floor(mmsi))), Reason.BAD_MMSI)
        mark(np.isnan(lat) | np.isnan(lon) | (lat == LAT_NOT_AVAILABLE) | (lon == LON_NOT_AVAILABLE), Reason.NO_POSITION)
        mark(~((lat >= -90) & (lat <= 90)), Reason.LAT_OUT_OF_RANGE)
        mark(~((lon >= -180) & (lon <= 180)), Reason.LON_OUT_OF_RANGE)
        sog = np.where(sog == SOG_NOT_AVAILABLE, np.nan, sog)
        cog = np.where(cog == COG_NOT_AVAILABLE, np.nan, cog)
        hdg = np.where(hdg == HEADING_NOT_AVAILABLE, np.nan, hdg)
        mark(~np.isnan(sog) & ~((sog >= 0) & (sog < SOG_NOT_AVAILABLE)), Reason.SOG_OUT_OF_RANGE)
        bad_cog = ~np.isnan(cog) & ~((cog >= 0) & (cog < 360))
        bad_hdg = ~np.isnan(hdg) & ~((hdg >= 0) & (hdg < 360))

    ok = reason == ""
    cog = np.where(bad_cog, np.nan, cog)
    hdg = np.where(bad_hdg, np.nan, hdg)
    warn_rows = np.concatenate([np.flatnonzero(ok & bad_cog), np.flatnonzero(ok & bad_hdg)])
    warn_why = [str(Reason.COG_OUT_OF_RANGE)] * int(np.count_nonzero(ok & bad_cog)) + \
        [str(Reason.HEADING_OUT_OF_RANGE)] * int(np.count_nonzero(ok & bad_hdg))
    warned = pd.Series(warn_why, index=frame.index[warn_rows], dtype=object)
    clean = frame.loc[ok].copy()
    clean["time_ms"] = time_ms[ok].astype(np.int64)
    clean["mmsi"] = mmsi[ok].astype(np.int64)
    clean["lat"] = lat[ok]
    clean["lon"] = lon[ok]
    clean["sog_knots"] = sog[ok]
    clean["cog_deg"] = cog[ok]
    clean["heading_deg"] = hdg[ok]
    rejected = pd.Series(reason[~ok], index=frame.index[~ok], dtype=object)
    return clean, rejected, warned
