"""The Parquet dataset: layout, explicit schema, idempotent merges, atomic replacement, version file."""

from __future__ import annotations

import json
import os

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from ingest.errors import ConfigError
from service.store.parquet import MINUTES_SCHEMA, SHIPS_SCHEMA, ParquetStore
from service.store.schema import SCHEMA_VERSION
from tests.unit.test_store_roundtrip import minutes_frame, open_store, ships_frame


def _files(root) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def test_layout_is_area_month_day_and_hive_readable(tmp_path):
    frame = minutes_frame("messina", "2018-01-31 23:00", 120)  # two UTC days, two months
    with open_store(tmp_path) as s:
        s.write(frame, ships_frame("messina", frame["minute"], 2))
    root = tmp_path / "parquet"
    data = [f for f in _files(root) if not f.startswith(".locks")]
    assert data == [
        "_deci_meta.json",
        "minutes/area=messina/month=2018-01/2018-01-31.parquet",
        "minutes/area=messina/month=2018-02/2018-02-01.parquet",
        "ships/area=messina/month=2018-01/2018-01-31.parquet",
        "ships/area=messina/month=2018-02/2018-02-01.parquet",
    ]
    assert json.loads((root / "_deci_meta.json").read_text()) == {"schema_version": SCHEMA_VERSION}
    table = ds.dataset(root / "minutes", partitioning="hive").to_table()
    assert table.num_rows == 120
    assert set(table["area"].to_pylist()) == {"messina"}
    assert sorted(set(table["month"].to_pylist())) == ["2018-01", "2018-02"]


def test_files_carry_the_explicit_schema(tmp_path):
    frame = minutes_frame("solent", "2018-06-01", 10)
    with open_store(tmp_path) as s:
        s.write(frame, ships_frame("solent", frame["minute"], 3))
    day = tmp_path / "parquet" / "minutes" / "area=solent" / "month=2018-06" / "2018-06-01.parquet"
    schema = pq.read_schema(day)
    assert schema.remove_metadata().equals(MINUTES_SCHEMA)
    assert schema.field("minute").type == pa.timestamp("us", tz="UTC")
    assert not schema.field("deci").nullable
    ships = pq.read_schema(str(day).replace("/minutes/", "/ships/"))
    assert ships.remove_metadata().equals(SHIPS_SCHEMA)
    assert ships.field("sog_knots").nullable and ships.field("mmsi").type == pa.int64()


def test_rewrite_is_idempotent_and_later_rows_replace(tmp_path):
    store = ParquetStore(tmp_path / "pq")
    with open_store(tmp_path) as s:  # for the local-time columns of a stored frame
        rows = s._prepare_minutes(minutes_frame("messina", "2018-01-01 23:00", 120, seed=1))
    store.write("minutes", rows)
    once = store.read("minutes", "messina")
    store.write("minutes", rows)
    pd.testing.assert_frame_equal(store.read("minutes", "messina"), once)
    changed = rows.iloc[50:70].assign(deci=rows["deci"].iloc[50:70] + 1000.0)
    store.write("minutes", changed)
    after = store.read("minutes", "messina")
    assert len(after) == 120
    assert np.array_equal(after["deci"].to_numpy()[50:70], rows["deci"].to_numpy()[50:70] + 1000.0)
    assert np.array_equal(after["deci"].to_numpy()[:50], rows["deci"].to_numpy()[:50])
    # duplicates inside one write: the last row of a key wins
    doubled = pd.concat([rows.iloc[:3], rows.iloc[:3].assign(n_ships=999)], ignore_index=True)
    store.write("minutes", doubled)
    assert store.read("minutes", "messina")["n_ships"].iloc[:3].tolist() == [999, 999, 999]


def test_no_temporary_files_are_left_and_old_inode_stays_readable(tmp_path):
    store = ParquetStore(tmp_path / "pq")
    with open_store(tmp_path) as s:
        rows = s._prepare_minutes(minutes_frame("messina", "2018-01-01", 30))
    store.write("minutes", rows.iloc[:10])
    path = tmp_path / "pq" / "minutes" / "area=messina" / "month=2018-01" / "2018-01-01.parquet"
    with open(path, "rb") as held:  # a reader holding the old file while the writer replaces it
        store.write("minutes", rows)
        old = pq.read_table(held)
    assert old.num_rows == 10  # the reader's file was replaced, never rewritten in place
    assert pq.read_table(path).num_rows == 30
    leftovers = [p.name for p in (tmp_path / "pq").rglob("*.tmp")]
    assert leftovers == []


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    store = ParquetStore(tmp_path / "pq")
    with open_store(tmp_path) as s:
        rows = s._prepare_minutes(minutes_frame("messina", "2018-01-01", 5))
    store.write("minutes", rows)
    before = store.read("minutes", "messina")
    bad = rows.assign(n_ships=-(2**40)).astype({"n_ships": "float64"})
    bad.loc[0, "n_ships"] = 0.5  # not an integer: the Arrow conversion refuses it
    with pytest.raises((pa.ArrowInvalid, ValueError, TypeError)):
        store.write("minutes", bad)
    pd.testing.assert_frame_equal(store.read("minutes", "messina"), before)
    assert list((tmp_path / "pq").rglob("*.tmp")) == []


def test_another_schema_version_is_refused(tmp_path):
    ParquetStore(tmp_path / "pq")
    (tmp_path / "pq" / "_deci_meta.json").write_text(
        json.dumps({"schema_version": SCHEMA_VERSION + 1})
    )
    with pytest.raises(ConfigError, match=r"schema version .*needs.*new empty folder.*migrate"):
        ParquetStore(tmp_path / "pq")


def test_a_foreign_dataset_without_version_is_refused(tmp_path):
    (tmp_path / "pq" / "minutes").mkdir(parents=True)
    with pytest.raises(ConfigError, match="not a DECI dataset"):
        ParquetStore(tmp_path / "pq")


def test_create_false_on_a_missing_dataset_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="no DECI Parquet dataset"):
        ParquetStore(tmp_path / "absent", create=False)
    assert not os.path.exists(tmp_path / "absent")


def test_a_day_file_written_before_the_data_quality_columns_reads_them_as_0(tmp_path):
    store = ParquetStore(tmp_path / "pq")
    minutes = pd.date_range("2026-01-01", periods=3, freq="min", tz="UTC")
    old_schema = pa.schema([f for f in MINUTES_SCHEMA if f.name not in ("n_no_length", "n_no_interval")])
    table = pa.table({
        "area": ["solent"] * 3, "minute": minutes, "deci": [1.0, 2.0, 3.0], "ln_deci": [0.0, 0.7, 1.1],
        "n_ships": [4, 5, 6], "n_moving": [1, 2, 3], "coord_mode": ["degrees"] * 3,
        "local_month": ["2026-01"] * 3, "local_date": ["2026-01-01"] * 3, "local_hour": [0, 0, 0],
    }, schema=old_schema)
    path = tmp_path / "pq" / "minutes" / "area=solent" / "month=2026-01" / "2026-01-01.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(table, path)
    got = store.read("minutes", "solent")
    assert got["n_ships"].tolist() == [4, 5, 6]
    assert got["n_no_length"].tolist() == [0, 0, 0] and got["n_no_interval"].tolist() == [0, 0, 0]
    assert str(got["n_no_length"].dtype) == "int64"
    # the next write of the day rewrites the file with the columns; the old rows keep 0
    new = got.iloc[[0]].assign(minute=minutes[[0]] + pd.Timedelta(minutes=10), n_no_length=4, n_no_interval=1)
    store.write("minutes", new)
    assert pq.ParquetFile(path).schema_arrow.get_field_index("n_no_length") >= 0
    assert store.read("minutes", "solent")["n_no_length"].tolist() == [0, 0, 0, 4]


def _minute_by_minute(store: ParquetStore, minutes: pd.DatetimeIndex, per_minute: int) -> list[pd.DataFrame]:
    """Write ships one minute at a time (the live worker's writes); every frame written, in order."""
    written = []
    for k, minute in enumerate(minutes):
        frame = ships_frame("messina", pd.Series([minute]), per_minute, seed=k)
        store.write("ships", frame)
        written.append(frame)
    return written


def _expected(frames: list[pd.DataFrame]) -> pd.DataFrame:
    """The rows of ``frames`` with the last of each key kept, in key order: computed with pandas alone."""
    rows = pd.concat(frames, ignore_index=True).drop_duplicates(["area", "minute", "mmsi"], keep="last")
    return rows.sort_values(["minute", "mmsi"], kind="stable").reset_index(drop=True)


def _assert_same_rows(got: pd.DataFrame, want: pd.DataFrame) -> None:
    assert len(got) == len(want)
    for name in ("minute", "mmsi", "lon", "lat", "radius_deg", "deci", "k"):
        assert got[name].tolist() == want[name].tolist(), name


def test_a_day_written_minute_by_minute_grows_by_parts_folded_into_the_day_file(tmp_path):
    store = ParquetStore(tmp_path / "pq", part_after_rows=12, max_parts=4, part_levels=1)
    day = tmp_path / "pq" / "ships" / "area=messina" / "month=2018-01"
    minutes = pd.date_range("2018-01-01 10:00", periods=23, freq="min", tz="UTC")
    frames = []
    most = 0
    for minute in minutes:
        frames += _minute_by_minute(store, pd.DatetimeIndex([minute]), 3)
        files = sorted(p.name for p in day.glob("*.parquet"))
        most = max(most, len(files))
        _assert_same_rows(store.read("ships", "messina"), _expected(frames))
    # 4 minutes of 3 ships make the day file (12 rows); then parts, folded into it by the 4th
    assert most == 1 + 3  # the day file and at most 3 parts between two writes
    assert len(list(day.glob("2018-01-01.part-*.parquet"))) == (23 - 4) % 4
    assert pq.read_metadata(day / "2018-01-01.parquet").num_rows + sum(
        pq.read_metadata(p).num_rows for p in day.glob("2018-01-01.part-*.parquet")) == 23 * 3
    hive = ds.dataset(tmp_path / "pq" / "ships", partitioning="hive").to_table()
    assert hive.num_rows == 23 * 3  # a dataset reader sees each row once: no minute was written twice


def test_a_minute_written_again_after_parts_reads_as_its_newer_rows(tmp_path):
    store = ParquetStore(tmp_path / "pq", part_after_rows=6, max_parts=3, part_levels=1)
    minutes = pd.date_range("2018-01-01 10:00", periods=7, freq="min", tz="UTC")
    frames = _minute_by_minute(store, minutes, 3)
    again = ships_frame("messina", pd.Series([minutes[1]]), 3, seed=99)  # a restart computing 10:01 again
    store.write("ships", again)
    frames.append(again)
    _assert_same_rows(store.read("ships", "messina"), _expected(frames))
    more = _minute_by_minute(store, pd.date_range("2018-01-01 10:07", periods=4, freq="min", tz="UTC"), 3)
    _assert_same_rows(store.read("ships", "messina"), _expected(frames + more))  # folded in memory by key
    sub = store.read("ships", "messina", columns=["deci"])
    assert list(sub.columns) == ["deci"]
    assert sub["deci"].tolist() == _expected(frames + more)["deci"].tolist()


def test_a_reader_whose_parts_were_folded_meanwhile_reads_the_day_again(tmp_path):
    store = ParquetStore(tmp_path / "pq", part_after_rows=6, max_parts=3, part_levels=1)
    minutes = pd.date_range("2018-01-01 10:00", periods=4, freq="min", tz="UTC")
    frames = _minute_by_minute(store, minutes, 3)  # the day file (2 minutes) and two parts
    listed = store._files("ships", "messina", None, None)
    assert [len(day) for day in listed] == [3]
    frames += _minute_by_minute(store, minutes[-1:] + pd.Timedelta(minutes=1), 3)  # the third part: a fold
    assert not list((tmp_path / "pq").rglob("*.part-*.parquet"))
    got = store._read_day_files("ships", listed[0], None)  # the list the reader made before the fold
    assert got is not None and got.num_rows == len(_expected(frames))


def test_a_streamed_fold_writes_bounded_row_groups(tmp_path, monkeypatch):
    import service.store.parquet as parquet_module

    monkeypatch.setattr(parquet_module, "FOLD_ROW_GROUP_ROWS", 8)
    store = ParquetStore(tmp_path / "pq", part_after_rows=3, max_parts=5, part_levels=1)
    frames = _minute_by_minute(store, pd.date_range("2018-01-01 10:00", periods=11, freq="min", tz="UTC"), 3)
    day = tmp_path / "pq" / "ships" / "area=messina" / "month=2018-01" / "2018-01-01.parquet"
    meta = pq.read_metadata(day)
    assert meta.num_rows == 33 and meta.num_row_groups > 1
    assert max(meta.row_group(i).num_rows for i in range(meta.num_row_groups)) <= 8 + 3
    _assert_same_rows(store.read("ships", "messina"), _expected(frames))


def _day_state(day) -> tuple[int, list[int]]:
    """The day file's rows and the rows of each part (oldest first) of 2018-01-01."""
    parts = sorted(day.glob("2018-01-01.part-*.parquet"))
    return pq.read_metadata(day / "2018-01-01.parquet").num_rows, [pq.read_metadata(p).num_rows for p in parts]


def test_parts_merge_in_levels_and_the_day_file_is_rewritten_once_per_max_parts_squared_writes(tmp_path):
    """With 2 levels and max_parts 3: three one-write parts become one level-1 part, three level-1
    parts fold into the day file. No write but a fold reads the day file, and every read is the
    rows written (the last of each key)."""
    import service.store.parquet as parquet_module

    store = ParquetStore(tmp_path / "pq", part_after_rows=6, max_parts=3, part_levels=2)
    day = tmp_path / "pq" / "ships" / "area=messina" / "month=2018-01"
    rewrites: list[str] = []
    rebuild, fold = store._rebuild, store._fold

    def counted(name, method):
        def call(*args, **kwargs):
            rewrites.append(name)
            return method(*args, **kwargs)
        return call

    store._rebuild = counted("rebuild", rebuild)  # type: ignore[method-assign]
    store._fold = counted("fold", fold)  # type: ignore[method-assign]
    frames = _minute_by_minute(store, pd.date_range("2018-01-01 10:00", periods=2, freq="min", tz="UTC"), 3)
    assert _day_state(day) == (6, [])  # two writes rebuild the day file to part_after_rows
    states, names = [], []
    for k in range(2, 2 + 10):
        frames += _minute_by_minute(store, pd.date_range("2018-01-01 10:00", periods=k + 1, freq="min",
                                                         tz="UTC")[-1:], 3)
        states.append(_day_state(day))
        names.append([p.name.removeprefix("2018-01-01.") for p in sorted(day.glob("2018-01-01.part-*"))])
        _assert_same_rows(store.read("ships", "messina"), _expected(frames))
    assert states == [
        (6, [3]), (6, [3, 3]), (6, [9]),  # the third one-write part: the three merged into one of level 1
        (6, [9, 3]), (6, [9, 3, 3]), (6, [9, 9]),
        (6, [9, 9, 3]), (6, [9, 9, 3, 3]), (33, []),  # the third level-1 part: everything into the day file
        (33, [3]),
    ]
    assert rewrites == ["rebuild", "rebuild", "fold"]
    assert names[2] == ["part-000003.l1.parquet"]  # the newest merged one's sequence number
    assert names[4] == ["part-000003.l1.parquet", "part-000004.parquet", "part-000005.parquet"]
    assert names[7] == ["part-000003.l1.parquet", "part-000006.l1.parquet", "part-000007.parquet",
                        "part-000008.parquet"]
    assert names[9] == ["part-000001.parquet"]  # after a fold the day has no part: numbering starts again
    assert [parquet_module._level(day / f"2018-01-01.{n}") for n in names[7]] == [1, 1, 0, 0]
    hive = ds.dataset(tmp_path / "pq" / "ships", partitioning="hive").to_table()
    assert hive.num_rows == len(_expected(frames))  # a dataset reader sees each row once


def test_a_level_merge_keeps_the_newest_row_of_a_minute_written_again(tmp_path):
    store = ParquetStore(tmp_path / "pq", part_after_rows=6, max_parts=3, part_levels=2)
    minutes = pd.date_range("2018-01-01 10:00", periods=4, freq="min", tz="UTC")
    frames = _minute_by_minute(store, minutes, 3)  # the day file (2 minutes) and two parts
    again = ships_frame("messina", pd.Series([minutes[2]]), 3, seed=99)  # a restart computing 10:02 again
    store.write("ships", again)  # the third part: overlapping minutes, merged in memory by key
    frames.append(again)
    day = tmp_path / "pq" / "ships" / "area=messina" / "month=2018-01"
    assert _day_state(day) == (6, [6])
    _assert_same_rows(store.read("ships", "messina"), _expected(frames))


def test_a_reader_that_listed_the_parts_before_a_level_merge_reads_the_same_rows(tmp_path):
    store = ParquetStore(tmp_path / "pq", part_after_rows=6, max_parts=3, part_levels=2)
    minutes = pd.date_range("2018-01-01 10:00", periods=4, freq="min", tz="UTC")
    frames = _minute_by_minute(store, minutes, 3)
    listed = store._files("ships", "messina", None, None)
    frames += _minute_by_minute(store, minutes[-1:] + pd.Timedelta(minutes=1), 3)  # a level merge
    got = store._read_day_files("ships", listed[0], None)  # its parts are gone: it reads the day again
    assert got is not None and got.num_rows == len(_expected(frames))


def test_an_unreadable_part_met_by_a_level_merge_is_kept_aside_and_its_rows_recovered(tmp_path):
    written: list[pd.DataFrame] = []

    def recover(table, area, start, end):  # what SQL holds: every row written so far
        rows = _expected(written)
        return rows[(rows["minute"] >= start) & (rows["minute"] < end)]

    store = ParquetStore(tmp_path / "pq", part_after_rows=6, max_parts=3, part_levels=2, recover=recover)
    minutes = pd.date_range("2018-01-01 10:00", periods=4, freq="min", tz="UTC")
    written += _minute_by_minute(store, minutes, 3)  # the day file (2 minutes) and two parts
    day = tmp_path / "pq" / "ships" / "area=messina" / "month=2018-01"
    broken = sorted(day.glob("2018-01-01.part-*.parquet"))[0]
    garbage = np.random.default_rng(3).bytes(3000)
    broken.write_bytes(garbage)
    written += _minute_by_minute(store, minutes[-1:] + pd.Timedelta(minutes=1), 3)  # the third part: a merge
    assert [orig for orig, _ in store.quarantined] == [broken]
    assert store.quarantined[0][1].read_bytes() == garbage  # kept, byte for byte
    _assert_same_rows(store.read("ships", "messina"), _expected(written))
