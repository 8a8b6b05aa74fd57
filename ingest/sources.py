"""Line sources: where raw NMEA lines come from, each line with its receive time.

Every source yields ``(line, receive_time_ms)``: the line as text without its
line ending (bytes that are not UTF-8 are replaced and counted, never raised),
and the unix time in ms at which it was read. Blank lines are skipped.

=========================  ===================================================
spec (:func:`open_source`)  source
=========================  ===================================================
``PATH``, ``file:PATH``     :class:`FileSource`: a file, or a directory of files
                            in name order; ``.gz``/``.bz2``/``.xz``/``.zip``
                            transparently (:mod:`ingest.files`)
``-``                       :class:`StdinSource`: standard input
``tail:PATH``               :class:`TailSource`: follows a growing file
``tcp://HOST:PORT``         :class:`TcpSource`: a TCP client that reconnects with
                            exponential backoff and treats a silent feed as down
``udp://HOST:PORT``         :class:`UdpSource`: listens for datagrams
``replay:PATH?speed=60``    :class:`ReplaySource`: a file paced by its own times
=========================  ===================================================

Options can be given as keyword arguments of :func:`open_source` or in the
spec's query string (``tcp://feed:5631?silence_timeout_s=20``, the query wins).

``live`` says whether ``receive_time_ms`` is a usable report time for lines
that carry none (docs/method.md §6: "for a live source, the receive time"). It is
``True`` for stdin, tail, TCP, UDP and replay, and ``False`` for files, whose
lines were received long before they are read: a bare NMEA file has no time.

Every source is an iterator and a context manager, has :meth:`Source.stop`
(ends iteration promptly, from any thread), :meth:`Source.close`, and
:class:`SourceCounters` (lines, bytes, connects, disconnects, decode errors,
read errors, silences, over-long lines, reconnects and outages). A source never
raises on a bad line; it raises :class:`~ingest.errors.SourceError` (with the
fix in its message) only when a file cannot be opened.

A line longer than ``max_line_bytes`` (default :data:`MAX_LINE_BYTES`) is
dropped as it arrives, never buffered whole: it is counted in ``too_long`` and
passed to the optional ``on_reject(reason, head)`` callback with reason
``"line_too_long"`` and its first :data:`REJECT_HEAD_BYTES` bytes, so a feed
sending garbage without line endings cannot grow memory without bound.

Sources that know whether they work (:class:`TcpSource`) report it through the
optional ``on_state(state, message)`` callback, with ``state`` one of
:data:`STATES` (``ok``, ``degraded``, ``down``: the vocabulary of the service's
health board, which this package does not import); :attr:`Source.state` holds
the last one.
"""

from __future__ import annotations

import errno
import logging
import os
import select
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any, BinaryIO
from urllib.parse import parse_qsl

from ingest import files
from ingest.errors import InputError, SourceError

log = logging.getLogger(__name__)

POLL_S = 0.1
"""How often blocking reads wake up to look at the stop flag."""
READ_BYTES = 65536
MAX_LINE_BYTES = 65536
"""Default longest line kept (an NMEA sentence is 82 characters; tag blocks add a few dozen)."""
REJECT_HEAD_BYTES = 200
"""How much of an over-long line is handed to ``on_reject``."""
LINE_TOO_LONG = "line_too_long"
"""Reject reason of an over-long line (``ingest.records.Reason.LINE_TOO_LONG``)."""
STATES = ("ok", "degraded", "down")
"""States a source reports through ``on_state``."""

Line = tuple[str, int]


def now_ms() -> int:
    """Wall-clock unix time in ms."""
    return time.time_ns() // 1_000_000


@dataclass
class SourceCounters:
    """What a source has read so far (updated by the iterating thread, readable from any)."""

    lines: int = 0
    bytes: int = 0
    connects: int = 0
    disconnects: int = 0
    decode_errors: int = 0   # lines that were not valid UTF-8 (bad bytes replaced)
    read_errors: int = 0     # files that broke while being read (corrupt archive, I/O error)
    silences: int = 0        # TCP feeds that went silent for silence_timeout_s
    files: int = 0           # files opened
    too_long: int = 0        # lines longer than max_line_bytes, dropped
    reconnects: int = 0      # TCP: connections that brought data back after an outage
    reconnect_attempts: int = 0  # TCP: connection attempts during outages (failed or not)
    outages: int = 0         # TCP: times a working feed stopped delivering (dropped, silent)
    outage_ms: int = 0       # TCP: time spent in finished outages

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class Source:
    """Base of every line source: iteration, stop, close, counters, line cap, state callbacks.

    Parameters
    ----------
    live : bool, optional
        Whether receive times are report times (see the module docstring).
    max_line_bytes : int, optional
        Longest line kept; longer ones are dropped and counted (default :data:`MAX_LINE_BYTES`).
    on_reject : callable, optional
        ``on_reject(reason, head)`` for every line the source itself drops (``line_too_long``).
    on_state : callable, optional
        ``on_state(state, message)`` when the source's state or its message changes.
    """

    kind = "source"
    live = True

    def __init__(self, *, live: bool | None = None, max_line_bytes: int | None = None,
                 on_reject: Callable[[str, str], None] | None = None,
                 on_state: Callable[[str, str], None] | None = None) -> None:
        self.counters = SourceCounters()
        self._stop = threading.Event()
        self._iterator: Iterator[Line] | None = None
        if live is not None:
            self.live = bool(live)
        limit = MAX_LINE_BYTES if max_line_bytes is None else int(max_line_bytes)
        if limit < 1:
            raise InputError(f"max_line_bytes must be >= 1; got {max_line_bytes!r}")
        self.max_line_bytes = limit
        self.on_reject = on_reject
        self.on_state = on_state
        self.state: str | None = None
        self.state_message = ""
        self._skipping = False  # inside an over-long line: drop bytes up to its end

    # subclasses implement _lines()
    def _lines(self) -> Iterator[Line]:  # pragma: no cover - abstract
        raise NotImplementedError

    def __iter__(self) -> Iterator[Line]:
        if self._iterator is None:
            self._iterator = self._lines()
        return self._iterator

    def __next__(self) -> Line:
        return next(iter(self))

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def stop(self) -> None:
        """End iteration promptly (safe from another thread); the iterator then finishes."""
        self._stop.set()
        self._wake()

    def _wake(self) -> None:
        """Interrupt a blocking read (sockets override it)."""

    def close(self) -> None:
        """Stop and release files and sockets."""
        self.stop()
        it, self._iterator = self._iterator, None
        if it is not None and hasattr(it, "close"):
            try:
                it.close()
            except ValueError:  # closed from another thread while running: stop() ends it
                pass

    # ------------------------------------------------------------------ helpers

    def _text(self, raw: bytes) -> str:
        """Decode one line's bytes (:func:`ingest.files.decode_line`); non-UTF-8 bytes are replaced and counted."""
        text, replaced = files.decode_line(raw)
        self.counters.decode_errors += replaced
        return text

    def _set_state(self, state: str, message: str) -> None:
        """Record the state and tell ``on_state`` when it or its message changed (never raises)."""
        if state == self.state and message == self.state_message:
            return
        self.state, self.state_message = state, message
        if self.on_state is not None:
            try:
                self.on_state(state, message)
            except Exception:  # a broken observer must not stop the feed  # noqa: BLE001
                log.exception("%s: on_state callback failed", getattr(self, "name", self.kind))

    def _too_long(self, head: bytes) -> None:
        """Count a dropped over-long line and hand its start to ``on_reject``."""
        self.counters.too_long += 1
        log.warning("%s: dropped a line longer than %d bytes", getattr(self, "name", self.kind), self.max_line_bytes)
        if self.on_reject is not None:
            try:
                self.on_reject(LINE_TOO_LONG, head[:REJECT_HEAD_BYTES].decode("utf-8", errors="replace"))
            except Exception:  # noqa: BLE001 - a broken observer must not stop the feed
                log.exception("%s: on_reject callback failed", getattr(self, "name", self.kind))

    def _split(self, buffer: bytearray, data: bytes, received_ms: int) -> Iterator[Line]:
        """Append ``data`` to ``buffer`` and yield its complete lines (the rest stays buffered).

        ``buffer`` never holds more than ``max_line_bytes`` plus one read: a line that grows past
        the cap is counted (``too_long``), dropped, and the bytes up to its end are skipped.
        """
        self.counters.bytes += len(data)
        if self._skipping:
            end = data.find(b"\n")
            if end < 0:
                return
            self._skipping = False
            data = data[end + 1:]
        buffer += data
        if b"\n" not in data:
            if len(buffer) > self.max_line_bytes:
                self._too_long(bytes(buffer[:REJECT_HEAD_BYTES]))
                buffer.clear()
                self._skipping = True
            return
        *complete, rest = bytes(buffer).split(b"\n")
        buffer[:] = rest
        for raw in complete:
            raw = raw.rstrip(b"\r")
            if len(raw) > self.max_line_bytes:
                self._too_long(raw)
            elif raw.strip():
                self.counters.lines += 1
                yield self._text(raw), received_ms
        if len(buffer) > self.max_line_bytes:
            self._too_long(bytes(buffer[:REJECT_HEAD_BYTES]))
            buffer.clear()
            self._skipping = True

    def _flush(self, buffer: bytearray, received_ms: int) -> Iterator[Line]:
        """Yield what is left in ``buffer`` as a last line (a feed that ended mid-line)."""
        raw = bytes(buffer).rstrip(b"\r\n")
        buffer.clear()
        self._skipping = False  # the rest of an over-long line was counted when it was dropped
        if raw.strip():
            self.counters.lines += 1
            yield self._text(raw), received_ms

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {getattr(self, 'name', '')}>"


# ----------------------------------------------------------------------------- files


def list_files(path: str | os.PathLike[str]) -> list[Path]:
    """The files a path stands for: itself, or a directory's files (recursively) in name order.

    The rule is :func:`ingest.files.list_files`' (hidden files and folders,
    ``.name``, left out). Raises :class:`SourceError` when the path does not
    exist or a directory holds no file.
    """
    found = files.list_files(path)
    if not found:
        raise SourceError(f"directory {path} holds no input files: put AIS logs in it or give a file path",
                          details={"path": str(path)})
    return found


class FileSource(Source):
    """Lines of a file, or of every file of a directory in name order.

    Compressed files (``.gz``, ``.bz2``, ``.xz``) and every member of a ``.zip``
    are read transparently (:mod:`ingest.files`). A file that cannot be opened or
    breaks while being read (a truncated archive, an I/O error) is counted in
    ``read_errors``, logged, and the next file is read.

    Parameters
    ----------
    path : path-like
        A file or a directory.
    live : bool, optional
        Default ``False``: the read time is not a report time.
    """

    kind = "file"
    live = False

    def __init__(self, path: str | os.PathLike[str], *, live: bool | None = None, **base: Any) -> None:
        super().__init__(live=live, **base)
        self.path = Path(path)
        self.name = str(self.path)
        self.files = list_files(self.path)
        # try the first file now, so that an unreadable one fails at open time, not mid-iteration
        files.open_binary(self.files[0]).close()

    def _lines(self) -> Iterator[Line]:
        for f in self.files:
            if self._stop.is_set():
                return
            members = files.iter_members(f)
            try:
                while not self._stop.is_set():
                    try:
                        where, stream = next(members)
                    except StopIteration:
                        break
                    except SourceError as exc:
                        self.counters.read_errors += 1
                        log.warning("%s; skipping it", exc.message)
                        break
                    self.counters.files += 1
                    yield from self._read_stream(stream, where)
            finally:
                members.close()

    def _read_stream(self, stream: IO[bytes], path: str) -> Iterator[Line]:
        counters, stop = self.counters, self._stop
        limit = self.max_line_bytes + 2  # room for the line ending
        try:
            while True:
                raw = stream.readline(limit)
                if not raw or stop.is_set():
                    return
                counters.bytes += len(raw)
                if len(raw) == limit and not raw.endswith(b"\n"):
                    head = raw
                    while raw and not raw.endswith(b"\n"):   # skip the rest of the line, a read at a time
                        raw = stream.readline(READ_BYTES)
                        counters.bytes += len(raw)
                    self._too_long(head)
                    continue
                raw = raw.rstrip(b"\r\n")
                if len(raw) > self.max_line_bytes:
                    self._too_long(raw)
                    continue
                if not raw.strip():
                    continue
                counters.lines += 1
                yield self._text(raw), now_ms()
        except files.READ_ERRORS as exc:
            counters.read_errors += 1
            log.warning("input file %s broke while being read (%s); going on with the next file", path, exc)


class StdinSource(Source):
    """Lines of standard input (or of another binary stream), stoppable from another thread.

    Parameters
    ----------
    stream : binary file, optional
        Default ``sys.stdin.buffer``.
    live : bool, optional
        Default ``True``: lines are stamped with their receive time.
    """

    kind = "stdin"

    def __init__(self, stream: BinaryIO | None = None, *, live: bool | None = None, **base: Any) -> None:
        super().__init__(live=live, **base)
        self.stream = stream if stream is not None else sys.stdin.buffer
        self.name = "-"

    def _lines(self) -> Iterator[Line]:
        buffer = bytearray()
        try:
            fd = self.stream.fileno()
            os.set_blocking(fd, True)
        except (OSError, ValueError, AttributeError):
            fd = None
        while not self._stop.is_set():
            if fd is not None:
                try:
                    ready, _, _ = select.select([fd], [], [], POLL_S)
                except (OSError, ValueError):
                    ready = [fd]
                if not ready:
                    continue
                data = os.read(fd, READ_BYTES)
            else:
                data = self.stream.readline()
            if not data:
                break
            yield from self._split(buffer, data, now_ms())
        yield from self._flush(buffer, now_ms())


class TailSource(Source):
    """Follows a growing file, like ``tail -F``, until stopped.

    Starts at the end of the file (``from_start=False``, as ``tail -f``) or at
    its beginning. A file truncated or replaced (log rotation) is read again
    from its start. A partial last line waits for its line ending.

    Parameters
    ----------
    path : path-like
        The file; it must exist when the source is opened.
    from_start : bool, optional
        Read what the file already holds first (default ``False``).
    poll_s : float, optional
        How often to look for new data (default 0.1 s).
    """

    kind = "tail"

    def __init__(self, path: str | os.PathLike[str], *, from_start: bool = False, poll_s: float = POLL_S,
                 live: bool | None = None, **base: Any) -> None:
        super().__init__(live=live, **base)
        self.path = Path(path)
        self.name = str(self.path)
        self.from_start = from_start
        self.poll_s = float(poll_s)
        if self.path.is_dir():
            raise SourceError(f"tail:{self.path} is a directory: tail follows one growing file")
        with _open_binary_plain(self.path) as f:   # fail now when it cannot be read
            # where following starts: the end as the file is now (tail -f), or its start
            self._start_offset = 0 if from_start else f.seek(0, os.SEEK_END)

    def _lines(self) -> Iterator[Line]:
        buffer = bytearray()
        f = _open_binary_plain(self.path)
        if f.seek(0, os.SEEK_END) >= self._start_offset:
            f.seek(self._start_offset)
        else:  # truncated since the source was opened
            f.seek(0)
        self.counters.files += 1
        try:
            while not self._stop.is_set():
                data = f.read(READ_BYTES)
                if data:
                    yield from self._split(buffer, data, now_ms())
                    continue
                if self._rotated(f):
                    yield from self._flush(buffer, now_ms())
                    f.close()
                    f = _open_binary_plain(self.path)
                    self.counters.files += 1
                    continue
                self._stop.wait(self.poll_s)
        finally:
            f.close()

    def _rotated(self, f: BinaryIO) -> bool:
        """True when the path now names another file, or the file shrank below our position."""
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return False  # being rotated: keep the old one until the new one appears
        own = os.fstat(f.fileno())
        return (st.st_ino, st.st_dev) != (own.st_ino, own.st_dev) or st.st_size < f.tell()


def _open_binary_plain(path: Path) -> BinaryIO:
    if files.is_compressed(path):
        raise SourceError(f"tail:{path} is compressed: a growing file must be plain text; use file:{path}")
    return files.open_binary(path)


# ----------------------------------------------------------------------------- network


def _host_port(text: str, *, what: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise InputError(f"{what}: expected HOST:PORT (for example 127.0.0.1:5631); got {text!r}")
    return host, int(port)


class TcpSource(Source):
    """A TCP client for an NMEA feed that reconnects by itself and reports its state.

    After a failed connection or a dropped one it waits ``reconnect_min_s``,
    doubling up to ``reconnect_max_s`` while attempts keep failing; the delay
    goes back to ``reconnect_min_s`` once a connection has delivered data. A
    connection that delivers nothing for ``silence_timeout_s`` is treated as
    down: counted in ``silences``, closed and reconnected.

    States (``on_state``; :attr:`state`):

    ``degraded``
        at start ("connecting") until the first data arrives, and as soon as a
        feed that delivered data stops: the server closed the connection, it
        broke, or it was silent for ``silence_timeout_s`` (an *outage* begins);
    ``down``
        after the first failed attempt to get data back: a connection that
        cannot be made (refused, timed out), or one that ends or stays silent
        without delivering anything; also when the very first connection fails;
    ``ok``
        when data arrives on a connection; this ends an outage.

    Connecting alone is not ``ok``: a server that accepts and sends nothing is
    not a working feed. The counters say how often and how long: ``outages``,
    ``outage_ms`` (finished outages; :meth:`outage_s` includes the current one),
    ``reconnects`` (outages ended by a connection that delivered data) and
    ``reconnect_attempts``.

    Parameters
    ----------
    host, port : str, int
        The feed's address.
    reconnect_min_s, reconnect_max_s : float, optional
        Backoff bounds in seconds (defaults 0.5 and 30, as ``[ingest]``).
    silence_timeout_s : float, optional
        Seconds without data after which the feed is reconnected (default 60).
    connect_timeout_s : float, optional
        Time allowed for one connection attempt (default 10 s).
    **base
        ``live``, ``max_line_bytes``, ``on_reject``, ``on_state`` (:class:`Source`).
    """

    kind = "tcp"

    def __init__(self, host: str, port: int, *, reconnect_min_s: float = 0.5, reconnect_max_s: float = 30.0,
                 silence_timeout_s: float = 60.0, connect_timeout_s: float = 10.0, live: bool | None = None,
                 **base: Any) -> None:
        super().__init__(live=live, **base)
        if reconnect_min_s <= 0 or reconnect_max_s < reconnect_min_s:
            raise InputError("reconnect_min_s must be > 0 and reconnect_max_s >= reconnect_min_s; "
                             f"got {reconnect_min_s!r}, {reconnect_max_s!r}")
        if silence_timeout_s <= 0:
            raise InputError(f"silence_timeout_s must be > 0; got {silence_timeout_s!r}")
        self.host, self.port = host, int(port)
        self.name = f"tcp://{host}:{port}"
        self.reconnect_min_s = float(reconnect_min_s)
        self.reconnect_max_s = float(reconnect_max_s)
        self.silence_timeout_s = float(silence_timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self.connected = False
        self._outage_since: float | None = None  # monotonic start of the current outage

    def outage_s(self) -> float:
        """Seconds spent in outages so far, the current one included."""
        current = 0.0 if self._outage_since is None else time.monotonic() - self._outage_since
        return self.counters.outage_ms / 1000.0 + current

    def _connect(self) -> socket.socket | None:
        """Connect within ``connect_timeout_s``, watching the stop flag; None when stopped."""
        deadline = time.monotonic() + self.connect_timeout_s
        last_error: OSError = OSError(f"cannot resolve {self.host}")
        for family, kind, proto, _, address in socket.getaddrinfo(self.host, self.port, type=socket.SOCK_STREAM):
            sock = socket.socket(family, kind, proto)
            try:
                sock.setblocking(False)
                err = sock.connect_ex(address)
                while err in (errno.EINPROGRESS, errno.EALREADY, errno.EWOULDBLOCK):
                    if self._stop.is_set():
                        sock.close()
                        return None
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise TimeoutError(f"no answer within {self.connect_timeout_s:g} s")
                    _, writable, _ = select.select([], [sock], [], min(POLL_S, remaining))
                    if writable:
                        err = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
                if err:
                    raise OSError(err, os.strerror(err))
                sock.setblocking(True)
                return sock
            except OSError as exc:
                sock.close()
                last_error = exc
        raise last_error

    def _wake(self) -> None:
        with self._lock:
            sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def _lost(self, why: str, got_data: bool, delay: float) -> None:
        """A connection ended: an outage begins (it delivered data) or an attempt failed (it did not)."""
        if got_data:
            self.counters.outages += 1
            self._outage_since = time.monotonic()
            self._set_state("degraded", f"{why}; reconnecting in {delay:.1f} s")
        else:
            self._set_state("down", f"{why} before any data; retrying in {delay:.1f} s")

    def _back(self) -> None:
        """Data arrived on a connection: the feed works (again)."""
        if self._outage_since is not None:
            self.counters.outage_ms += int(round((time.monotonic() - self._outage_since) * 1000))
            self.counters.reconnects += 1
            self._outage_since = None
        self._set_state("ok", f"receiving from {self.host}:{self.port}")

    def _lines(self) -> Iterator[Line]:
        delay = self.reconnect_min_s
        stop = self._stop
        self._set_state("degraded", "connecting")
        while not stop.is_set():
            if self._outage_since is not None or self.state == "down":
                self.counters.reconnect_attempts += 1
            try:
                sock = self._connect()
                if sock is None:   # stopped while connecting
                    break
            except OSError as exc:
                log.info("%s: cannot connect (%s); retrying in %.1f s", self.name, exc, delay)
                self._set_state("down", f"cannot connect ({exc}); retrying in {delay:.1f} s")
                if stop.wait(delay):
                    break
                delay = min(delay * 2, self.reconnect_max_s)
                continue
            with self._lock:
                self._sock = sock
            self.counters.connects += 1
            self.connected = True
            log.info("%s: connected", self.name)
            got_data = False
            why = "connection ended"
            buffer = bytearray()
            try:
                sock.settimeout(min(POLL_S, self.silence_timeout_s))
                last_data = time.monotonic()
                while not stop.is_set():
                    try:
                        data = sock.recv(READ_BYTES)
                    except TimeoutError:
                        if time.monotonic() - last_data >= self.silence_timeout_s:
                            self.counters.silences += 1
                            why = f"no data for {self.silence_timeout_s:g} s"
                            log.warning("%s: no data for %.1f s; reconnecting", self.name, self.silence_timeout_s)
                            break
                        continue
                    except OSError as exc:
                        why = f"connection broke ({exc})"
                        log.info("%s: connection broke (%s)", self.name, exc)
                        break
                    if not data:
                        why = "the server closed the connection"
                        log.info("%s: the server closed the connection", self.name)
                        break
                    if not got_data:
                        got_data = True
                        self._back()
                    last_data = time.monotonic()
                    yield from self._split(buffer, data, now_ms())
                yield from self._flush(buffer, now_ms())
            finally:
                with self._lock:
                    self._sock = None
                sock.close()
                self.connected = False
                self.counters.disconnects += 1
            if got_data:
                delay = self.reconnect_min_s
            if stop.is_set():
                break
            self._lost(why, got_data, delay)
            if stop.wait(delay):
                break
            if not got_data:
                delay = min(delay * 2, self.reconnect_max_s)


class UdpSource(Source):
    """Listens for UDP datagrams of NMEA lines (one or several lines per datagram).

    Parameters
    ----------
    host, port : str, int
        Address to bind (port 0 picks a free one: see :attr:`address`).
    """

    kind = "udp"

    def __init__(self, host: str, port: int, *, live: bool | None = None, **base: Any) -> None:
        super().__init__(live=live, **base)
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, int(port)))
        except OSError as exc:
            self._sock.close()
            raise SourceError(f"udp://{host}:{port}: cannot listen ({exc.strerror or exc}): "
                              "choose a free port, or a local address of this machine") from None
        self._sock.settimeout(POLL_S)
        self.address: tuple[str, int] = self._sock.getsockname()[:2]
        self.name = f"udp://{self.address[0]}:{self.address[1]}"

    def _lines(self) -> Iterator[Line]:
        stop = self._stop
        sock = self._sock
        while not stop.is_set():
            try:
                data, _peer = sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                if stop.is_set():
                    break
                continue
            buffer = bytearray()
            received = now_ms()
            yield from self._split(buffer, data, received)
            yield from self._flush(buffer, received)

    def close(self) -> None:
        super().close()
        self._sock.close()


# ----------------------------------------------------------------------------- replay


def pace(items: Iterable[tuple[int | None, Any]], speed: float, stop: threading.Event) -> Iterator[Any]:
    """Release ``(time_ms, item)`` pairs at ``speed`` times the pace of their own times.

    The first timed item sets the origin; an item at time ``t`` is released
    when ``(t - t0) / speed`` seconds have passed since then. Items without a
    time (``None``) or earlier than the previous one go at once. ``speed`` 0
    means as fast as possible. Ends early when ``stop`` is set.
    """
    if speed < 0:
        raise InputError(f"speed must be >= 0 (0 = as fast as possible, 1 = real time); got {speed!r}")
    origin: tuple[int, float] | None = None
    for t_ms, item in items:
        if stop.is_set():
            return
        if speed > 0 and t_ms is not None:
            if origin is None:
                origin = (t_ms, time.monotonic())
            else:
                due = origin[1] + (t_ms - origin[0]) / 1000.0 / speed
                wait = due - time.monotonic()
                if wait > 0 and stop.wait(wait):
                    return
        yield item


def _default_time_of() -> Callable[[str], int | None]:
    from ingest.nmea import line_time_ms  # lazily: the decoder is a heavier import

    return line_time_ms


class ReplaySource(Source):
    """A file (or directory) replayed at a chosen speed, paced by the lines' own times.

    Parameters
    ----------
    path : path-like
        What :class:`FileSource` reads.
    speed : float, optional
        1 = real time, 60 = a minute per second, 0 = as fast as possible.
    time_of : callable, optional
        ``line -> time_ms | None``; default ``ingest.nmea.line_time_ms``
        (tag block ``c:``, leading epoch, ...). Lines without a time go
        right after the previous one.
    live : bool, optional
        Default ``True``: lines are stamped with the time they are released.
    """

    kind = "replay"

    def __init__(self, path: str | os.PathLike[str], *, speed: float = 1.0,
                 time_of: Callable[[str], int | None] | None = None, live: bool | None = None,
                 **base: Any) -> None:
        super().__init__(live=live, **base)
        speed = float(speed)
        if speed < 0:
            raise InputError(f"speed must be >= 0 (0 = as fast as possible, 1 = real time); got {speed!r}")
        self.speed = speed
        self.file = FileSource(path, max_line_bytes=self.max_line_bytes, on_reject=self.on_reject)
        self.counters = self.file.counters
        self.name = f"replay:{path}?speed={speed:g}"
        self._time_of = time_of

    def _lines(self) -> Iterator[Line]:
        time_of = self._time_of or _default_time_of()

        def timed() -> Iterator[tuple[int | None, str]]:
            for line, _ in self.file:
                try:
                    t = time_of(line)
                except Exception:  # a bad line must never stop the replay  # noqa: BLE001
                    t = None
                yield t, line

        for line in pace(timed(), self.speed, self._stop):
            yield line, now_ms()

    def close(self) -> None:
        super().close()
        self.file.close()


# ----------------------------------------------------------------------------- specs

_OPTIONS: dict[str, Callable[[str], Any]] = {
    "speed": float,
    "reconnect_min_s": float,
    "reconnect_max_s": float,
    "silence_timeout_s": float,
    "connect_timeout_s": float,
    "from_start": lambda v: str(v).lower() in ("1", "true", "yes", "on"),
    "poll_s": float,
    "live": lambda v: str(v).lower() in ("1", "true", "yes", "on"),
    "time_of": lambda v: v,
    "stream": lambda v: v,
    "max_line_bytes": int,
    "on_reject": lambda v: v,
    "on_state": lambda v: v,
}
_CALLABLE_OPTIONS = frozenset({"time_of", "stream", "on_reject", "on_state"})
_BASE = ("live", "max_line_bytes", "on_reject", "on_state")
"""Options every kind takes (:class:`Source`)."""
_ACCEPTS: dict[str, tuple[str, ...]] = {
    "file": _BASE,
    "stdin": ("stream", *_BASE),
    "tail": ("from_start", "poll_s", *_BASE),
    "tcp": ("reconnect_min_s", "reconnect_max_s", "silence_timeout_s", "connect_timeout_s", *_BASE),
    "udp": _BASE,
    "replay": ("speed", "time_of", *_BASE),
}
SPEC_FORMS = "PATH, file:PATH, -, tail:PATH, tcp://HOST:PORT, udp://HOST:PORT, replay:PATH?speed=X"


def open_source(spec: str, **options: Any) -> Source:
    """Open the line source a spec names (see the module docstring for the forms).

    Parameters
    ----------
    spec : str
        ``PATH``, ``file:PATH``, ``-``, ``tail:PATH``, ``tcp://HOST:PORT``,
        ``udp://HOST:PORT`` or ``replay:PATH?speed=X``; options may follow
        as a query string (``?silence_timeout_s=20&reconnect_max_s=10``).
    **options
        Options of the source kinds (``speed``, ``reconnect_min_s``,
        ``reconnect_max_s``, ``silence_timeout_s``, ``connect_timeout_s``,
        ``from_start``, ``poll_s``, ``live``, ``time_of``, ``stream``) and of
        every kind (``max_line_bytes``, ``on_reject``, ``on_state``).
        Options meant for another kind are ignored, so one set (say, the
        ``[ingest]`` settings) serves every spec; the query string wins over them.

    Raises
    ------
    InputError
        For a spec of unknown form, an unknown option or a bad value.
    SourceError
        When a file cannot be opened or a UDP port cannot be bound.
    """
    kind, target, merged = _parse(spec, options)
    if kind == "file":
        return FileSource(target, **merged)
    if kind == "stdin":
        return StdinSource(**merged)
    if kind == "tail":
        return TailSource(target, **merged)
    if kind == "replay":
        return ReplaySource(target, **merged)
    host, port = _host_port(target, what=f"source {spec!r}")
    if kind == "tcp":
        return TcpSource(host, port, **merged)
    return UdpSource(host, port, **merged)


def check_spec(spec: str) -> None:
    """Refuse a spec :func:`open_source` would refuse for its form, without opening anything.

    Raises
    ------
    InputError
        For a spec of unknown form, an unknown option, a bad value or a bad host:port.
    """
    kind, target, _ = _parse(spec, {})
    if kind in ("tcp", "udp"):
        _host_port(target, what=f"source {spec.strip()!r}")


def _parse(spec: str, options: dict[str, Any]) -> tuple[str, str, dict[str, Any]]:
    """``(kind, target, options)`` of a spec (see :func:`open_source`)."""
    if not isinstance(spec, str) or not spec.strip():
        raise InputError(f"source spec must be a non-empty string ({SPEC_FORMS}); got {spec!r}")
    spec = spec.strip()
    kind, target = _kind_of(spec)
    query: dict[str, str] = {}
    if kind != "stdin" and "?" in target:
        base, _, qs = target.rpartition("?")
        pairs = parse_qsl(qs, keep_blank_values=True)
        if pairs and all(k in _OPTIONS for k, _ in pairs):
            target, query = base, dict(pairs)
        elif pairs and kind != "file":
            bad = [k for k, _ in pairs if k not in _OPTIONS]
            raise InputError(f"source {spec!r}: unknown option(s) {', '.join(bad)}; known: {', '.join(_OPTIONS)}")
    unknown = [k for k in options if k not in _OPTIONS]
    if unknown:
        raise InputError(f"open_source: unknown option(s) {', '.join(unknown)}; known: {', '.join(_OPTIONS)}")
    merged: dict[str, Any] = {k: v for k, v in options.items() if k in _ACCEPTS[kind] and v is not None}
    for k, v in query.items():
        if k in _CALLABLE_OPTIONS:
            raise InputError(f"source {spec!r}: option {k!r} is a Python object, it cannot be given in the spec")
        if k not in _ACCEPTS[kind]:
            raise InputError(f"source {spec!r}: option {k!r} does not apply to {kind} sources; "
                             f"they take: {', '.join(_ACCEPTS[kind])}")
        try:
            merged[k] = _OPTIONS[k](v)
        except ValueError:
            raise InputError(f"source {spec!r}: option {k}={v!r} is not a number") from None
    return kind, target, merged


def _kind_of(spec: str) -> tuple[str, str]:
    if spec == "-":
        return "stdin", ""
    lowered = spec.lower()
    for prefix, kind in (("tcp://", "tcp"), ("udp://", "udp"), ("file:", "file"), ("tail:", "tail"),
                         ("replay:", "replay")):
        if lowered.startswith(prefix):
            target = spec[len(prefix):]
            if kind == "file" and target.startswith("//"):
                target = target[2:]
            if not target:
                raise InputError(f"source {spec!r}: nothing after {prefix!r}; forms: {SPEC_FORMS}")
            return kind, target
    if lowered.startswith("sim:"):
        raise InputError(f"source {spec!r}: sim: sources are built by the pipeline from ingest.simulate, "
                         "not by open_source; or run `deci simulate --out FILE` and read the file")
    scheme, sep, _ = spec.partition("://")
    if sep and scheme.isalnum():
        raise InputError(f"source {spec!r}: unknown scheme {scheme!r}; forms: {SPEC_FORMS}")
    return "file", spec
