"""The pipeline end to end: real and simulated AIS -> snapshots -> engine -> SQLite + Parquet.

DECI is recomputed here from the stored per-ship rows with a plain loop per
ship (an implementation of docs/method.md §1-2 written in this file), and the
live worker fed a file in time order must write exactly what the backfill
of the same file writes. The tests that take ``new_store_url`` run twice: on
SQLite and on a real PostgreSQL server (tests.pgserver).
"""

from __future__ import annotations

import math
import os
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import sqlalchemy as sa

from ingest.simulate import nmea_checksum, simulate
from service.backfill import backfill
from service.live import LiveWorker
from service.pipeline import Pipeline
from service.settings import load_settings
from service.store import Store
from tests.conftest import ais_corpus
from tests.pgserver import new_store_url, postgres_url  # noqa: F401

C = (2 * math.pi * math.e) ** 2
SOLENT_BBOX = [-1.60, 50.50, -0.70, 50.95]
SOCAL_BBOX = [-121.5, 32.0, -117.0, 34.6]
MESSINA_BBOX = [15.45, 37.90, 15.80, 38.35]


def write_config(tmp: Path, *, default_length_m: float = 0.0, areas: str | None = None,
                 database_url: str | None = None) -> Path:
    areas = areas or textwrap.dedent(f"""
        [[areas]]
        name = "solent"
        bbox = {SOLENT_BBOX}
        timezone = "Europe/London"

        [[areas]]
        name = "socal"
        bbox = {SOCAL_BBOX}
        timezone = "America/Los_Angeles"

        [[areas]]
        name = "messina"
        bbox = {MESSINA_BBOX}
        timezone = "Europe/Rome"
        coord_mode = "local"
    """)
    path = tmp / "deci.toml"
    path.write_text(
        textwrap.dedent(f"""
            [snapshot]
            default_length_m = {default_length_m}
            [store]
            data_dir = "{tmp / 'var'}"
            database_url = "{database_url or f"sqlite:///{tmp / 'var' / 'deci.sqlite'}"}"
        """) + areas,
        encoding="utf-8",
    )
    return path


def loop_deci(x: np.ndarray, y: np.ndarray, r: np.ndarray) -> float:
    """DECI of one snapshot, one point at a time (docs/method.md §1-2)."""
    total = 0.0
    for i in range(len(x)):
        if r[i] <= 0:
            continue
        near = [j for j in range(len(x)) if math.hypot(x[j] - x[i], y[j] - y[i]) <= r[i]]
        k = len(near)
        if k < 2:
            continue
        cov = np.cov(np.vstack([x[near], y[near]]), ddof=1)
        arg = (cov[0, 0] + cov[1, 1]) ** 2 if k == 2 else max(float(np.linalg.det(cov)), 0.0)
        h = 0.5 * math.log1p(C * arg)
        total += 1.0 / h if h > 0 else 0.0
    return total / len(x)


MINUTES_QUERY = "SELECT area, minute, deci, ln_deci, n_ships, n_moving, coord_mode FROM minutes ORDER BY area, minute"


def sql_minutes(db: Path | str) -> pd.DataFrame:
    """The minutes table of a SQLite file (``Path``) or of any store URL (``str``)."""
    if isinstance(db, str):
        engine = sa.create_engine(db)
        try:
            with engine.connect() as conn:
                return pd.read_sql_query(sa.text(MINUTES_QUERY), conn)
        finally:
            engine.dispose()
    with sqlite3.connect(db) as con:
        return pd.read_sql_query(MINUTES_QUERY, con)


def sql_rows(url: str, query: str) -> list[tuple]:
    engine = sa.create_engine(url)
    try:
        with engine.begin() as conn:
            result = conn.execute(sa.text(query))
            return [tuple(r) for r in result] if result.returns_rows else []
    finally:
        engine.dispose()


def check_store_against_loop(tmp: Path, settings, area: str, *, rel: float = 1e-9) -> pd.DataFrame:
    with Store.open(data_dir=settings.store.data_dir, database_url=settings.store.database_url,
                    area_timezones={a.name: a.timezone for a in settings.areas}) as store:
        sql = store.read_minutes(area, source="sql")
        parquet = store.read_minutes(area, source="parquet")
        ships = store.read_ships(area, start=sql["minute"].min(), end=sql["minute"].max() + pd.Timedelta(minutes=1))
    assert len(sql) > 0
    pd.testing.assert_frame_equal(sql.reset_index(drop=True), parquet.reset_index(drop=True), check_like=True)
    by_minute = dict(tuple(ships.groupby("minute")))
    for row in sql.itertuples(index=False):
        snap = by_minute[row.minute]
        assert len(snap) == row.n_ships
        assert int((snap["radius_deg"] > 0).sum()) == row.n_moving
        expected = loop_deci(snap["x_deg"].to_numpy(), snap["y_deg"].to_numpy(), snap["radius_deg"].to_numpy())
        assert row.deci == pytest.approx(expected, rel=rel, abs=0.0)
        assert row.ln_deci == pytest.approx(math.log(expected) if expected > 0 else 0.0, rel=1e-12, abs=1e-12)
    return sql


def test_stonesoup_solent_backfill_sql_equals_parquet_equals_independent_deci(tmp_path: Path, new_store_url) -> None:  # noqa: F811 - the fixture imported above
    csv = ais_corpus("stonesoup_solent") / "SolentAIS_20160112_130211.csv"
    settings = load_settings(write_config(tmp_path, default_length_m=100.0, database_url=new_store_url(tmp_path)))
    report = backfill(settings, [str(csv)], area_names=["solent"], progress=False)
    raw = pd.read_csv(csv)
    assert report.rows == len(raw)
    sql = check_store_against_loop(tmp_path, settings, "solent")
    # Ship counts per minute, independently: distinct MMSIs per minute inside the bbox.
    t = pd.to_datetime(raw["Time"], utc=True).dt.floor("min")
    inside = raw["Longitude_degrees"].between(SOLENT_BBOX[0], SOLENT_BBOX[2]) & raw["Latitude_degrees"].between(
        SOLENT_BBOX[1], SOLENT_BBOX[3])
    expected = raw[inside].assign(minute=t[inside]).groupby("minute")["MMSI"].nunique()
    got = sql.set_index("minute")["n_ships"]
    assert got.index.tolist() == expected.index.tolist()
    assert got.tolist() == expected.tolist()
    assert sql["n_moving"].sum() > 0 and (sql["deci"] > 0).any()


def test_simpleais_backfill_lengths_from_type5(tmp_path: Path, new_store_url) -> None:  # noqa: F811 - the fixture imported above
    log = ais_corpus("simpleais") / "sample.ais"
    settings = load_settings(write_config(tmp_path, database_url=new_store_url(tmp_path)))
    backfill(settings, [str(log)], area_names=["socal"], progress=False)
    sql = check_store_against_loop(tmp_path, settings, "socal")
    assert len(sql) >= 7
    # Without a default length only ships with a type 5 static report can move (r > 0).
    with Store.open(data_dir=settings.store.data_dir, database_url=settings.store.database_url,
                    area_timezones={"socal": "America/Los_Angeles"}) as store:
        ships = store.read_ships("socal", start=sql["minute"].min(), end=sql["minute"].max() + pd.Timedelta(minutes=1))
    moving = ships[ships["radius_deg"] > 0]
    assert len(moving) > 0
    assert moving["length_m"].notna().all() and (moving["length_m"] > 0).all()


def live_replay(settings, path: Path, *, drain_every: int = 97, name: str | None = None,
                stop_after: int | None = None) -> LiveWorker:
    """Feed ``path`` line by line to a live worker; ``stop_after`` lines stops it as a signal would."""
    pipeline = Pipeline.open(settings)
    published: list[tuple[str, object]] = []
    worker = LiveWorker(pipeline, name or f"replay:{path.name}",
                        publish=lambda a, row: published.append((a, row["minute"])), drain_every=drain_every)
    stop = threading.Event()

    def lines():
        with path.open(encoding="utf-8", errors="replace") as fh:
            for n, line in enumerate(fh, 1):
                yield line.rstrip("\n"), 0
                if stop_after is not None and n >= stop_after:
                    stop.set()

    worker.run(lines(), stop=stop)
    pipeline.store.close()
    worker.published = published  # type: ignore[attr-defined]
    return worker


def test_live_replay_of_simpleais_equals_backfill(tmp_path: Path, new_store_url) -> None:  # noqa: F811 - the fixture imported above
    log = ais_corpus("simpleais") / "sample.ais"
    batch_dir, live_dir = tmp_path / "batch", tmp_path / "live"
    batch_dir.mkdir()
    live_dir.mkdir()
    batch_url, live_url = new_store_url(batch_dir), new_store_url(live_dir)
    batch = load_settings(write_config(batch_dir, database_url=batch_url))
    live = load_settings(write_config(live_dir, database_url=live_url))
    backfill(batch, [str(log)], progress=False)
    worker = live_replay(live, log)
    a = sql_minutes(batch_url)
    b = sql_minutes(live_url)
    assert len(a) >= 7
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    # each minute published once, in order
    assert [m for _, m in worker.published] == sorted(m for _, m in worker.published)
    assert len(worker.published) == len(b)


def test_live_equals_backfill_on_simulated_traffic_and_restart_continues(tmp_path: Path, new_store_url) -> None:  # noqa: F811 - the fixture imported above
    start_ms = 1_514_764_800_000  # 2018-01-01T00:00Z
    lines = [line for _, line in simulate(MESSINA_BBOX, ships=25, seed=7, start_ms=start_ms, duration_s=20 * 60,
                                          duplicates=0.05, garbage=0.01)]
    feed = tmp_path / "sim.nmea"
    feed.write_text("\n".join(lines) + "\n", encoding="utf-8")
    batch_dir, live_dir = tmp_path / "batch", tmp_path / "live"
    batch_dir.mkdir()
    live_dir.mkdir()
    batch_url, live_url = new_store_url(batch_dir), new_store_url(live_dir)
    backfill(load_settings(write_config(batch_dir, database_url=batch_url)), [str(feed)], progress=False)
    expected = sql_minutes(batch_url)
    assert len(expected) >= 19 and (expected["coord_mode"] == "local").all()

    # Live, stopped after the first half and restarted on the whole file: continues, recomputes nothing.
    settings = load_settings(write_config(live_dir, database_url=live_url))
    first = live_replay(settings, feed, name="replay:feed", stop_after=len(lines) // 2)
    done = sql_minutes(live_url)
    assert 0 < len(done) < len(expected)
    second = live_replay(settings, feed, name="replay:feed")
    assert second.status.before_checkpoint > 0
    assert [m for _, m in second.published][0] > [m for _, m in first.published][-1]
    got = sql_minutes(live_url)
    pd.testing.assert_frame_equal(expected, got, check_exact=True)


def test_backfill_twice_gives_the_same_rows(tmp_path: Path, new_store_url) -> None:  # noqa: F811 - the fixture imported above
    csv = ais_corpus("stonesoup_solent") / "SolentAIS_20160112_130211.csv"
    url = new_store_url(tmp_path)
    settings = load_settings(write_config(tmp_path, default_length_m=100.0, database_url=url))
    backfill(settings, [str(csv)], progress=False)
    first = sql_minutes(url)
    ships_before = sql_rows(url, "SELECT count(*), sum(deci) FROM ships")
    assert ships_before[0][0] > 0
    sql_rows(url, "DELETE FROM runs")  # forget the checkpoint: the month is computed and written again
    again = backfill(settings, [str(csv)], progress=False)
    assert again.months == 1
    pd.testing.assert_frame_equal(first, sql_minutes(url), check_exact=True)
    assert sql_rows(url, "SELECT count(*), sum(deci) FROM ships") == ships_before
    skipped = backfill(settings, [str(csv)], progress=False)
    assert skipped.months == 0 and skipped.months_skipped == 1


def test_deci_backfill_command_with_time_bounds_and_area(tmp_path: Path) -> None:
    csv = ais_corpus("stonesoup_solent") / "SolentAIS_20160112_130211.csv"
    cfg = write_config(tmp_path, default_length_m=100.0)
    summary = tmp_path / "summary.json"
    result = subprocess.run(
        [sys.executable, "-m", "service", "backfill", "--config", str(cfg), str(csv), "--area", "solent",
         "--from", "2016-01-12T13:30", "--to", "2016-01-12T13:40:00+00:00", "--summary", str(summary)],
        capture_output=True, text=True, timeout=120, check=False,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])},
    )
    assert result.returncode == 0, result.stderr
    minutes = sql_minutes(tmp_path / "var" / "deci.sqlite")
    assert minutes["minute"].tolist()[0].startswith("2016-01-12 13:30")
    assert minutes["minute"].tolist()[-1].startswith("2016-01-12 13:39")
    assert len(minutes) == 10 and set(minutes["area"]) == {"solent"}
    assert '"minutes": 10' in summary.read_text(encoding="utf-8")
    bad = subprocess.run(
        [sys.executable, "-m", "service", "backfill", "--config", str(cfg), str(csv), "--area", "atlantis"],
        capture_output=True, text=True, timeout=120, check=False,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])},
    )
    assert bad.returncode == 2 and "unknown area(s) atlantis; configured: messina, socal, solent" in bad.stderr


def test_logs_of_two_stations_count_each_report_once_and_a_readme_is_skipped(tmp_path: Path) -> None:
    log = ais_corpus("simpleais") / "sample.ais"
    one, two = tmp_path / "one", tmp_path / "two"
    one.mkdir()
    two.mkdir()
    logs = two / "logs"
    logs.mkdir()
    lines = log.read_text(encoding="utf-8", errors="replace").splitlines()
    (logs / "a.ais").write_text("\n".join(lines) + "\n", encoding="utf-8")
    # the same reports heard by a second station 50 ms later
    later = []
    for line in lines:
        stamp, _, rest = line.partition(" ")
        later.append(f"{float(stamp) + 0.05:.3f} {rest}" if rest else line)
    (logs / "b.ais").write_text("\n".join(later) + "\n", encoding="utf-8")
    (logs / "README.md").write_text("# Station logs\nTwo receivers, one day.\n", encoding="utf-8")
    backfill(load_settings(write_config(one)), [str(log)], area_names=["socal"], progress=False)
    report = backfill(load_settings(write_config(two)), [str(logs)], area_names=["socal"], progress=False)
    assert report.skipped == [str(logs / "README.md")] and report.files == 2
    a = sql_minutes(one / "var" / "deci.sqlite")
    b = sql_minutes(two / "var" / "deci.sqlite")
    pd.testing.assert_frame_equal(a, b, check_exact=True)


def test_a_report_stamped_in_the_future_is_rejected_and_closes_nothing(tmp_path: Path) -> None:
    start_ms = 1_514_764_800_000
    lines = [line for _, line in simulate(MESSINA_BBOX, ships=10, seed=5, start_ms=start_ms, duration_s=5 * 60)]
    tag_body, _, rest = lines[100][1:].partition("\\")
    new_tag = tag_body.split("*")[0].replace("c:1514764", "c:9914764", 1)  # a clock far in the future
    assert new_tag != tag_body.split("*")[0]
    fixed = f"\\{new_tag}*{nmea_checksum(new_tag):02X}\\{rest}"
    feed = tmp_path / "feed.nmea"
    feed.write_text("\n".join(lines[:100] + [fixed] + lines[100:]) + "\n", encoding="utf-8")
    settings = load_settings(write_config(tmp_path))
    worker = live_replay(settings, feed)
    assert worker.status.rejected.get("future_time") == 1
    assert worker.status.late == 0
    assert worker.status.minutes_closed <= 6


def test_a_restart_that_re_sends_part_of_a_closed_minute_keeps_its_counters(tmp_path: Path) -> None:
    start_ms = 1_514_764_800_000
    lines = [line for _, line in simulate(MESSINA_BBOX, ships=15, seed=9, start_ms=start_ms, duration_s=10 * 60)]
    feed = tmp_path / "feed.nmea"
    feed.write_text("\n".join(lines) + "\n", encoding="utf-8")
    resent = tmp_path / "resent.nmea"  # the feed comes back mid-way through an already closed minute
    resent.write_text("\n".join(lines[int(len(lines) * 0.3):]) + "\n", encoding="utf-8")
    settings = load_settings(write_config(tmp_path))
    db = tmp_path / "var" / "deci.sqlite"
    q = "SELECT minute, messages, positions, statics, duplicates, rejected FROM ingest_stats ORDER BY minute"
    live_replay(settings, feed, name="tcp://feed", stop_after=int(len(lines) * 0.6))
    with sqlite3.connect(db) as con:
        before = con.execute(q).fetchall()
        last = con.execute("SELECT max(minute) FROM minutes").fetchone()[0]
    second = live_replay(settings, resent, name="tcp://feed")
    assert second.status.before_checkpoint > 0
    with sqlite3.connect(db) as con:
        after = con.execute(q).fetchall()
    closed = [r for r in before if r[0] <= last]
    assert len(closed) >= 3
    assert [r for r in after if r[0] <= last] == closed


ALERT_ROWS = ("SELECT id, area, rule, state, opened_minute, closed_minute, peak_minute, peak_ln_deci, "
              "peak_percentile, top FROM alerts ORDER BY id")
EVENT_ROWS = "SELECT seq, event_id, alert_id, area, type, minute, data FROM alert_events ORDER BY seq"


def expected_episodes(minutes: pd.DataFrame, threshold: float, for_n: int, clear_n: int) -> list[tuple]:
    """(opened, closed or None, peak ln_deci) of docs/method.md §10 over every minute, unstored ones below."""
    stored = dict(zip(minutes["minute"], minutes["ln_deci"], strict=True))
    t = pd.date_range(minutes["minute"].min(), minutes["minute"].max(), freq="60s")
    out, run, episode, below = [], [], None, 0
    for m in t:
        above = m in stored and stored[m] > threshold
        if episode is None:
            run = [*run, m] if above else []
            if len(run) == for_n:
                episode = [run[0], None, max(stored[x] for x in run), run[-1]]
        elif above:
            below, episode[2], episode[3] = 0, max(episode[2], stored[m]), m
        else:
            below += 1
            if below == clear_n:
                episode[1] = episode[3] + pd.Timedelta(minutes=clear_n)
                out.append(tuple(episode[:3]))
                episode, run, below = None, [], 0
    if episode is not None:
        out.append(tuple(episode[:3]))
    return out


def test_live_and_backfill_find_the_same_alert_episodes_and_a_restart_loses_or_repeats_none(
    tmp_path: Path, new_store_url  # noqa: F811 - the fixture imported above
) -> None:
    start_ms = 1_514_764_800_000  # 2018-01-01T00:00Z
    lines = [line for _, line in simulate(MESSINA_BBOX, ships=25, seed=11, start_ms=start_ms, duration_s=40 * 60)]
    feed = tmp_path / "sim.nmea"
    feed.write_text("\n".join(lines) + "\n", encoding="utf-8")
    dirs = {name: tmp_path / name for name in ("probe", "batch", "live")}
    for d in dirs.values():
        d.mkdir()
    # The threshold: the median stored ln DECI of the same traffic, so that the rule opens and closes.
    probe_url = new_store_url(dirs["probe"])
    backfill(load_settings(write_config(dirs["probe"], database_url=probe_url)), [str(feed)], progress=False)
    probe = sql_minutes(probe_url)
    probe = probe[probe["area"] == "messina"].assign(minute=lambda f: f["minute"].map(utc))
    threshold = float(np.median(probe["ln_deci"]))
    rule = textwrap.dedent(f"""
        [[alerts.rules]]
        name = "busy"
        area = "messina"
        above_ln_deci = {threshold!r}
        for_minutes = 2
        clear_minutes = 2
        cooldown_minutes = 0
    """)

    def settings_of(name: str, url: str):
        path = write_config(dirs[name], database_url=url)
        path.write_text(path.read_text(encoding="utf-8") + rule, encoding="utf-8")
        return load_settings(path)

    batch_url, live_url = new_store_url(dirs["batch"]), new_store_url(dirs["live"])
    report = backfill(settings_of("batch", batch_url), [str(feed)], progress=False)
    live = settings_of("live", live_url)
    live_replay(live, feed, name="replay:feed", stop_after=len(lines) // 2)  # stopped mid-run, then restarted
    live_replay(live, feed, name="replay:feed")

    batch_alerts, live_alerts = sql_rows(batch_url, ALERT_ROWS), sql_rows(live_url, ALERT_ROWS)
    batch_events, live_events = sql_rows(batch_url, EVENT_ROWS), sql_rows(live_url, EVENT_ROWS)
    assert batch_alerts == live_alerts and batch_events == live_events
    assert report.alert_events == len(batch_events) > 0
    assert len({e[1] for e in live_events}) == len(live_events)  # no state change twice

    want = expected_episodes(probe, threshold, for_n=2, clear_n=2)
    end = probe["minute"].max()
    got = sorted((utc(a[4]), None if a[5] is None else utc(a[5]), a[7]) for a in batch_alerts)
    # an episode still open when the feed ended has no close in the store; the brute force's last one neither
    assert len(want) > 0
    assert [(o, c if c is not None and c <= end else None, p) for o, c, p in got] == [
        (o, c if c is not None and c <= end else None, p) for o, c, p in want]


def utc(value) -> pd.Timestamp:
    """A stored time (SQLite text or a PostgreSQL datetime) as a UTC Timestamp."""
    t = pd.Timestamp(value)
    return t.tz_localize("UTC") if t.tzinfo is None else t.tz_convert("UTC")


def test_a_feed_that_goes_quiet_after_a_burst_has_its_minutes_closed_without_a_next_line(tmp_path: Path) -> None:
    """deci ingest's worker (a look at most every 0.25 s) closes what a burst allows while the source is silent."""
    from service.live import LIVE_DRAIN_MIN_S

    start_ms = 1_514_764_800_000  # 2018-01-01T00:00Z
    timed = list(simulate(MESSINA_BBOX, ships=25, seed=7, start_ms=start_ms, duration_s=8 * 60))
    lines = [line for _, line in timed]
    # a minute closes once the feed's newest report is 5 s (ingest.lateness_s) past its end
    horizon_ms = (max(t for t, _ in timed) - 5_000) // 60_000 * 60_000
    first_ms = min(t for t, _ in timed) // 60_000 * 60_000
    expected = [pd.Timestamp(m, unit="ms", tz="UTC") for m in range(first_ms, horizon_ms, 60_000)]
    assert len(expected) >= 6
    settings = load_settings(write_config(tmp_path))
    pipeline = Pipeline.open(settings, area_names=["messina"])
    published: list[pd.Timestamp] = []
    worker = LiveWorker(pipeline, "quiet-feed", publish=lambda a, row: published.append(pd.Timestamp(row["minute"])),
                        drain_min_s=LIVE_DRAIN_MIN_S)
    quiet, release = threading.Event(), threading.Event()

    def source():
        yield from ((line, None) for line in lines)  # fewer than drain_every lines after the last look
        quiet.set()
        release.wait(30.0)  # silent, as a feed between two bursts: bounded

    runner = threading.Thread(target=worker.run, args=(source(),), kwargs={"idle_flush_s": 1.0})
    runner.start()
    try:
        assert quiet.wait(60.0)
        deadline = time.monotonic() + 10.0
        while len(published) < len(expected) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert published == expected  # closed, stored and published while no line came
        assert len(sql_minutes(tmp_path / "var" / "deci.sqlite")) == len(expected)
    finally:
        release.set()
        runner.join(60.0)
        pipeline.store.close()
    assert not runner.is_alive()
