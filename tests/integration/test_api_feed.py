"""The live feed end to end in one process: a background writer appends minutes to a real SQLite
store, uvicorn serves the app on a loopback port, and SSE / WebSocket clients read the feed."""

from __future__ import annotations

import json
import socket
import threading
import time
from datetime import UTC, datetime, timedelta

import httpx
import pandas as pd
import pytest
import sqlalchemy as sa
import uvicorn

from service.api import feed
from service.api.app import create_app
from service.commands.serve import _make_server_class
from service.settings import load_settings
from tests.api_helpers import (
    TestClient,
    create_store,
    insert_minutes,
    read_minutes_frame,
    simulated_minutes,
)

AREA = "messina"
TZ = {AREA: "Europe/Rome"}
T0 = datetime(2026, 3, 1, 12, 0, tzinfo=UTC)
TIMEOUT_S = 20.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rows(start: datetime, n: int, seed: int = 1) -> pd.DataFrame:
    return simulated_minutes(AREA, start, start + timedelta(minutes=n), keep_fraction=1.0, seed=seed)


class Writer(threading.Thread):
    """Appends one minute every ``every_s`` seconds, as a worker in another process would."""

    def __init__(self, engine: sa.Engine, start: datetime, n: int, every_s: float = 0.05) -> None:
        super().__init__(daemon=True)
        self.engine, self.rows, self.every_s = engine, _rows(start, n, seed=7), every_s
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            for i in range(len(self.rows)):
                insert_minutes(self.engine, self.rows.iloc[[i]], TZ)
                time.sleep(self.every_s)
        except BaseException as exc:  # surfaced by the test
            self.error = exc


class Served:
    """The app under uvicorn in a thread, on a free loopback port."""

    def __init__(self, app) -> None:
        self.port = _free_port()
        config = uvicorn.Config(app, host="127.0.0.1", port=self.port, lifespan="on", log_level="warning",
                                timeout_graceful_shutdown=2)
        self.server = _make_server_class()(config, stop_feed=app.state.deci.hub.stop_threadsafe)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> Served:
        self.thread.start()
        deadline = time.monotonic() + TIMEOUT_S
        while not self.server.started:
            assert time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.02)
        return self

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"

    def stop(self) -> float:
        started = time.monotonic()
        self.server.handle_exit(2, None)
        self.thread.join(TIMEOUT_S)
        assert not self.thread.is_alive(), "uvicorn did not stop"
        return time.monotonic() - started

    def __exit__(self, *exc) -> None:
        if self.thread.is_alive():
            self.stop()


def read_events(url: str, *, until: str | None = None, count: int | None = None, headers=None,
                comments: list[str] | None = None, first: threading.Event | None = None) -> list[tuple[str, dict]]:
    """SSE events (id, data) until the event with id ``until`` or ``count`` events; bounded by TIMEOUT_S.

    ``first`` is set when the first minute event arrives (the client is connected and followed)."""
    events: list[tuple[str, dict]] = []
    deadline = time.monotonic() + TIMEOUT_S
    with httpx.Client(timeout=httpx.Timeout(5.0)) as client, client.stream("GET", url, headers=headers) as resp:
        assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/event-stream")
        fields: dict[str, str] = {}
        for line in resp.iter_lines():
            assert time.monotonic() < deadline, f"timed out after {len(events)} events"
            if line.startswith(":"):
                if comments is not None:
                    comments.append(line)
                    if count is None and until is None:
                        return events
                continue
            if line:
                name, _, value = line.partition(":")
                fields[name] = value.removeprefix(" ")
                continue
            if fields.get("event") == "minute":
                events.append((fields["id"], json.loads(fields["data"])))
                if first is not None:
                    first.set()
                if fields["id"] == until or (count is not None and len(events) >= count):
                    return events
            fields = {}
    return events


@pytest.fixture
def store(tmp_path):
    url = f"sqlite:///{tmp_path / 'feed.sqlite'}"
    engine = create_store(url)
    insert_minutes(engine, _rows(T0, 5), TZ)
    yield url, engine
    engine.dispose()


def _settings(url: str, poll_s: float = 0.05):
    return load_settings().with_overrides(store={"database_url": url}, api={"stream_poll_s": poll_s})


def _iso(t: datetime) -> str:
    return t.astimezone(UTC).isoformat()


def test_sse_sees_each_minute_once_in_order(store):
    url, engine = store
    app = create_app(_settings(url))
    n_new = 30
    with Served(app) as served:
        writer = Writer(engine, T0 + timedelta(minutes=5), n_new)
        last_id = _iso(T0 + timedelta(minutes=4 + n_new))
        got: list = []
        connected = threading.Event()
        reader = threading.Thread(target=lambda: got.extend(
            read_events(served.url(f"/api/v1/areas/{AREA}/stream"), until=last_id, first=connected)))
        reader.start()
        assert connected.wait(TIMEOUT_S)  # the client is connected and has had the newest stored minute
        writer.start()
        writer.join(TIMEOUT_S)
        reader.join(TIMEOUT_S)
        assert writer.error is None and not reader.is_alive()
        ids = [i for i, _ in got]
        assert ids == [_iso(T0 + timedelta(minutes=k)) for k in range(4, 5 + n_new)]  # newest first, then each once
        rows = _rows(T0 + timedelta(minutes=5), n_new, seed=7)
        assert [d["ln_deci"] for _, d in got[1:]] == rows["ln_deci"].tolist()
        assert all(d["area"] == AREA and d["minute"] == i for i, d in got)
        assert served.stop() < 5.0


def test_reconnect_with_last_event_id_misses_nothing(store):
    url, engine = store
    app = create_app(_settings(url))
    with Served(app) as served:
        stream = served.url(f"/api/v1/areas/{AREA}/stream")
        first = read_events(stream, headers={"Last-Event-ID": _iso(T0)}, count=2)  # resume from the store
        assert [i for i, _ in first] == [_iso(T0 + timedelta(minutes=k)) for k in (1, 2)]
        writer = Writer(engine, T0 + timedelta(minutes=5), 20, every_s=0.02)
        writer.start()  # minutes keep coming while the client is away
        time.sleep(0.2)
        last_id = _iso(T0 + timedelta(minutes=24))
        rest = read_events(stream, headers={"Last-Event-ID": first[-1][0]}, until=last_id)
        writer.join(TIMEOUT_S)
        assert writer.error is None
        ids = [i for i, _ in first + rest]
        assert ids == [_iso(T0 + timedelta(minutes=k)) for k in range(1, 25)]
        after = read_events(stream + "?after=" + _iso(T0 + timedelta(minutes=22)).replace("+", "%2B"), count=2)
        assert [i for i, _ in after] == [_iso(T0 + timedelta(minutes=k)) for k in (23, 24)]


def test_in_process_publish_reaches_clients_before_the_store_poll(store):
    url, engine = store
    app = create_app(_settings(url, poll_s=60.0))  # the poll would be far too slow: only the push can deliver
    with Served(app) as served:
        got: list = []
        connected = threading.Event()
        reader = threading.Thread(target=lambda: got.extend(
            read_events(served.url(f"/api/v1/areas/{AREA}/stream"), count=3, first=connected)))
        reader.start()
        assert connected.wait(TIMEOUT_S)  # the newest stored minute came: the client follows
        pushed = [{"minute": T0 + timedelta(minutes=5 + k), "deci": 0.5 + k, "ln_deci": -0.5 + k, "n_ships": 3,
                   "n_moving": 2, "n_no_length": 1, "n_no_interval": 0, "coord_mode": "degrees"} for k in range(2)]
        sent_at = time.monotonic()
        for row in pushed:
            feed.publish(AREA, row)
        reader.join(TIMEOUT_S)
        assert not reader.is_alive() and time.monotonic() - sent_at < 5.0
        assert [i for i, _ in got] == [_iso(T0 + timedelta(minutes=k)) for k in (4, 5, 6)]
        assert [d["deci"] for _, d in got[1:]] == [0.5, 1.5]


def test_keepalive_comments_while_idle(store):
    url, _ = store
    app = create_app(_settings(url), keepalive_s=0.2)
    with Served(app) as served:
        comments: list[str] = []
        events = read_events(served.url(f"/api/v1/areas/{AREA}/stream"), comments=comments)
        assert comments == [": keep-alive"] and [i for i, _ in events] == [_iso(T0 + timedelta(minutes=4))]


def test_websocket_twin_resumes_after(store):
    url, engine = store
    app = create_app(_settings(url))
    with TestClient(app, client=("127.0.0.1", 1)) as c:
        with c.websocket_connect(f"/api/v1/areas/{AREA}/ws?after={_iso(T0 + timedelta(minutes=1)).replace('+', '%2B')}") as ws:
            got = [json.loads(ws.receive_text())["minute"] for _ in range(3)]
            assert got == [_iso(T0 + timedelta(minutes=k)) for k in (2, 3, 4)]
            insert_minutes(engine, _rows(T0 + timedelta(minutes=5), 1, seed=3), TZ)
            live = json.loads(ws.receive_text())
            assert live["minute"] == _iso(T0 + timedelta(minutes=5)) and live["area"] == AREA


def test_replay_source_through_the_live_worker_to_sse(tmp_path):
    """A replayed real AIS file -> LiveWorker (store + in-process publish) -> SSE: each minute once, in order."""
    from service.live import LiveWorker, source_lines
    from service.pipeline import Pipeline
    from tests.conftest import ais_corpus

    path = ais_corpus("simpleais") / "sample.ais"
    url = f"sqlite:///{tmp_path / 'live.sqlite'}"
    settings = load_settings().with_overrides(store={"database_url": url, "data_dir": str(tmp_path)},
                                              api={"stream_poll_s": 0.05})
    pipeline = Pipeline.open(settings, area_names=["socal"])  # creates the store
    app = create_app(settings, keepalive_s=0.2)  # keep-alives let the client notice the end
    stop = threading.Event()
    with Served(app) as served:
        got: list = []
        done = threading.Event()

        def listen() -> None:
            deadline = time.monotonic() + TIMEOUT_S
            with httpx.Client(timeout=5.0) as client, client.stream(
                    "GET", served.url("/api/v1/areas/socal/stream")) as resp:
                fields: dict[str, str] = {}
                for line in resp.iter_lines():
                    if time.monotonic() > deadline or (done.is_set() and line.startswith(":")):
                        return
                    if line and not line.startswith(":"):
                        name, _, value = line.partition(":")
                        fields[name] = value.removeprefix(" ")
                    elif not line and fields.get("event") == "minute":
                        got.append((fields["id"], json.loads(fields["data"])))
                        fields = {}
                        if done.is_set() and got[-1][0] == expected_last[0]:
                            return

        expected_last = [""]
        listener = threading.Thread(target=listen, daemon=True)
        listener.start()
        time.sleep(0.3)
        name, lines = source_lines(f"replay:{path}?speed=300", settings, stop)
        worker = LiveWorker(pipeline, "replay-test")
        worker.run(lines, stop=stop)
        engine = sa.create_engine(url)
        stored = read_minutes_frame(engine, "socal")
        engine.dispose()
        assert len(stored) >= 5
        expected_last[0] = stored["minute"].iloc[-1].isoformat()
        done.set()
        listener.join(TIMEOUT_S)
        assert not listener.is_alive()
    pipeline.store.close()
    assert [i for i, _ in got] == [t.isoformat() for t in stored["minute"]]
    assert [d["deci"] for _, d in got] == stored["deci"].tolist()
    assert [d["n_ships"] for _, d in got] == stored["n_ships"].tolist()
