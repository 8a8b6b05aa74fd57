"""TCP and UDP sources against real sockets on 127.0.0.1, every wait bounded."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import threading
import time

import pytest

from ingest.sources import TcpSource, UdpSource, open_source
from tests.unit.test_sources import drain

pytestmark = pytest.mark.timeout(60)


class ScriptedServer:
    """A TCP server on 127.0.0.1 that plays one script per accepted connection.

    A script is a list of steps: ``bytes`` are sent, a float sleeps that long,
    ``"close"`` closes the connection, ``"hold"`` keeps it open (silent) until
    the server is shut. Connections beyond the scripts are held silent. Accept
    times are recorded.
    """

    def __init__(self, scripts: list[list]) -> None:
        self.scripts = list(scripts)
        self.accepted: list[float] = []
        self._listener = socket.create_server(("127.0.0.1", 0))
        self._listener.settimeout(0.1)
        self.port = self._listener.getsockname()[1]
        self._done = threading.Event()
        self._threads: list[threading.Thread] = []
        self._conns: list[socket.socket] = []
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._done.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self.accepted.append(time.monotonic())
            self._conns.append(conn)
            script = self.scripts.pop(0) if self.scripts else ["hold"]
            t = threading.Thread(target=self._play, args=(conn, script), daemon=True)
            t.start()
            self._threads.append(t)

    def _play(self, conn: socket.socket, script: list) -> None:
        try:
            for step in script:
                if isinstance(step, bytes):
                    conn.sendall(step)
                elif isinstance(step, float):
                    if self._done.wait(step):
                        return
                elif step == "close":
                    return
                elif step == "hold":
                    self._done.wait(30)
                    return
        except OSError:
            return
        finally:
            conn.close()

    def close(self) -> None:
        self._done.set()
        self._listener.close()
        self._thread.join(5)
        for t in self._threads:
            t.join(5)
        assert not self._thread.is_alive() and not any(t.is_alive() for t in self._threads)

    def __enter__(self) -> ScriptedServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def test_tcp_reconnects_after_the_server_drops_and_gets_both_connections_lines():
    first = [b"!AIVDM,first,1\r\n", b"!AIVDM,first,2\r\n!AIVDM,fir", b"st,3\r\n", "close"]
    second = [0.05, b"!AIVDM,second,1\n!AIVDM,second,2\n", "hold"]
    with ScriptedServer([first, second]) as server:
        source = TcpSource("127.0.0.1", server.port, reconnect_min_s=0.1, reconnect_max_s=1.0,
                           silence_timeout_s=10.0)
        got = drain(source, until=lambda g: len(g) >= 5, timeout_s=10)
        assert [line for line, _ in got] == [
            "!AIVDM,first,1", "!AIVDM,first,2", "!AIVDM,first,3", "!AIVDM,second,1", "!AIVDM,second,2",
        ]
        assert source.counters.connects == 2
        assert source.counters.disconnects == 2          # the drop, and the stop at the end
        assert source.counters.lines == 5
        assert len(server.accepted) == 2
        # it waited about reconnect_min_s before coming back
        assert 0.08 <= server.accepted[1] - server.accepted[0] <= 1.0
    # receive times are wall-clock ms of this run
    now = time.time_ns() // 1_000_000
    assert all(now - 20_000 < t <= now for _, t in got)


def test_tcp_treats_a_silent_feed_as_down_and_reconnects():
    with ScriptedServer([["hold"], [b"hello\n", "hold"]]) as server:
        source = TcpSource("127.0.0.1", server.port, reconnect_min_s=0.05, reconnect_max_s=0.5,
                           silence_timeout_s=0.4)
        t0 = time.monotonic()
        got = drain(source, until=lambda g: len(g) >= 1, timeout_s=10)
        assert [line for line, _ in got] == ["hello"]
        assert source.counters.silences == 1
        assert source.counters.connects == 2
        gap = server.accepted[1] - server.accepted[0]
        assert 0.4 <= gap <= 0.4 + 0.05 + 1.0, gap
        assert time.monotonic() - t0 < 5


def test_tcp_backoff_doubles_up_to_the_maximum_while_connections_give_nothing():
    # every connection is closed at once without data: the delay doubles 0.05, 0.1, 0.2, 0.4, 0.4
    with ScriptedServer([["close"]] * 8) as server:
        source = TcpSource("127.0.0.1", server.port, reconnect_min_s=0.05, reconnect_max_s=0.4,
                           silence_timeout_s=10.0)
        thread = threading.Thread(target=lambda: list(source), daemon=True)
        thread.start()
        deadline = time.monotonic() + 10
        while len(server.accepted) < 6 and time.monotonic() < deadline:
            time.sleep(0.02)
        source.stop()
        thread.join(5)
        assert not thread.is_alive()
        source.close()
        gaps = [b - a for a, b in zip(server.accepted, server.accepted[1:], strict=False)][:5]
        assert len(gaps) == 5
        for gap, expected in zip(gaps, (0.05, 0.1, 0.2, 0.4, 0.4), strict=True):
            assert expected * 0.9 <= gap <= expected + 0.3, gaps
        assert gaps[3] > gaps[0] + 0.2   # it did grow, and (above) stopped growing at the cap


def test_tcp_keeps_trying_until_the_feed_appears():
    probe = socket.create_server(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()                      # nothing listens there now: connections are refused
    source = open_source(f"tcp://127.0.0.1:{port}", reconnect_min_s=0.05, reconnect_max_s=0.2)
    holder: dict = {}

    def start_server_later() -> None:
        time.sleep(0.5)
        listener = socket.create_server(("127.0.0.1", port))
        listener.settimeout(5)
        conn, _ = listener.accept()
        conn.sendall(b"late\n")
        holder["conn"], holder["listener"] = conn, listener

    t = threading.Thread(target=start_server_later)
    t.start()
    try:
        got = drain(source, until=lambda g: len(g) >= 1, timeout_s=10)
    finally:
        t.join(10)
        for s in holder.values():
            s.close()
    assert [line for line, _ in got] == ["late"]
    assert source.counters.connects == 1


def test_tcp_stop_from_another_thread_is_prompt_while_connected():
    with ScriptedServer([["hold"]]) as server:
        source = TcpSource("127.0.0.1", server.port, silence_timeout_s=60.0)
        thread = threading.Thread(target=lambda: list(source), daemon=True)
        thread.start()
        deadline = time.monotonic() + 5
        while not source.connected and time.monotonic() < deadline:
            time.sleep(0.01)
        assert source.connected
        t0 = time.monotonic()
        source.stop()
        thread.join(5)
        assert not thread.is_alive() and time.monotonic() - t0 < 1.0
        source.close()


def test_udp_datagrams_with_several_lines():
    source = UdpSource("127.0.0.1", 0)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    datagrams = [b"!AIVDM,a\r\n!AIVDM,b\r\n", b"!AIVDM,c", b"!AIVDM,d\n\n!AIVDM,\xffe\n"]

    def send() -> None:
        time.sleep(0.1)
        for d in datagrams:
            sender.sendto(d, source.address)
            time.sleep(0.02)

    t = threading.Thread(target=send)
    t.start()
    try:
        got = drain(source, until=lambda g: len(g) >= 5, timeout_s=10)
    finally:
        t.join(5)
        sender.close()
    assert [line for line, _ in got] == ["!AIVDM,a", "!AIVDM,b", "!AIVDM,c", "!AIVDM,d", "!AIVDM,\ufffde"]
    assert source.counters.decode_errors == 1
    assert source.counters.bytes == sum(len(d) for d in datagrams)
    # lines of one datagram share its receive time
    assert got[0][1] == got[1][1]


def test_udp_port_in_use_says_the_fix():
    from ingest.errors import SourceError

    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    try:
        with pytest.raises(SourceError, match="choose a free port"):
            UdpSource("127.0.0.1", taken.getsockname()[1])
    finally:
        taken.close()


# ----------------------------------------------------------------------------- deci simulate on the network

MESSINA = (15.45, 37.90, 15.80, 38.35)
START = "2024-05-01T00:00"
START_MS = 1_714_521_600_000


def _deci_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("DECI_")}


def _listening_port(proc: subprocess.Popen, timeout_s: float = 20) -> int:
    """Read ``deci simulate``'s stderr until it says where it listens."""
    box: dict = {}

    def read() -> None:
        for line in proc.stderr:
            m = re.search(r"listening on tcp://[^:]+:(\d+)", line)
            if m:
                box["port"] = int(m.group(1))
                return

    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(timeout_s)
    assert "port" in box, "deci simulate did not say where it listens"
    return box["port"]


def _read_until_closed(sock: socket.socket, timeout_s: float) -> bytes:
    sock.settimeout(timeout_s)
    chunks = []
    while True:
        data = sock.recv(65536)
        if not data:
            return b"".join(chunks)
        chunks.append(data)


def test_deci_simulate_serves_every_tcp_client(tmp_path):
    from ingest.simulate import simulate

    expected = [line for _, line in simulate(MESSINA, ships=10, seed=4, start_ms=START_MS, duration_s=120)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "simulate", "--tcp-listen", "127.0.0.1:0", "--speed", "60",
         "--start", START, "--minutes", "2", "--ships", "10", "--seed", "4"],
        cwd=tmp_path, env=_deci_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        port = _listening_port(proc)
        first = socket.create_connection(("127.0.0.1", port), timeout=5)
        time.sleep(0.5)                      # the feed runs; a second client joins it a quarter in
        second = socket.create_connection(("127.0.0.1", port), timeout=5)
        with first, second:
            got_first = _read_until_closed(first, 15).decode().split("\r\n")
            got_second = _read_until_closed(second, 15).decode().split("\r\n")
        assert proc.wait(15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        proc.stderr.close()
    assert got_first[-1] == "" and got_first[:-1] == expected
    tail = got_second[:-1]
    assert 0 < len(tail) < len(expected) * 0.9
    assert tail == expected[-len(tail):]


def test_tcp_source_reads_deci_simulate_as_a_live_feed(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "simulate", "--tcp-listen", "127.0.0.1:0", "--speed", "0",
         "--start", START, "--minutes", "3", "--ships", "8", "--seed", "2"],
        cwd=tmp_path, env=_deci_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        port = _listening_port(proc)
        source = open_source(f"tcp://127.0.0.1:{port}", reconnect_min_s=0.1, silence_timeout_s=5)
        from ingest.simulate import simulate

        expected = [line for _, line in simulate(MESSINA, ships=8, seed=2, start_ms=START_MS, duration_s=180)]
        got = drain(source, until=lambda g: len(g) >= len(expected), timeout_s=20)
        assert proc.wait(15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        proc.stderr.close()
    assert [line for line, _ in got] == expected


def test_deci_simulate_sends_udp_datagrams_to_a_udp_source(tmp_path):
    from ingest.simulate import simulate

    expected = [line for _, line in simulate(MESSINA, ships=5, seed=6, start_ms=START_MS, duration_s=60)]
    source = UdpSource("127.0.0.1", 0)
    holder: dict = {}

    def listen() -> None:
        holder["got"] = drain(source, until=lambda g: len(g) >= len(expected), timeout_s=20)

    t = threading.Thread(target=listen)
    t.start()
    done = subprocess.run(
        [sys.executable, "-m", "service", "simulate", "--udp", f"127.0.0.1:{source.address[1]}", "--speed", "30",
         "--start", START, "--minutes", "1", "--ships", "5", "--seed", "6", "--quiet"],
        cwd=tmp_path, env=_deci_env(), capture_output=True, text=True, timeout=30,
    )
    t.join(25)
    assert not t.is_alive()
    assert done.returncode == 0, done.stderr
    assert [line for line, _ in holder["got"]] == expected
