"""``deci ingest`` and ``deci backfill`` killed with SIGKILL at random points lose nothing.

Each run is killed one or more times at points drawn from a seeded RNG (either when the stores
hold a random number of minutes or months, plus a random delay, or after a random delay from
start), restarted, and finally left to finish. Its stores must then equal those of an
uninterrupted run of the same input: the same minutes, ships and ingest counters in SQL (exact
floats), every Parquet file readable by pyarrow with one row per key, no temporary file of a
killed write left behind, and the Parquet rows equal to the uninterrupted run's.

The default suite runs one seed of each; ``--run-slow`` adds ``DECI_FAULT_RUNS`` (default 20)
seeds of each with up to four kills per run.
"""

from __future__ import annotations

import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import pytest

from ingest.nmea import line_time_ms
from ingest.simulate import simulate
from service.backfill import backfill
from service.settings import load_settings
from service.store.parquet import ParquetStore
from service.store.schema import KEYS
from tests import config_files
from tests.integration.test_backfill_resume import make_export, months_done
from tests.unit.test_store_roundtrip import minutes_frame, open_store

PROJECT = Path(__file__).resolve().parents[2]
MESSINA_BBOX = config_files.MESSINA_BBOX
START_MS = 1_514_764_800_000  # 2018-01-01T00:00Z
FEED_MINUTES = 60
FEED_SHIPS = 15
EXPORT_MONTHS = 3
DEFAULT_SEEDS = range(1)
SLOW_SEEDS = range(100, 100 + int(os.environ.get("DECI_FAULT_RUNS", "20")))
WAIT_S = 120.0
"""Longest wait for one process (a bound on every loop here)."""
DAY_FILE = re.compile(r"^\d{4}-\d{2}-\d{2}\.parquet$")

SQL_QUERIES = {
    "minutes": "SELECT * FROM minutes ORDER BY area, minute",
    "ships": "SELECT * FROM ships ORDER BY area, minute, mmsi",
    "ingest_stats": "SELECT * FROM ingest_stats ORDER BY source, minute",
}


# --------------------------------------------------------------------------- set-up


def write_config(folder: Path) -> Path:
    """Two overlapping areas, so that a kill can fall between their checkpoints.

    Every ship row stays in SQL (the runs are compared table by table), not only the last
    ``store.sql_ships_days``."""
    north = {"name": "messina-north", "bbox": config_files.MESSINA_NORTH_BBOX, "timezone": "Europe/Rome"}
    return config_files.write_config(folder, [config_files.MESSINA, north], store={"sql_ships_days": 36500})


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(PROJECT)}


def ingest_cmd(cfg: Path, feed: Path) -> list[str]:
    # replayed at 1,800x real time (the 120 minutes in 4 s): the worker closes minutes in several writes
    # (as fast as it can go, the whole backlog is one write and a kill cannot land mid-run)
    return [sys.executable, "-m", "service", "ingest", "--config", str(cfg), "--source", f"replay:{feed}?speed=1800",
            "--status-every", "3600"]


def backfill_cmd(cfg: Path, export: Path) -> list[str]:
    return [sys.executable, "-m", "service", "backfill", "--config", str(cfg), str(export), "--no-progress"]


def db_of(folder: Path) -> Path:
    return folder / "var" / "deci.sqlite"


def stored_minutes(db: Path) -> int:
    """Rows of the minutes table (0 before the database exists); the live worker's progress."""
    if not db.exists():
        return 0
    try:
        with sqlite3.connect(db, timeout=5) as con:
            return int(con.execute("SELECT count(*) FROM minutes").fetchone()[0])
    except sqlite3.OperationalError:  # created but no schema yet
        return 0


# --------------------------------------------------------------------------- reading the stores


def sql_tables(db: Path) -> dict[str, pd.DataFrame]:
    with sqlite3.connect(db) as con:
        return {name: pd.read_sql_query(q, con) for name, q in SQL_QUERIES.items()}


def parquet_table(root: Path, table: str) -> pd.DataFrame:
    """Every file of one Parquet table, each opened on its own, with the checks of a reader.

    Every day file opens; a key occurs once in a file and once over all files; nothing else is in
    the folders (no temporary file of a killed write); and ``pyarrow.dataset`` reads exactly the
    day files' rows.
    """
    base = root / table
    frames, leftovers = [], []
    for path in sorted(p for p in base.rglob("*") if p.is_file()):
        if not DAY_FILE.match(path.name):
            leftovers.append(path)
            continue
        frame = pq.read_table(path).to_pandas()
        assert not frame.duplicated(list(KEYS[table])).any(), f"{path}: a key occurs twice"
        frames.append(frame)
    # a write killed before its rename leaves a hidden temporary file; the rewrite of its day after
    # the restart removes it
    assert not leftovers, f"left in the dataset: {leftovers}"
    assert frames, f"no Parquet file under {base}"
    rows = pd.concat(frames, ignore_index=True)
    assert not rows.duplicated(list(KEYS[table])).any(), f"{table}: a key occurs in two files"
    dataset = pads.dataset(base, format="parquet", partitioning="hive")
    assert dataset.count_rows() == len(rows)
    return rows.sort_values(list(KEYS[table])).reset_index(drop=True)


def store_contents(folder: Path) -> dict[str, pd.DataFrame]:
    """SQL tables and Parquet tables (``parquet:minutes``, ``parquet:ships``) of one run."""
    got = sql_tables(db_of(folder))
    root = folder / "var" / "parquet"
    for table in ("minutes", "ships"):
        got[f"parquet:{table}"] = parquet_table(root, table)
    return got


def assert_same_stores(expected: dict[str, pd.DataFrame], got: dict[str, pd.DataFrame]) -> None:
    for name, frame in expected.items():
        pd.testing.assert_frame_equal(frame, got[name], check_exact=True, obj=name)
    # SQL and Parquet hold the same rows
    for table in ("minutes", "ships"):
        sql = got[table].copy()
        sql["minute"] = pd.to_datetime(sql["minute"], utc=True)
        parquet = got[f"parquet:{table}"]
        parquet = parquet.assign(minute=parquet["minute"].astype("datetime64[ns, UTC]"))
        pd.testing.assert_frame_equal(sql[list(parquet.columns)].astype(parquet.dtypes.to_dict()), parquet,
                                      check_exact=True, obj=f"{table}: SQL vs Parquet")


# --------------------------------------------------------------------------- killing


def run_with_kills(cmd: list[str], rng: np.random.Generator, *, kills: int, progress: Callable[[], int],
                   total: int, full_s: float, jitter_s: float) -> list[dict[str, object]]:
    """Start ``cmd``, SIGKILL it at a random point, ``kills`` times; then run it to its end.

    A kill point is either a random progress count in ``(now, total)`` plus up to ``jitter_s`` of
    delay (always so for the first kill, with a count in the first half, so that every run is
    killed mid-way at least once), or a random delay of up to ``full_s`` (the uninterrupted run's
    duration) from the start.
    """
    log: list[dict[str, object]] = []
    for i in range(kills):
        before = progress()
        if before >= total:
            break
        proc = subprocess.Popen(cmd, env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + WAIT_S
            if i == 0 or rng.random() < 0.5:
                # the first kill in the first half of the work, so that work is left after it
                # (minutes are written in batches: a late target can be passed by the last one)
                top = max(before + 1, total // 2) if i == 0 else total - 1
                target = int(rng.integers(before + 1, top + 1)) if before + 1 < total else total
                mode = f"progress>={target}"
                while progress() < target and proc.poll() is None and time.monotonic() < deadline:
                    time.sleep(0.005)
                time.sleep(float(rng.uniform(0, jitter_s)))
            else:
                delay = float(rng.uniform(0, full_s))
                mode = f"delay {delay:.2f} s"
                end = time.monotonic() + delay
                while proc.poll() is None and time.monotonic() < end:
                    time.sleep(0.005)
            killed = proc.poll() is None
            if killed:
                os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=30)
        log.append({"mode": mode, "killed": killed, "before": before, "after": progress()})
    done = subprocess.run(cmd, env=env(), capture_output=True, text=True, timeout=WAIT_S, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    log.append({"mode": "final", "stderr": done.stderr[-400:]})
    return log


def assert_killed_mid_run(log: list[dict[str, object]], total: int, what: str) -> None:
    kills = [k for k in log if k.get("killed")]
    mid = [k for k in kills if 0 < int(k["after"]) < total]  # type: ignore[call-overload]
    assert mid, f"no kill landed mid-run: {log}"
    print(f"{what}: {len(kills)} SIGKILL(s) at " + ", ".join(f"{k['mode']} (stored {k['after']}/{total})"
                                                          for k in kills))


# --------------------------------------------------------------------------- live worker


def feed_lines() -> list[str]:
    return [line for _, line in simulate(MESSINA_BBOX, ships=FEED_SHIPS, seed=21, start_ms=START_MS,
                                         duration_s=FEED_MINUTES * 60, duplicates=0.03, garbage=0.01)]


@pytest.fixture(scope="module")
def live_reference(tmp_path_factory) -> dict[str, object]:
    """One simulated hour as an NMEA file, and the stores of an uninterrupted ``deci ingest`` of it."""
    base = tmp_path_factory.mktemp("live")
    feed = base / "feed.nmea"
    lines = feed_lines()
    feed.write_text("\n".join(lines) + "\n", encoding="utf-8")
    whole = base / "whole"
    cfg = write_config(whole)
    t0 = time.monotonic()
    done = subprocess.run(ingest_cmd(cfg, feed), env=env(), capture_output=True, text=True, timeout=WAIT_S,
                          check=False)
    full_s = time.monotonic() - t0
    assert done.returncode == 0, done.stderr[-2000:]
    expected = store_contents(whole)

    # What the input and the config say, computed here: the messina minutes are every minute from
    # the first report's to the last one's, in both configured areas, in the default coord mode.
    times = [t for t in map(line_time_ms, lines) if t is not None]
    first, last = min(times) // 60_000, max(times) // 60_000
    minutes = expected["minutes"]
    assert set(minutes["area"]) == {"messina", "messina-north"}
    assert set(minutes["coord_mode"]) == {"degrees"}
    messina = pd.to_datetime(minutes.loc[minutes["area"] == "messina", "minute"], utc=True)
    assert ((messina - pd.Timestamp(0, tz="UTC")) // pd.Timedelta(minutes=1)).tolist() == list(range(first, last + 1))
    per_minute = expected["ships"].groupby(["area", "minute"]).size()
    n_ships = minutes.set_index(["area", "minute"])["n_ships"]
    assert (per_minute.reindex(n_ships.index, fill_value=0) == n_ships).all()

    # ... and the live run equals a backfill of the same file (the batch path).
    batch = base / "batch"
    backfill(load_settings(write_config(batch)), [str(feed)], progress=False)
    with sqlite3.connect(db_of(batch)) as con:
        batch_minutes = pd.read_sql_query(SQL_QUERIES["minutes"], con)
    pd.testing.assert_frame_equal(batch_minutes, minutes, check_exact=True)
    return {"feed": feed, "expected": expected, "total": len(minutes), "full_s": full_s}


def _kill_live(tmp_path: Path, reference: dict[str, object], seed: int, max_kills: int) -> None:
    rng = np.random.default_rng(seed)
    folder = tmp_path / "killed"
    cfg = write_config(folder)
    total = int(reference["total"])  # type: ignore[call-overload]
    log = run_with_kills(ingest_cmd(cfg, reference["feed"]), rng,  # type: ignore[arg-type]
                         kills=int(rng.integers(1, max_kills + 1)), progress=lambda: stored_minutes(db_of(folder)),
                         total=total, full_s=float(reference["full_s"]), jitter_s=0.1)  # type: ignore[arg-type]
    assert_killed_mid_run(log, total, f"live seed {seed}")
    assert_same_stores(reference["expected"], store_contents(folder))  # type: ignore[arg-type]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("seed", DEFAULT_SEEDS)
def test_live_worker_killed_at_random_points_ends_equal_to_an_uninterrupted_run(tmp_path, live_reference, seed):
    _kill_live(tmp_path, live_reference, seed, max_kills=2)


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("seed", SLOW_SEEDS)
def test_live_worker_killed_many_times_ends_equal_to_an_uninterrupted_run(tmp_path, live_reference, seed):
    _kill_live(tmp_path, live_reference, seed, max_kills=4)


# --------------------------------------------------------------------------- backfill


@pytest.fixture(scope="module")
def backfill_reference(tmp_path_factory) -> dict[str, object]:
    """Three months of three ships as a Parquet export, and the stores of an uninterrupted backfill."""
    base = tmp_path_factory.mktemp("backfill")
    export = base / "export.parquet"
    rows = make_export(export, months=EXPORT_MONTHS, ships=3, step_s=600)
    whole = base / "whole"
    t0 = time.monotonic()
    done = subprocess.run(backfill_cmd(write_config(whole), export), env=env(), capture_output=True, text=True,
                          timeout=WAIT_S, check=False)
    full_s = time.monotonic() - t0
    assert done.returncode == 0, done.stderr[-2000:]
    expected = store_contents(whole)
    # every report of every ship is in one minute of the whole area (the export stays inside it)
    messina = expected["ships"].loc[expected["ships"]["area"] == "messina"]
    assert len(messina) == rows
    months = pd.to_datetime(expected["minutes"]["minute"], utc=True).dt.strftime("%Y-%m")
    assert sorted(set(months)) == ["2018-01", "2018-02", "2018-03"]
    return {"export": export, "expected": expected, "full_s": full_s}


def _kill_backfill(tmp_path: Path, reference: dict[str, object], seed: int, max_kills: int) -> None:
    rng = np.random.default_rng(seed)
    folder = tmp_path / "killed"
    cfg = write_config(folder)
    log = run_with_kills(backfill_cmd(cfg, reference["export"]), rng,  # type: ignore[arg-type]
                         kills=int(rng.integers(1, max_kills + 1)), progress=lambda: months_done(db_of(folder)),
                         total=EXPORT_MONTHS, full_s=float(reference["full_s"]),  # type: ignore[arg-type]
                         jitter_s=0.5)
    assert_killed_mid_run(log, EXPORT_MONTHS, f"backfill seed {seed}")
    assert "already done" in str(log[-1]["stderr"])
    assert_same_stores(reference["expected"], store_contents(folder))  # type: ignore[arg-type]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("seed", DEFAULT_SEEDS)
def test_backfill_killed_at_random_points_ends_equal_to_an_uninterrupted_run(tmp_path, backfill_reference, seed):
    _kill_backfill(tmp_path, backfill_reference, seed, max_kills=2)


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("seed", SLOW_SEEDS)
def test_backfill_killed_many_times_ends_equal_to_an_uninterrupted_run(tmp_path, backfill_reference, seed):
    _kill_backfill(tmp_path, backfill_reference, seed, max_kills=4)


# --------------------------------------------------------------------------- the store's part


def test_a_temporary_file_of_a_killed_write_is_removed_by_the_next_write_of_its_day(tmp_path):
    store = ParquetStore(tmp_path / "pq")
    with open_store(tmp_path) as s:
        rows = s._prepare_minutes(minutes_frame("messina", "2018-01-01", 30))
    store.write("minutes", rows.iloc[:10])
    day = tmp_path / "pq" / "minutes" / "area=messina" / "month=2018-01" / "2018-01-01.parquet"
    stale = day.with_name(f".{day.name}.4242.0123abcd.tmp")  # what a SIGKILL before the rename leaves
    stale.write_bytes(b"PAR1 half a file")
    other_day = day.with_name(".2018-01-02.parquet.4242.0123abcd.tmp")
    other_day.write_bytes(b"PAR1")
    assert len(pads.dataset(tmp_path / "pq" / "minutes", format="parquet", partitioning="hive").files) == 1
    store.write("minutes", rows)
    assert not stale.exists()
    assert other_day.exists()  # another day's: removed when that day is written
    assert pq.read_table(day).num_rows == 30
