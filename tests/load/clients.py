"""The load's clients: keep-alive HTTP clients mixing every GET endpoint, SSE and WebSocket subscribers.

HTTP goes through the bare asyncio client of :mod:`tests.benchmarks.bench_api`
(httpx at this concurrency costs more than the server and would measure the
client). Each HTTP client walks :data:`KINDS` in turn from its own offset, so
every endpoint is hit by every client; it follows ``next_cursor`` through the
pages of a ``/minutes`` range, and asks for the snapshot of the newest minute
its last ``/live`` gave. Like a browser, every request says
``Accept-Encoding: gzip, deflate, br, zstd`` (the server compresses large
cached bodies, the snapshots, once each). Every request and every read is
bounded by a timeout; a client stops at its deadline or when the shared
request budget is spent.
"""

from __future__ import annotations

import asyncio
import gzip
import json
import time
from collections import Counter
from dataclasses import dataclass, field
from urllib.parse import quote

from websockets.asyncio.client import connect as ws_connect

from tests.benchmarks.bench_api import http_get, read_chunk

REQUEST_TIMEOUT_S = 10.0
PAGE = 60
"""Rows per ``/minutes`` page: a six-hour range is walked in six pages, five of them by cursor."""
KINDS = (
    "areas", "live", "minutes", "config", "snapshot", "monthly", "minutes", "hourly", "minutes csv",
    "daily", "healthz", "live", "overview", "minutes", "readyz", "metrics", "openapi.json",
)
"""One turn of a client; ``minutes`` is ``minutes (range)`` or, with a cursor in hand, ``minutes (cursor)``."""
TRANSPORT_ERRORS = (TimeoutError, OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ValueError)


@dataclass(frozen=True)
class MixPlan:
    """What the HTTP clients ask for: the area, and dates inside the store's history."""

    area: str
    days: tuple[str, ...]
    """ISO dates (YYYY-MM-DD) the store holds in full: ranges, CSV and /daily are taken from them."""
    month_start: str
    month_end: str

    def path(self, kind: str, state: dict, turn: int) -> tuple[str, str]:
        """``(label, path)`` of a client's request of ``kind``."""
        a = f"/api/v1/areas/{self.area}"
        day = self.days[turn % len(self.days)]
        if kind == "minutes":
            if state.get("cursor"):
                start, end = state["range"]
                return "minutes (cursor)", f"{a}/minutes?start={start}&end={end}&limit={PAGE}&cursor={state['cursor']}"
            hour = 6 * (turn % 4)
            start, end = f"{day}T{hour:02d}:00:00Z", f"{day}T{hour + 5:02d}:59:59Z"
            state["range"] = (start, end)
            return "minutes (range)", f"{a}/minutes?start={start}&end={end}&limit={PAGE}"
        if kind == "snapshot":
            minute = state.get("live") or f"{day}T12:00:00+00:00"
            return kind, f"{a}/minutes/{quote(minute, safe='')}"
        paths = {
            "areas": "/api/v1/areas",
            "config": "/api/v1/config",
            "live": f"{a}/live",
            "minutes csv": f"{a}/minutes?format=csv&start={day}T00:00:00Z&end={day}T23:59:59Z",
            "monthly": f"{a}/monthly",
            "hourly": f"{a}/hourly?start={self.month_start}&end={self.month_end}",
            "daily": f"{a}/daily?date={day}",
            "healthz": "/healthz",
            "overview": "/api/v1/overview",
            "readyz": "/readyz",
            "metrics": "/metrics",
            "openapi.json": "/openapi.json",
        }
        return kind, paths[kind]


ACCEPT_ENCODING = "Accept-Encoding: gzip, deflate, br, zstd\r\n"
"""What a browser sends (the dashboard's requests)."""


def json_body(body: bytes) -> dict:
    """A JSON body, gzip-compressed or not (JSON never starts with gzip's magic bytes)."""
    return json.loads(gzip.decompress(body) if body[:2] == b"\x1f\x8b" else body)


def observe(label: str, body: bytes, state: dict) -> None:
    """Keep what a later request needs: the newest minute (/live), the next page's cursor."""
    if label == "live":
        state["live"] = json_body(body)["minute"]
    elif label.startswith("minutes ("):
        state["cursor"] = json_body(body)["next_cursor"]


@dataclass
class MixResult:
    latencies_s: dict[str, list[float]] = field(default_factory=dict)
    statuses: dict[str, Counter[int]] = field(default_factory=dict)
    errors: dict[str, list[str]] = field(default_factory=dict)
    """Transport failures (timeouts, broken connections) by endpoint."""
    requests: int = 0
    done_s: dict[str, list[float]] = field(default_factory=dict)
    """Monotonic time each answer of ``latencies_s`` came in (same order): latencies per interval."""

    def record(self, label: str, status: int | None, elapsed_s: float, error: str | None = None) -> None:
        self.requests += 1
        if status is None:
            self.errors.setdefault(label, []).append(error or "?")
            return
        self.latencies_s.setdefault(label, []).append(elapsed_s)
        self.done_s.setdefault(label, []).append(time.monotonic())
        self.statuses.setdefault(label, Counter())[status] += 1


async def run_mix(port: int, plan: MixPlan, *, clients: int, duration_s: float, max_requests: int) -> MixResult:
    """``clients`` keep-alive connections cycling through :data:`KINDS` for ``duration_s`` or ``max_requests``."""
    result = MixResult()
    stop_at = time.monotonic() + duration_s
    host = f"Host: 127.0.0.1:{port}\r\n{ACCEPT_ENCODING}\r\n"

    async def client(index: int) -> None:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        state: dict = {}
        turn = index
        try:
            while time.monotonic() < stop_at and result.requests < max_requests:
                label, path = plan.path(KINDS[turn % len(KINDS)], state, turn)
                turn += 1
                request = f"GET {path} HTTP/1.1\r\n{host}".encode()
                t0 = time.perf_counter()
                try:
                    status, body = await asyncio.wait_for(http_get(reader, writer, request), REQUEST_TIMEOUT_S)
                except TRANSPORT_ERRORS as exc:
                    result.record(label, None, 0.0, f"{type(exc).__name__}: {exc}"[:200])
                    writer.close()
                    reader, writer = await asyncio.wait_for(
                        asyncio.open_connection("127.0.0.1", port), REQUEST_TIMEOUT_S)
                    continue
                result.record(label, status, time.perf_counter() - t0)
                if status == 200:
                    observe(label, body, state)
        finally:
            writer.close()

    await asyncio.gather(*(client(i) for i in range(clients)))
    return result


# --------------------------------------------------------------------------- live feed subscribers


@dataclass
class FeedLog:
    """What one subscriber saw over its connections (a reconnect resumes the same log)."""

    name: str
    connections: list[tuple[float, float]] = field(default_factory=list)
    """(opened, closed) monotonic times: opened when the response head (or handshake) is in."""
    events: list[tuple[str, float, float]] = field(default_factory=list)
    """(minute ISO, deci, monotonic time received)."""
    errors: list[str] = field(default_factory=list)

    @property
    def ids(self) -> list[str]:
        return [e[0] for e in self.events]


def parse_sse(buffer: str) -> tuple[list[dict[str, str]], str]:
    """Complete SSE messages of ``buffer`` (field -> value; comments dropped) and the incomplete rest."""
    *blocks, rest = buffer.split("\n\n")
    out = []
    for block in blocks:
        fields: dict[str, str] = {}
        for line in block.split("\n"):
            if not line or line.startswith(":"):
                continue
            name, _, value = line.partition(":")
            fields[name] = value[1:] if value.startswith(" ") else value
        if fields:
            out.append(fields)
    return out, rest


async def sse_subscriber(port: int, area: str, log: FeedLog, segments: list[tuple[float, float]]) -> None:
    """Follow the SSE feed over each ``(open_at, close_at)`` monotonic window, resuming with Last-Event-ID."""
    for open_at, close_at in segments:
        await asyncio.sleep(max(0.0, open_at - time.monotonic()))
        resume = f"Last-Event-ID: {log.events[-1][0]}\r\n" if log.events else ""
        request = (f"GET /api/v1/areas/{area}/stream HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                   f"Accept: text/event-stream\r\n{resume}\r\n").encode()
        writer = None
        try:
            reader, writer = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), REQUEST_TIMEOUT_S)
            writer.write(request)
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), REQUEST_TIMEOUT_S)
            opened = time.monotonic()
            status_line = head.split(b"\r\n", 1)[0]
            if status_line.split(b" ")[1:2] != [b"200"]:
                log.errors.append(f"stream answered {status_line!r}")
                continue
            buffer = ""
            while (left := close_at - time.monotonic()) > 0:
                try:
                    chunk = await asyncio.wait_for(read_chunk(reader), left)
                except TimeoutError:
                    break
                if not chunk:
                    log.errors.append("the server ended the stream")
                    break
                messages, buffer = parse_sse(buffer + chunk.decode())
                now = time.monotonic()
                for m in messages:
                    if m.get("event") == "minute":
                        log.events.append((m["id"], float(json.loads(m["data"])["deci"]), now))
            log.connections.append((opened, time.monotonic()))
        except TRANSPORT_ERRORS as exc:
            log.errors.append(f"{type(exc).__name__}: {exc}"[:200])
        finally:
            if writer is not None:
                writer.close()


async def ws_subscriber(port: int, area: str, log: FeedLog, until: float) -> None:
    """Follow the WebSocket feed until monotonic time ``until``."""
    try:
        async with ws_connect(f"ws://127.0.0.1:{port}/api/v1/areas/{area}/ws", open_timeout=REQUEST_TIMEOUT_S,
                              close_timeout=2) as ws:
            opened = time.monotonic()
            while (left := until - time.monotonic()) > 0:
                try:
                    text = await asyncio.wait_for(ws.recv(), left)
                except TimeoutError:
                    break
                payload = json.loads(text)
                log.events.append((payload["minute"], float(payload["deci"]), time.monotonic()))
            log.connections.append((opened, time.monotonic()))
    except Exception as exc:  # a failed subscriber is a finding, never a crash
        log.errors.append(f"{type(exc).__name__}: {exc}"[:200])
