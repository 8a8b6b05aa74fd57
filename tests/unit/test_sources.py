"""Line sources on files and pipes: file, directory, compressed files, stdin, tail, replay, specs."""

from __future__ import annotations

import bz2
import gzip
import os
import re
import threading
import time
from pathlib import Path

import pytest

from ingest.errors import InputError, SourceError
from ingest.simulate import simulate
from ingest.sources import (
    FileSource,
    ReplaySource,
    StdinSource,
    TailSource,
    TcpSource,
    UdpSource,
    open_source,
)

pytestmark = pytest.mark.timeout(60)

START_MS = 1_700_000_000_000
MESSINA = (15.45, 37.90, 15.80, 38.35)
TAG_TIME = re.compile(r"^\\[^\\]*\bc:(\d+)")


def tag_time_ms(line: str) -> int | None:
    """The test's own reading of a tag block's ``c:`` (seconds) as ms."""
    m = TAG_TIME.match(line)
    return int(m.group(1)) * 1000 if m else None


def drain(source, *, until=None, timeout_s: float = 10.0) -> list[tuple[str, int]]:
    """Iterate ``source`` in a thread until it ends, ``until(got)`` holds, or the timeout; then stop it."""
    got: list[tuple[str, int]] = []
    done = threading.Event()

    def run() -> None:
        try:
            for item in source:
                got.append(item)
                if until is not None and until(got):
                    break
        finally:
            done.set()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    done.wait(timeout_s)
    source.stop()
    thread.join(5.0)
    assert not thread.is_alive(), "source did not stop"
    source.close()
    return got


# ----------------------------------------------------------------------------- files


def test_file_lines_without_endings_and_blank_lines_skipped(tmp_path):
    path = tmp_path / "feed.nmea"
    path.write_bytes(b"one\r\ntwo\n\n   \nthree")   # CRLF, LF, blanks, no final newline
    before = time.time_ns() // 1_000_000
    with FileSource(path) as source:
        got = list(source)
        assert [line for line, _ in got] == ["one", "two", "three"]
        assert all(before <= t <= time.time_ns() // 1_000_000 for _, t in got)
        assert source.counters.lines == 3
        assert source.counters.bytes == path.stat().st_size
        assert source.counters.files == 1
        assert source.live is False


def test_bad_bytes_are_replaced_and_counted_not_raised(tmp_path):
    path = tmp_path / "dirty.nmea"
    path.write_bytes(b"good\n\xff\xfebad\xc3\n\x80\nfine\n")
    with FileSource(path) as source:
        lines = [line for line, _ in source]
        assert lines == ["good", "\ufffd\ufffdbad\ufffd", "\ufffd", "fine"]
        assert source.counters.decode_errors == 2


def test_directory_in_name_order_with_compressed_files(tmp_path):
    (tmp_path / "b").mkdir()
    (tmp_path / "a_first.txt").write_text("a1\na2\n")
    with gzip.open(tmp_path / "b" / "c.nmea.gz", "wt") as f:
        f.write("c1\nc2\n")
    with bz2.open(tmp_path / "b" / "d.nmea.bz2", "wt") as f:
        f.write("d1\n")
    (tmp_path / "e.txt").write_text("e1\n")
    (tmp_path / ".hidden").write_text("never\n")
    with open_source(str(tmp_path)) as source:
        assert [line for line, _ in source] == ["a1", "a2", "c1", "c2", "d1", "e1"]
        assert source.counters.files == 4


def test_a_broken_archive_is_counted_and_the_next_file_read(tmp_path):
    good = gzip.compress(b"x1\nx2\nx3\n" * 1000)
    (tmp_path / "1.gz").write_bytes(good[: len(good) // 2])     # truncated archive
    (tmp_path / "2.txt").write_text("after\n")
    with FileSource(tmp_path) as source:
        lines = [line for line, _ in source]
        assert lines[-1] == "after"
        assert source.counters.read_errors == 1


def test_missing_file_and_empty_directory_say_the_fix(tmp_path):
    with pytest.raises(SourceError, match="not found: check the path"):
        open_source(str(tmp_path / "nope.nmea"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="holds no input files"):
        open_source(f"file:{tmp_path / 'empty'}")
    with pytest.raises(SourceError, match="not found"):
        open_source(f"tail:{tmp_path / 'nope.log'}")


# ----------------------------------------------------------------------------- stdin


def test_stdin_reads_a_pipe_and_stops_promptly_while_it_is_quiet():
    read_fd, write_fd = os.pipe()
    with os.fdopen(read_fd, "rb", buffering=0) as r, os.fdopen(write_fd, "wb", buffering=0) as w:
        source = StdinSource(stream=r)
        w.write(b"l1\r\nl2\n")
        got = drain(source, until=lambda g: len(g) >= 2, timeout_s=5)
        assert [line for line, _ in got] == ["l1", "l2"]
        # a quiet pipe: stop() from another thread ends iteration within a poll
        source = StdinSource(stream=r)
        t0 = time.monotonic()
        threading.Timer(0.3, source.stop).start()
        assert drain(source, timeout_s=5) == []
        assert 0.25 < time.monotonic() - t0 < 2.0


def test_stdin_flushes_the_last_line_at_end_of_input():
    read_fd, write_fd = os.pipe()
    with os.fdopen(read_fd, "rb", buffering=0) as r:
        with os.fdopen(write_fd, "wb", buffering=0) as w:
            w.write(b"a\nb")
        with StdinSource(stream=r) as source:
            assert [line for line, _ in source] == ["a", "b"]
            assert source.live is True


# ----------------------------------------------------------------------------- tail


def test_tail_follows_appends_from_the_end_and_waits_for_whole_lines(tmp_path):
    path = tmp_path / "growing.log"
    path.write_text("old1\nold2\n")
    source = TailSource(path, poll_s=0.02)
    written: dict[str, int] = {}

    def writer() -> None:
        with path.open("a") as f:
            for i in range(5):
                time.sleep(0.05)
                f.write(f"new{i}\n")
                f.flush()
            f.write("hal")
            f.flush()
            time.sleep(0.1)
            written["f_ms"] = time.time_ns() // 1_000_000
            f.write("f\n")
            f.flush()

    thread = threading.Thread(target=writer)
    thread.start()
    got = drain(source, until=lambda g: len(g) >= 6, timeout_s=10)
    thread.join(5)
    assert [line for line, _ in got] == [f"new{i}" for i in range(5)] + ["half"]
    # the half-written line was not given out before its end was written
    assert got[5][1] >= written["f_ms"]


def test_tail_from_start_and_after_truncation(tmp_path):
    path = tmp_path / "rotating.log"
    path.write_text("a\nb\n")
    source = TailSource(path, from_start=True, poll_s=0.02)

    def rotate() -> None:
        time.sleep(0.2)
        path.write_text("c\n")            # truncated and rewritten
        time.sleep(0.2)
        os.replace(_write(tmp_path / "next.log", "d\ne\n"), path)   # replaced by another file

    thread = threading.Thread(target=rotate)
    thread.start()
    got = drain(source, until=lambda g: len(g) >= 5, timeout_s=10)
    thread.join(5)
    assert [line for line, _ in got] == ["a", "b", "c", "d", "e"]
    assert source.counters.files == 3


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_tail_refuses_compressed_and_directories(tmp_path):
    (tmp_path / "x.gz").write_bytes(gzip.compress(b"a\n"))
    with pytest.raises(SourceError, match="plain text"):
        TailSource(tmp_path / "x.gz")
    with pytest.raises(SourceError, match="directory"):
        TailSource(tmp_path)


# ----------------------------------------------------------------------------- replay


@pytest.fixture(scope="module")
def two_minutes(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("replay") / "two_minutes.nmea"
    lines = [line for _, line in simulate(MESSINA, ships=10, seed=3, start_ms=START_MS, duration_s=120)]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_replay_at_60x_takes_about_two_seconds(two_minutes):
    lines = two_minutes.read_text().splitlines()
    span_s = (tag_time_ms(lines[-1]) - tag_time_ms(lines[0])) / 1000.0
    assert 115 <= span_s <= 120
    source = ReplaySource(two_minutes, speed=60)     # paced by ingest.nmea.line_time_ms
    t0 = time.monotonic()
    got = drain(source, timeout_s=20)
    elapsed = time.monotonic() - t0
    assert [line for line, _ in got] == lines
    assert span_s / 60 * 0.85 <= elapsed <= span_s / 60 * 1.6 + 0.3, elapsed
    # lines are released at their own pace: halfway through the file's time, about halfway through the run
    mid_time = tag_time_ms(lines[0]) + span_s * 500
    first_after_mid = next(i for i, line in enumerate(lines) if tag_time_ms(line) >= mid_time)
    released_s = (got[first_after_mid][1] - got[0][1]) / 1000.0
    assert abs(released_s - span_s / 120) < 0.4, released_s


def test_replay_at_speed_0_is_as_fast_as_possible(two_minutes):
    source = ReplaySource(two_minutes, speed=0, time_of=tag_time_ms)
    t0 = time.monotonic()
    got = drain(source, timeout_s=20)
    assert len(got) == len(two_minutes.read_text().splitlines())
    assert time.monotonic() - t0 < 1.0


def test_replay_sends_untimed_lines_after_the_previous_and_survives_a_bad_time_of(tmp_path):
    path = tmp_path / "mixed.nmea"
    path.write_text(
        "\\c:1700000000*00\\first\nno time\n\\c:1700000001*00\\second\nboom\n\\c:1700000001*00\\third\n"
    )

    def fussy(line: str) -> int | None:
        if line == "boom":
            raise ValueError("a decoder bug")
        return tag_time_ms(line)

    source = ReplaySource(path, speed=2, time_of=fussy)
    got = drain(source, timeout_s=10)
    assert [line.rpartition("\\")[2] for line, _ in got] == ["first", "no time", "second", "boom", "third"]
    t = [ms for _, ms in got]
    assert t[1] - t[0] < 100                 # untimed: straight after "first"
    assert 400 <= t[2] - t[0] <= 800         # one second of file time at 2x
    assert t[4] - t[2] < 100


def test_replay_stops_promptly_during_a_long_wait(tmp_path):
    path = tmp_path / "gap.nmea"
    path.write_text("\\c:1700000000*00\\a\n\\c:1700003600*00\\b\n")   # an hour apart, at real time
    source = open_source(f"replay:{path}?speed=1", time_of=tag_time_ms)
    threading.Timer(0.3, source.stop).start()
    t0 = time.monotonic()
    got = drain(source, timeout_s=10)
    assert [line[-1] for line, _ in got] == ["a"]
    assert time.monotonic() - t0 < 2.0


# ----------------------------------------------------------------------------- specs


def test_open_source_forms(tmp_path):
    path = tmp_path / "f.nmea"
    path.write_text("x\n")
    for spec in (str(path), f"file:{path}", f"file://{path}"):
        with open_source(spec) as s:
            assert isinstance(s, FileSource) and [line for line, _ in s] == ["x"]
    with open_source("-") as s:
        assert isinstance(s, StdinSource)
    with open_source(f"tail:{path}?from_start=1&poll_s=0.05") as s:
        assert isinstance(s, TailSource) and s.from_start and s.poll_s == 0.05
    with open_source(f"replay:{path}?speed=60", speed=5) as s:
        assert isinstance(s, ReplaySource) and s.speed == 60    # the spec wins over the options
    with open_source(f"replay:{path}", speed=5) as s:
        assert s.speed == 5
    # one set of options serves every kind: those of other kinds are ignored
    ingest_options = {"reconnect_min_s": 0.1, "reconnect_max_s": 2.0, "silence_timeout_s": 3.0, "speed": 2.0}
    with open_source("tcp://127.0.0.1:9?silence_timeout_s=7", **ingest_options) as s:
        assert isinstance(s, TcpSource)
        assert (s.host, s.port, s.reconnect_min_s, s.reconnect_max_s, s.silence_timeout_s) == (
            "127.0.0.1", 9, 0.1, 2.0, 7.0)
    with open_source("udp://127.0.0.1:0", **ingest_options) as s:
        assert isinstance(s, UdpSource) and s.address[1] > 0
    with open_source(str(path), **ingest_options) as s:
        assert isinstance(s, FileSource)


@pytest.mark.parametrize(
    ("spec", "options", "message"),
    [
        ("", {}, "non-empty"),
        ("sim:messina", {}, "pipeline"),
        ("http://example.org/feed", {}, "unknown scheme 'http'"),
        ("tcp://localhost", {}, "HOST:PORT"),
        ("tcp://localhost:99999", {}, "HOST:PORT"),
        ("udp://:5000", {}, "HOST:PORT"),
        ("tcp://127.0.0.1:5000?speedd=2", {}, "unknown option"),
        ("tcp://127.0.0.1:5000?speed=2", {}, "does not apply to tcp"),
        ("replay:x.nmea?speed=fast", {}, "not a number"),
        ("-", {"sped": 3}, "unknown option"),
        ("tcp://127.0.0.1:5000", {"reconnect_min_s": 5, "reconnect_max_s": 1}, "reconnect_max_s"),
    ],
)
def test_bad_specs_say_what_to_write(spec, options, message):
    with pytest.raises(InputError, match=re.escape(message)):
        open_source(spec, **options)


def test_a_file_path_with_a_question_mark_is_still_a_file(tmp_path):
    path = tmp_path / "odd?name.txt"
    path.write_text("y\n")
    with open_source(str(path)) as s:
        assert [line for line, _ in s] == ["y"]


def test_replay_of_a_missing_file_raises_source_error(tmp_path):
    with pytest.raises(SourceError, match="not found"):
        open_source(f"replay:{tmp_path / 'nope'}?speed=0")
