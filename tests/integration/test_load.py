"""The service under load on loopback: a real ``deci serve`` and a real ``deci ingest`` on one SQLite store.

50 keep-alive HTTP clients mix every GET endpoint, 20 SSE subscribers (half of
them reconnecting with Last-Event-ID) and 3 WebSocket subscribers follow the
feed, while the worker ingests 2,000 lines a second over TCP. The bounded run
(20 s) is in the default suite; the five-minute one runs with ``--run-slow``
(or ``make load``). The figures are checked against what the driver observed
outside the service: the lines it sent, the minutes it saw appear in the
SQLite file (read with ``sqlite3``), ``/proc`` of the server process.
"""

from __future__ import annotations

import pytest

from tests.load.clients import KINDS, FeedLog
from tests.load.driver import (
    DELIVERY_GRACE_S,
    FD_SLACK,
    RSS_GROWTH_MAX,
    LoadConfig,
    LoadReport,
    feed_problems,
    problems,
    run_load,
    summary,
)


def _check(report: LoadReport, *, judge_rss: bool = True) -> None:
    cfg = report.config
    print(summary(report))
    found = problems(report)
    if not judge_rss:
        found = [p for p in found if not p.startswith("server RSS grew")]
    assert found == []
    # the same figures, asserted one by one where a failure reads better
    statuses = [s for c in report.mix.statuses.values() for s in c]
    assert statuses and set(statuses) == {200}
    assert not report.mix.errors
    assert {label.split(" (")[0] for label in report.mix.statuses} == set(KINDS)
    assert {"minutes (range)", "minutes (cursor)"} <= set(report.mix.statuses)
    answered = sum(sum(c.values()) for c in report.mix.statuses.values())
    assert report.server_statuses.get("200", 0) >= answered  # the server counted at least what the clients got
    assert not any(s.startswith("5") for s in report.server_statuses)
    assert report.rate_main >= 0.95 * cfg.rate_per_s
    assert report.worker["lines"] == report.lines_sent
    assert report.worker["minutes_closed"] == report.live_minutes > 0
    sse = [f for f in report.feeds if f.name.startswith("sse")]
    ws = [f for f in report.feeds if f.name.startswith("ws")]
    assert len(sse) == cfg.sse and len(ws) == cfg.ws
    assert all(len(f.events) >= 3 for f in report.feeds)
    assert sum(len(f.connections) == 2 for f in sse) == cfg.sse // 2  # the reconnecting half
    main = [s for s in report.samples if s.phase == "main"]
    half = len(main) // 2
    rss = [s.server.rss_kib for s in main]
    if judge_rss:
        assert sum(rss[half:]) / len(rss[half:]) <= (1 + RSS_GROWTH_MAX) * sum(rss[:half]) / half
    assert report.after.fds <= report.baseline.fds + FD_SLACK
    assert report.after_fds.get("socket", 0) <= report.baseline_fds.get("socket", 0)
    assert max(s.feed_clients for s in main) == cfg.sse + cfg.ws
    assert report.after_feed_clients == 0


@pytest.mark.slow  # 20 s of load and its set-up: with the five-minute run in make load and make test-all
def test_load_bounded(tmp_path):
    """Every criterion of the load run, the server's memory trend included (second half's mean RSS
    within 10 % of the first's); the five-minute run (``--run-slow``, ``make load``) and the soak
    (``make soak``) judge it over longer."""
    _check(run_load(LoadConfig(duration_s=20.0, warmup_s=3.0, sample_every_s=1.0), folder=tmp_path))


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_load_five_minutes(tmp_path):
    _check(run_load(LoadConfig(duration_s=300.0, warmup_s=10.0, sample_every_s=2.0), folder=tmp_path))


STORED = [f"2026-03-01T12:0{k}:00+00:00" for k in range(8)]
APPEARED = {m: 100.0 + k for k, m in enumerate(STORED)}
DECI = {m: 0.1 * k for k, m in enumerate(STORED)}


def _log(ids: list[str], opened: float = 101.5, closed: float = 108.0 + DELIVERY_GRACE_S) -> FeedLog:
    log = FeedLog("sse-x", connections=[(opened, closed)])
    log.events = [(m, DECI[m], APPEARED[m] + 0.5) for m in ids]
    return log


def test_feed_check_accepts_a_complete_feed():
    # connected at 101.5: the newest stored then was 12:01; every later one came, in order, once
    assert feed_problems(_log(STORED[1:]), STORED, APPEARED, DECI) == []


def test_feed_check_accepts_a_first_event_stored_soon_after_connecting():
    # the request reached the server's handler at 103.2 (under load): 12:03 was the newest then, so 12:02
    # (stored 0.5 s after the connection opened) is rightly never sent
    assert feed_problems(_log(STORED[3:]), STORED, APPEARED, DECI) == []


@pytest.mark.parametrize(
    ("ids", "what"),
    [
        (STORED[1:4] + STORED[5:], "missing between"),           # a gap
        (STORED[1:5] + STORED[4:], "out of order or repeated"),  # a duplicate
        (STORED[1:3] + STORED[4:2:-1] + STORED[5:], "out of order"),
        (STORED, "older than the newest"),                       # 12:00 first, though 12:01 was stored when it connected
        (STORED[6:], "never received"),                          # 12:02-12:05 stored after it connected, long before 12:06
        (STORED[1:6], "never received"),                         # left at 12:07 + grace, saw up to 12:05
    ],
)
def test_feed_check_finds_each_fault(ids, what):
    found = feed_problems(_log(ids), STORED, APPEARED, DECI)
    assert any(what in p for p in found), found


def test_feed_check_compares_values_with_the_store():
    log = _log(STORED[1:])
    log.events[2] = (log.events[2][0], log.events[2][1] + 1e-9, log.events[2][2])
    assert any("deci differs" in p for p in feed_problems(log, STORED, APPEARED, DECI))
