"""Simulated AIS traffic, sent to a live worker over loopback TCP at a fixed rate of lines per second.

The worker (``deci ingest --source tcp://127.0.0.1:PORT``) connects to
:class:`TcpFeeder` as it would to a receiver. The lines come from
:func:`ingest.simulate.simulate`, generated before the run so that the
pacing costs nothing but the sends; their tag-block times lie in the past
(the worker rejects reports stamped ahead of the wall clock), and the feed's
time runs ``rate / lines-per-simulated-minute`` minutes per second.
"""

from __future__ import annotations

import bisect
import itertools
import socket
import threading
import time
from dataclasses import dataclass, field

from ingest.simulate import simulate

MINUTE_MS = 60_000
SEND_EVERY_S = 0.005
"""The feeder sends the lines that are due every 5 ms (10 lines at 2,000 lines/s)."""


@dataclass
class Traffic:
    """Pre-generated lines and their report times (ms)."""

    lines: list[bytes]
    times_ms: list[int]

    @property
    def lines_per_minute(self) -> float:
        span_ms = max(1, self.times_ms[-1] - self.times_ms[0])
        return len(self.lines) / (span_ms / MINUTE_MS)


def make_traffic(bbox: tuple[float, float, float, float], *, n_lines: int, ships: int, seed: int = 1,
                 now_ms: int | None = None) -> Traffic:
    """``n_lines`` simulated NMEA lines of ``ships`` ships whose times end before ``now_ms - 5 min``.

    The first pass starts ``n_lines / (5 lines per ship-minute)`` minutes
    (plus ten) before now; when the lines span more than that, the traffic is
    regenerated from earlier on, with a third more than the span the lines took
    (the simulator's traffic follows the hour of day, so the same lines span
    more or less time from another start).
    """
    now_ms = int(time.time() * 1000) if now_ms is None else now_ms
    span_ms = int(n_lines / (5.0 * ships) * MINUTE_MS) + 10 * MINUTE_MS
    for _ in range(6):  # bounded: each pass starts earlier than the last one's lines reached
        start_ms = (now_ms - span_ms) // MINUTE_MS * MINUTE_MS
        pairs = list(itertools.islice(simulate(bbox, ships=ships, seed=seed, start_ms=start_ms), n_lines))
        traffic = Traffic([(line + "\r\n").encode() for _, line in pairs], [t for t, _ in pairs])
        if traffic.times_ms[-1] <= now_ms - 5 * MINUTE_MS:
            return traffic
        span_ms = max(span_ms, int((traffic.times_ms[-1] - start_ms) * 4 / 3)) + 20 * MINUTE_MS
    raise RuntimeError("the simulated traffic does not fit before the wall clock")


@dataclass
class FeedProgress:
    """Lines sent so far, with a (monotonic time, lines sent) mark at every send."""

    sent: int = 0
    started_s: float | None = None
    mark_s: list[float] = field(default_factory=list)
    mark_sent: list[int] = field(default_factory=list)

    def sent_at(self, t_s: float) -> int:
        """Lines sent by monotonic time ``t_s``."""
        i = bisect.bisect_right(self.mark_s, t_s)
        return self.mark_sent[i - 1] if i else 0

    def rate_between(self, t0_s: float, t1_s: float) -> float:
        """Lines per second sent between two monotonic times."""
        return (self.sent_at(t1_s) - self.sent_at(t0_s)) / max(1e-9, t1_s - t0_s)


class TcpFeeder(threading.Thread):
    """A one-client TCP server on 127.0.0.1 that sends ``traffic`` at ``rate_per_s`` lines a second.

    The schedule is absolute (line ``k`` is due ``k / rate`` seconds after the
    first), so a late send is caught up at the next one. Sending ends when the
    lines run out, :meth:`stop` is called, or the worker goes away.
    """

    def __init__(self, traffic: Traffic, rate_per_s: float, *, accept_timeout_s: float = 60.0) -> None:
        super().__init__(name="load-feeder", daemon=True)
        self.traffic = traffic
        self.rate_per_s = float(rate_per_s)
        self.accept_timeout_s = accept_timeout_s
        self.progress = FeedProgress()
        self.error: BaseException | None = None
        self._halt = threading.Event()
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port: int = self._server.getsockname()[1]

    def stop(self) -> None:
        self._halt.set()

    def feed_time_ms(self) -> int | None:
        """The report time of the last line sent (the worker's feed time, once it has read it)."""
        n = self.progress.sent
        return self.traffic.times_ms[n - 1] if n else None

    def run(self) -> None:
        try:
            self._server.settimeout(self.accept_timeout_s)
            conn, _ = self._server.accept()
        except OSError as exc:
            self.error = exc
            self._server.close()
            return
        lines = self.traffic.lines
        progress = self.progress
        try:
            with conn:
                t0 = time.monotonic()
                progress.started_s = t0
                while not self._halt.is_set() and progress.sent < len(lines):
                    due = min(len(lines), int((time.monotonic() - t0) * self.rate_per_s) + 1)
                    if due > progress.sent:
                        conn.sendall(b"".join(lines[progress.sent:due]))
                        progress.sent = due
                        progress.mark_s.append(time.monotonic())
                        progress.mark_sent.append(due)
                    self._halt.wait(SEND_EVERY_S)
        except OSError as exc:
            self.error = exc
        finally:
            self._server.close()
