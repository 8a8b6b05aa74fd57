"""Malformed and adversarial export files: CSV in every known layout and a mapped one, Parquet, compressed.

Rows start as the simulated positions of :func:`tests.fuzz.corpus.position_rows`
written in the layout's own way (NOAA ISO times, DMA day-first times and text
statuses, unix seconds for a mapping) and are then damaged:

* cells: negative, NaN, inf, overflowing, empty, text, unicode digits,
  sentinels, times out of range or in another format;
* rows: missing and extra columns, quoted newlines and commas, blank lines,
  duplicated rows, NUL bytes, unbalanced quotes;
* files: BOMs, CR/CRLF/LF line ends, Latin-1 or UTF-16 text, a damaged header
  (a column missing, renamed or twice), truncation;
* containers: ``.gz``, ``.bz2``, ``.zip`` with bytes flipped, cut or zeroed;
  Parquet with odd column types (null, bool, binary, lists, timestamps with
  zones) and damaged bytes.

``ExportCase.expected_rows`` is the number of data rows written when the
damage keeps the row structure known (cells and row lengths only), else None.
"""

from __future__ import annotations

import base64
import bz2
import csv
import gzip
import io
import math
import zipfile
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from ingest.exports import DMA_NAV_STATUS
from tests.fuzz import corpus
from tests.fuzz.draw import Draw

LAYOUTS: dict[str, list[str]] = {
    "noaa": ["MMSI", "BaseDateTime", "LAT", "LON", "SOG", "COG", "Heading", "VesselName", "IMO", "CallSign",
             "VesselType", "Status", "Length", "Width", "Draft", "Cargo", "TransceiverClass"],
    "noaa_snake": ["mmsi", "base_date_time", "latitude", "longitude", "sog", "cog", "heading", "vessel_name",
                   "imo", "call_sign", "vessel_type", "status", "length", "width", "draft", "cargo",
                   "transceiver"],
    "dma": ["# Timestamp", "Type of mobile", "MMSI", "Latitude", "Longitude", "Navigational status", "ROT",
            "SOG", "COG", "Heading", "Name", "Ship type", "Length"],
    "solent": ["Time", "MMSI", "Latitude_degrees", "Longitude_degrees", "COG_degrees", "SOG_knots"],
    "plain": ["timestamp", "mmsi", "lat", "lon", "sog", "cog", "heading", "status", "length"],
    "mapping": ["when", "ship", "y", "x", "speed", "course", "hdg", "len", "cls", "nav"],
}
# the file column of each of our fields, per layout
FIELD_OF: dict[str, dict[str, str]] = {
    "noaa": {"MMSI": "mmsi", "BaseDateTime": "time", "LAT": "lat", "LON": "lon", "SOG": "sog_knots",
             "COG": "cog_deg", "Heading": "heading_deg", "VesselName": "name", "Status": "nav_status",
             "Length": "length_m", "TransceiverClass": "ship_class", "VesselType": "ship_type"},
    "noaa_snake": {"mmsi": "mmsi", "base_date_time": "time", "latitude": "lat", "longitude": "lon",
                   "sog": "sog_knots", "cog": "cog_deg", "heading": "heading_deg", "vessel_name": "name",
                   "status": "nav_status", "length": "length_m", "transceiver": "ship_class",
                   "vessel_type": "ship_type"},
    "dma": {"# Timestamp": "time", "Type of mobile": "ship_class", "MMSI": "mmsi", "Latitude": "lat",
            "Longitude": "lon", "Navigational status": "nav_status", "SOG": "sog_knots", "COG": "cog_deg",
            "Heading": "heading_deg", "Name": "name", "Ship type": "ship_type", "Length": "length_m"},
    "solent": {"Time": "time", "MMSI": "mmsi", "Latitude_degrees": "lat", "Longitude_degrees": "lon",
               "COG_degrees": "cog_deg", "SOG_knots": "sog_knots"},
    "plain": {"timestamp": "time", "mmsi": "mmsi", "lat": "lat", "lon": "lon", "sog": "sog_knots",
              "cog": "cog_deg", "heading": "heading_deg", "status": "nav_status", "length": "length_m"},
    "mapping": {"when": "time", "ship": "mmsi", "y": "lat", "x": "lon", "speed": "sog_knots",
                "course": "cog_deg", "hdg": "heading_deg", "len": "length_m", "cls": "ship_class",
                "nav": "nav_status"},
}
MAPPING = {"time": "when", "mmsi": "ship", "lat": "y", "lon": "x", "sog_knots": "speed", "cog_deg": "course",
           "heading_deg": "hdg", "length_m": "len", "ship_class": "cls", "nav_status": "nav"}

NUMBERS = ("NaN", "nan", "inf", "-inf", "Infinity", "-Infinity", "-1", "-0", "0", "1e309", "-1e309", "1e20",
           "9" * 30, "", " ", "abc", "1,5", "1 000", "\u0661\u0662", "0x10", "1_000", "NULL", "N/A", "None",
           "+5", ".5", "5.", "1e-400", "91", "181", "-91", "-181", "102.3", "360", "511", "102.2", "359.9",
           "99999999", "1000000000", "100000000", "211000001.5", "\x00", "12\x00", "\ufeff1", "2e9",
           "-9223372036854775809", "18446744073709551616", "TRUE", "[1]", "1;2")
TIMES = ("2023-13-01T00:00:00", "0000-01-01T00:00:00", "0001-01-01T00:00:00", "9999-12-31T23:59:59",
         "10000-01-01T00:00:00", "1e300", "-1e300", "nan", "inf", "2023-01-01T00:00:00+25:00",
         "2023-01-01 00:00:00Z", "2023-01-01T00:00:00.123456789", "1700000000", "1700000000123",
         "-62135596800", "62135596800000000", "1e18", "-1", "0", "", "yesterday", "31/12/2023 23:59:59",
         "12/31/2023 23:59:59", "2023-02-29T00:00:00", "2024-02-29T24:00:00", "\u0662\u0660\u0662\u0663",
         "2023-06-01T12:00:00-07:00", "1677-09-21T00:12:43", "2262-04-11T23:47:17", "2262-04-12T00:00:00",
         "1500000000.5", "99999999999999999999999", "9.2e18")
CLASSES = ("A", "B", "Class A", "Class B", "", "Undefined", "Base Station", "AtoN", "SAR Airborne", "a ",
           "\u00e9", "C", "NaN")
NAV_TEXT = {v: k for k, v in DMA_NAV_STATUS.items()}


@dataclass
class ExportCase:
    """One export file: its suffix and bytes, a column mapping or None, and a block size or None."""

    suffix: str
    data: bytes
    columns: dict[str, str] | None = None
    block_bytes: int | None = None
    expected_rows: int | None = None
    note: str = ""

    def to_json(self) -> dict[str, Any]:
        return {"suffix": self.suffix, "data_b64": base64.b64encode(self.data).decode("ascii"),
                "columns": self.columns, "block_bytes": self.block_bytes,
                "expected_rows": self.expected_rows, "note": self.note}

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> ExportCase:
        return cls(obj["suffix"], base64.b64decode(obj["data_b64"]), obj.get("columns"),
                   obj.get("block_bytes"), obj.get("expected_rows"), obj.get("note", ""))


# ---------------------------------------------------------------------- containers


def compress(data: bytes, suffix: str, member: str = "export.csv") -> bytes:
    """``data`` as a ``.gz``, ``.bz2`` or ``.zip`` (one member) file's bytes."""
    if suffix.endswith(".gz"):
        return gzip.compress(data, mtime=0)
    if suffix.endswith(".bz2"):
        return bz2.compress(data)
    if suffix.endswith(".zip"):
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.writestr(member, data)
        return buf.getvalue()
    return data


def corrupt_bytes(d: Draw, data: bytes) -> bytes:
    """Bytes flipped, cut, zeroed or appended, anywhere (header, body, trailer)."""
    buf = bytearray(data)
    for _ in range(d.int(1, 3)):
        op = d.int(0, 4)
        n = len(buf)
        if op == 0 and n:
            i = d.int(0, n - 1)
            buf[i] ^= 1 << d.int(0, 7)
        elif op == 1:
            del buf[d.int(0, n) :]
        elif op == 2 and n:
            i = d.int(0, n - 1)
            buf[i : i + d.int(1, 16)] = b"\x00" * min(16, n - i)
        elif op == 3:
            buf += bytes(d.int(0, 255) for _ in range(d.int(1, 8)))
        elif op == 4 and n > 20:  # the tail only (trailers, CRCs, central directories)
            i = d.int(max(0, n - 24), n - 1)
            buf[i] ^= 0xFF
    return bytes(buf)


# ---------------------------------------------------------------------- cells


def _num(v: float, digits: int = 6) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{v:.{digits}f}".rstrip("0").rstrip(".") if isinstance(v, float) else str(v)


def _time(layout: str, t_ms: int, d: Draw) -> str:
    dt = datetime.fromtimestamp(t_ms / 1000, tz=UTC)
    if layout == "dma":
        return dt.strftime("%d/%m/%Y %H:%M:%S")
    if layout == "mapping":
        return str(t_ms // 1000) if d.chance(0.7) else str(t_ms)
    if layout == "plain" and d.chance(0.3):
        return str(t_ms / 1000)
    if layout == "solent":
        return dt.strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]
    return dt.strftime("%Y-%m-%dT%H:%M:%S")


def _cell(layout: str, column: str, row: dict, d: Draw) -> str:
    field = FIELD_OF[layout].get(column)
    if field is None:
        return d.choice(("", "1", "9123456", "AB12", "7.5"))
    if field == "time":
        return _time(layout, row["time_ms"], d)
    if field == "ship_class":
        if layout == "dma":
            return "Class " + row["ship_class"]
        return row["ship_class"]
    if field == "nav_status":
        if row["nav_status"] < 0:
            return ""
        return NAV_TEXT.get(row["nav_status"], "Unknown value") if layout == "dma" else str(row["nav_status"])
    if field == "name":
        return row["name"] or ""
    if field == "ship_type":
        return "Cargo" if layout == "dma" else "70"
    if field == "mmsi":
        return str(row["mmsi"])
    return _num(row[field])


def _bad_cell(d: Draw, column: str, layout: str) -> str:
    field = FIELD_OF[layout].get(column)
    if field == "time":
        return d.choice(TIMES)
    if field == "ship_class":
        return d.choice(CLASSES)
    if field == "nav_status" and layout == "dma":
        return d.choice(("Moored", "MOORED", "at anchor ", "Unknown value", "", "sailing", "\u00e9"))
    if d.chance(0.1):
        return d.text(10)
    return d.choice(NUMBERS)


def _quote(cell: str) -> str:
    if any(c in cell for c in ',"\r\n') or cell != cell.strip():
        return '"' + cell.replace('"', '""') + '"'
    return cell


def export_case(d: Draw) -> ExportCase:
    """A damaged CSV export of one layout, plain or compressed (maybe corrupted)."""
    layout = d.choice(list(LAYOUTS))
    header = list(LAYOUTS[layout])
    pool = corpus.position_rows()
    start = d.int(0, len(pool) - 1)
    rows = [pool[(start + k) % len(pool)] for k in range(d.int(0, 12))]
    known = True
    table: list[list[str]] = [[_cell(layout, c, r, d) for c in header] for r in rows]
    if table and d.chance(0.3):  # exact duplicates
        for _ in range(d.int(1, 3)):
            table.insert(d.int(0, len(table)), list(d.choice(table)))
    for _ in range(d.int(0, 6)):  # cells
        if not table:
            break
        r = d.int(0, len(table) - 1)
        c = d.int(0, len(header) - 1)
        table[r][c] = _bad_cell(d, header[c], layout)
    if table and d.chance(0.3):  # rows too short or too long
        r = d.int(0, len(table) - 1)
        if d.chance(0.5) and table[r]:
            del table[r][d.int(0, len(table[r]) - 1)]
        else:
            table[r].append(d.choice(("", "x", "1.0")))
    if table and d.chance(0.15):  # a quoted newline, comma or quote inside a cell
        r = d.int(0, len(table) - 1)
        table[r][0] = table[r][0] + d.choice(("\nNEXT", ",COMMA", "\r\nCRLF", '"quote"'))
    header_note = ""
    if d.chance(0.1):  # a damaged header
        op = d.int(0, 2)
        k = d.int(0, len(header) - 1)
        if op == 0:
            header[k] = header[k] + "_x"
        elif op == 1:
            header[k] = header[(k + 1) % len(header)]
        else:
            header[k] = ""
        header_note = f" header-op={op}"
    end = d.choice(("\n", "\r\n", "\r"))
    lines = [",".join(_quote(c) for c in header)] + [",".join(_quote(c) for c in row) for row in table]
    if len(lines) > 1 and d.chance(0.05):  # a very long cell
        lines[-1] = lines[-1] + "," + "9" * d.int(10_000, 200_000)
    if len(lines) > 1 and d.chance(0.15):  # blank lines (skipped, not rows)
        lines.insert(d.int(1, len(lines)), "")
    text = end.join(lines) + (end if d.chance(0.8) else "")
    if d.chance(0.05):  # an unbalanced quote
        i = d.int(len(lines[0]), len(text))
        text = text[:i] + '"' + text[i:]
        known = False
    if d.chance(0.05):
        i = d.int(0, len(text))
        text = text[:i] + "\x00" + text[i:]
        known = False
    encoding = d.choice(("utf-8",) * 8 + ("latin-1", "utf-16", "cp1252"))
    data = text.encode(encoding, errors="replace")
    if encoding != "utf-8" and any(ord(ch) > 127 for ch in text):
        known = False
    if encoding == "utf-16":
        known = False
    if d.chance(0.1):
        data = b"\xef\xbb\xbf" + data
    if d.chance(0.05):  # truncated mid-file
        data = data[: d.int(0, len(data))]
        known = False
    if d.chance(0.03):  # a byte that is not UTF-8
        i = d.int(0, len(data))
        data = data[:i] + bytes([d.int(0x80, 0xFF)]) + data[i:]
        known = False
    suffix = d.choice((".csv",) * 5 + (".csv.gz", ".csv.bz2", ".zip", ".txt"))
    note = f"{layout} enc={encoding} end={end!r}{header_note}"
    if suffix != ".csv" and suffix != ".txt":
        data = compress(data, suffix)
        if d.chance(0.4):
            data = corrupt_bytes(d, data)
            note += " corrupted"
            known = False
    expected = _count_rows(table) if known and not header_note else None
    columns = MAPPING if layout == "mapping" else None
    if layout != "mapping" and d.chance(0.05):  # a mapping given for a known layout's file
        columns = {"time": header[1], "mmsi": header[0], "lat": header[2], "lon": header[3]}
    block = d.choice((None, None, 256, 4096, 1 << 16))
    return ExportCase(suffix, data, columns, block, expected, note)


def _count_rows(table: list[list[str]]) -> int:
    """Data rows as a CSV reader sees them (the standard library's, independent of pyarrow)."""
    text = "\n".join(",".join(_quote(c) for c in row) for row in table)
    return sum(1 for row in csv.reader(io.StringIO(text, newline="")) if row)


# ---------------------------------------------------------------------- Parquet


def _parquet_column(d: Draw, field: str, values: list) -> pa.Array:
    """A column of an odd type for the values (text when the values do not fit the type)."""
    kind = d.int(0, 9)
    try:
        return _odd_column(kind, d, field, values)
    except (ValueError, TypeError, OverflowError, pa.ArrowException):
        return pa.array([None if v is None else str(v) for v in values], type=pa.string())


def _odd_column(kind: int, d: Draw, field: str, values: list) -> pa.Array:
    if field == "time" and kind < 4:
        unit = d.choice(("s", "ms", "us", "ns"))
        tz = d.choice((None, "UTC", "Europe/Rome", "+05:30"))
        scale = {"s": 1, "ms": 1000, "us": 1_000_000, "ns": 1_000_000_000}[unit]
        ints = [None if v is None else int(v * scale) for v in values]
        return pa.array(ints, type=pa.timestamp(unit, tz=tz))
    if kind == 4:
        return pa.nulls(len(values))
    if kind == 5:
        return pa.array([None if v is None else bool(v) for v in values], type=pa.bool_())
    if kind == 6:
        return pa.array([None if v is None else str(v).encode() for v in values], type=pa.binary())
    if kind == 7:
        return pa.array([None if v is None else [v] for v in values], type=pa.list_(pa.float64()))
    if kind == 8:
        return pa.array([None if v is None else str(v) for v in values], type=pa.string()).dictionary_encode()
    return pa.array(values)


def parquet_case(d: Draw) -> ExportCase:
    """A Parquet export (NOAA names or a mapping) with odd column types and values; maybe corrupted."""
    layout = d.choice(("noaa", "mapping"))
    pool = corpus.position_rows()
    start = d.int(0, len(pool) - 1)
    rows = [pool[(start + k) % len(pool)] for k in range(d.int(0, 10))]
    bad = (float("nan"), float("inf"), -1.0, 1e300, None, -1e20, 0.0, 2**63, -(2**63), "x", "")
    cols: dict[str, pa.Array] = {}
    raw: dict[str, list] = {}
    for column, field in FIELD_OF[layout].items():
        if field == "time":
            values: list = [r["time_ms"] / 1000 for r in rows]
        elif field in ("name", "ship_class"):
            values = [r.get(field) for r in rows]
        elif field == "ship_type":
            values = [70 for _ in rows]
        else:
            values = [r[field] for r in rows]
        for _ in range(d.int(0, 2)):
            if values:
                values[d.int(0, len(values) - 1)] = d.choice(bad)
        if field in ("time", "mmsi", "lat", "lon") or d.chance(0.7):
            cols[column] = _parquet_column(d, field, values) if d.chance(0.4) else _plain_column(values)
            raw[column] = values
    as_text = pa.table({k: pa.array([None if v is None else str(v) for v in vs], type=pa.string())
                        for k, vs in raw.items()})
    row_group = d.int(1, 8)
    try:
        data = _parquet_bytes(pa.table(cols), row_group)
    except pa.ArrowException:  # a value Parquet cannot store in that type (seconds beyond ms range)
        data = _parquet_bytes(as_text, row_group)
    corrupted = d.chance(0.3)
    if corrupted:
        data = corrupt_bytes(d, data)
    columns = MAPPING if layout == "mapping" else None
    return ExportCase(".parquet", data, columns, d.choice((None, 1024)), None if corrupted else len(rows),
                      f"parquet {layout}{' corrupted' if corrupted else ''}")


def _parquet_bytes(table: pa.Table, row_group: int) -> bytes:
    buf = io.BytesIO()
    pq.write_table(table, buf, row_group_size=row_group)
    return buf.getvalue()


def _plain_column(values: list) -> pa.Array:
    try:
        return pa.array(values)
    except (ValueError, TypeError, OverflowError, pa.ArrowException):
        return pa.array([None if v is None else str(v) for v in values], type=pa.string())
