"""`deci simulate`: a synthetic AIS feed for a configured area (ingest.simulate), to stdout, a file or the network."""

from __future__ import annotations

import argparse
import gzip
import logging
import queue
import socket
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import IO

from ingest.errors import ConfigError, InputError
from service.commands._common import add_config

log = logging.getLogger(__name__)

DESCRIPTION = """\
Write realistic synthetic AIS traffic for a sea area as NMEA lines with tag
blocks (\\s:deci-sim,c:UNIX_SECONDS*hh\\!AIVDM,...): ships on shipping lanes,
ferries, anchored and moored ships; class A and B reporting at the ITU-R
M.1371 rates; static data (message 5, message 24 A/B) every 6 minutes. The
same seed gives the same traffic.

The area is one of the config's [[areas]] (its bbox, or the bounding box of its
GeoJSON polygon); the first one by default. --ships, --seed and --speed
default to the config's [simulate] section.

Time: --minutes M simulates M minutes from now (or from --start); --start and
--end give a fixed span (ISO 8601, UTC when no offset is given); with neither,
the feed runs until interrupted. --speed 1 writes in real time, 60 a minute
per second, 0 as fast as possible.

Output: stdout by default; --out FILE (FILE.gz is compressed); --tcp-listen
HOST:PORT serves every client that connects (the feed starts when the first
client connects; later ones join the running feed); --udp HOST:PORT sends one
datagram per line.

-q (--quiet) leaves out the summary line on stderr.

examples:
  deci simulate --minutes 60 --speed 0 --out var/messina-hour.nmea
  deci simulate --area solent --start 2024-05-01T00:00 --end 2024-05-01T02:00 --speed 0 --out solent.nmea.gz
  deci simulate --tcp-listen 127.0.0.1:5631 --speed 1    # a live feed; in another shell:
  deci ingest --source tcp://127.0.0.1:5631
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="write a synthetic AIS feed (NMEA) for an area",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config(p)
    p.add_argument("--area", metavar="NAME", help="area name from the config's [[areas]] (default: the first)")
    p.add_argument("--ships", type=int, metavar="N", help="ships in the area at once (default: [simulate] ships)")
    p.add_argument("--seed", type=int, metavar="S", help="random seed (default: [simulate] seed)")
    when = p.add_mutually_exclusive_group()
    when.add_argument("--minutes", type=float, metavar="M", help="simulate M minutes (from --start, or now)")
    when.add_argument("--end", metavar="ISO", help="end of the simulated span (needs --start)")
    p.add_argument("--start", metavar="ISO", help="start of the simulated span (default: now)")
    p.add_argument("--speed", type=float, metavar="X",
                   help="pace: 1 = real time, 60 = a minute per second, 0 = as fast as possible "
                        "(default: [simulate] speed)")
    p.add_argument("--duplicates", type=float, default=0.0, metavar="F",
                   help="fraction of messages heard twice, by a second station (default 0)")
    p.add_argument("--garbage", type=float, default=0.0, metavar="F",
                   help="fraction of junk lines mixed in: bad checksums, truncations, text (default 0)")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--out", metavar="FILE", help="write to FILE (.gz compressed) instead of stdout")
    out.add_argument("--tcp-listen", metavar="HOST:PORT", help="serve the feed to every TCP client (port 0: any free)")
    out.add_argument("--udp", metavar="HOST:PORT", help="send each line as a UDP datagram to HOST:PORT")
    p.set_defaults(func=run)


# ----------------------------------------------------------------------------- inputs


def parse_time_ms(text: str, *, option: str) -> int:
    """ISO 8601 to unix ms (UTC when no offset is given)."""
    try:
        dt = datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    except ValueError:
        raise InputError(f"{option}: {text!r} is not an ISO 8601 time (example: 2024-05-01T12:00 or "
                         "2024-05-01T12:00:00+02:00)") from None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    return int(round(dt.timestamp() * 1000))


def geojson_bbox(path: Path, name: str) -> tuple[float, float, float, float]:
    """Bounding box (lon_min, lat_min, lon_max, lat_max) of a GeoJSON area, as the worker reads it.

    The file is read by :meth:`ingest.areas.Area.from_geojson`, so an area the
    simulator accepts is one the worker accepts.
    """
    from ingest.areas import Area

    try:
        return Area.from_geojson(path, name=name).bbox
    except InputError as exc:
        raise ConfigError(f"area {name!r}: {exc.message} (geojson paths are relative to the config file)",
                          details=exc.details) from None


def area_bbox(settings, name: str | None) -> tuple[str, tuple[float, float, float, float]]:
    """The chosen area's name and bbox (the first configured area when ``name`` is None)."""
    if not settings.areas:
        raise ConfigError("no [[areas]] in the config: add one with a name and a bbox or geojson")
    area = settings.area(name) if name else settings.areas[0]
    if area.bbox is not None:
        return area.name, tuple(area.bbox)
    return area.name, geojson_bbox(settings.geojson_path(area), area.name)


def _span(args: argparse.Namespace) -> tuple[int, float | None]:
    """Start (unix ms) and duration (s, None = endless) from --start/--end/--minutes."""
    start_ms = parse_time_ms(args.start, option="--start") if args.start else (time.time_ns() // 1_000_000_000) * 1000
    if args.minutes is not None:
        if args.minutes <= 0:
            raise InputError(f"--minutes must be > 0; got {args.minutes:g}")
        return start_ms, args.minutes * 60.0
    if args.end is not None:
        if not args.start:
            raise InputError("--end needs --start (or use --minutes M from now)")
        end_ms = parse_time_ms(args.end, option="--end")
        if end_ms <= start_ms:
            raise InputError(f"--end ({args.end}) must be after --start ({args.start})")
        return start_ms, (end_ms - start_ms) / 1000.0
    return start_ms, None


def _host_port(text: str, option: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise InputError(f"{option}: expected HOST:PORT (for example 127.0.0.1:5631); got {text!r}")
    return host, int(port)


# ----------------------------------------------------------------------------- outputs


class _Clients:
    """A TCP server that sends every line to every connected client.

    Each client has a writer thread and a queue. At speed 0 a full queue makes
    the producer wait (backpressure, up to ``stall_s``); at speed > 0 a client
    that falls that far behind is dropped, so that one slow client cannot hold
    back the others.
    """

    QUEUE_LINES = 20_000

    def __init__(self, host: str, port: int, *, backpressure: bool, stall_s: float = 30.0) -> None:
        try:
            self.listener = socket.create_server((host, port), family=socket.AF_INET6 if ":" in host else socket.AF_INET)
        except OSError as exc:
            raise InputError(f"--tcp-listen {host}:{port}: cannot listen ({exc.strerror or exc}): "
                             "choose a free port, or a local address of this machine") from None
        self.listener.settimeout(0.2)
        self.address = self.listener.getsockname()[:2]
        self.backpressure = backpressure
        self.stall_s = stall_s
        self.stop = threading.Event()
        self.connected = threading.Event()
        self._lock = threading.Lock()
        self._clients: dict[socket.socket, tuple[queue.Queue, threading.Thread]] = {}
        self.served = 0
        self._accept_thread = threading.Thread(target=self._accept, name="simulate-accept", daemon=True)
        self._accept_thread.start()

    def _accept(self) -> None:
        while not self.stop.is_set():
            try:
                conn, peer = self.listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            q: queue.Queue = queue.Queue(self.QUEUE_LINES)
            t = threading.Thread(target=self._write, args=(conn, q, peer), name=f"simulate-client-{peer}",
                                 daemon=True)
            with self._lock:
                self._clients[conn] = (q, t)
                self.served += 1
            log.info("client %s connected", peer)
            t.start()
            self.connected.set()

    def _write(self, conn: socket.socket, q: queue.Queue, peer) -> None:
        try:
            while True:
                chunk = q.get()
                if chunk is None:
                    break
                parts = [chunk]
                while len(parts) < 512:
                    try:
                        more = q.get_nowait()
                    except queue.Empty:
                        break
                    if more is None:
                        conn.sendall(b"".join(parts))
                        return
                    parts.append(more)
                conn.sendall(b"".join(parts))
        except OSError as exc:
            log.info("client %s went away (%s)", peer, exc)
        finally:
            with self._lock:
                self._clients.pop(conn, None)
            conn.close()

    def send(self, data: bytes) -> None:
        with self._lock:
            clients = list(self._clients.items())
        for conn, (q, _) in clients:
            try:
                q.put(data, block=self.backpressure, timeout=self.stall_s if self.backpressure else None)
            except queue.Full:
                log.warning("a client fell %d lines behind; dropping it", self.QUEUE_LINES)
                with self._lock:
                    self._clients.pop(conn, None)
                try:
                    conn.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def close(self) -> None:
        """Let every client receive what is queued, then close."""
        self.stop.set()
        self.listener.close()
        self._accept_thread.join(5)
        with self._lock:
            clients = list(self._clients.values())
        for q, _ in clients:
            try:
                q.put(None, timeout=self.stall_s)
            except queue.Full:
                pass
        for _, t in clients:
            t.join(self.stall_s)


def run(args: argparse.Namespace) -> int:
    from ingest.simulate import simulate
    from ingest.sources import pace
    from service.commands._common import load

    settings = load(args)
    name, bbox = area_bbox(settings, args.area)
    ships = args.ships if args.ships is not None else settings.simulate.ships
    seed = args.seed if args.seed is not None else settings.simulate.seed
    speed = args.speed if args.speed is not None else settings.simulate.speed
    if speed < 0:
        raise InputError(f"--speed must be >= 0 (0 = as fast as possible, 1 = real time); got {speed:g}")
    start_ms, duration_s = _span(args)
    stream = simulate(bbox, ships=ships, seed=seed, start_ms=start_ms, duration_s=duration_s,
                      duplicates=args.duplicates, garbage=args.garbage)
    stop = threading.Event()

    def say(text: str) -> None:
        if getattr(args, "verbosity", 0) >= 0:  # -q/--quiet: no summary on stderr
            print(f"deci simulate: {text}", file=sys.stderr, flush=True)

    span = "endless" if duration_s is None else f"{duration_s / 60:g} min"
    lines = 0
    t0 = time.monotonic()
    clients: _Clients | None = None
    udp: socket.socket | None = None
    out: IO[str] | None = None
    try:
        if args.tcp_listen:
            host, port = _host_port(args.tcp_listen, "--tcp-listen")
            clients = _Clients(host, port, backpressure=speed == 0)
            say(f"listening on tcp://{clients.address[0]}:{clients.address[1]} ({name}, {ships} ships, {span}); "
                "the feed starts when the first client connects")
            while not clients.connected.wait(0.5):
                pass
            t0 = time.monotonic()
            for line in pace(stream, speed, stop):
                clients.send(f"{line}\r\n".encode("ascii"))
                lines += 1
        elif args.udp:
            host, port = _host_port(args.udp, "--udp")
            udp = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
            target = (host, port)
            say(f"sending to udp://{host}:{port} ({name}, {ships} ships, {span})")
            for line in pace(stream, speed, stop):
                try:
                    udp.sendto(f"{line}\r\n".encode("ascii"), target)
                except OSError as exc:   # nobody listening yet (ICMP refused): UDP goes on
                    log.debug("udp send failed: %s", exc)
                lines += 1
        else:
            if args.out:
                path = Path(args.out)
                try:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    out = (gzip.open(path, "wt", encoding="ascii", newline="\n") if path.suffix == ".gz"
                           else path.open("w", encoding="ascii", newline="\n"))
                except OSError as exc:
                    raise InputError(f"--out {args.out}: cannot write it ({exc.strerror or exc}: {exc.filename}); "
                                     "give a file path in a folder you can write") from None
            else:
                out = sys.stdout
            write = out.write
            for line in pace(stream, speed, stop):
                write(line + "\n")
                lines += 1
                if speed > 0 and out is sys.stdout:
                    out.flush()
            out.flush()
    finally:
        stop.set()
        if clients is not None:
            clients.close()
        if udp is not None:
            udp.close()
        if out is not None and out is not sys.stdout:
            out.close()
    elapsed = time.monotonic() - t0
    say(f"{lines} lines for {name} ({ships} ships, seed {seed}, {span}) in {elapsed:.2f} s"
        + (f", {lines / elapsed:,.0f} lines/s" if elapsed > 0 else ""))
    return 0
