"""Export readers on the real sample files, their compressed copies, mapped CSV/Parquet and dirty rows.

Expected counts are recomputed here with the standard library's ``csv``
module, independently of the pyarrow/pandas reader under test.
"""

from __future__ import annotations

import bz2
import csv
import gzip
import json
import shutil
import zipfile
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ingest.errors import InputError, SourceError
from ingest.exports import FORMATS, NOT_A_VESSEL, detect_format, iter_export, read_export
from ingest.records import RejectCounter
from ingest.schema import POSITION_COLUMNS, STATIC_COLUMNS
from tests.conftest import ais_corpus


def csv_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def iso_ms(text: str) -> int:
    dt = datetime.fromisoformat(text.replace("Z", "+00:00"))
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    return round(dt.timestamp() * 1000)


def test_noaa_marinecadastre_sample() -> None:
    path = ais_corpus("aisdb") / "test_data_noaa_20230101.csv"
    rows = csv_rows(path)
    bad_mmsi = [r for r in rows if not (100_000_000 <= int(r["MMSI"]) <= 999_999_999)]
    rc = RejectCounter()
    got = read_export(path, rejects=rc)
    assert got.format == "noaa"
    assert got.rows == len(rows) == 1000
    assert len(got.positions) == len(rows) - len(bad_mmsi)
    assert rc.as_dict() == ({"bad_mmsi": len(bad_mmsi)} if bad_mmsi else {})
    assert got.duplicates == 0
    assert list(got.positions.columns) == list(POSITION_COLUMNS)
    assert got.positions.dtypes.astype(str).to_dict() == POSITION_COLUMNS
    good = [r for r in rows if r not in bad_mmsi]
    by_mmsi = got.positions.set_index("mmsi")
    for r in good[:50]:
        p = by_mmsi.loc[int(r["MMSI"])]
        assert p["time_ms"] == iso_ms(r["BaseDateTime"])
        assert (p["lat"], p["lon"]) == (float(r["LAT"]), float(r["LON"]))
        assert p["ship_class"] == r["TransceiverClass"]
        cog = float(r["COG"])
        assert (np.isnan(p["cog_deg"]) if cog == 360.0 else p["cog_deg"] == cog)
    assert (got.positions["ship_class"] == "B").sum() == sum(r["TransceiverClass"] == "B" for r in good)
    with_length = {int(r["MMSI"]): float(r["Length"]) for r in good if r["Length"] and float(r["Length"]) > 0}
    assert dict(zip(got.statics["mmsi"], got.statics["length_m"], strict=True)) == with_length
    assert got.statics.dtypes.astype(str).to_dict() == STATIC_COLUMNS


def test_noaa_boston_plain_header() -> None:
    path = ais_corpus("noaa_boston_gpkg") / "ais_boston_2014-01.csv"
    rows = csv_rows(path)
    got = read_export(path)
    assert got.format == "plain"
    assert got.rows == len(got.positions) == len(rows) == 972
    assert got.positions["time_ms"].tolist() == [iso_ms(r["timestamp"]) for r in rows]
    assert got.positions["mmsi"].value_counts().to_dict() == pd.Series([int(r["mmsi"]) for r in rows]).value_counts().to_dict()
    assert got.positions["nav_status"].tolist() == [int(r["status"]) for r in rows]
    assert got.statics.empty


def test_dma_sample_with_index_column_and_day_first_times() -> None:
    path = ais_corpus("mobiml") / "test_aisdk_20180208_sample.csv"
    rows = csv_rows(path)
    got = read_export(path)
    assert got.format == "dma"
    assert got.rows == len(got.positions) == len(rows) == 10
    expected_ms = [round(datetime.strptime(r["# Timestamp"], "%d/%m/%Y %H:%M:%S").replace(tzinfo=UTC).timestamp()
                         * 1000) for r in rows]
    assert got.positions["time_ms"].tolist() == expected_ms
    assert datetime.fromtimestamp(expected_ms[0] / 1000, tz=UTC).date().isoformat() == "2018-02-08"
    status = dict(zip(got.positions["mmsi"], got.positions["nav_status"], strict=True))
    assert status[244678000] == 1          # "At anchor"
    assert status[265177000] == 0          # "Under way using engine"
    assert status[266065000] == 9          # "Reserved for future amendment [HSC]"
    assert status[265550210] == 15         # "Unknown value"
    assert set(got.positions["ship_class"]) == {"A"}


def test_solent_decoded_positions_and_duplicates() -> None:
    path = next(ais_corpus("stonesoup_solent").glob("*.csv"))
    rows = csv_rows(path)
    keys = [(r["MMSI"], r["Time"], r["Latitude_degrees"], r["Longitude_degrees"]) for r in rows]
    n_dup = len(keys) - len(set(keys))
    got = read_export(path)
    assert got.format == "solent"
    assert got.rows == len(rows)
    assert got.duplicates == n_dup
    assert len(got.positions) == len(rows) - n_dup
    assert got.positions["mmsi"].nunique() == len({r["MMSI"] for r in rows})
    n_cog_na = sum(float(r["COG_degrees"]) == 360.0 for r in rows)
    assert int(got.positions["cog_deg"].isna().sum()) in range(n_cog_na - n_dup, n_cog_na + 1)
    assert got.positions["time_ms"].iloc[0] == iso_ms(rows[0]["Time"])  # millisecond precision kept


def write_variants(src: Path, tmp_path: Path) -> list[Path]:
    data = src.read_bytes()
    gz = tmp_path / (src.name + ".gz")
    gz.write_bytes(gzip.compress(data))
    bz = tmp_path / (src.name + ".bz2")
    bz.write_bytes(bz2.compress(data))
    zp = tmp_path / (src.stem + ".zip")
    with zipfile.ZipFile(zp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(src.name, data)
    return [gz, bz, zp]


def test_compressed_variants_give_the_same_frames(tmp_path: Path) -> None:
    src = ais_corpus("aisdb") / "test_data_noaa_20230101.csv"
    plain = read_export(src)
    for path in write_variants(src, tmp_path):
        got = read_export(path)
        pd.testing.assert_frame_equal(got.positions, plain.positions)
        pd.testing.assert_frame_equal(got.statics, plain.statics)
        assert got.rows == plain.rows


def test_zip_with_two_csvs_reads_both_in_name_order(tmp_path: Path) -> None:
    src = ais_corpus("noaa_boston_gpkg") / "ais_boston_2014-01.csv"
    lines = src.read_text().splitlines(keepends=True)
    zp = tmp_path / "two.zip"
    with zipfile.ZipFile(zp, "w") as zf:
        zf.writestr("b.csv", "".join([lines[0], *lines[501:]]))
        zf.writestr("a.csv", "".join(lines[:501]))
        zf.writestr("README.txt.md", "not data")
    got = read_export(zp)
    pd.testing.assert_frame_equal(got.positions, read_export(src).positions)


DIRTY = """MMSI,BaseDateTime,LAT,LON,SOG,COG,Heading,VesselName,IMO,CallSign,VesselType,Status,Length,Width,Draft,Cargo,TransceiverClass
211000001,2023-01-11T00:00:00,38.1,15.6,10.0,90.0,511,A,,,70,0,100,20,5,70,A
211000001,2023-01-11T00:00:00,38.1,15.6,10.0,90.0,511,A,,,70,0,100,20,5,70,A
211000001,2023-01-11T00:00:10,38.1,15.7,10.0,90.0,511,A,,,70,0,100,20,5,70,A
211000002,not a time,38.1,15.6,10.0,90.0,90,B,,,70,0,,,,,B
211000003,2023-01-11T00:00:00,91,181,10.0,90.0,90,C,,,70,0,,,,,A
211000004,2023-01-11T00:00:00,95.5,15.6,10.0,90.0,90,D,,,70,0,,,,,A
211000005,2023-01-11T00:00:00,38.1,abc,10.0,90.0,90,E,,,70,0,,,,,A
211000006,2023-01-11T00:00:00,38.1,15.6
12345,2023-01-11T00:00:00,38.1,15.6,10.0,90.0,90,F,,,70,0,,,,,A
211000007,2023-01-11T00:00:00,38.1,15.6,102.3,360,511,G,,,70,1,0,,,,B
211000008,2023-01-11T00:00:00,38.1,15.6,10.0,90.0,90,H,,,70,0,,,,,Base Station
"""


def test_dirty_rows_are_counted_by_reason_and_kept(tmp_path: Path) -> None:
    path = tmp_path / "dirty.csv"
    path.write_text(DIRTY)
    kept = tmp_path / "rejects.jsonl"
    with RejectCounter(kept) as rc:
        got = read_export(path, rejects=rc, source="dirty")
    assert got.rows == 11
    assert got.duplicates == 1
    assert rc.as_dict() == {"bad_mmsi": 1, "bad_time": 1, "lat_out_of_range": 1, "malformed_row": 2,
                            "no_position": 1, NOT_A_VESSEL: 1}
    assert got.rejected == 7
    assert len(got.positions) + got.duplicates + got.rejected == got.rows
    lines = [json.loads(x) for x in kept.read_text().splitlines()]
    assert len(lines) == 7 and all(x["source"] == "dirty" for x in lines)
    assert any(x["reason"] == "malformed_row" and isinstance(x["input"], str) and "211000006" in x["input"]
               for x in lines)
    assert any(x["reason"] == "malformed_row" and isinstance(x["input"], dict) and x["input"]["LON"] == "abc"
               for x in lines)
    p = got.positions.set_index("mmsi")
    assert np.isnan(p.loc[211000007, "sog_knots"]) and np.isnan(p.loc[211000007, "cog_deg"])
    assert p.loc[211000007, "ship_class"] == "B" and p.loc[211000007, "nav_status"] == 1
    assert np.isnan(p.loc[211000001, "heading_deg"]).all()
    # one static per ship for repeated identical values; Length 0 is unknown
    assert got.statics[["mmsi", "length_m"]].values.tolist() == [[211000001, 100.0]]


def test_generic_mapping_csv_and_parquet(tmp_path: Path) -> None:
    n = 50
    rng = np.random.default_rng(4)
    t = 1_500_000_000 + np.arange(n) * 7
    df = pd.DataFrame({"when": t, "ship": 211000000 + rng.integers(0, 5, n), "y": rng.uniform(38, 39, n),
                       "x": rng.uniform(15, 16, n), "speed": rng.uniform(0, 20, n), "len": 120.0,
                       "cls": rng.choice(["A", "B"], n)})
    mapping = {"time": "when", "mmsi": "ship", "lat": "y", "lon": "x", "sog_knots": "speed", "length_m": "len",
               "ship_class": "cls", "cog_deg": None}
    csv_path = tmp_path / "g.csv"
    df.to_csv(csv_path, index=False)
    pq_path = tmp_path / "g.parquet"
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False), pq_path)
    for path in (csv_path, pq_path):
        got = read_export(path, columns=mapping)
        assert got.format == "mapping"
        assert got.positions["time_ms"].tolist() == (t * 1000).tolist()
        assert got.positions["mmsi"].tolist() == df["ship"].tolist()
        assert got.positions["ship_class"].tolist() == df["cls"].tolist()
        assert np.allclose(got.positions["lat"], df["y"], rtol=0, atol=1e-12)
        assert set(got.statics["length_m"]) == {120.0}
    with pytest.raises(InputError, match="unknown export header"):
        read_export(csv_path)
    with pytest.raises(InputError, match="lon"):
        read_export(csv_path, columns={"time": "when", "mmsi": "ship", "lat": "y"})
    with pytest.raises(InputError, match="not in the file"):
        read_export(csv_path, columns={**mapping, "lon": "nope"})


def test_iter_export_blocks_add_up_and_catch_duplicates_across_blocks(tmp_path: Path) -> None:
    src = next(ais_corpus("stonesoup_solent").glob("*.csv"))
    whole = read_export(src)
    parts = list(iter_export(src, block_bytes=64 << 10))
    assert len(parts) > 5
    assert sum(p.rows for p in parts) == whole.rows
    pos = pd.concat([p.positions for p in parts], ignore_index=True)
    pd.testing.assert_frame_equal(pos, whole.positions)
    # a duplicate split across a block boundary
    lines = src.read_text().splitlines(keepends=True)
    body = lines[1:2001]
    text = lines[0] + "".join(body) + body[-1]
    dup = tmp_path / "dup.csv"
    dup.write_text(text)
    counts = [(p.rows, p.duplicates) for p in iter_export(dup, block_bytes=len("".join(body).encode()))]
    assert sum(d for _, d in counts) == read_export(dup).duplicates >= 1


def test_detect_format_headers() -> None:
    assert detect_format(["mmsi", "base_date_time", "longitude", "latitude", "sog"]).name == "noaa_snake"
    assert detect_format(["Time", "MMSI", "Latitude_degrees", "Longitude_degrees"]).name == "solent"
    assert detect_format(["", "# Timestamp", "Type of mobile", "MMSI", "Latitude", "Longitude"]).name == "dma"
    assert detect_format(["a", "b"]) is None
    assert set(FORMATS) >= {"noaa", "noaa_snake", "dma", "solent", "plain"}


def test_missing_file_is_a_source_error(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="not found"):
        read_export(tmp_path / "nope.csv")
    broken = tmp_path / "broken.zip"
    shutil.copy(ais_corpus("mobiml") / "test_aisdk_20180208_sample.csv", broken)
    with pytest.raises(SourceError):
        read_export(broken)


def test_noaa_snake_case_header_gz_and_typed_parquet_times(tmp_path: Path) -> None:
    text = (
        "mmsi,base_date_time,longitude,latitude,sog,cog,heading,vessel_name,imo,call_sign,vessel_type,status,"
        "length,width,draft,cargo,transceiver\n"
        "367000001,2024-03-01 00:00:05,-70.1,42.1,12.5,45.0,44,ALPHA,,,70,0,180,30,9,70,A\n"
        "367000002,2024-03-01T00:00:07Z,-70.2,42.2,0.1,360.0,511,BETA,,,37,15,12,4,1,,B\n"
    )
    path = tmp_path / "AIS_2024_03_01.csv.gz"
    path.write_bytes(gzip.compress(text.encode()))
    got = read_export(path)
    assert got.format == "noaa_snake"
    base = round(datetime(2024, 3, 1, tzinfo=UTC).timestamp() * 1000)
    assert got.positions["time_ms"].tolist() == [base + 5000, base + 7000]
    assert got.positions["ship_class"].tolist() == ["A", "B"]
    assert got.positions["nav_status"].tolist() == [0, 15]
    assert got.statics["length_m"].tolist() == [180.0, 12.0]
    assert got.statics["name"].tolist() == ["ALPHA", "BETA"]
    # a Parquet export with a real timestamp column (zone-less = UTC)
    df = pd.DataFrame({"timestamp": pd.to_datetime(["2024-03-01 00:00:05", "2024-03-01 00:00:07"]),
                       "mmsi": [367000001, 367000002], "lat": [42.1, 42.2], "lon": [-70.1, -70.2],
                       "sog": [12.5, 0.1], "cog": [45.0, 10.0], "heading": [44.0, 511.0]})
    pq_path = tmp_path / "typed.parquet"
    df.to_parquet(pq_path)
    got_pq = read_export(pq_path)
    assert got_pq.format == "plain"
    assert got_pq.positions["time_ms"].tolist() == [base + 5000, base + 7000]
    assert np.isnan(got_pq.positions["heading_deg"].iloc[1])


def test_a_header_only_csv_has_no_rows_and_a_binary_file_is_refused_clearly(tmp_path):
    from ingest.errors import SourceError
    from ingest.exports import read_export

    empty = tmp_path / "empty.csv"
    empty.write_text("MMSI,BaseDateTime,LAT,LON,SOG,COG,Heading,VesselName,IMO,CallSign,VesselType,Status,"
                     "Length,Width,Draft,Cargo,TransceiverClass\n", encoding="utf-8")
    result = read_export(empty)
    assert result.rows == 0 and result.positions.empty
    binary = tmp_path / "ais.gpkg"
    binary.write_bytes(b"SQLite format 3\x00\xff\xfe\x00\x10" * 4)
    with pytest.raises(SourceError, match="not a text export"):
        read_export(binary)


FIELD_WARNINGS_CSV = """MMSI,BaseDateTime,LAT,LON,SOG,COG,Heading,VesselName,IMO,CallSign,VesselType,Status,Length,Width,Draft,Cargo,TransceiverClass
211000001,2023-01-11T00:00:00,38.1,15.6,10.0,90.0,360,A,,,70,0,100,20,5,70,A
211000002,2023-01-11T00:00:05,38.2,15.6,10.0,400.0,45,B,,,70,0,,,,,A
211000003,2023-01-11T00:00:07,38.3,15.6,10.0,-1,720,C,,,70,0,,,,,A
211000004,2023-01-11T00:00:09,38.4,15.6,10.0,10.0,20,D,,,70,0,,,,,A
"""


def test_a_cog_or_heading_out_of_range_keeps_the_row_with_the_field_null_and_counts_a_warning(tmp_path):
    path = tmp_path / "fields.csv"
    path.write_text(FIELD_WARNINGS_CSV)
    kept = tmp_path / "rejects.jsonl"
    with RejectCounter(kept) as rc:
        got = read_export(path, rejects=rc, source="fields")
    assert got.rejected == 0 and rc.as_dict() == {}
    p = got.positions.set_index("mmsi")
    assert sorted(p.index) == [211000001, 211000002, 211000003, 211000004]  # every ship kept
    assert np.isnan(p.loc[211000001, "heading_deg"]) and p.loc[211000001, "cog_deg"] == 90.0
    assert np.isnan(p.loc[211000002, "cog_deg"]) and p.loc[211000002, "heading_deg"] == 45.0
    assert np.isnan(p.loc[211000003, "cog_deg"]) and np.isnan(p.loc[211000003, "heading_deg"])
    assert (p.loc[211000004, "cog_deg"], p.loc[211000004, "heading_deg"]) == (10.0, 20.0)
    assert rc.warnings_dict() == {"cog_out_of_range": 2, "heading_out_of_range": 2} and got.warnings == 4
    lines = [json.loads(x) for x in kept.read_text().splitlines()]
    assert all(x["kept"] is True for x in lines) and len(lines) == 4
    assert sorted((x["reason"], int(x["input"]["MMSI"])) for x in lines) == [
        ("cog_out_of_range", 211000002), ("cog_out_of_range", 211000003),
        ("heading_out_of_range", 211000001), ("heading_out_of_range", 211000003)]
