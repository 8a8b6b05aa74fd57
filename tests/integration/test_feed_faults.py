"""A TCP feed that drops, stalls, sends garbage or floods: the live worker reconnects and loses nothing.

A real TCP server on 127.0.0.1 (a thread of this test) plays simulated AIS traffic to a real live
worker (:func:`service.live.run_live`, SQLite + Parquet in tmp_path) and breaks in one of four
ways part-way. During the outage a real app on the same store (TestClient) answers ``/readyz`` 503
naming the source ``down``, and ``/metrics`` shows it; after it the source is ``ok`` again with its
reconnect and outage figures. At the end the stored minutes equal a backfill of exactly the lines
the server delivered (the batch path: every minute and every ship row, exact floats), every
minute outside the outage is there, and the worker's rejects are the backfill's plus the garbage
injected, by reason.
"""

from __future__ import annotations

import json
import re
import socket
import sqlite3
import threading
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ingest.nmea import line_time_ms
from ingest.simulate import simulate
from ingest.sources import REJECT_HEAD_BYTES, FileSource, TcpSource
from service import status
from service.api.app import create_app
from service.backfill import backfill
from service.live import run_live
from service.settings import load_settings
from tests import config_files
from tests.api_helpers import TestClient
from tests.integration.test_sources_network import ScriptedServer
from tests.unit.test_sources import drain

pytestmark = pytest.mark.timeout(120)

MESSINA_BBOX = config_files.MESSINA_BBOX
MINUTE_MS = 60_000
FEED_MINUTES = 14
OUTAGE = (6, 8)
"""Minutes (from the feed's start) whose lines are lost while the feed is down."""
SILENCE_S = 1.5
SPEC_OPTIONS = f"silence_timeout_s={SILENCE_S}&reconnect_min_s=0.1&reconnect_max_s=0.4&connect_timeout_s=2"
WAIT_S = 30.0
"""Longest wait for any one step (every loop here is bounded by it)."""
TEN_MB = 10 * 1024 * 1024
FLOOD_REPEATS = 40
"""The flood sends every line of part A this many times in a row (duplicates: the same minutes)."""


def wait_for(predicate: Callable[[], object], what: str, timeout_s: float = WAIT_S) -> object:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


# --------------------------------------------------------------------------- the feed server


class FeedServer:
    """A TCP feed on 127.0.0.1 playing one handler per accepted connection.

    ``handlers`` are called in a thread with the connection and the server; connections beyond
    them get ``default`` (by default: held silent until :attr:`release` is set, then closed). :meth:`refuse` closes the
    listening socket (connections are refused) and :meth:`listen` opens it again on the same port.
    """

    def __init__(self, handlers: list[Callable[[socket.socket, FeedServer], None]],
                 default: Callable[[socket.socket, FeedServer], None] | None = None) -> None:
        self.handlers = list(handlers)
        self.default = default or hold_until_released
        self.release = threading.Event()
        self.done = threading.Event()
        self.accepted = 0
        self._threads: list[threading.Thread] = []
        self._listener: socket.socket | None = None
        self._lock = threading.Lock()
        self.port = 0
        self.listen()

    def listen(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", self.port))
        sock.listen(8)
        sock.settimeout(0.05)
        self.port = sock.getsockname()[1]
        with self._lock:
            self._listener = sock
        t = threading.Thread(target=self._accept, args=(sock,), daemon=True)
        t.start()
        self._threads.append(t)

    def refuse(self) -> None:
        with self._lock:
            sock, self._listener = self._listener, None
        if sock is not None:
            sock.close()

    def _accept(self, sock: socket.socket) -> None:
        while not self.done.is_set():
            try:
                conn, _ = sock.accept()
            except TimeoutError:
                continue
            except OSError:  # closed by refuse()
                return
            self.accepted += 1
            handler = self.handlers.pop(0) if self.handlers else self.default
            t = threading.Thread(target=self._play, args=(handler, conn), daemon=True)
            t.start()
            self._threads.append(t)

    def _play(self, handler: Callable[[socket.socket, FeedServer], None], conn: socket.socket) -> None:
        try:
            handler(conn, self)
        except OSError:
            pass
        finally:
            conn.close()

    def close(self) -> None:
        self.done.set()
        self.release.set()
        self.refuse()
        for t in self._threads:
            t.join(5)


def hold_until_released(conn: socket.socket, server: FeedServer) -> None:
    """Accept and send nothing (a stalled feed) until the test releases it."""
    server.release.wait(WAIT_S)


def keep_alive(conn: socket.socket, event: threading.Event) -> None:
    """Wait for ``event``, sending blank lines (skipped by sources) so the feed never looks silent."""
    deadline = time.monotonic() + WAIT_S
    while not event.wait(0.2) and time.monotonic() < deadline:
        conn.sendall(b"\r\n")


def send_paced(conn: socket.socket, lines: list[bytes], *, total_s: float, chunks: int = 20) -> None:
    """Send ``lines`` in ``chunks`` pieces spread over ``total_s`` (a feed at a steady pace)."""
    for part in np.array_split(np.arange(len(lines)), chunks):
        conn.sendall(b"".join(lines[i] for i in part))
        time.sleep(total_s / chunks)


# --------------------------------------------------------------------------- feed and stores


@pytest.fixture(scope="module")
def feed() -> dict[str, object]:
    """Fourteen minutes of 40 ships, starting half an hour ago (fresh enough for /metrics' last hour)."""
    start = (int(time.time() * 1000) - 30 * MINUTE_MS) // MINUTE_MS * MINUTE_MS
    lines = [line for _, line in simulate(MESSINA_BBOX, ships=40, seed=17, start_ms=start,
                                          duration_s=FEED_MINUTES * 60)]
    minute = [(line_time_ms(line) - start) // MINUTE_MS for line in lines]  # type: ignore[operator]
    assert minute == sorted(minute)
    part_a = [line for line, m in zip(lines, minute, strict=True) if m < OUTAGE[0]]
    part_b = [line for line, m in zip(lines, minute, strict=True) if m >= OUTAGE[1]]
    return {"start": start, "a": part_a, "b": part_b}


def write_config(folder: Path) -> Path:
    return config_files.write_config(folder, api={"live_fresh_s": 7200})


def sql(db: Path, query: str) -> pd.DataFrame:
    with sqlite3.connect(db) as con:
        return pd.read_sql_query(query, con)


MINUTES = "SELECT area, minute, deci, ln_deci, n_ships, n_moving, coord_mode FROM minutes ORDER BY minute"
SHIPS = "SELECT * FROM ships ORDER BY minute, mmsi"


def encode(lines: list[str]) -> list[bytes]:
    return [f"{line}\r\n".encode() for line in lines]


def half(line: str) -> str:
    """The line cut in the middle of its sentence, after its tag block (a sender that broke)."""
    tag_end = line.index("\\", 1) + 1
    star = line.rindex("*")
    return line[: tag_end + (star - tag_end) // 2]


def metric(text: str, name: str, component: str) -> float | None:
    m = re.search(rf'^{re.escape(name)}\{{component="{re.escape(component)}"(?:,state="[a-z]+")?\}} (\S+)$',
                  text, re.M)
    return None if m is None else float(m.group(1))


# --------------------------------------------------------------------------- the four faults


def plan(case: str, feed: dict[str, object], rng: np.random.Generator):
    """Server handlers for one fault, the lines it delivers whole, and the garbage's expected rejects.

    The first connection waits for ``start``, sends part A (paced, so that the test sees the feed
    ``ok`` while it flows; the flood sends it at once), waits for ``go`` (sending blank lines, so
    that a slow test never sees a silent feed) and breaks. Until ``mend``
    every new connection is held silent (then closed without data); after it, the first new
    connection gets part B, waits for ``finish`` and closes (an end the worker notices only once it
    has taken every line).
    """
    part_a, part_b = list(feed["a"]), list(feed["b"])  # type: ignore[call-overload]
    ev = {name: threading.Event() for name in ("start", "go", "mend", "finish")}
    extra: dict[str, int] = {}
    if case == "flood":
        part_a = [line for line in part_a for _ in range(FLOOD_REPEATS)]  # duplicates: the same minutes
    sent_a = part_a
    payload_a = encode(part_a)
    if case == "garbage":
        # random bytes (no line ending) after an 'x', halves of real lines, and a 10 MB line
        # whose only line ending is its last byte, spread through part A
        n_random, n_half = 25, 15
        spots = sorted(rng.choice(np.arange(1, len(payload_a)), size=n_random + n_half + 1, replace=False),
                       reverse=True)
        kinds = ["random"] * n_random + ["half"] * n_half + ["huge"]
        rng.shuffle(kinds)
        for spot, kind in zip(spots, kinds, strict=True):
            if kind == "random":
                junk = rng.integers(0, 256, size=int(rng.integers(5, 300)), dtype=np.uint8).tobytes()
                item = b"x" + junk.replace(b"\n", b"?").replace(b"\r", b"?") + b"\n"
            elif kind == "half":
                item = half(part_a[int(spot)]).encode() + b"\n"
            else:
                item = b"Z" * TEN_MB + b"\n"
            payload_a.insert(int(spot), item)
        extra = {"not_ais": n_random, "malformed_sentence": n_half, "line_too_long": 1}
    if case == "drop":  # the last line of part A is cut in half by the drop
        sent_a = part_a[:-1]
        payload_a = payload_a[:-1]
        extra = {"malformed_sentence": 1}
    part_b_sent = threading.Event()
    timing: dict[str, float] = {}

    def first(conn: socket.socket, server: FeedServer) -> None:
        ev["start"].wait(WAIT_S)
        if case == "flood":
            t0 = time.perf_counter()
            conn.sendall(b"".join(payload_a))  # as fast as the worker takes it
            timing["flood_s"] = time.perf_counter() - t0
        else:
            send_paced(conn, payload_a, total_s=2.0)
        keep_alive(conn, ev["go"])
        if case == "stall":
            ev["mend"].wait(WAIT_S)  # silent: the worker gives up on it, and on the next connection
            return
        if case == "drop":
            conn.sendall(half(part_a[-1]).encode())
        server.refuse()  # the feed is gone: connections are refused until it mends
        conn.close()
        ev["mend"].wait(WAIT_S)
        server.listen()

    def later(conn: socket.socket, server: FeedServer) -> None:
        if not ev["mend"].is_set() or part_b_sent.is_set():
            ev["mend"].wait(WAIT_S)  # held silent, then closed: the worker reconnects
            return
        part_b_sent.set()
        conn.sendall(b"".join(encode(part_b)))
        keep_alive(conn, ev["finish"])

    return [first], later, ev, sent_a + part_b, extra, timing


@pytest.mark.parametrize("case", ["drop", "stall", "garbage", "flood"])
def test_feed_fault_is_survived_and_every_delivered_minute_equals_a_backfill(tmp_path, feed, case):
    rng = np.random.default_rng(["drop", "stall", "garbage", "flood"].index(case))
    handlers, later, ev, delivered, extra, timing = plan(case, feed, rng)
    server = FeedServer(handlers, later)
    settings = load_settings(write_config(tmp_path / "live"))
    spec = f"tcp://127.0.0.1:{server.port}?{SPEC_OPTIONS}"
    component = f"source:tcp://127.0.0.1:{server.port}"
    db = tmp_path / "live" / "var" / "deci.sqlite"
    stop = threading.Event()
    result: dict[str, object] = {}

    def work() -> None:
        try:
            result["status"] = run_live(settings, spec, stop=stop, publish=lambda area, row: None,
                                        status_every_s=3600)
        except BaseException as exc:  # re-raised by the test  # noqa: BLE001
            result["error"] = exc

    def state() -> status.ComponentStatus:
        return status.board().snapshot().get(component)  # type: ignore[return-value]

    worker = threading.Thread(target=work, name="live-worker", daemon=True)
    worker.start()
    try:
        wait_for(lambda: state() is not None or "error" in result, "the worker's source")  # the store is open
        assert "error" not in result, result.get("error")
        with TestClient(create_app(settings), client=("127.0.0.1", 40011)) as api:
            ev["start"].set()
            # before the fault: ready, the source ok
            ready = wait_for(lambda: (r := api.get("/readyz")).status_code == 200 and r, "ready before the fault")
            assert ready.json()["components"][component]["state"] == "ok"  # type: ignore[union-attr]
            ev["go"].set()

            # the outage: down after the first failed reconnect; 503; /metrics; the heartbeat file
            wait_for(lambda: state() is not None and state().state == "down", "the source down")
            body = api.get("/readyz")
            assert body.status_code == 503, body.text
            err = body.json()
            assert component in err["message"] and err["details"]["components"][component]["state"] == "down"
            text = api.get("/metrics").text
            assert f'deci_component_up{{component="{component}",state="down"}} 0.0' in text
            assert status.read_status(status.board().folder)[component].state == "down"  # the file other processes read
            time.sleep(0.3)
            down_for = float(state().details["outage_s"])
            ev["mend"].set()
            server.release.set()

            # after it: ok again, the outage counted
            wait_for(lambda: state() is not None and state().state == "ok", "the source ok again")
            after = wait_for(lambda: (r := api.get("/readyz")).status_code == 200 and r, "ready after the fault")
            assert after.json()["components"][component]["state"] == "ok"  # type: ignore[union-attr]
            details = state().details
            assert details["reconnects"] == 1 and details["outages"] == 1
            assert details["outage_s"] >= down_for > 0
            text = api.get("/metrics").text
            assert metric(text, "deci_source_reconnects_total", component) == 1.0
            assert metric(text, "deci_source_outage_seconds_total", component) >= down_for  # type: ignore[operator]
            assert metric(text, "deci_component_up", component) == 1.0
            ev["finish"].set()
            # the server closes after part B; once the worker notices, it has taken every line
            wait_for(lambda: state() is not None and state().details.get("outages") == 2, "the end of part B")
            stop.set()
            worker.join(WAIT_S)
            assert not worker.is_alive(), "the worker did not stop"
            if "error" in result:
                raise result["error"]  # type: ignore[misc]
            if extra.get("line_too_long"):
                text = api.get("/metrics").text
                assert 'deci_store_ingest_rejects_last_hour{reason="line_too_long"} 1.0' in text
    finally:
        for event in ev.values():
            event.set()
        stop.set()
        server.close()
        worker.join(WAIT_S)
    live_status = result["status"]
    assert component not in status.board().snapshot()  # a stop on purpose is not a fault
    if case == "flood":
        n = len(feed["a"]) * FLOOD_REPEATS  # type: ignore[call-overload]
        print(f"flood: {n} lines sent in {timing['flood_s']:.2f} s, {n / timing['flood_s']:,.0f} lines/s "
              "taken (the sender is held back by TCP flow control; socket buffers included)")

    # the minutes: equal to a backfill of exactly the delivered lines, complete outside the outage
    batch_dir = tmp_path / "batch"
    feed_file = tmp_path / "delivered.nmea"
    feed_file.write_text("\n".join(delivered) + "\n", encoding="utf-8")
    report = backfill(load_settings(write_config(batch_dir)), [str(feed_file)], progress=False)
    batch_db = batch_dir / "var" / "deci.sqlite"
    newest = max(t for t in map(line_time_ms, delivered) if t is not None)
    end_ms = (newest - int(settings.ingest.lateness_s * 1000)) // MINUTE_MS * MINUTE_MS  # first open minute
    end = pd.Timestamp(end_ms, unit="ms", tz="UTC")
    for query in (MINUTES, SHIPS):
        live, batch = sql(db, query), sql(batch_db, query)
        batch = batch[pd.to_datetime(batch["minute"], utc=True) < end].reset_index(drop=True)
        assert len(live) > 0
        pd.testing.assert_frame_equal(live, batch, check_exact=True)
    start = int(feed["start"])  # type: ignore[call-overload]
    stored = {int(t.value // 1_000_000) for t in pd.to_datetime(sql(db, MINUTES)["minute"], utc=True)}
    outside = [m for m in range(start, end_ms, MINUTE_MS)
               if not start + OUTAGE[0] * MINUTE_MS <= m < start + OUTAGE[1] * MINUTE_MS]
    assert len(outside) >= FEED_MINUTES - 3 and set(outside) <= stored

    # every line counted; the rejects are the batch's plus the garbage, by reason, also in ingest_stats
    garbage_lines = sum(n for reason, n in extra.items() if reason != "line_too_long")
    assert live_status.lines == len(delivered) + garbage_lines  # type: ignore[attr-defined]
    expected = dict(report.rejected)
    for reason, n in extra.items():
        expected[reason] = expected.get(reason, 0) + n
    assert {k: v for k, v in live_status.rejected.items() if v} == expected  # type: ignore[attr-defined]
    by_reason: dict[str, int] = {}
    for text in sql(db, "SELECT rejects_json FROM ingest_stats")["rejects_json"]:
        for reason, n in json.loads(text).items():
            by_reason[reason] = by_reason.get(reason, 0) + int(n)
    assert by_reason == expected


# --------------------------------------------------------------------------- the source alone


def test_a_10_mb_line_without_an_ending_is_dropped_without_holding_it_in_memory():
    payload = b"Z" * TEN_MB  # made before tracing: the server's copy is not the source's
    good = b"!AIVDM,1,1,,A,13u?etPv2;0n:dDPwUM1U1Cb069D,0*24"
    server = ScriptedServer([[payload, b"\n" + good + b"\n", "hold"]])
    rejects: list[tuple[str, str]] = []
    source = TcpSource("127.0.0.1", server.port, silence_timeout_s=5, on_reject=lambda r, h: rejects.append((r, h)))
    try:
        tracemalloc.start()
        got = drain(source, until=lambda got: len(got) >= 1, timeout_s=20)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        server.close()
    assert [line for line, _ in got] == [good.decode()]
    assert source.counters.too_long == 1 and source.counters.bytes == TEN_MB + len(good) + 2
    assert rejects == [("line_too_long", "Z" * REJECT_HEAD_BYTES)]
    assert peak < 2 * 1024 * 1024, f"peak {peak / 1e6:.1f} MB while a 10 MB line arrived"


def test_a_file_line_longer_than_the_cap_is_dropped_and_the_next_ones_read(tmp_path):
    path = tmp_path / "feed.nmea"
    path.write_bytes(b"first\n" + b"Q" * 5000 + b"\n" + b"R" * 1001 + b"\r\n" + b"S" * 1000 + b"\r\nlast")
    rejects: list[str] = []
    source = FileSource(path, max_line_bytes=1000, on_reject=lambda r, h: rejects.append(r))
    assert [line for line, _ in source] == ["first", "S" * 1000, "last"]
    assert source.counters.too_long == 2 and rejects == ["line_too_long"] * 2


def test_tcp_states_and_outage_counters_through_a_drop_and_a_failed_reconnect():
    server = ScriptedServer([[b"one\n", "close"], ["close"], [b"two\n", "hold"]])
    states: list[tuple[str, str]] = []
    source = TcpSource("127.0.0.1", server.port, reconnect_min_s=0.05, reconnect_max_s=0.1,
                       on_state=lambda s, m: states.append((s, m)))
    try:
        got = drain(source, until=lambda got: len(got) >= 2)
    finally:
        server.close()
    assert [line for line, _ in got] == ["one", "two"]
    assert [s for s, _ in states] == ["degraded", "ok", "degraded", "down", "ok"]
    assert "closed the connection" in states[2][1] and "before any data" in states[3][1]
    c = source.counters
    assert (c.outages, c.reconnects, c.reconnect_attempts, c.connects) == (1, 1, 2, 3)
    assert 0.05 <= c.outage_ms / 1000 == source.outage_s() < 5
