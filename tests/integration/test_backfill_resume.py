"""A backfill killed with SIGKILL mid-run resumes from its checkpoint and ends equal to an uninterrupted run."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.integration.test_pipeline import sql_minutes

PROJECT = Path(__file__).resolve().parents[2]
MONTHS = 2
SHIPS = 6
STEP_S = 120


def make_export(path: Path, *, months: int = MONTHS, ships: int = SHIPS, step_s: int = STEP_S) -> int:
    """``months`` months of ``ships`` ships reporting every ``step_s`` seconds in the Strait of Messina
    (default: two months of six ships every two minutes), as a plain Parquet export."""
    rng = np.random.default_rng(11)
    start = pd.Timestamp("2018-01-01", tz="UTC")
    end = pd.Timestamp("2018-01-01", tz="UTC") + pd.DateOffset(months=months)
    times = pd.date_range(start, end, freq=f"{step_s}s", inclusive="left")
    parts = []
    for s in range(ships):
        n = len(times)
        lon = 15.55 + 0.1 * rng.random() + np.cumsum(rng.normal(0, 2e-4, n))
        lat = 38.05 + 0.1 * rng.random() + np.cumsum(rng.normal(0, 2e-4, n))
        parts.append(pd.DataFrame({
            "timestamp": (times + pd.Timedelta(seconds=17 * s)).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "mmsi": 247_000_001 + s,
            "lat": np.clip(lat, 37.91, 38.34),
            "lon": np.clip(lon, 15.46, 15.79),
            "sog": rng.uniform(0, 15, n).round(1),
            "cog": rng.uniform(0, 359, n).round(1),
            "heading": 511.0,
            "status": 0,
            "length": 80.0 + 20 * s,
        }))
    frame = pd.concat(parts, ignore_index=True)
    pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), path)
    return len(frame)


def config(tmp: Path) -> Path:
    path = tmp / "deci.toml"
    path.write_text(textwrap.dedent(f"""
        [store]
        data_dir = "{tmp / 'var'}"
        database_url = "sqlite:///{tmp / 'var' / 'deci.sqlite'}"
        [[areas]]
        name = "messina"
        bbox = [15.45, 37.90, 15.80, 38.35]
        timezone = "Europe/Rome"
    """), encoding="utf-8")
    return path


def backfill_cmd(cfg: Path, export: Path) -> list[str]:
    return [sys.executable, "-m", "service", "backfill", "--config", str(cfg), str(export), "--no-progress"]


def months_done(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        with sqlite3.connect(db, timeout=5) as con:
            row = con.execute("SELECT state FROM runs WHERE kind = 'backfill'").fetchone()
    except sqlite3.OperationalError:
        return 0
    return 0 if row is None else len(json.loads(row[0]).get("months", []))


@pytest.mark.slow  # the default suite kills a backfill at a random point in test_kill_runs
def test_sigkill_mid_backfill_then_resume_equals_uninterrupted(tmp_path: Path) -> None:
    export = tmp_path / "messina.parquet"
    rows = make_export(export)
    end = pd.Timestamp("2018-01-01") + pd.DateOffset(months=MONTHS)
    assert rows == SHIPS * len(pd.date_range("2018-01-01", end, freq=f"{STEP_S}s", inclusive="left"))
    env = {**os.environ, "PYTHONPATH": str(PROJECT)}

    whole, broken = tmp_path / "whole", tmp_path / "broken"
    whole.mkdir()
    broken.mkdir()
    subprocess.run(backfill_cmd(config(whole), export), check=True, env=env, timeout=300,
                   capture_output=True)
    expected = sql_minutes(whole / "var" / "deci.sqlite")
    assert expected["minute"].str.slice(0, 7).nunique() == MONTHS

    db = broken / "var" / "deci.sqlite"
    proc = subprocess.Popen(backfill_cmd(config(broken), export), env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while months_done(db) < 1 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, "the backfill ended before it could be killed mid-run"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    killed_at = months_done(db)
    assert 1 <= killed_at < MONTHS

    result = subprocess.run(backfill_cmd(config(broken), export), check=True, env=env, timeout=300,
                            capture_output=True, text=True)
    assert f"{killed_at} already done" in result.stderr
    got = sql_minutes(db)
    pd.testing.assert_frame_equal(expected, got, check_exact=True)
    with sqlite3.connect(whole / "var" / "deci.sqlite") as a, sqlite3.connect(db) as b:
        q = "SELECT count(*), sum(deci), sum(k) FROM ships"
        assert a.execute(q).fetchone() == b.execute(q).fetchone()
