"""What the load driver watches from outside the service: process figures, /metrics and the store.

* :func:`process_figures`: resident memory (``VmRSS`` of ``/proc/<pid>/status``)
  and open file descriptors (entries of ``/proc/<pid>/fd``) of a process;
* :func:`scrape`: ``/metrics`` parsed with prometheus_client's own text
  parser (the feed clients gauge, request counts by status);
* :class:`StoreWatcher`: polls the SQLite file with the standard library's
  ``sqlite3`` (not the service's code) and notes when each minute appears.
"""

from __future__ import annotations

import os
import sqlite3
import threading
import time
from collections import Counter
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import httpx
from prometheus_client.parser import text_string_to_metric_families


@dataclass(frozen=True)
class ProcFigures:
    rss_kib: int
    fds: int
    cpu_s: float
    """User + system CPU time so far."""
    threads: int = 0
    """``Threads`` of ``/proc/<pid>/status``."""


def process_figures(pid: int) -> ProcFigures:
    """``VmRSS`` (KiB), open file descriptors, CPU seconds and threads of process ``pid`` (Linux ``/proc``)."""
    rss = threads = 0
    for line in Path(f"/proc/{pid}/status").read_text(encoding="ascii").splitlines():
        if line.startswith("VmRSS:"):
            rss = int(line.split()[1])
        elif line.startswith("Threads:"):
            threads = int(line.split()[1])
    stat = Path(f"/proc/{pid}/stat").read_text(encoding="ascii")
    utime, stime = stat[stat.rindex(")") + 2:].split()[11:13]  # fields 14 and 15 of proc(5)
    cpu_s = (int(utime) + int(stime)) / os.sysconf("SC_CLK_TCK")
    return ProcFigures(rss_kib=rss, fds=len(os.listdir(f"/proc/{pid}/fd")), cpu_s=cpu_s, threads=threads)


def children(pid: int) -> list[int]:
    """The child processes of ``pid`` (``deci serve --workers N``'s workers)."""
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text(encoding="ascii").split()]
    except OSError:
        return []


def tree_figures(pid: int) -> ProcFigures:
    """:func:`process_figures` of ``pid`` and its children, summed (the whole server, with its workers)."""
    figs = [process_figures(pid)]
    for child in children(pid):
        try:
            figs.append(process_figures(child))
        except OSError:  # gone meanwhile
            continue
    return ProcFigures(rss_kib=sum(f.rss_kib for f in figs), fds=sum(f.fds for f in figs),
                       cpu_s=sum(f.cpu_s for f in figs), threads=sum(f.threads for f in figs))


def fd_kinds(pid: int) -> Counter[str]:
    """Open file descriptors of ``pid`` and its children by what they point at (``socket``, ``pipe``, a file's
    name, ...)."""
    kinds: Counter[str] = Counter()
    for p in [pid, *children(pid)]:
        folder = Path(f"/proc/{p}/fd")
        for fd in os.listdir(folder):
            try:
                target = os.readlink(folder / fd)
            except OSError:  # closed meanwhile
                continue
            kinds[target.split(":")[0] if ":[" in target else Path(target).name] += 1
    return kinds


@dataclass(frozen=True)
class Scrape:
    feed_clients: float
    requests_by_status: dict[str, float]
    """Sum of ``deci_http_requests_total`` over methods and routes, by status."""


def scrape(base: str, *, timeout_s: float = 10.0) -> Scrape:
    """``GET /metrics`` of the server at ``base``, parsed."""
    text = httpx.get(f"{base}/metrics", timeout=timeout_s).raise_for_status().text
    clients = float("nan")
    by_status: dict[str, float] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == "deci_feed_clients":
                clients = sample.value
            elif sample.name == "deci_http_requests_total":
                key = sample.labels["status"]
                by_status[key] = by_status.get(key, 0.0) + sample.value
    return Scrape(feed_clients=clients, requests_by_status=by_status)


def iso_minute(text: str) -> str:
    """A minute as SQLite holds it (naive UTC text) -> the ISO form of the API (``...+00:00``)."""
    return datetime.fromisoformat(text).replace(tzinfo=UTC).isoformat()


class StoreWatcher(threading.Thread):
    """Notes the monotonic time at which each minute of ``area`` becomes visible in the SQLite file.

    ``appeared_s`` maps each minute (ISO) to that time, ``deci`` to its stored value.
    """

    def __init__(self, path: Path, area: str, *, every_s: float = 0.2) -> None:
        super().__init__(name="load-store-watcher", daemon=True)
        self.path, self.area, self.every_s = path, area, every_s
        self.appeared_s: dict[str, float] = {}
        self.deci: dict[str, float] = {}
        self.error: BaseException | None = None
        self._halt = threading.Event()
        self._last = ""

    def stop(self) -> None:
        self._halt.set()

    def newest(self) -> str | None:
        return max(self.appeared_s, default=None)

    def poll(self, conn: sqlite3.Connection) -> None:
        rows = conn.execute(
            "SELECT minute, deci FROM minutes WHERE area = ? AND minute > ? ORDER BY minute",
            (self.area, self._last),
        ).fetchall()
        now = time.monotonic()
        for minute, deci in rows:
            key = iso_minute(minute)
            self.appeared_s.setdefault(key, now)
            self.deci[key] = float(deci)
        if rows:
            self._last = rows[-1][0]

    def run(self) -> None:
        try:
            conn = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=30)
            try:
                while not self._halt.is_set():
                    self.poll(conn)
                    self._halt.wait(self.every_s)
                self.poll(conn)
            finally:
                conn.close()
        except BaseException as exc:  # surfaced by the driver
            self.error = exc


def stored_minutes(path: Path, area: str) -> list[str]:
    """Every stored minute of ``area``, in time order, in the API's ISO form."""
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=30)
    try:
        rows = conn.execute("SELECT minute FROM minutes WHERE area = ? ORDER BY minute", (area,)).fetchall()
    finally:
        conn.close()
    return [iso_minute(m) for (m,) in rows]
