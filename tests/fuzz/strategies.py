"""Hypothesis strategies of malformed ingest inputs (each a composite over the shared generators).

The generators of :mod:`tests.fuzz.nmea_cases` and :mod:`tests.fuzz.export_cases`
draw every choice through :class:`~tests.fuzz.draw.HypothesisDraw`, so a
failing input shrinks towards fewer edits, shorter streams and smaller files.
"""

from __future__ import annotations

from hypothesis import strategies as st

from tests.fuzz import export_cases, nmea_cases
from tests.fuzz.draw import HypothesisDraw


@st.composite
def nmea_streams(draw) -> nmea_cases.NmeaCase:
    """Damaged line streams with receive times and decoder options."""
    return nmea_cases.nmea_case(HypothesisDraw(draw))


@st.composite
def nmea_files(draw) -> nmea_cases.FileCase:
    """Damaged NMEA log files (line ends, encodings, compression, corruption)."""
    return nmea_cases.nmea_file_case(HypothesisDraw(draw))


@st.composite
def csv_exports(draw) -> export_cases.ExportCase:
    """Damaged CSV exports of every layout, plain or compressed."""
    return export_cases.export_case(HypothesisDraw(draw))


@st.composite
def parquet_exports(draw) -> export_cases.ExportCase:
    """Parquet exports with odd column types and values, sometimes damaged."""
    return export_cases.parquet_case(HypothesisDraw(draw))
