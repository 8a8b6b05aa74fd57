"""The backfill on a Dask cluster writes what the single-process backfill writes, row for row.

One ``LocalCluster`` (two worker processes, one thread each, loopback) is shared by the module.
The inputs are simulated traffic in two areas around two midnights, January 30/31 and
January 31/February 1 (three UTC days, two months): two NMEA station logs of one area (heard
twice: the duplicates must count once), a CSV export of the other area, and a hand-made export
with a ship whose length is first reported at exactly midnight. Partitions are (area, UTC day),
so ships reporting across midnight need the previous day's reports for their report interval.
"""

from __future__ import annotations

import gzip
import json
import os
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from ingest.errors import DeciError
from ingest.nmea import NmeaDecoder
from ingest.simulate import simulate
from service.backfill import backfill
from service.settings import load_settings
from tests import config_files

distributed = pytest.importorskip("dask.distributed", reason="dask is not installed: pip install 'deci[dask]'")

from service.distributed import (  # noqa: E402  (after the skip when dask is absent)
    Partition,
    _result,
    backfill_distributed,
    compute_partition,
    dask_client,
)

PROJECT = Path(__file__).resolve().parents[2]
DECI = PROJECT / ".venv" / "bin" / "deci"
MESSINA_BBOX = config_files.MESSINA_BBOX
SOLENT_BBOX = config_files.SOLENT_BBOX
SEGMENTS = (  # (start, hours): traffic across a midnight, then across the month boundary
    (pd.Timestamp("2024-01-30T22:30Z"), 2.5),
    (pd.Timestamp("2024-01-31T23:00Z"), 1.5),
)
MIDNIGHT = pd.Timestamp("2024-01-31T00:00Z")
EDGE_MMSI = 235_000_999
ENTERING_MMSI = 235_000_998
WINDOW_S = 600.0  # [snapshot] interval_window_s and max_gap_s of the default config


def ms(ts: pd.Timestamp) -> int:
    return int(ts.value // 1_000_000)


def write_config(folder: Path) -> Path:
    return config_files.write_config(
        folder, [config_files.MESSINA, {**config_files.SOLENT, "coord_mode": "local"}],
        ingest={"rejects_file": folder / "rejects.jsonl"},
    )


def traffic(bbox: list[float], seed: int, **options: float) -> Iterator[tuple[int, str]]:
    """Simulated NMEA lines of the :data:`SEGMENTS`, in time order."""
    for i, (start, hours) in enumerate(SEGMENTS):
        yield from simulate(bbox, ships=10, seed=seed + i, start_ms=ms(start), duration_s=hours * 3600, **options)


def write_station_logs(folder: Path) -> list[Path]:
    """Messina traffic as two stations' logs: every line on station 1, a tenth heard again on station 2."""
    lines = traffic(MESSINA_BBOX, 3, duplicates=0.1, garbage=0.002)
    one, two = folder / "station1.nmea", folder / "station2.nmea"
    with one.open("w", encoding="utf-8") as f1, two.open("w", encoding="utf-8") as f2:
        for _, line in lines:
            (f2 if "s:deci-sim-2" in line else f1).write(line + "\n")
    return [one, two]


def write_solent_export(folder: Path) -> tuple[Path, pd.DataFrame]:
    """Solent traffic decoded into a plain CSV export (one length per ship from its static reports)."""
    decoder = NmeaDecoder(dedup_window_s=10)
    for _, line in traffic(SOLENT_BBOX, 40):
        decoder.feed(line)
    decoder.finish()
    pos, st = decoder.take_positions(), decoder.take_statics()
    length = st.dropna(subset=["length_m"]).groupby("mmsi")["length_m"].last()
    frame = pd.DataFrame({
        "timestamp": pd.to_datetime(pos["time_ms"], unit="ms", utc=True).dt.strftime("%Y-%m-%dT%H:%M:%SZ"),
        "mmsi": pos["mmsi"], "lat": pos["lat"].round(6), "lon": pos["lon"].round(6),
        "sog": pos["sog_knots"].round(1), "cog": pos["cog_deg"].round(1), "heading": 511, "status": 0,
        "length": pos["mmsi"].map(length),
    })
    path = folder / "solent.csv"
    frame.to_csv(path, index=False)
    return path, frame


def write_edge_export(folder: Path) -> Path:
    """Two ships at the midnight of January 30/31, written by hand.

    One is in the Solent every 20 s from 23:50 to 00:10 and its only length arrives at 00:00:00
    exactly. A minute's length is the latest length report at or before the minute's end
    (docs/method.md §6), so the minute 23:59 already has it: the partition of January 30 must see
    that static of January 31, 00:00:00.

    The other reports every 12 s just west of the area from 23:52:00 to 23:59:48, then inside it
    at 00:00:00 and 00:00:30: its report interval in the minute 00:00 is the mean of 41 gaps,
    40 of 12 s and one of 30 s, most of them outside the area and on the day before.
    """
    outside = pd.date_range(MIDNIGHT - pd.Timedelta(minutes=8), periods=40, freq="12s")
    inside = pd.DatetimeIndex([MIDNIGHT, MIDNIGHT + pd.Timedelta(seconds=30)])
    entering = pd.DataFrame({
        "timestamp": outside.append(inside).strftime("%Y-%m-%dT%H:%M:%SZ"), "mmsi": ENTERING_MMSI,
        "lat": 50.70, "lon": [-1.65] * len(outside) + [-1.55] * len(inside),
        "sog": 12.0, "cog": 90.0, "heading": 511, "status": 0, "length": 120.0,
    })
    times = pd.date_range(MIDNIGHT - pd.Timedelta(minutes=10), MIDNIGHT + pd.Timedelta(minutes=10),
                          freq="20s", inclusive="left")
    n = len(times)
    frame = pd.DataFrame({
        "timestamp": times.strftime("%Y-%m-%dT%H:%M:%SZ"), "mmsi": EDGE_MMSI,
        "lat": 50.70 + 1e-4 * np.arange(n), "lon": -1.20 + 1e-4 * np.arange(n),
        "sog": 9.0, "cog": 45.0, "heading": 511, "status": 0,
        "length": np.where(times == MIDNIGHT, 150.0, np.nan),
    })
    path = folder / "edge.csv"
    pd.concat([frame, entering]).sort_values("timestamp", kind="stable").to_csv(path, index=False)
    return path


@dataclass
class Runs:
    inputs: list[str]
    solent: pd.DataFrame
    single: Path
    dask: Path
    single_report: object
    dask_report: object
    written: list[tuple[int, int]]


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as local:
        yield local.scheduler_address


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory, cluster: str) -> Runs:
    data = tmp_path_factory.mktemp("inputs")
    logs = write_station_logs(data)
    solent, frame = write_solent_export(data)
    inputs = [str(solent), str(write_edge_export(data)), *map(str, logs)]
    root = tmp_path_factory.mktemp("runs")
    single_report = backfill(load_settings(write_config(root / "single")), inputs, progress=False)
    written: list[tuple[int, int]] = []
    dask_report = backfill_distributed(load_settings(write_config(root / "dask")), inputs, scheduler=cluster,
                                       progress=False, on_month=lambda m0, m1: written.append((m0, m1)))
    return Runs(inputs, frame, root / "single", root / "dask", single_report, dask_report, written)


def sql_table(folder: Path, table: str, order: str) -> pd.DataFrame:
    with sqlite3.connect(folder / "var" / "deci.sqlite") as con:
        return pd.read_sql_query(f"SELECT * FROM {table} ORDER BY {order}", con)


def parquet_rows(folder: Path, table: str) -> pd.DataFrame:
    """Every row of every Parquet file of a table, with its file's path, in a stable order."""
    base = folder / "var" / "parquet" / table
    frames = []
    for path in sorted(base.rglob("*.parquet")):
        frame = pq.read_table(path).to_pandas()
        frame.insert(0, "file", str(path.relative_to(base)))
        frames.append(frame)
    out = pd.concat(frames, ignore_index=True)
    keys = ["file", "minute"] + (["mmsi"] if "mmsi" in out else [])
    return out.sort_values(keys, kind="stable").reset_index(drop=True)


def test_dask_backfill_writes_the_single_process_rows_in_sql_and_parquet(runs: Runs) -> None:
    for table, order in (("minutes", "area, minute"), ("ships", "area, minute, mmsi"),
                         ("ingest_stats", "source, minute")):
        expected = sql_table(runs.single, table, order)
        got = sql_table(runs.dask, table, order)
        assert len(expected) > 0, table
        pd.testing.assert_frame_equal(expected, got, check_exact=True, obj=f"SQL {table}")
    for table in ("minutes", "ships"):
        pd.testing.assert_frame_equal(parquet_rows(runs.single, table), parquet_rows(runs.dask, table),
                                      check_exact=True, obj=f"Parquet {table}")
    minutes = sql_table(runs.dask, "minutes", "area, minute")
    assert set(minutes["area"]) == {"messina", "solent"}
    assert minutes["minute"].str.slice(0, 10).nunique() == 3  # Jan 30, Jan 31, Feb 1: three day partitions
    assert runs.single_report.months == runs.dask_report.months == 2  # January and February
    first, last = pd.to_datetime(minutes["minute"], utc=True).agg(["min", "max"])
    feb = pd.Timestamp("2024-02-01T00:00Z")
    assert runs.written == [(ms(first), ms(feb)), (ms(feb), ms(last) + 60_000)]  # each after its checkpoint
    summary = {k: v for k, v in runs.dask_report.as_dict().items() if k not in ("seconds", "timings")}
    assert summary == {k: v for k, v in runs.single_report.as_dict().items() if k not in ("seconds", "timings")}
    assert runs.dask_report.duplicates > 0 and runs.dask_report.rejected  # station 2's copies, the garbage
    # the kept rejects: the same lines in the same order
    assert (runs.single / "rejects.jsonl").read_text() == (runs.dask / "rejects.jsonl").read_text() != ""


def test_report_intervals_across_midnight_use_the_previous_days_reports(runs: Runs) -> None:
    """The minute 00:00 of a partition: interval_s from the gaps of [00:01 - 600 s, 00:01), computed here."""
    ships = sql_table(runs.dask, "ships", "mmsi")
    first = ships.loc[(ships["area"] == "solent") & (pd.to_datetime(ships["minute"], utc=True) == MIDNIGHT)]
    entering = first.loc[first["mmsi"] == ENTERING_MMSI, "interval_s"].tolist()
    assert entering == [pytest.approx((40 * 12 + 30) / 41, rel=1e-12)]  # not 30 s: the reports outside count
    first = first.loc[~first["mmsi"].isin([EDGE_MMSI, ENTERING_MMSI])]
    t = pd.to_datetime(runs.solent["timestamp"], utc=True).dt.as_unit("ms").astype("int64").to_numpy()
    end = ms(MIDNIGHT) + 60_000
    crossing = 0
    for row in first.itertuples(index=False):
        times = np.sort(t[(runs.solent["mmsi"].to_numpy() == row.mmsi) & (t >= end - WINDOW_S * 1000) & (t < end)])
        gaps = [g for g in np.diff(times).tolist() if 0 < g <= WINDOW_S * 1000]
        if not gaps:
            continue  # one report in the window: the nominal interval, not a mean gap
        assert row.interval_s == pytest.approx(sum(gaps) / len(gaps) / 1000.0, rel=1e-12), row.mmsi
        # a window that reaches back into January 30: only the day before's reports give these gaps
        crossing += bool(times[0] < ms(MIDNIGHT))
    assert crossing >= 3


def test_a_length_reported_at_midnight_already_counts_for_the_minute_before(runs: Runs) -> None:
    ships = sql_table(runs.dask, "ships", "minute")
    edge = ships.loc[ships["mmsi"] == EDGE_MMSI]
    minute = pd.to_datetime(edge["minute"], utc=True)
    before = edge.loc[minute < MIDNIGHT - pd.Timedelta(minutes=1), "length_m"]
    assert len(before) == 9 and before.isna().all()  # 23:50 .. 23:58: no length yet
    assert edge.loc[minute == MIDNIGHT - pd.Timedelta(minutes=1), "length_m"].tolist() == [150.0]
    assert (edge.loc[minute >= MIDNIGHT, "length_m"] == 150.0).all()
    assert (minute >= MIDNIGHT).sum() == 10


def test_a_rerun_skips_the_done_months_whichever_way_it_runs(runs: Runs, cluster: str) -> None:
    settings = load_settings(runs.dask / "deci.toml")
    before = sql_table(runs.dask, "minutes", "area, minute")
    again = backfill_distributed(settings, runs.inputs, scheduler=cluster, progress=False)
    assert (again.months, again.months_skipped) == (0, 2)
    single = backfill(settings, runs.inputs, progress=False)
    assert (single.months, single.months_skipped) == (0, 2)
    pd.testing.assert_frame_equal(before, sql_table(runs.dask, "minutes", "area, minute"), check_exact=True)


def test_deci_backfill_workers_flag_end_to_end(runs: Runs, tmp_path: Path) -> None:
    cfg = write_config(tmp_path / "cli")
    summary = tmp_path / "summary.json"
    result = subprocess.run(
        [str(DECI), "backfill", "--workers", "2", "--config", str(cfg), *runs.inputs, "--no-progress",
         "--summary", str(summary)],
        capture_output=True, text=True, timeout=240, cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(PROJECT)},
    )
    assert result.returncode == 0, result.stderr
    assert "2 month(s) written" in result.stderr
    report = json.loads(summary.read_text())
    assert report["timings"]["cluster_s"] > 0 and report["minutes"] == runs.single_report.minutes
    for table, order in (("minutes", "area, minute"), ("ships", "area, minute, mmsi")):
        pd.testing.assert_frame_equal(sql_table(runs.single, table, order), sql_table(tmp_path / "cli", table, order),
                                      check_exact=True)


def test_an_unreachable_scheduler_is_a_clear_error_and_writes_nothing(runs: Runs, tmp_path: Path) -> None:
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = write_config(tmp_path / "nowhere")
    result = subprocess.run(
        [str(DECI), "backfill", "--scheduler", f"tcp://127.0.0.1:{port}", "--connect-timeout", "1",
         "--config", str(cfg), runs.inputs[1], "--no-progress"],
        capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(PROJECT)},
    )
    assert result.returncode == 2, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith(f"deci backfill: error: cannot reach the Dask scheduler at tcp://127.0.0.1:{port} within 1 s")
    assert "--workers N" in last and "dask scheduler" in last
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "nowhere" / "var" / "parquet" / "minutes").exists()


def test_without_dask_the_flags_say_how_to_install_it(tmp_path: Path, runs: Runs) -> None:
    # Python refuses to import a module whose sys.modules entry is None: Dask is absent for this run.
    code = ("import sys; sys.modules['dask'] = None; sys.modules['distributed'] = None; "
            "from service.cli import main; sys.exit(main(sys.argv[1:]))")
    result = subprocess.run(
        [sys.executable, "-c", code, "backfill", "--workers", "2", "--config", str(write_config(tmp_path)),
         runs.inputs[1], "--no-progress"],
        capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(PROJECT)},
    )
    assert result.returncode == 2
    assert "pip install 'deci[dask]'" in result.stderr and "Traceback" not in result.stderr


def test_scheduler_and_workers_together_are_refused(tmp_path: Path) -> None:
    result = subprocess.run(
        [str(DECI), "backfill", "--scheduler", "tcp://127.0.0.1:8786", "--workers", "2", "x.nmea"],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2
    assert "not allowed with argument" in result.stderr


def test_an_unreadable_export_names_the_file(tmp_path: Path, cluster: str, runs: Runs) -> None:
    """A gzip file cut short: its first line reads (it is an export), the worker then fails on it."""
    whole = gzip.compress(Path(runs.inputs[0]).read_bytes())
    broken = tmp_path / "cut.csv.gz"
    broken.write_bytes(whole[: len(whole) // 2])
    settings = load_settings(write_config(tmp_path / "cut"))
    with pytest.raises(DeciError, match=r"reading export .*cut\.csv\.gz"):
        backfill_distributed(settings, [str(broken)], scheduler=cluster, progress=False)


def test_a_failing_partition_names_its_area_and_day(cluster: str) -> None:
    from ingest.areas import Area
    from ingest.schema import STATIC_COLUMNS, empty_frame
    from ingest.snapshots import SnapshotParams

    area = Area.from_bbox("messina", MESSINA_BBOX)
    day = ms(MIDNIGHT)
    no_columns = pd.DataFrame({"time_ms": [day]})  # a frame without the position columns fails on the worker
    with dask_client(scheduler=cluster) as client:
        fut = client.submit(compute_partition, no_columns, empty_frame(STATIC_COLUMNS), area, SnapshotParams(),
                            day, day + 86_400_000, pure=False)
        with pytest.raises(DeciError, match=r"partition area=messina day=2024-01-31 \(UTC\) failed on the Dask "
                                            r"cluster: KeyError"):
            _result(fut, Partition("messina", day, day + 86_400_000).label)
