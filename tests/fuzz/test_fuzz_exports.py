"""Bounded fuzzing of the export readers, and the fixes it led to, each with its expected outcome."""

from __future__ import annotations

import bz2
import csv
import gzip
import io
import json
import tempfile
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings

from ingest.errors import InputError, SourceError
from ingest.exports import iter_export, read_export
from ingest.records import RejectCounter
from tests.fuzz.conftest import FUZZ
from tests.fuzz.export_cases import ExportCase
from tests.fuzz.invariants import RejectsTap, run_export
from tests.fuzz.strategies import csv_exports, parquet_exports

HEADER = ("MMSI,BaseDateTime,LAT,LON,SOG,COG,Heading,VesselName,IMO,CallSign,VesselType,Status,Length,Width,"
          "Draft,Cargo,TransceiverClass")
ROWS = [f"21100000{k},2023-01-11T00:00:0{k},38.{k},15.{k},10.0,90.0,90,SHIP {k},,,70,0,100,,,,A" for k in range(1, 6)]


def _check(case: ExportCase) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tap = RejectsTap(Path(tmp) / "rejects")
        try:
            run_export(case, Path(tmp) / "input", tap)
        finally:
            tap.close()


@settings(FUZZ, max_examples=50)
@given(csv_exports())
def test_damaged_csv_exports_keep_rows_read_equal_to_kept_rejected_and_duplicates(case: ExportCase) -> None:
    _check(case)


@settings(FUZZ, max_examples=25)
@given(parquet_exports())
def test_odd_and_damaged_parquet_exports_keep_the_row_accounting(case: ExportCase) -> None:
    _check(case)


def test_cr_only_line_ends_are_rows_like_any_other(tmp_path: Path) -> None:
    text = "\r".join([HEADER, *ROWS]) + "\r"
    path = tmp_path / "cr.csv"
    path.write_bytes(text.encode())
    got = read_export(path)
    rows = list(csv.reader(io.StringIO(text, newline="")))  # the standard library reads CR ends too
    assert got.rows == len(rows) - 1 == 5
    assert got.positions["mmsi"].tolist() == [int(r[0]) for r in rows[1:]]


def test_a_row_with_bytes_that_are_not_utf8_is_one_malformed_row_not_a_refused_file(tmp_path: Path) -> None:
    path = tmp_path / "latin1.csv"
    bad_number = ROWS[1].replace("38.2", "38.\xb02")
    bad_name = ROWS[2].replace("SHIP 3", "SH\xc9P")  # a Latin-1 name: kept, with U+FFFD
    path.write_bytes("\n".join([HEADER, ROWS[0], bad_number, bad_name, ROWS[3]]).encode("latin-1") + b"\n")
    kept = tmp_path / "rejects.jsonl"
    with RejectCounter(kept) as rc:
        got = read_export(path, rejects=rc)
    assert (got.rows, len(got.positions), got.rejected) == (4, 3, 1)
    assert rc.as_dict() == {"malformed_row": 1}
    record = json.loads(kept.read_text())
    assert record["input"]["LAT"] == "38.\ufffd2"


@pytest.mark.parametrize("suffix", [".csv.gz", ".csv.bz2", ".zip"])
def test_damaged_compressed_exports_are_source_errors(tmp_path: Path, suffix: str) -> None:
    body = ("\n".join([HEADER, *ROWS * 200]) + "\n").encode()
    if suffix == ".csv.gz":
        data = bytearray(gzip.compress(body, mtime=0))
    elif suffix == ".csv.bz2":
        data = bytearray(bz2.compress(body))
    else:
        from tests.fuzz.export_cases import compress

        data = bytearray(compress(body, ".zip"))
    data[len(data) // 2] ^= 0xFF
    path = tmp_path / f"export{suffix}"
    path.write_bytes(bytes(data))
    with pytest.raises(SourceError, match="damaged"):
        read_export(path)


def test_times_outside_the_years_1_to_9999_are_bad_times(tmp_path: Path) -> None:
    path = tmp_path / "plain.csv"
    path.write_text("timestamp,mmsi,lat,lon\n1700000000,211000001,38,15\n1e18,211000002,38,15\n"
                    "-62167219200,211000003,38,15\n1e300,211000004,38,15\n253402300799,211000005,38,15\n")
    rc = RejectCounter()
    got = read_export(path, rejects=rc)
    assert got.positions["mmsi"].tolist() == [211000001, 211000005]
    assert rc.as_dict() == {"bad_time": 3}


def test_quoted_newlines_are_one_row_also_across_blocks(tmp_path: Path) -> None:
    rows = []
    for k in range(100):
        name = f'"SHIP\nNO {k}"' if k % 2 else f"SHIP {k}"
        rows.append(f"2110000{k:02d},2023-01-11T00:00:{k % 60:02d},38.1,15.1,10.0,90.0,90,{name},,,70,0,100,,,,A")
    text = "\n".join([HEADER, *rows]) + "\n"
    path = tmp_path / "quoted.csv"
    path.write_text(text)
    expected = sum(1 for _ in csv.reader(io.StringIO(text, newline=""))) - 1
    assert expected == 100
    parts = list(iter_export(path, block_bytes=300))
    assert len(parts) > 3
    assert sum(p.rows for p in parts) == expected
    assert sum(len(p.positions) for p in parts) == expected


def test_a_used_column_twice_in_the_header_is_an_input_error(tmp_path: Path) -> None:
    path = tmp_path / "twice.csv"
    path.write_text(HEADER.replace("SOG", "LAT") + "\n" + ROWS[0] + "\n")
    with pytest.raises(InputError, match="LAT appear more than once"):
        read_export(path)


def test_parquet_list_columns_and_huge_integers_are_malformed_or_out_of_range(tmp_path: Path) -> None:
    table = pa.table({
        "MMSI": pa.array([211000001, 211000002, 2**62]), "BaseDateTime": pa.array([1_700_000_000] * 3),
        "LAT": pa.array([[38.0], None, [38.2]], type=pa.list_(pa.float64())), "LON": pa.array([15.0, 15.1, 15.2]),
    })
    path = tmp_path / "odd.parquet"
    pq.write_table(table, path)
    rc = RejectCounter()
    got = read_export(path, rejects=rc)
    # a list is not a number (malformed); the null one is a missing position
    assert rc.as_dict() == {"malformed_row": 2, "no_position": 1}
    assert got.rows == 3 and got.positions.empty
