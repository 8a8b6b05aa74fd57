"""Historical AIS exports (CSV, Parquet, compressed) into position and static frames (docs/method.md §5-6).

Known formats, recognised by their header (:func:`detect_format`):

``noaa``
    NOAA MarineCadastre: ``MMSI,BaseDateTime,LAT,LON,SOG,COG,Heading,
    VesselName,IMO,CallSign,VesselType,Status,Length,Width,Draft,Cargo,
    TransceiverClass``.
``noaa_snake``
    the newer MarineCadastre header: ``mmsi,base_date_time,latitude,longitude,
    sog,cog,heading,vessel_name,imo,call_sign,vessel_type,status,length,width,
    draft,cargo,transceiver``.
``dma``
    Danish Maritime Authority: ``# Timestamp,Type of mobile,MMSI,Latitude,
    Longitude,Navigational status,ROT,SOG,COG,Heading,...,Length,...`` with
    day-first times (``08/02/2018 00:00:00``) and text navigational status.
``solent``
    decoded positions ``Time,MMSI,Latitude_degrees,Longitude_degrees,
    COG_degrees,SOG_knots``.
``plain``
    ``timestamp,mmsi,lat,lon,sog,cog,heading,...`` (optionally ``status``).

Anything else is read with a column mapping ``{our_field: file_column}``
(fields ``time, mmsi, lat, lon, sog_knots, cog_deg, heading_deg, length_m,
ship_class``, and optionally ``nav_status, name, ship_type``), the
``[ingest.columns]`` table of the config.

Files may be ``.csv``, ``.parquet``, ``.csv.gz``, ``.csv.bz2``, ``.csv.xz`` or
``.zip`` (every ``.csv``/``.txt`` member that is not hidden, in name order);
opening and decompression are :mod:`ingest.files`'. :func:`iter_export` reads a block at a time
(bounded memory); :func:`read_export` reads everything.

Rules
-----
* Every data row is a position, a duplicate, or a counted reject: a row with
  the wrong number of fields or a non-numeric value in a numeric column is
  ``malformed_row``, an empty or unparseable time ``bad_time``, the rest as
  :func:`ingest.records.validate_position_frame` says.
* Times without a zone are UTC. A numeric time column (generic mapping) is
  unix seconds, or unix ms when above 1e11.
* Duplicates: rows with the same MMSI, time and position (docs/method.md §5); the
  first is kept and the others counted. In block reading, a duplicate is
  found within its block and against the previous block.
* Class: ``TransceiverClass``/``transceiver``/``Type of mobile`` (``A``,
  ``B``, ``Class A``, ``Class B``); empty, ``Undefined`` or a file without a
  class column means Class A. Rows of other kinds of station (base station,
  AtoN, SAR aircraft, ...) are not vessels: they are counted as
  ``not_a_vessel`` and kept out, as their NMEA messages (types 4, 21, 9) are.
* The rejects file keeps a rejected row's columns that the format uses (a
  row with the wrong number of fields: its whole text).
* Lines may end in LF, CRLF or CR; quoted values may hold line ends and
  commas. Bytes that are not UTF-8 become U+FFFD, so their row is counted
  (as ``malformed_row`` when the value is a number), not the file refused.
* A time outside the years 1-9999 is ``bad_time``.
* A damaged file (a compressed stream, a zip member, a Parquet page) or a
  row longer than the read block raises :class:`~ingest.errors.SourceError`;
  the blocks before the damage were already yielded and counted. A column
  the format uses that appears twice in the header is an
  :class:`~ingest.errors.InputError`.
* Statics: a clean row with a length (``Length`` > 0) gives a static record
  (``msg_type`` 0, only ``length_m``, ``name`` and ``ship_type`` known); a
  ship's repeated identical static values are emitted once per block.
"""

from __future__ import annotations

import codecs
import csv
import io
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO, Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from ingest import files
from ingest.errors import InputError, SourceError
from ingest.records import Reason, RejectCounter, validate_position_frame
from ingest.schema import POSITION_COLUMNS, STATIC_COLUMNS, empty_frame

FIELDS = ("time", "mmsi", "lat", "lon", "sog_knots", "cog_deg", "heading_deg", "length_m", "ship_class",
          "nav_status", "name", "ship_type")
REQUIRED_FIELDS = ("time", "mmsi", "lat", "lon")
NOT_A_VESSEL = str(Reason.NOT_A_VESSEL)
"""Reject reason for rows of base stations, AtoN, SAR aircraft (``Reason.NOT_A_VESSEL``)."""

NULL_STRINGS = ["", "None", "NULL", "null", "NaN", "nan", "NA", "N/A"]
DEFAULT_BLOCK_BYTES = 32 << 20
MAX_HEADER_BYTES = 1 << 20
"""A CSV whose first line end is further in than this has no header line: it is refused."""
# a damaged file or compressed stream (ingest.files.READ_ERRORS)
_READ_ERRORS = files.READ_ERRORS


@dataclass(frozen=True)
class ExportFormat:
    """A known export layout: our field -> the file's column, and how to read its times."""

    name: str
    columns: Mapping[str, str]
    time_format: str | None = "ISO8601"   # a pandas format, or None for "number or ISO"
    nav_status_text: bool = False


FORMATS: dict[str, ExportFormat] = {
    "noaa": ExportFormat("noaa", {
        "time": "BaseDateTime", "mmsi": "MMSI", "lat": "LAT", "lon": "LON", "sog_knots": "SOG",
        "cog_deg": "COG", "heading_deg": "Heading", "length_m": "Length", "ship_class": "TransceiverClass",
        "nav_status": "Status", "name": "VesselName", "ship_type": "VesselType"}),
    "noaa_snake": ExportFormat("noaa_snake", {
        "time": "base_date_time", "mmsi": "mmsi", "lat": "latitude", "lon": "longitude", "sog_knots": "sog",
        "cog_deg": "cog", "heading_deg": "heading", "length_m": "length", "ship_class": "transceiver",
        "nav_status": "status", "name": "vessel_name", "ship_type": "vessel_type"}),
    "dma": ExportFormat("dma", {
        "time": "# Timestamp", "mmsi": "MMSI", "lat": "Latitude", "lon": "Longitude", "sog_knots": "SOG",
        "cog_deg": "COG", "heading_deg": "Heading", "length_m": "Length", "ship_class": "Type of mobile",
        "nav_status": "Navigational status", "name": "Name", "ship_type": "Ship type"},
        time_format="%d/%m/%Y %H:%M:%S", nav_status_text=True),
    "solent": ExportFormat("solent", {
        "time": "Time", "mmsi": "MMSI", "lat": "Latitude_degrees", "lon": "Longitude_degrees",
        "sog_knots": "SOG_knots", "cog_deg": "COG_degrees"}),
    "plain": ExportFormat("plain", {
        "time": "timestamp", "mmsi": "mmsi", "lat": "lat", "lon": "lon", "sog_knots": "sog", "cog_deg": "cog",
        "heading_deg": "heading", "nav_status": "status", "length_m": "length"}, time_format=None),
}

# DMA "Navigational status" text -> ITU-R M.1371 code (matched case-insensitively)
DMA_NAV_STATUS: dict[str, int] = {
    "under way using engine": 0, "at anchor": 1, "not under command": 2, "restricted maneuverability": 3,
    "restricted manoeuverability": 3, "restricted manoeuvrability": 3, "constrained by her draught": 4,
    "moored": 5, "aground": 6, "engaged in fishing": 7, "under way sailing": 8,
    "reserved for future amendment [hsc]": 9, "reserved for future amendment [wig]": 10,
    "power-driven vessel towing astern": 11, "power-driven vessel pushing ahead or towing alongside": 12,
    "reserved for future use": 13, "ais-sart": 14, "unknown value": 15,
}
CLASS_VALUES = {"a": "A", "class a": "A", "b": "B", "class b": "B", "undefined": "A", "unknown": "A"}


@dataclass
class ExportResult:
    """What one read gave.

    Attributes
    ----------
    positions : DataFrame
        ``POSITION_COLUMNS``, valid, duplicates removed, in file order.
    statics : DataFrame
        ``STATIC_COLUMNS`` from the length column.
    rows : int
        Data rows read (header excluded), malformed ones included.
    duplicates : int
        Rows dropped as duplicates (same MMSI, time, position).
    rejected : int
        Rows rejected (counted by reason in the :class:`RejectCounter`).
    format : str
        The detected format's name, or ``"mapping"``.
    warnings : int
        Field warnings of kept rows (a COG or heading out of range, set to null; counted by
        reason in the :class:`RejectCounter`'s ``warnings``).
    """

    positions: pd.DataFrame
    statics: pd.DataFrame
    rows: int = 0
    duplicates: int = 0
    rejected: int = 0
    format: str = ""
    warnings: int = 0


# --------------------------------------------------------------------------- format detection


def detect_format(header: list[str]) -> ExportFormat | None:
    """The known format whose columns the header holds (None when no known format matches)."""
    names = {h.strip() for h in header}
    for fmt in FORMATS.values():
        if all(fmt.columns[f] in names for f in REQUIRED_FIELDS):
            return fmt
    return None


def _mapping_format(columns: Mapping[str, Any]) -> ExportFormat:
    mapping = {k: str(v) for k, v in columns.items() if v}
    unknown = sorted(set(mapping) - set(FIELDS))
    if unknown:
        raise InputError(
            f"columns: unknown field(s) {', '.join(unknown)}; fields are {', '.join(FIELDS)}",
            details={"parameter": "columns"},
        )
    missing = [f for f in REQUIRED_FIELDS if f not in mapping]
    if missing:
        raise InputError(
            f"columns: the mapping needs {', '.join(missing)} (our field = the file's column name)",
            details={"parameter": "columns"},
        )
    return ExportFormat("mapping", mapping, time_format=None)


def _choose_format(header: list[str], columns: Mapping[str, Any] | None, where: str) -> ExportFormat:
    if columns and any(columns.values()):
        fmt = _mapping_format(columns)
    else:
        found = detect_format(header)
        if found is None:
            raise InputError(
                f"{where}: unknown export header ({', '.join(header[:8])}{', ...' if len(header) > 8 else ''}); "
                "give a column mapping ([ingest.columns] time = ..., mmsi = ..., lat = ..., lon = ...)",
                details={"parameter": "columns"},
            )
        fmt = found
    absent = [c for f, c in fmt.columns.items() if f in REQUIRED_FIELDS and c not in {h.strip() for h in header}]
    if absent:
        raise InputError(f"{where}: column(s) {', '.join(absent)} not in the file's header",
                         details={"parameter": "columns"})
    names = [h.strip() for h in header]
    twice = sorted({c for c in fmt.columns.values() if names.count(c) > 1})
    if twice:
        raise InputError(f"{where}: column(s) {', '.join(twice)} appear more than once in the header; "
                         "rename the copies (or map another column)", details={"parameter": "columns"})
    return fmt


# --------------------------------------------------------------------------- normalisation
#
# Columns stay pyarrow arrays: a clean block is converted by pyarrow casts
# (fast, vectorised); only a block whose cast fails (a stray non-numeric
# value, mixed time formats) takes the slower per-value pandas path.

_NULLS_LOWER = [s.lower() for s in NULL_STRINGS]


def _is_text(t: pa.DataType) -> bool:
    return pa.types.is_string(t) or pa.types.is_large_string(t)


def _text(arr: pa.Array) -> pa.Array:
    """A column as text: pyarrow's cast, or each value's ``str`` for types it cannot cast (lists, structs)."""
    if _is_text(arr.type):
        return arr
    try:
        return pc.cast(arr, pa.string())
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):  # also binary values that are not UTF-8
        return pa.array([None if v is None else str(v) for v in arr.to_pylist()], type=pa.string())


def _numeric(arr: pa.Array) -> tuple[np.ndarray, np.ndarray]:
    """Floats (NaN where empty) and a mask of present-but-not-numeric values."""
    n = len(arr)
    t = arr.type
    if pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_decimal(t) or pa.types.is_null(t):
        # safe=False: integers beyond 2**53 become the nearest float (range checks reject them)
        return np.asarray(pc.cast(arr, pa.float64(), safe=False).to_numpy(zero_copy_only=False),
                          dtype=np.float64), np.zeros(n, dtype=bool)
    arr = _text(arr)
    trimmed = pc.utf8_trim_whitespace(arr)
    try:
        return np.asarray(pc.cast(trimmed, pa.float64()).to_numpy(zero_copy_only=False), dtype=np.float64), \
            np.zeros(n, dtype=bool)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        pass
    raw = pd.Series(trimmed.to_numpy(zero_copy_only=False), dtype=object)
    num = pd.to_numeric(raw, errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    present = raw.notna().to_numpy() & ~raw.astype(str).str.lower().isin(_NULLS_LOWER).to_numpy()
    return num, present & np.isnan(num)


def _epoch_ms(num: np.ndarray) -> np.ndarray:
    """Unix seconds, or ms when above 1e11, to ms."""
    return np.where(num > 1e11, num, num * 1000.0).round()


def _timestamp_ms(arr: pa.Array) -> np.ndarray:
    """A pyarrow timestamp array (zone-less = UTC) to unix ms as float, NaN where null."""
    ms = pc.cast(pc.cast(arr, pa.timestamp("ms", tz=arr.type.tz), safe=False), pa.int64())
    return np.asarray(pc.cast(ms, pa.float64()).to_numpy(zero_copy_only=False), dtype=np.float64)


def _times_ms(arr: pa.Array, time_format: str | None) -> np.ndarray:
    """Unix ms as float, NaN where empty or unparseable; zone-less times are UTC."""
    t = arr.type
    if pa.types.is_timestamp(t):
        return _timestamp_ms(arr)
    if pa.types.is_date(t):
        return _timestamp_ms(pc.cast(arr, pa.timestamp("ms")))
    if not _is_text(t):
        num, _bad = _numeric(arr)
        return _epoch_ms(num)
    arr = pc.utf8_trim_whitespace(arr)
    if time_format is None:
        try:
            return _epoch_ms(np.asarray(pc.cast(arr, pa.float64()).to_numpy(zero_copy_only=False), dtype=np.float64))
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            time_format = "ISO8601"
    if time_format == "ISO8601":
        for target in (pa.timestamp("ms"), pa.timestamp("ms", tz="UTC")):
            try:
                return _timestamp_ms(pc.cast(arr, target))
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
                continue
    elif "%" in time_format and "%f" not in time_format:
        return _timestamp_ms(pc.strptime(arr, format=time_format, unit="ms", error_is_null=True))
    raw = pd.Series(arr.to_numpy(zero_copy_only=False), dtype=object)
    return _ms_of(pd.to_datetime(raw, format=time_format, utc=True, errors="coerce"))


def _ms_of(ts: pd.Series) -> np.ndarray:
    """Unix ms (float, exact below 2**53) of a UTC datetime Series, NaN where NaT."""
    missing = ts.isna().to_numpy()
    # in ms, not ns: years 1-9999 fit (ns overflows before 1678 and after 2262)
    ms = pd.DatetimeIndex(ts).as_unit("ms").asi8.astype(np.float64)
    ms[missing] = np.nan
    return ms


def _lookup(arr: pa.Array, table: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Case-insensitive lookup of text values: (index into table keys or -1, is_null, found)."""
    text = _text(arr)
    lower = pc.utf8_lower(pc.utf8_trim_whitespace(text))
    keys = list(table)
    idx = np.asarray(pc.fill_null(pc.index_in(lower, value_set=pa.array(keys)), -1).to_numpy(zero_copy_only=False),
                     dtype=np.int64)
    null = np.asarray(pc.fill_null(pc.or_(pc.is_null(lower), pc.is_in(lower, value_set=pa.array(_NULLS_LOWER))),
                                   True).to_numpy(zero_copy_only=False), dtype=bool)
    return idx, null, idx >= 0


def _nav_status(arr: pa.Array | None, n: int, text: bool) -> tuple[np.ndarray, np.ndarray]:
    if arr is None:
        return np.full(n, -1, dtype=np.int16), np.zeros(n, dtype=bool)
    if text:
        idx, _null, found = _lookup(arr, DMA_NAV_STATUS)
        codes = np.asarray(list(DMA_NAV_STATUS.values()), dtype=np.int16)
        return np.where(found, codes[np.maximum(idx, 0)], -1).astype(np.int16), np.zeros(n, dtype=bool)
    num, bad = _numeric(arr)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(num) & (num >= 0) & (num <= 15) & (num == np.floor(num))
    return np.where(ok, num, -1).astype(np.int16), bad


def _ship_class(arr: pa.Array | None, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Class "A"/"B" per row and a mask of rows that are not vessels."""
    if arr is None:
        return np.full(n, "A", dtype=object), np.zeros(n, dtype=bool)
    idx, null, found = _lookup(arr, CLASS_VALUES)
    values = np.asarray(list(CLASS_VALUES.values()), dtype=object)
    cls = np.where(found, values[np.maximum(idx, 0)], "A").astype(object)
    return cls, ~found & ~null


def _duplicated(keys: pd.DataFrame) -> np.ndarray:
    """Rows repeating an earlier row's (mmsi, time_ms, lat, lon); only rows sharing MMSI and time are compared."""
    n = len(keys)
    mmsi = keys["mmsi"].to_numpy()
    t = keys["time_ms"].to_numpy()
    order = np.lexsort((mmsi, t))
    ms, ts = mmsi[order], t[order]
    tie = (ms[1:] == ms[:-1]) & (ts[1:] == ts[:-1])
    dup = np.zeros(n, dtype=bool)
    if not np.any(tie):
        return dup
    cand = np.unique(np.concatenate((order[1:][tie], order[:-1][tie])))  # file order
    dup[cand] = keys.iloc[cand].duplicated(keep="first").to_numpy()
    return dup


class _Normaliser:
    """Turns raw column blocks into positions/statics, counting rejects and duplicates."""

    def __init__(self, fmt: ExportFormat, rejects: RejectCounter, source: str) -> None:
        self.fmt = fmt
        self.rejects = rejects
        self.source = source
        self._prev_keys: pd.DataFrame | None = None

    def __call__(self, block: pa.RecordBatch | pa.Table) -> ExportResult:
        fmt, n = self.fmt, block.num_rows
        names = block.schema.names
        cols = {f: block.column(names.index(c)) for f, c in fmt.columns.items() if c in names}
        cols = {f: (c.combine_chunks() if isinstance(c, pa.ChunkedArray) else c) for f, c in cols.items()}
        malformed = np.zeros(n, dtype=bool)
        nums: dict[str, np.ndarray] = {}
        for f in ("mmsi", "lat", "lon", "sog_knots", "cog_deg", "heading_deg", "length_m", "ship_type"):
            if f in cols:
                nums[f], bad = _numeric(cols[f])
                if f != "ship_type":  # a text ship type ("Cargo", "Undefined") is only unknown
                    malformed |= bad
            else:
                nums[f] = np.full(n, np.nan)
        nav, bad_nav = _nav_status(cols.get("nav_status"), n, fmt.nav_status_text)
        malformed |= bad_nav
        cls, not_vessel = _ship_class(cols.get("ship_class"), n)
        time_ms = _times_ms(cols["time"], fmt.time_format)

        frame = pd.DataFrame({
            "time_ms": time_ms, "mmsi": nums["mmsi"], "msg_type": np.zeros(n, dtype=np.int16),
            "lat": nums["lat"], "lon": nums["lon"], "sog_knots": nums["sog_knots"], "cog_deg": nums["cog_deg"],
            "heading_deg": nums["heading_deg"], "nav_status": nav, "ship_class": pd.Series(cls, dtype=object),
            "length_m": nums["length_m"], "ship_type": nums["ship_type"],
        })
        pre = np.full(n, "", dtype=object)
        pre[not_vessel] = NOT_A_VESSEL
        pre[malformed] = str(Reason.MALFORMED_ROW)
        first_pass = pre == ""
        clean, reasons, warned = validate_position_frame(frame.loc[first_pass])
        if not warned.empty:  # kept rows with a COG or heading set to null: counted, not rejected
            warned = warned.sort_index(kind="stable")
            warn_rows = block.take(pa.array(warned.index.to_numpy(dtype=np.int64))).to_pandas()
            self.rejects.warn_frame(warned.reset_index(drop=True), warn_rows, source=self.source)
        all_reasons = pd.concat([pd.Series(pre[~first_pass], index=frame.index[~first_pass], dtype=object),
                                 reasons])
        if not all_reasons.empty:
            all_reasons = all_reasons.sort_index()
            raw_rows = block.take(pa.array(all_reasons.index.to_numpy(dtype=np.int64))).to_pandas()
            raw_rows.index = all_reasons.index
            self.rejects.add_frame(all_reasons, raw_rows, source=self.source)

        # duplicates: same MMSI, time and position; the first kept, also across the previous block
        keys = clean[["mmsi", "time_ms", "lat", "lon"]].reset_index(drop=True)
        prev = self._prev_keys
        if prev is not None and len(prev) and len(keys):
            prev = prev[prev["time_ms"].to_numpy() >= keys["time_ms"].min()]
            dup = _duplicated(pd.concat([prev, keys], ignore_index=True))[len(prev):]
        else:
            dup = _duplicated(keys)
        self._prev_keys = keys
        clean = clean.loc[~dup]
        positions = clean[list(POSITION_COLUMNS)].astype(POSITION_COLUMNS).reset_index(drop=True)
        statics = self._statics(clean, cols.get("name"))
        return ExportResult(positions, statics, n, int(dup.sum()), int(len(all_reasons)), fmt.name,
                            warnings=int(len(warned)))

    @staticmethod
    def _statics(clean: pd.DataFrame, name_col: pa.Array | None) -> pd.DataFrame:
        length = clean["length_m"].to_numpy(dtype=np.float64)
        has = np.isfinite(length) & (length > 0)
        if not np.any(has):
            return empty_frame(STATIC_COLUMNS)
        s = clean.loc[has, ["time_ms", "mmsi", "ship_class", "ship_type", "length_m"]]
        block_rows = s.index.to_numpy(dtype=np.int64)  # clean keeps the block's row numbers
        if name_col is not None:
            enc = pc.dictionary_encode(name_col.take(pa.array(block_rows)))
            name_code = np.asarray(pc.fill_null(enc.indices, -1).to_numpy(zero_copy_only=False), dtype=np.int64)
            name_values = np.asarray(enc.dictionary.to_pylist() + [None], dtype=object)
        else:
            name_code = np.full(len(s), -1, dtype=np.int64)
            name_values = np.asarray([None], dtype=object)
        order = np.lexsort((s["time_ms"].to_numpy(), s["mmsi"].to_numpy()))
        vals = np.column_stack((s["mmsi"].to_numpy(dtype=np.float64), s["length_m"].to_numpy(dtype=np.float64),
                                s["ship_type"].to_numpy(dtype=np.float64), name_code.astype(np.float64)))[order]
        same = np.zeros(len(s), dtype=bool)
        if len(s) > 1:
            eq = (vals[1:] == vals[:-1]) | (np.isnan(vals[1:]) & np.isnan(vals[:-1]))
            same[1:] = eq.all(axis=1)
        pick = order[~same]
        out = pd.DataFrame({
            "time_ms": s["time_ms"].to_numpy(dtype=np.int64)[pick], "mmsi": s["mmsi"].to_numpy(dtype=np.int64)[pick],
            "msg_type": np.zeros(pick.size, dtype=np.int16),
            "ship_class": pd.Series(s["ship_class"].to_numpy(dtype=object)[pick], dtype=object),
            "name": pd.Series(name_values[name_code[pick]], dtype=object),
            "ship_type": s["ship_type"].to_numpy(dtype=np.float64)[pick],
            "to_bow_m": np.nan, "to_stern_m": np.nan, "to_port_m": np.nan, "to_starboard_m": np.nan,
            "length_m": s["length_m"].to_numpy(dtype=np.float64)[pick],
        })
        return out.astype(STATIC_COLUMNS)


# --------------------------------------------------------------------------- file access


def _is_csv_member(name: str) -> bool:
    return name.lower().endswith((".csv", ".txt")) and not files.is_hidden(PurePosixPath(name))


def _open_streams(path: Path) -> Iterator[tuple[str, IO[bytes]]]:
    """(name, binary stream) of each CSV inside ``path`` (:func:`ingest.files.iter_members`)."""
    found = False
    try:
        for name, stream in files.iter_members(path, accept=_is_csv_member):
            found = True
            yield name, stream
    except _READ_ERRORS as exc:
        raise SourceError(f"cannot read {path}: {exc}") from exc
    if not found and path.suffix.lower() in files.ARCHIVE_SUFFIXES:
        raise SourceError(f"{path}: the zip archive holds no .csv file")


class _Utf8Body(io.RawIOBase):
    """The rows after the header: ``rest`` (already read) then the stream, invalid UTF-8 as U+FFFD.

    pyarrow refuses a block with bytes that are not UTF-8 (and cannot hand
    such a row to the invalid-row handler); replaced, the value fails its
    column's parse and the row is counted like any other bad row.
    """

    def __init__(self, rest: bytes, stream: IO[bytes]) -> None:
        super().__init__()
        self._stream = stream
        self._decoder = codecs.getincrementaldecoder("utf-8")("replace")
        self._buf = self._decoder.decode(rest).encode("utf-8")
        self._pos = 0
        self._eof = False

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        while self._pos >= len(self._buf) and not self._eof:
            chunk = self._stream.read(1 << 20)
            if not chunk:
                self._eof = True
            self._buf = self._decoder.decode(chunk, final=not chunk).encode("utf-8")
            self._pos = 0
        n = min(len(b), len(self._buf) - self._pos)
        b[:n] = self._buf[self._pos : self._pos + n]
        self._pos += n
        return n


_LINE_END = re.compile(rb"\r\n|\r|\n")


def _header(stream: IO[bytes]) -> tuple[list[str], IO[bytes]]:
    """The header's column names and a stream of the rows after it.

    The header ends at the first CR, LF or CRLF (files with CR line ends
    too); it must be UTF-8 (else the file is not a text export).
    """
    data = b""
    while True:
        chunk = stream.read(64 << 10)
        data += chunk
        end = _LINE_END.search(data)
        # a CR at the very end of what was read may be the first half of a CRLF
        if (end and (end.end() < len(data) or end.group() != b"\r")) or not chunk:
            break
        if len(data) > MAX_HEADER_BYTES:
            raise SourceError(f"no header line in the first {MAX_HEADER_BYTES} bytes: give a CSV whose first "
                              "line names the columns")
    line, rest = (data[: end.start()], data[end.end() :]) if end else (data, b"")
    if not line and not rest:
        return [], io.BytesIO(b"")
    try:
        text = line.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise SourceError(
            "not a text export (its first line is not UTF-8): give a CSV, a compressed CSV or a Parquet file"
        ) from None
    return next(csv.reader([text]), []), io.BufferedReader(_Utf8Body(rest, stream), 1 << 20)


def _csv_blocks(stream: IO[bytes], header: list[str], block_bytes: int, on_invalid: Any,
                fmt: ExportFormat) -> Iterator[pa.RecordBatch]:
    """Record batches of the format's columns only, every value as text (empty = null)."""
    names = [h.strip() or f"_column{i}" for i, h in enumerate(header)]
    used = [c for c in names if c in set(fmt.columns.values())]
    try:
        reader = pacsv.open_csv(
            stream,
            read_options=pacsv.ReadOptions(column_names=names, block_size=block_bytes),
            # quoted values may hold line ends (one row, not two broken ones)
            parse_options=pacsv.ParseOptions(invalid_row_handler=on_invalid, newlines_in_values=True),
            convert_options=pacsv.ConvertOptions(
                include_columns=used, column_types={c: pa.string() for c in used}, null_values=NULL_STRINGS,
                strings_can_be_null=True),
        )
    except pa.ArrowInvalid as exc:
        if "Empty CSV file" in str(exc):
            return  # a header and no rows
        raise SourceError(f"cannot read the rows of the export: {exc}") from exc
    while True:
        try:
            block = reader.read_next_batch()
        except StopIteration:
            return
        except pa.ArrowInvalid as exc:
            raise SourceError(
                f"cannot read the rows of the export after the rows already read: {exc}; a row longer than "
                f"the read block ({block_bytes} bytes) or a damaged file"
            ) from exc
        yield block


def iter_export(
    path: str | Path,
    *,
    columns: Mapping[str, Any] | None = None,
    rejects: RejectCounter | None = None,
    source: str | None = None,
    block_bytes: int = DEFAULT_BLOCK_BYTES,
) -> Iterator[ExportResult]:
    """Read an export a block at a time (about ``block_bytes`` of text each); see :func:`read_export`."""
    p = Path(path)
    if not p.exists():
        raise SourceError(f"export file {p} not found")
    counter = rejects if rejects is not None else RejectCounter()
    if p.suffix.lower() == ".parquet":
        yield from _iter_parquet(p, columns, counter, source or str(p), block_bytes)
        return
    for name, stream in _open_streams(p):
        try:
            yield from _iter_csv(name, stream, columns, counter, source or name, block_bytes)
        except _READ_ERRORS as exc:
            raise SourceError(
                f"cannot read {name}: {exc}; the file is damaged or not in the format its name says "
                "(rows before the damage were read and counted)"
            ) from exc


def _iter_csv(name: str, stream: IO[bytes], columns: Mapping[str, Any] | None, counter: RejectCounter,
              src: str, block_bytes: int) -> Iterator[ExportResult]:
    """The blocks of one CSV stream (one file, or one member of a zip)."""
    header, stream = _header(stream)
    if not header:
        return
    fmt = _choose_format(header, columns, name)
    norm = _Normaliser(fmt, counter, src)
    invalid: list[str] = []

    def on_invalid(row: pacsv.InvalidRow, _acc: list[str] = invalid) -> str:
        _acc.append(row.text)
        return "skip"

    try:
        for block in _csv_blocks(stream, header, block_bytes, on_invalid, fmt):
            result = norm(block)
            if invalid:
                for text in invalid:
                    counter.add(Reason.MALFORMED_ROW, text, source=src)
                result.rows += len(invalid)
                result.rejected += len(invalid)
                invalid.clear()
            yield result
    except Exception:
        for text in invalid:  # rows read before the error are still counted
            counter.add(Reason.MALFORMED_ROW, text, source=src)
        raise
    if invalid:  # malformed rows after the last block
        for text in invalid:
            counter.add(Reason.MALFORMED_ROW, text, source=src)
        yield ExportResult(empty_frame(POSITION_COLUMNS), empty_frame(STATIC_COLUMNS), len(invalid), 0,
                           len(invalid), fmt.name)
        invalid.clear()


def _iter_parquet(p: Path, columns: Mapping[str, Any] | None, counter: RejectCounter, src: str,
                  block_bytes: int) -> Iterator[ExportResult]:
    try:
        pf = pq.ParquetFile(p)
        header = pf.schema_arrow.names
    except (OSError, pa.ArrowException, UnicodeDecodeError) as exc:  # damaged metadata: names not UTF-8
        raise SourceError(f"cannot read {p} as Parquet: {exc}") from exc
    fmt = _choose_format(header, columns, str(p))
    wanted = [c for c in fmt.columns.values() if c in header]
    norm = _Normaliser(fmt, counter, src)
    batch_rows = max(1024, block_bytes // 100)
    batches = pf.iter_batches(batch_size=batch_rows, columns=wanted)
    while True:
        try:
            batch = next(batches)
        except StopIteration:
            return
        except (OSError, pa.ArrowException) as exc:
            raise SourceError(f"cannot read {p} as Parquet: {exc}; the file is damaged "
                              "(row groups before the damage were read and counted)") from exc
        yield norm(batch)


def read_export(
    path: str | Path,
    *,
    columns: Mapping[str, Any] | None = None,
    rejects: RejectCounter | None = None,
    source: str | None = None,
) -> ExportResult:
    """Read a whole export into position and static frames.

    Parameters
    ----------
    path : path-like
        ``.csv``, ``.parquet``, ``.csv.gz``, ``.csv.bz2``, ``.csv.xz`` or ``.zip``.
    columns : mapping, optional
        ``{our_field: file_column}`` for a generic export (``None`` values
        ignored, so ``settings.ingest.columns`` can be passed as a dict);
        without it the header must be a known format.
    rejects : RejectCounter, optional
        Where rejected rows are counted (and kept, when it has a file).
    source : str, optional
        Label of the rows in the rejects file (default: the path).

    Returns
    -------
    ExportResult

    Raises
    ------
    SourceError
        The file is missing or unreadable.
    InputError
        The header is not a known format and no mapping was given.
    """
    parts = list(iter_export(path, columns=columns, rejects=rejects, source=source))
    if not parts:
        return ExportResult(empty_frame(POSITION_COLUMNS), empty_frame(STATIC_COLUMNS))
    positions = pd.concat([r.positions for r in parts], ignore_index=True)
    statics = pd.concat([r.statics for r in parts], ignore_index=True)
    return ExportResult(
        positions.astype(POSITION_COLUMNS), statics.astype(STATIC_COLUMNS),
        sum(r.rows for r in parts), sum(r.duplicates for r in parts), sum(r.rejected for r in parts),
        parts[0].format, warnings=sum(r.warnings for r in parts),
    )


def sniff_header(path: str | Path) -> list[str]:
    """The header row of a CSV export (first CSV of a zip), for format checks."""
    p = Path(path)
    if p.suffix.lower() == ".parquet":
        try:
            return list(pq.ParquetFile(p).schema_arrow.names)
        except (OSError, pa.ArrowException, UnicodeDecodeError) as exc:
            raise SourceError(f"cannot read {p} as Parquet: {exc}") from exc
    for _name, stream in _open_streams(p):
        header, _ = _header(stream)
        return header
    return []


__all__ = [
    "FORMATS", "ExportFormat", "ExportResult", "detect_format", "iter_export", "read_export", "sniff_header",
    "NOT_A_VESSEL",
]

