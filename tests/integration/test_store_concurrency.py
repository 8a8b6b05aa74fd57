"""Readers during writes: real writer processes, reader threads and a reader process.

Two writer processes (one per area) write batches of minutes (one ``Store.write``
each, 60 minutes and their ships), then rewrite every batch with new values.
Meanwhile reader threads and a reader process read SQL and Parquet in a loop.
Every read must be consistent: a batch is all there or not at all, all of one
version, values as written; the batches present are a prefix; no read fails
(in particular no ``database is locked``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path

import numpy as np
import pandas as pd

from service.store import Store

ROOT = Path(__file__).resolve().parents[2]
AREAS = {"messina": "Europe/Rome", "solent": "Europe/London"}
START = pd.Timestamp("2018-01-31 22:00", tz="UTC")  # batches cross a UTC day and a month boundary
BATCH_MIN = 60
BATCHES = 30
SHIPS_PER_MINUTE = 8
TIMEOUT_S = 90.0


def _open(data_dir: str) -> Store:
    return Store.open(
        data_dir=data_dir, database_url=f"sqlite:///{data_dir}/deci.sqlite", area_timezones=AREAS
    )


def _batch(area: str, b: int, version: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    i = np.arange(b * BATCH_MIN, (b + 1) * BATCH_MIN)
    minute = START + pd.to_timedelta(i, unit="min")
    minutes = pd.DataFrame(
        {
            "area": area,
            "minute": minute,
            "deci": i + (version - 1) * 1e6 + 0.25,
            "ln_deci": float(version),
            "n_ships": SHIPS_PER_MINUTE,
            "n_moving": b,
            "n_no_length": 0,
            "n_no_interval": 0,
            "coord_mode": "degrees",
        }
    )
    n = len(i) * SHIPS_PER_MINUTE
    ships = pd.DataFrame(
        {
            "area": area,
            "minute": pd.DatetimeIndex(minute).repeat(SHIPS_PER_MINUTE),
            "mmsi": np.tile(np.arange(SHIPS_PER_MINUTE, dtype=np.int64) + 211_000_000, len(i)),
            "lon": 15.5,
            "lat": 38.1,
            "x_deg": 15.5,
            "y_deg": 38.1,
            "sog_knots": np.nan,
            "ship_class": "A",
            "length_m": 20.0,
            "interval_s": 10.0,
            "d_min_deg": 0.001,
            "radius_deg": 0.002,
            "k": np.full(n, version, dtype=np.int64),
            "entropy": 0.5,
            "deci": float(version),
        }
    )
    return minutes, ships


def writer_main(data_dir: str, area: str) -> None:
    """Write every batch, then rewrite every batch with version 2 (run in its own process)."""
    with _open(data_dir) as store:
        for version in (1, 2):
            for b in range(BATCHES):
                store.write(*_batch(area, b, version))


def check_minutes(frame: pd.DataFrame) -> None:
    """One read of an area's minutes: complete batches, a prefix, one version per batch, values as written."""
    if frame.empty:
        return
    i = ((frame["minute"] - START) // pd.Timedelta(minutes=1)).to_numpy()
    assert np.array_equal(i, np.arange(len(i))), "minutes are not a gap-free prefix in order"
    assert len(i) % BATCH_MIN == 0, f"a partial batch: {len(i)} minutes"
    version = frame["ln_deci"].to_numpy()
    assert np.isin(version, (1.0, 2.0)).all()
    per_batch = version.reshape(-1, BATCH_MIN)
    assert (per_batch == per_batch[:, :1]).all(), "a batch mixes two writes"
    assert np.array_equal(frame["deci"].to_numpy(), i + (version - 1) * 1e6 + 0.25)
    assert (frame["n_moving"].to_numpy() == i // BATCH_MIN).all()


def check_ships(frame: pd.DataFrame) -> None:
    assert len(frame) in (0, SHIPS_PER_MINUTE), f"{len(frame)} ships in one minute"
    if len(frame):
        assert frame["k"].nunique() == 1 and (frame["deci"] == frame["k"]).all()


def reader_loop(data_dir: str, stop: threading.Event | float, result: dict, seed: int) -> None:
    """Read both backends until ``stop`` (an Event, or a deadline in ``time.monotonic()``)."""
    rng = np.random.default_rng(seed)
    reads = errors = 0
    failures: list[str] = []
    try:
        store = _open(data_dir)
    except Exception:  # noqa: BLE001 - reported to the test
        result.update(reads=0, errors=1, failures=[traceback.format_exc()])
        return
    done = stop.is_set if isinstance(stop, threading.Event) else (lambda: time.monotonic() > stop)
    while not done():
        for area in AREAS:
            for source in ("sql", "parquet"):
                try:
                    check_minutes(store.read_minutes(area, source=source))
                    minute = START + pd.Timedelta(minutes=int(rng.integers(0, BATCHES * BATCH_MIN)))
                    check_ships(store.read_ships(area, minute, source=source))
                    reads += 2
                except Exception:  # noqa: BLE001 - every failure is reported to the test
                    errors += 1
                    if len(failures) < 5:
                        failures.append(f"{area}/{source}: {traceback.format_exc()}")
    store.close()
    result.update(reads=reads, errors=errors, failures=failures)


def reader_process_main(data_dir: str, seconds: float, out_path: str) -> None:
    result: dict = {}
    reader_loop(data_dir, time.monotonic() + seconds, result, seed=99)
    Path(out_path).write_text(json.dumps(result))


def _python(code: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True
    )


def test_readers_see_only_whole_writes_and_never_a_locked_database(tmp_path):
    data_dir = str(tmp_path)
    _open(data_dir).close()  # create both backends before anyone races to
    module = "tests.integration.test_store_concurrency"
    writers = [
        _python(f"from {module} import writer_main; writer_main({data_dir!r}, {a!r})")
        for a in AREAS
    ]
    out = tmp_path / "reader-process.json"
    reader_proc = _python(
        f"from {module} import reader_process_main; reader_process_main({data_dir!r}, 8.0, {str(out)!r})"
    )
    stop = threading.Event()
    results = [{} for _ in range(3)]
    threads = [
        threading.Thread(target=reader_loop, args=(data_dir, stop, r, k))
        for k, r in enumerate(results)
    ]
    for t in threads:
        t.start()
    deadline = time.monotonic() + TIMEOUT_S
    try:
        for w in writers:
            _, err = w.communicate(timeout=max(1.0, deadline - time.monotonic()))
            assert w.returncode == 0, f"writer failed: {err[-2000:]}"
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=30)
        for w in writers:
            if w.poll() is None:
                w.kill()
    _, err = reader_proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
    assert reader_proc.returncode == 0, err[-2000:]
    results.append(json.loads(out.read_text()))
    for r in results:
        assert r["errors"] == 0, "\n".join(r["failures"])
        assert r["reads"] > 10
    # after the writers: everything is version 2, in both backends, and they agree
    with _open(data_dir) as store:
        for area in AREAS:
            sql = store.read_minutes(area)
            check_minutes(sql)
            assert len(sql) == BATCHES * BATCH_MIN and (sql["ln_deci"] == 2.0).all()
            pd.testing.assert_frame_equal(sql, store.read_minutes(area, source="parquet"))
            ships = store.read_ships(area, start=START)
            assert len(ships) == BATCHES * BATCH_MIN * SHIPS_PER_MINUTE and (ships["k"] == 2).all()
