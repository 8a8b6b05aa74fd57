"""Storage faults end to end: a read-only data folder, a full disk, a locked database, a corrupt
Parquet file left by someone else, and a backfill stopped by a fault.

Everything is real: the live worker writes a real SQLite file and Parquet dataset, the faults are
real (a read-only bind mount over the data folder, or ``chmod`` when not root; a small tmpfs
filled to the last byte; another SQLite connection holding ``BEGIN EXCLUSIVE``; garbage bytes
and another program's Parquet file at a day's path), and ``/readyz`` is the real application.
Each test checks: the clear error in the log, ``/readyz`` 503 naming the fault, no exception out
of the worker, nothing published that is not stored, and once the fault clears every minute
written: the same rows (SQL and Parquet) as a run of the same lines without the fault, and
``/readyz`` 200 again.
"""

from __future__ import annotations

import contextlib
import logging
import os
import random
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ingest.errors import StoreError
from ingest.simulate import simulate
from ingest.units import MINUTE_MS
from service import status
from service.api.app import create_app
from service.backfill import backfill
from service.cli import main as cli_main
from service.live import LiveWorker
from service.pipeline import Pipeline
from service.settings import Settings, load_settings
from service.store import open_store
from service.store.queue import COMPONENT
from tests import config_files
from tests.api_helpers import TestClient, assert_api_error

MESSINA_BBOX = config_files.MESSINA_BBOX
AREA = "messina"
SOURCE = "faults"
TRAFFIC_MINUTES = 12
TIMEOUT_S = 20.0
LOOPBACK = ("127.0.0.1", 40000)
ROOT = Path(__file__).resolve().parents[2]


# --------------------------------------------------------------------------- set-up


def write_config(tmp: Path, data_dir: Path, **store: object) -> Settings:
    """Settings of one area writing SQLite and Parquet under ``data_dir``; fast retries."""
    values = {"busy_timeout_s": 0.2, "retry_min_s": 0.05, "retry_max_s": 0.2, "down_after_s": 0.3,
              "min_free_mb": 0, **store}
    area = {"name": AREA, "bbox": MESSINA_BBOX, "timezone": "Europe/Rome", "coord_mode": "local"}
    return load_settings(config_files.write_config(tmp, [area], data_dir=data_dir, store=values,
                                                   api={"live_fresh_s": 3600}))


@pytest.fixture(scope="module")
def traffic() -> list[tuple[int, str]]:
    """Twelve minutes of simulated traffic ending a few minutes ago (fresh for /readyz)."""
    start_ms = (int(time.time() * 1000) - 20 * MINUTE_MS) // MINUTE_MS * MINUTE_MS
    return list(simulate(MESSINA_BBOX, ships=8, seed=11, start_ms=start_ms, duration_s=TRAFFIC_MINUTES * 60))


@pytest.fixture(scope="module")
def reference(traffic, tmp_path_factory) -> dict[str, pd.DataFrame]:
    """The rows a run of the same lines writes without any fault."""
    tmp = tmp_path_factory.mktemp("reference")
    settings = write_config(tmp, tmp / "data")
    worker, published = new_worker(settings, board=status.StatusBoard(None))
    worker.run(iter([(line, None) for _, line in traffic]))
    worker.pipeline.store.close()
    rows = stored_rows(settings)
    assert published == list(rows["minutes"]["minute"])
    return rows


@pytest.fixture(autouse=True)
def _forget_store_component():
    yield
    status.board().remove(COMPONENT)


def new_worker(settings: Settings, **kwargs) -> tuple[LiveWorker, list[pd.Timestamp]]:
    """A live worker on a fresh store; the list receives each published minute."""
    published: list[pd.Timestamp] = []
    worker = LiveWorker(Pipeline.open(settings), SOURCE, drain_every=50,
                        publish=lambda area, row: published.append(pd.Timestamp(row["minute"])), **kwargs)
    return worker, published


def stored_rows(settings: Settings) -> dict[str, pd.DataFrame]:
    with open_store(settings, create=False) as store:
        return {
            "minutes": store.read_minutes(AREA),
            "minutes_parquet": store.read_minutes(AREA, source="parquet"),
            "ships": store.read_ships(AREA),
            "ships_parquet": store.read_ships(AREA, source="parquet"),
            "stats": store.read_stats(SOURCE),
        }


def sql_minutes(settings: Settings) -> list[pd.Timestamp]:
    db = settings.store.database_url.removeprefix("sqlite:///")
    with contextlib.closing(sqlite3.connect(db)) as con:
        return [pd.Timestamp(m, tz="UTC") for (m,) in con.execute("SELECT minute FROM minutes ORDER BY minute")]


def assert_same_rows(got: dict[str, pd.DataFrame], expected: dict[str, pd.DataFrame], traffic) -> None:
    for name, frame in expected.items():
        pd.testing.assert_frame_equal(got[name].reset_index(drop=True), frame.reset_index(drop=True),
                                      check_exact=True, obj=name)
    # and every minute of the traffic is there, counted from the simulator's own report times
    first, last = traffic[0][0] // MINUTE_MS, traffic[-1][0] // MINUTE_MS
    expected_minutes = [pd.Timestamp(m * MINUTE_MS, unit="ms", tz="UTC") for m in range(first, last + 1)]
    assert list(got["minutes"]["minute"]) == expected_minutes


def feed(worker: LiveWorker, lines: list[tuple[int, str]]) -> None:
    for _, line in lines:
        worker.feed(line)
    worker.drain()


def phases(traffic) -> tuple[list, list, list]:
    """The traffic cut in three: before, during and after the fault."""
    n = len(traffic)
    return traffic[: n // 3], traffic[n // 3: 2 * n // 3], traffic[2 * n // 3:]


def readyz(settings: Settings):
    with TestClient(create_app(settings), client=LOOPBACK) as client:
        return client.get("/readyz")


def store_errors(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "deci.store" and r.levelno >= logging.ERROR]


def wait_until(predicate, what: str, timeout_s: float = TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


# --------------------------------------------------------------------------- mounts


def _run(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=30, check=False)


def _umount(path: Path) -> None:
    if _run("umount", str(path)).returncode != 0:  # busy: a connection opened through the mount
        _run("umount", "-l", str(path))


@contextlib.contextmanager
def read_only(folder: Path):
    """Make ``folder`` (and all below it) read-only for this process; yields the expected fault kind.

    As root (where chmod does not stop writes), a read-only bind mount over the folder; otherwise
    chmod a-w of the folder tree.
    """
    if os.geteuid() != 0:
        dirs = [folder, *(p for p in folder.rglob("*") if p.is_dir())]
        for d in dirs:
            d.chmod(0o555)
        try:
            yield "permission"
        finally:
            for d in dirs:
                d.chmod(0o755)
        return
    done = _run("mount", "--bind", "-o", "ro", str(folder), str(folder))
    if done.returncode != 0:
        pytest.skip(f"a read-only bind mount was refused ({done.stderr.strip()}); needs CAP_SYS_ADMIN, "
                    "and chmod does not stop root")
    try:
        yield "read_only"
    finally:
        _umount(folder)


@pytest.fixture
def small_disk(tmp_path):
    """A 16 MiB tmpfs mounted at ``tmp_path/disk`` (needs root with CAP_SYS_ADMIN)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0:
        pytest.skip("a full disk needs a small file system of its own: mounting a tmpfs needs root")
    done = _run("mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(disk))
    if done.returncode != 0:
        pytest.skip(f"mount -t tmpfs was refused ({done.stderr.strip()}): no small file system to fill")
    try:
        yield disk
    finally:
        _umount(disk)


def fill(disk: Path) -> Path:
    """Fill the file system of ``disk`` to the last byte; returns the filler file."""
    filler = disk / "filler.bin"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        for size in (1 << 20, 1 << 12, 1):
            with contextlib.suppress(OSError):
                while os.write(fd, b"\0" * size) == size:
                    pass
    finally:
        os.close(fd)
    assert os.statvfs(disk).f_bavail == 0
    return filler


# --------------------------------------------------------------------------- live worker


def test_read_only_data_folder_holds_minutes_and_writes_them_once_writable(tmp_path, traffic, reference, caplog):
    data = tmp_path / "data"
    settings = write_config(tmp_path, data)
    board = status.StatusBoard(None)  # the worker's report cannot reach the API: it must look itself
    worker, published = new_worker(settings, board=board)
    before, during, after = phases(traffic)
    feed(worker, before)
    stored_before = sql_minutes(settings)
    assert stored_before and published == stored_before

    with read_only(data) as kind:
        feed(worker, during)  # closes minutes, cannot store them, does not raise
        assert worker.status.pending_minutes > 0
        assert sql_minutes(settings) == stored_before
        assert published == stored_before  # nothing announced that is not stored
        errors = store_errors(caplog)
        assert len(errors) == 1, errors  # one error for the fault, not one per retry
        assert kind.replace("_", " ") in errors[0] and str(data) in errors[0]
        assert "read-write" in errors[0] or "write access" in errors[0]  # how to fix it
        state = board.snapshot()[COMPONENT]
        assert state.state == "down" and state.details["kind"] == kind
        assert state.details["pending_minutes"] == worker.status.pending_minutes
        body = assert_api_error(readyz(settings), 503, "not_ready")
        assert body["details"]["store"] == kind, body
        assert str(data) in body["message"]

    worker.run(iter([(line, None) for _, line in after]))
    worker.pipeline.store.close()
    assert worker.status.pending_minutes == 0
    assert board.snapshot()[COMPONENT].state == "ok"
    got = stored_rows(settings)
    assert_same_rows(got, reference, traffic)
    assert published == list(got["minutes"]["minute"])
    assert readyz(settings).status_code == 200


def test_full_disk_holds_minutes_and_writes_them_once_space_is_freed(small_disk, tmp_path, traffic, reference, caplog):
    data = small_disk / "data"
    settings = write_config(tmp_path, data)
    worker, published = new_worker(settings)  # the process's board: /readyz sees the worker too
    before, during, after = phases(traffic)
    feed(worker, before)
    stored_before = sql_minutes(settings)
    assert stored_before

    filler = fill(small_disk)
    feed(worker, during)
    assert worker.status.pending_minutes > 0 and worker.status.store_failures >= 1
    assert sql_minutes(settings) == stored_before and published == stored_before
    errors = store_errors(caplog)
    assert len(errors) == 1 and "disk full" in errors[0] and "free space" in errors[0], errors
    assert status.board().snapshot()[COMPONENT].state == "down"
    response = readyz(settings)
    body = assert_api_error(response, 503, "not_ready")
    assert body["details"]["store"] == "disk_full", body
    assert body["details"]["components"][COMPONENT]["state"] == "down"

    filler.unlink()
    worker.run(iter([(line, None) for _, line in after]))
    worker.pipeline.store.close()
    assert status.board().snapshot()[COMPONENT].state == "ok"
    got = stored_rows(settings)
    assert_same_rows(got, reference, traffic)
    assert published == list(got["minutes"]["minute"])
    assert readyz(settings).status_code == 200
    assert any("writes work again" in r.getMessage() for r in caplog.records)


def test_locked_database_is_degraded_then_down_with_backpressure_and_recovers(tmp_path, traffic, reference, caplog):
    data = tmp_path / "data"
    settings = write_config(tmp_path, data, max_pending_minutes=2, down_after_s=0.5)
    worker, published = new_worker(settings)
    before, during, after = phases(traffic)
    feed(worker, before)
    stored_before = sql_minutes(settings)

    holder = sqlite3.connect(data / "deci.sqlite", isolation_level=None, timeout=5)
    holder.execute("BEGIN EXCLUSIVE")  # another program's long write transaction
    try:
        feeder = threading.Thread(target=feed, args=(worker, during + after), daemon=True)
        feeder.start()
        wait_until(lambda: worker.status.pending_minutes >= 2, "minutes to pile up")
        # Backpressure: the worker stops taking lines while the queue is full.
        lines, pending = worker.status.lines, worker.status.pending_minutes
        time.sleep(0.5)
        assert worker.status.lines == lines and feeder.is_alive()
        # it stopped at the bound: the close that crossed it may hold more than one minute (a quiet minute
        # closes with the next), but nothing is added while the queue is full
        assert worker.status.pending_minutes == pending >= 2
        wait_until(lambda: status.board().snapshot()[COMPONENT].state == "down", "the store to be down")
        state = status.board().snapshot()[COMPONENT]
        assert state.details["kind"] == "locked" and state.details["backpressure"] is True
        body = assert_api_error(readyz(settings), 503, "not_ready")  # readers are not blocked (WAL)
        assert body["details"]["store"] == "locked" and "locked" in body["message"], body
        assert sql_minutes(settings) == stored_before and published == stored_before
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    feeder.join(TIMEOUT_S)
    assert not feeder.is_alive()
    worker.finish_writes()
    worker.drain(final=True)
    worker.finish_writes()
    worker.pipeline.store.close()
    errors = store_errors(caplog)
    assert any("database is locked" in e and "busy_timeout_s" in e for e in errors), errors
    assert any("stops reading its source" in e for e in errors), errors
    got = stored_rows(settings)
    assert_same_rows(got, reference, traffic)
    assert published == list(got["minutes"]["minute"])
    assert status.board().snapshot()[COMPONENT].state == "ok"
    assert readyz(settings).status_code == 200


def _foreign_parquet(path: Path) -> None:
    pq.write_table(pa.table({"vessel": ["a", "b"], "speed": [1.5, 2.5]}), path)


CORRUPTIONS = {
    "truncated": lambda path: path.write_bytes(path.read_bytes()[: path.stat().st_size // 2]),
    "random_bytes": lambda path: path.write_bytes(random.Random(3).randbytes(3000)),
    "foreign_schema": _foreign_parquet,
}


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_corrupt_parquet_day_is_kept_aside_and_rebuilt_from_sql(tmp_path, traffic, reference, caplog, corruption):
    data = tmp_path / "data"
    settings = write_config(tmp_path, data)
    worker, published = new_worker(settings)
    before, during, after = phases(traffic)
    feed(worker, before)
    day = pd.Timestamp(worker.next_minute_ms, unit="ms", tz="UTC")  # the day the next write goes to
    broken = {}
    for table in ("minutes", "ships"):
        path = data / "parquet" / table / f"area={AREA}" / f"month={day:%Y-%m}" / f"{day:%Y-%m-%d}.parquet"
        if not path.exists():  # the traffic crosses midnight: garbage in a day that has no file yet
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(b"PAR1 not really")
        CORRUPTIONS[corruption](path)
        broken[path] = path.read_bytes()

    # Readers: a clear error naming the file, not a traceback.
    with open_store(settings, create=False) as store, pytest.raises(StoreError) as caught:
        store.read_minutes(AREA, source="parquet")
    assert caught.value.kind == "corrupt_parquet" and "minutes" in str(caught.value)
    assert any(str(p) in caught.value.message for p in broken), caught.value.message

    n = 0
    while len(worker.pipeline.store.parquet.quarantined) < len(broken):  # until a write reaches that day
        assert n < len(during), "no write reached the corrupt day"
        worker.feed(during[n][1])
        n += 1
    state = status.board().snapshot()[COMPONENT]
    assert state.state == "degraded" and "kept unreadable Parquet file" in state.message
    response = readyz(settings)
    assert response.status_code == 200  # nothing is at risk: the day was rebuilt, the file kept
    assert response.json()["components"][COMPONENT]["state"] == "degraded"
    for original, kept in worker.pipeline.store.parquet.quarantined:
        assert kept.read_bytes() == broken[original]  # never deleted, byte for byte
        assert kept.parent.is_relative_to(data / "parquet" / "_corrupt")
    errors = store_errors(caplog)
    assert len(errors) == len(broken) and all("not a readable DECI" in e and "kept it as" in e for e in errors)

    worker.run(iter([(line, None) for _, line in during[n:] + after]))
    worker.pipeline.store.close()
    got = stored_rows(settings)
    assert_same_rows(got, reference, traffic)  # Parquet too: the rebuilt day holds every row
    assert published == list(got["minutes"]["minute"])
    assert status.board().snapshot()[COMPONENT].state == "ok"


# --------------------------------------------------------------------------- backfill


def two_month_feed(tmp: Path) -> Path:
    start_ms = 1_517_442_720_000  # 2018-01-31T23:52Z: eight minutes in January, eight in February
    lines = [line for _, line in simulate(MESSINA_BBOX, ships=8, seed=5, start_ms=start_ms, duration_s=16 * 60)]
    path = tmp / "feed.nmea"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def deci(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DECI_")}
    return subprocess.run([sys.executable, "-m", "service", *args], capture_output=True, text=True,
                          timeout=120, cwd=ROOT, env=env, check=False)


def test_backfill_stopped_by_a_locked_database_exits_clearly_and_a_rerun_completes(tmp_path, capsys):
    feed_file = two_month_feed(tmp_path)
    ref_dir, run_dir = tmp_path / "ref", tmp_path / "run"
    ref_dir.mkdir()
    run_dir.mkdir()
    ref = write_config(ref_dir, ref_dir / "data")
    backfill(ref, [str(feed_file)], progress=False)
    expected = {k: v for k, v in stored_rows(ref).items() if k != "stats"}
    assert {m.month for m in expected["minutes"]["minute"]} == {1, 2}

    settings = write_config(run_dir, run_dir / "data")
    holder: list[sqlite3.Connection] = []

    def lock_after_first_month(m0: int, m1: int) -> None:
        if not holder:
            con = sqlite3.connect(run_dir / "data" / "deci.sqlite", isolation_level=None,
                                  check_same_thread=False, timeout=5)
            con.execute("BEGIN EXCLUSIVE")
            holder.append(con)

    try:
        with pytest.raises(StoreError) as caught:
            backfill(settings, [str(feed_file)], progress=False, on_month=lock_after_first_month)
        assert caught.value.kind == "locked"
        assert "1 month(s)" in caught.value.message and "rerun the same command" in caught.value.message
        # the command: exit status 2, the message, no traceback
        done = deci("backfill", "--config", str(run_dir / "deci.toml"), "--no-progress", str(feed_file))
        assert done.returncode == 2, done.stderr
        assert "deci backfill: error:" in done.stderr and "locked" in done.stderr
        assert "Traceback" not in done.stderr
    finally:
        for con in holder:
            con.execute("ROLLBACK")
            con.close()
    with open_store(settings, create=False) as store:
        january = store.read_minutes(AREA)
    assert {m.month for m in january["minute"]} == {1}  # the finished month is stored and checkpointed

    # the fault cleared: the same command again (in this process, for time) completes the work
    assert cli_main(["backfill", "--config", str(run_dir / "deci.toml"), "--no-progress", str(feed_file)]) == 0
    assert "1 month(s) written, 1 already done" in capsys.readouterr().err
    got = stored_rows(settings)
    for name, frame in expected.items():
        pd.testing.assert_frame_equal(got[name], frame, check_exact=True, obj=name)
