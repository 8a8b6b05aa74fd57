"""Data-quality truth and /metrics counting, end to end on real files and simulated feeds.

* Per minute the stores hold ``n_no_length`` / ``n_no_interval`` beside
  ``n_ships``; they are checked here against the stored per-ship rows and,
  for the Solent sample (a positions-only export: no ship has a length),
  against the distinct MMSIs per minute counted from the CSV with pandas.
* A run whose moving ships mostly have no length warns once, with what it
  means and the two fixes; with ``snapshot.default_length_m`` it does not.
* A position report with heading 360 keeps its ship in its minute.
* After a live replay every ingest counter of :mod:`service.metrics` equals
  the ``SUM`` of the ``ingest_stats`` rows of that source (the worker rewrites
  the last hour's rows on every close; the counters must not add them again).
"""

from __future__ import annotations

import json
import logging
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ingest.simulate import simulate
from service import metrics
from service.backfill import backfill
from service.settings import load_settings
from service.store import Store
from tests.integration.test_pipeline import MESSINA_BBOX, SOLENT_BBOX, live_replay, write_config
from tests.unit.test_nmea import payload, sentence, tag

SOLENT_CSV = "SolentAIS_20160112_130211.csv"


def stored(settings, area: str) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    with Store.open(data_dir=settings.store.data_dir, database_url=settings.store.database_url,
                    area_timezones={a.name: a.timezone for a in settings.areas}) as store:
        sql = store.read_minutes(area)
        parquet = store.read_minutes(area, source="parquet")
        ships = store.read_ships(area)
    return sql, parquet, ships


def check_counts_against_ships(sql: pd.DataFrame, parquet: pd.DataFrame, ships: pd.DataFrame) -> None:
    pd.testing.assert_frame_equal(sql, parquet, check_like=True)
    per = ships.groupby("minute").agg(
        n=("mmsi", "size"),
        no_length=("length_m", lambda s: int((s.isna() | (s <= 0)).sum())),
        no_interval=("interval_s", lambda s: int((s.isna() | (s <= 0)).sum())),
    )
    got = sql.set_index("minute")
    assert got.index.tolist() == per.index.tolist()
    assert got["n_ships"].tolist() == per["n"].tolist()
    assert got["n_no_length"].tolist() == per["no_length"].tolist()
    assert got["n_no_interval"].tolist() == per["no_interval"].tolist()


def test_solent_without_a_default_length_warns_and_stores_every_ship_without_length(
        tmp_path: Path, shared_ais, caplog) -> None:
    csv = shared_ais("stonesoup_solent") / SOLENT_CSV
    settings = load_settings(write_config(tmp_path))
    with caplog.at_level(logging.WARNING, logger="deci.backfill"):
        report = backfill(settings, [str(csv)], area_names=["solent"], progress=False)
    sql, parquet, ships = stored(settings, "solent")
    check_counts_against_ships(sql, parquet, ships)
    # independently, from the CSV: distinct MMSIs per minute inside the box, none of them with a length
    raw = pd.read_csv(csv)
    t = pd.to_datetime(raw["Time"], utc=True).dt.floor("min")
    inside = raw["Longitude_degrees"].between(SOLENT_BBOX[0], SOLENT_BBOX[2]) & raw["Latitude_degrees"].between(
        SOLENT_BBOX[1], SOLENT_BBOX[3])
    per_minute = raw[inside].assign(minute=t[inside]).groupby("minute")["MMSI"].nunique()
    assert sql["n_ships"].tolist() == per_minute.tolist()
    assert (sql["n_no_length"] == sql["n_ships"]).all() and sql["n_ships"].sum() > 0
    assert (sql["n_moving"] == 0).all()  # every radius is 0: the silent zeros the warning is about
    # the summary carries the counts; moving = SOG > 0 in the stored ship rows
    moving = int((ships["sog_knots"] > 0).sum())
    assert moving > 0
    assert (report.ship_minutes, report.no_length) == (int(per_minute.sum()), int(per_minute.sum()))
    assert (report.moving_ship_minutes, report.moving_no_length) == (moving, moving)
    assert report.no_interval == int(sql["n_no_interval"].sum())
    warning = report.length_warning
    assert warning is not None
    for words in ("no ship length", "radius is 0", "type 5/24", "length column", "snapshot.default_length_m"):
        assert words in warning
    logged = [r.getMessage() for r in caplog.records if "no ship length" in r.getMessage()]
    assert logged == [warning]  # once


def test_solent_with_a_default_length_of_50_m_does_not_warn(tmp_path: Path, shared_ais, caplog) -> None:
    csv = shared_ais("stonesoup_solent") / SOLENT_CSV
    settings = load_settings(write_config(tmp_path, default_length_m=50.0))
    with caplog.at_level(logging.WARNING, logger="deci.backfill"):
        report = backfill(settings, [str(csv)], area_names=["solent"], progress=False)
    sql, parquet, ships = stored(settings, "solent")
    check_counts_against_ships(sql, parquet, ships)
    assert (sql["n_no_length"] == 0).all() and (ships["length_m"] == 50.0).all()
    assert report.length_warning is None and report.no_length == 0 and report.moving_no_length == 0
    assert report.moving_ship_minutes > 0 and sql["n_moving"].sum() > 0
    assert not [r for r in caplog.records if "no ship length" in r.getMessage()]


def test_a_heading_of_360_keeps_the_ship_in_its_minute_and_counts_a_field_warning(tmp_path: Path) -> None:
    t0 = 1_514_764_800  # 2018-01-01T00:00Z
    ships = {211000001: (15.60, 38.10), 211000002: (15.601, 38.101), 211000003: (15.602, 38.10)}
    lines = []
    for k in range(3):  # three reports each, 10 s apart, in one minute
        for mmsi, (lon, lat) in ships.items():
            heading = 360 if mmsi == 211000002 else 90
            data, fill = payload({"type": 1, "mmsi": mmsi, "lat": lat, "lon": lon + k * 1e-4, "speed": 8.0,
                                  "course": 90.0, "heading": heading, "status": 0})
            lines.append(tag(f"c:{t0 + 10 * k}") + sentence(data, fill))
    feed = tmp_path / "heading.nmea"
    feed.write_text("\n".join(lines) + "\n", encoding="utf-8")
    settings = load_settings(write_config(tmp_path, default_length_m=50.0))
    report = backfill(settings, [str(feed)], area_names=["messina"], progress=False)
    assert report.rejected == {} and report.field_warnings == {"heading_out_of_range": 3}
    sql, _, stored_ships = stored(settings, "messina")
    assert sql["n_ships"].tolist() == [3]
    assert sorted(stored_ships["mmsi"]) == sorted(ships)
    with sqlite3.connect(tmp_path / "var" / "deci.sqlite") as con:
        rows = con.execute("SELECT rejected, rejects_json, warnings_json FROM ingest_stats").fetchall()
    assert rows == [(0, "{}", json.dumps({"heading_out_of_range": 3}))]


def simulated_feed(tmp_path: Path, *, minutes: int, statics: bool = True, seed: int = 3) -> tuple[Path, int]:
    start_ms = 1_514_764_800_000
    lines = [line for _, line in simulate(MESSINA_BBOX, ships=20, seed=seed, start_ms=start_ms,
                                          duration_s=minutes * 60, duplicates=0.05, garbage=0.01)]
    if not statics:  # single-fragment messages only, no type 24 ("H"): no type 5 or 24, no ship has a length
        lines = [ln for ln in lines if "!AIVDM,1,1," in ln and ln.split("!AIVDM,1,1,", 1)[1].split(",")[1][:1] != "H"]
    feed = tmp_path / "sim.nmea"
    feed.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return feed, len(lines)


def sample(name: str, labels: dict[str, str]) -> float:
    value = metrics.REGISTRY.get_sample_value(name, labels)
    return 0.0 if value is None else value


def test_metrics_equal_the_stored_ingest_stats_after_a_live_replay(tmp_path: Path) -> None:
    feed, n_lines = simulated_feed(tmp_path, minutes=25)
    settings = load_settings(write_config(tmp_path))
    source = f"replay:metrics-{tmp_path.name}"
    reasons = ("bad_checksum", "not_ais", "malformed_sentence", "orphan_fragment", "late", "decode_error")
    rejects_before = {r: sample("deci_ingest_rejects_total", {"reason": r}) for r in reasons}
    minutes_before = sample("deci_minutes_computed_total", {"area": "messina"})
    worker = live_replay(settings, feed, name=source, drain_every=53)
    assert worker.status.minutes_closed >= 20  # many closes: each rewrote the last hour's rows
    with sqlite3.connect(tmp_path / "var" / "deci.sqlite") as con:
        messages, positions, late = con.execute(
            "SELECT SUM(messages), SUM(positions), SUM(late) FROM ingest_stats WHERE source = ?", (source,)).fetchone()
        by_reason: dict[str, int] = {}
        for (text,) in con.execute("SELECT rejects_json FROM ingest_stats WHERE source = ?", (source,)):
            for k, v in json.loads(text).items():
                by_reason[k] = by_reason.get(k, 0) + v
        n_minutes = con.execute("SELECT COUNT(*) FROM minutes WHERE area = 'messina'").fetchone()[0]
    assert messages > 500 and positions > 500
    assert sample("deci_ingest_messages_total", {"source": source}) == messages
    assert sample("deci_ingest_positions_total", {"source": source}) == positions
    assert sample("deci_minutes_computed_total", {"area": "messina"}) - minutes_before == n_minutes
    if late:
        by_reason["late"] = by_reason.get("late", 0) + late
    assert sum(by_reason.values()) > 0  # the simulated garbage is rejected
    for reason in reasons:
        got = sample("deci_ingest_rejects_total", {"reason": reason}) - rejects_before[reason]
        assert got == by_reason.get(reason, 0), reason
    # lines are not messages: a two-fragment static is two lines and one message
    assert n_lines >= messages


def test_the_live_worker_warns_once_when_moving_ships_have_no_length(tmp_path: Path, caplog) -> None:
    feed, _ = simulated_feed(tmp_path, minutes=20, statics=False)
    settings = load_settings(write_config(tmp_path))
    with caplog.at_level(logging.WARNING, logger="deci.live"):
        worker = live_replay(settings, feed, name="replay:nostatics")
    cov = worker.status.length_coverage
    assert cov.moving > 0 and cov.moving_no_length > 0.2 * cov.moving  # type 19 reports carry a few lengths
    warning = worker.status.length_warning
    assert warning is not None and "snapshot.default_length_m" in warning and "radius is 0" in warning
    assert len([r for r in caplog.records if "no ship length" in r.getMessage()]) == 1
    assert len([r for r in caplog.records if "data_quality:replay:nostatics is degraded" in r.getMessage()]) == 1
    with sqlite3.connect(tmp_path / "var" / "deci.sqlite") as con:
        moving, no_length = con.execute(
            "SELECT COUNT(*), SUM(length_m IS NULL) FROM ships WHERE sog_knots > 0").fetchone()
        n, n_no_length = con.execute("SELECT SUM(n_ships), SUM(n_no_length) FROM minutes").fetchone()
        rows_no_length = con.execute("SELECT COUNT(*) FROM ships WHERE length_m IS NULL").fetchone()[0]
    assert no_length > 0.2 * moving and n_no_length == rows_no_length and n > n_no_length > 0


@pytest.mark.parametrize("default_length_m", [0.0, 50.0])
def test_the_live_worker_with_statics_or_a_default_length_does_not_warn(tmp_path: Path, default_length_m) -> None:
    feed, _ = simulated_feed(tmp_path, minutes=20, statics=default_length_m == 0.0)
    settings = load_settings(write_config(tmp_path, default_length_m=default_length_m))
    worker = live_replay(settings, feed, name=f"replay:lengths-{default_length_m:g}")
    cov = worker.status.length_coverage
    assert cov.moving > 0 and cov.share_no_length is not None and cov.share_no_length <= 0.2
    assert worker.status.length_warning is None
    assert np.isfinite(cov.share_no_length)


def test_deci_backfill_prints_the_counts_and_the_warning(tmp_path: Path, shared_ais) -> None:
    csv = shared_ais("stonesoup_solent") / SOLENT_CSV
    cfg = write_config(tmp_path)
    summary = tmp_path / "summary.json"
    result = subprocess.run(
        [sys.executable, "-m", "service", "backfill", "--config", str(cfg), str(csv), "--area", "solent",
         "--from", "2016-01-12T13:30", "--to", "2016-01-12T13:40", "--summary", str(summary), "--no-progress"],
        capture_output=True, text=True, timeout=120, check=False,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])},
    )
    assert result.returncode == 0, result.stderr
    with sqlite3.connect(tmp_path / "var" / "deci.sqlite") as con:
        n_ships, n_no_length = con.execute("SELECT SUM(n_ships), SUM(n_no_length) FROM minutes").fetchone()
    assert n_ships == n_no_length > 0
    assert f"ships without length {n_no_length:,} of {n_ships:,} ship-minutes" in result.stderr
    warning_lines = [ln for ln in result.stderr.splitlines() if ln.startswith("backfill: WARNING:")]
    assert len(warning_lines) == 1 and "snapshot.default_length_m" in warning_lines[0]
    data = json.loads(summary.read_text(encoding="utf-8"))
    assert (data["ship_minutes"], data["no_length"]) == (n_ships, n_no_length)
    assert data["length_warning"] in warning_lines[0]
