"""The single-area report page: what DECI is, the period's alert episodes, a partial period, one day of data,
the daily chart over the whole month with gaps.

A real SQLite store in tmp_path written through ``Store.write``; alerts through the store's
``record_alert_changes``. Expected values are recomputed here with pandas from the rows the test wrote.
"""

from __future__ import annotations

import csv
import html
import json
import math
import re
from datetime import datetime

import matplotlib.dates as mdates
import numpy as np
import pandas as pd
import pytest

from service import reports
from service.risk.alerts import Episode
from service.settings import load_settings
from service.store import open_store
from tests import config_files

AREA = "messina"
TZ = "Europe/Rome"
FEB = reports.Period.month("2016-02")
FEB_START = pd.Timestamp("2016-01-31T23:00Z")  # 2016-02-01 00:00 CET
FEB_END = pd.Timestamp("2016-02-29T23:00Z")


def minutes_at(times: pd.DatetimeIndex, seed: int = 1, area: str = AREA) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    deci = rng.lognormal(1.0, 0.5, len(times))
    n_ships = rng.integers(2, 30, len(times))
    return pd.DataFrame(
        {
            "area": area,
            "minute": pd.DatetimeIndex(times).tz_convert("UTC"),
            "deci": deci,
            "ln_deci": np.log(deci),
            "n_ships": n_ships.astype(np.int64),
            "n_moving": (n_ships // 2).astype(np.int64),
            "n_no_length": 0,
            "n_no_interval": 0,
            "coord_mode": "degrees",
        }
    )


def ms(text: str) -> int:
    return int(pd.Timestamp(text).value // 1_000_000)


TOP = (
    {"mmsi": 247000001, "share": 0.62, "deci": 5.0e3, "k": 3, "neighbours": [247000002, 247000003],
     "nearest_m": 85.4, "sog_knots": 0.5, "length_m": 180.0},
    {"mmsi": 247000002, "share": 0.31, "deci": 2.5e3, "k": 2, "neighbours": [247000001],
     "nearest_m": 85.4, "sog_knots": 12.0, "length_m": None},
    {"mmsi": 247000003, "share": 0.05, "deci": 4.0e2, "k": 2, "neighbours": [247000001],
     "nearest_m": 120.0, "sog_knots": 8.0, "length_m": 30.0},
)

EPISODES = [
    # closed inside February
    Episode(AREA, "high-any", "closed", ms("2016-02-03T10:15Z"), ms("2016-02-03T10:40Z"), ms("2016-02-03T10:20Z"),
            9.5, 99.7, TOP),
    # opened in January, closed on 1 February (local): overlaps February
    Episode(AREA, "elevated", "closed", ms("2016-01-31T22:30Z"), ms("2016-01-31T23:20Z"), ms("2016-01-31T22:50Z"),
            6.25, 93.0, TOP[:1]),
    # still open
    Episode(AREA, "elevated", "open", ms("2016-02-28T07:00Z"), None, ms("2016-02-28T07:04Z"), 7.0, None, ()),
    # closed before February: not in the report
    Episode(AREA, "elevated", "closed", ms("2016-01-20T07:00Z"), ms("2016-01-20T08:00Z"), ms("2016-01-20T07:10Z"),
            7.0, 95.0, ()),
    # opened after February (local): not in the report
    Episode(AREA, "elevated", "closed", ms("2016-02-29T23:10Z"), ms("2016-03-01T00:00Z"), ms("2016-02-29T23:20Z"),
            7.0, 95.0, ()),
    # another area
    Episode("solent", "high-any", "closed", ms("2016-02-10T07:00Z"), ms("2016-02-10T08:00Z"), ms("2016-02-10T07:10Z"),
            7.0, 95.0, ()),
]


@pytest.fixture
def settings(tmp_path):
    areas = [{"name": AREA, "bbox": config_files.MESSINA_BBOX, "timezone": TZ}, config_files.SOLENT]
    return load_settings(config_files.write_config(tmp_path, areas))


def write(settings, minutes: pd.DataFrame, episodes=()) -> None:
    with open_store(settings) as store:
        store.write(minutes)
        if episodes:
            store.record_alert_changes(list(episodes), [], [], {})


def html_text(page: str) -> str:
    return html.unescape(re.sub(r"<[^>]+>", " ", re.sub(r"<svg.*?</svg>", " ", page, flags=re.S)))


@pytest.fixture
def month_store(settings):
    """February with gaps (days 5 and 17 to 19 missing) and the alert episodes above."""
    t = pd.date_range(FEB_START, FEB_END, freq="7min", inclusive="left")
    local_day = t.tz_convert(TZ).day
    t = t[~np.isin(local_day, [5, 17, 18, 19])]
    minutes = minutes_at(t)
    write(settings, minutes, EPISODES)
    return settings, minutes


def test_alert_episodes_of_the_month_in_json_csv_and_html(month_store, tmp_path):
    settings, _ = month_store
    out = tmp_path / "out"
    summary = reports.write_report(reports.data_from_aggregates(settings, AREA, FEB), out)

    # independent: the episodes of this area that overlap [Feb start, Feb end), oldest first
    expected = sorted(
        (ep for ep in EPISODES if ep.area == AREA and ep.opened_minute_ms < FEB_END.value // 10**6
         and (ep.closed_minute_ms is None or ep.closed_minute_ms >= FEB_START.value // 10**6)),
        key=lambda ep: ep.opened_minute_ms,
    )
    assert len(expected) == 3
    got = summary["alerts"]
    assert [a["id"] for a in got] == [ep.id for ep in expected]
    for a, ep in zip(got, expected, strict=True):
        assert a["rule"] == ep.rule and a["state"] == ep.state
        assert pd.Timestamp(a["opened_minute"]).value // 10**6 == ep.opened_minute_ms
        assert pd.Timestamp(a["peak_minute"]).value // 10**6 == ep.peak_minute_ms
        assert a["peak_ln_deci"] == ep.peak_ln_deci and a["peak_percentile"] == ep.peak_percentile
        if ep.closed_minute_ms is None:
            assert a["closed_minute"] is None and a["duration_minutes"] is None
        else:
            assert a["duration_minutes"] == (ep.closed_minute_ms - ep.opened_minute_ms) // 60_000
        assert [t["mmsi"] for t in a["top"]] == [t["mmsi"] for t in ep.top]
    # in words: 62 % + 31 % = 93 % >= 90 %: the first two ships, each with share, speed and nearest ship
    words = got[1]["contributors"]
    assert words.startswith("2 ships carry 93 % of the peak minute's DECI")
    assert "MMSI 247000001 (62 %, 0.5 kn, 180 m long, 2 ships within its search radius, nearest ship 85 m away)" in words
    assert "MMSI 247000002 (31 %, 12.0 kn, 1 ship within its search radius" in words
    assert "247000003" not in words
    assert got[2]["contributors"] == "No contributing ship was recorded for the peak minute."

    assert json.loads((out / "report.json").read_text())["alerts"] == json.loads(json.dumps(got))
    rows = list(csv.DictReader((out / "report.csv").read_text().splitlines()))
    alert_rows = [r for r in rows if r["section"] == "alerts"]
    assert {r["key"] for r in alert_rows} == {ep.id for ep in expected}
    peak = {r["key"]: float(r["value"]) for r in alert_rows if r["sub"] == "peak_ln_deci"}
    assert peak == {ep.id: ep.peak_ln_deci for ep in expected}
    tops = {r["key"]: r["value"] for r in alert_rows if r["sub"] == "top_mmsi"}
    assert tops[expected[1].id] == "247000001 247000002 247000003"

    page = (out / "report.html").read_text()
    section = page[page.index("<h2>Alert episodes</h2>"):page.index("<h2>Busiest and quietest</h2>")]
    text = html_text(section)
    for ep in expected:   # opened on the area's wall clock, independently formatted
        local = pd.Timestamp(ep.opened_minute_ms, unit="ms", tz="UTC").tz_convert(TZ)
        assert local.strftime("%Y-%m-%d %H:%M %Z") in text
    assert "still open" in text and "99.7" in text and words in text
    assert section.count("<tr>") == 1 + len(expected)


def test_the_page_says_what_deci_is_and_cites_the_thesis_once(month_store, tmp_path):
    settings, _ = month_store
    out = tmp_path / "out"
    reports.write_report(reports.data_from_aggregates(settings, AREA, FEB), out)
    page = (out / "report.html").read_text()
    body = page[page.index("</h1>"):]
    lead = re.search(r"<p[^>]*>(.*?)</p>", body, flags=re.S)
    assert lead is not None and 'class="lead"' in lead.group(0)   # the first paragraph after the title
    sentences = [s for s in re.split(r"(?<=[.;])\s+(?=[A-Z])", html_text(lead.group(1)).strip()) if s]
    assert len(sentences) == 2
    assert "compact" in sentences[0] and "closer" in sentences[0] and "speed and size" in sentences[0]
    assert "risk" in sentences[0]
    assert "ln DECI" in sentences[1] and "natural logarithm" in sentences[1]
    assert html_text(page).lower().count("thesis") == 1
    headings = re.findall(r"<h[1-6][^>]*>(.*?)</h[1-6]>", page, flags=re.S)
    assert headings and not [h for h in headings if re.search(r"Table \d|Figure \d", h)]


def test_a_partial_month_shows_a_banner_with_its_minutes(month_store, tmp_path):
    settings, minutes = month_store
    out = tmp_path / "out"
    reports.write_report(reports.data_from_aggregates(settings, AREA, FEB), out)
    page = (out / "report.html").read_text()
    n = int(((minutes["minute"] >= FEB_START) & (minutes["minute"] < FEB_END)).sum())
    assert re.search(r"<p class='banner' role='status' id='partial'>partial: " + f"{n:,} of 41,760 minutes", page)
    days = minutes["minute"].dt.tz_convert(TZ).dt.strftime("%Y-%m-%d").nunique()
    assert f"on {days} of 29 days" in page


def test_a_fully_covered_month_has_no_banner():
    t = pd.date_range("2016-02-01", "2016-03-01", freq="1min", tz="UTC", inclusive="left")
    data = reports.data_from_rows(minutes_at(t), area="x", timezone="UTC", period=FEB)
    summary = reports.summarise(data)
    assert summary["partial"] is False and summary["total"]["minutes"] == 41_760
    assert reports.partial_banner(summary) == ""


def test_one_day_of_data_is_not_both_the_busiest_and_the_quietest(settings, tmp_path):
    t = pd.date_range("2016-02-10T07:00Z", periods=74, freq="1min")   # 08:00 to 09:13 CET
    minutes = minutes_at(t)
    write(settings, minutes)
    out = tmp_path / "out"
    summary = reports.write_report(reports.data_from_aggregates(settings, AREA, FEB), out)
    assert [d["date"] for d in summary["busiest_days"]] == ["2016-02-10"]
    assert summary["quietest_days"] == []
    hours_busy = {h["hour"] for h in summary["busiest_hours"]}
    hours_quiet = {h["hour"] for h in summary["quietest_hours"]}
    # two local hours (8 and 9): the one of higher mean is the busiest, the other the quietest
    local = minutes.assign(hour=minutes["minute"].dt.tz_convert(TZ).dt.hour).groupby("hour")["ln_deci"].mean()
    assert hours_busy == {int(local.idxmax())} and hours_quiet == {int(local.idxmin())}
    page = (out / "report.html").read_text()
    assert "partial: 74 of 41,760 minutes" in page
    busy = page[page.index("<h2>Busiest and quietest</h2>"):page.index("<h2>Ships</h2>")]
    assert busy.count("2016-02-10") == 1
    assert "there is no quietest day" in busy


def test_busiest_and_quietest_never_share_a_day():
    rng = np.random.default_rng(3)
    for n_days in range(1, 9):
        t = pd.date_range("2016-02-01", periods=n_days * 24, freq="1h", tz="UTC")
        frame = minutes_at(t, seed=n_days)
        frame["ln_deci"] = rng.normal(size=len(frame))
        s = reports.summarise(reports.data_from_rows(frame, area="x", timezone="UTC", period=FEB))
        busy = [d["date"] for d in s["busiest_days"]]
        quiet = [d["date"] for d in s["quietest_days"]]
        assert not set(busy) & set(quiet)
        assert len(busy) == min(3, math.ceil(n_days / 2)) and len(quiet) == min(3, n_days - len(busy))
        means = frame.groupby(frame["minute"].dt.strftime("%Y-%m-%d"))["ln_deci"].mean()
        assert busy[0] == means.idxmax()
        if quiet:
            assert quiet[0] == means.idxmin()


def test_the_daily_chart_spans_the_whole_month_with_missing_days_as_gaps(month_store):
    settings, minutes = month_store
    summary = reports.summarise(reports.data_from_aggregates(settings, AREA, FEB))
    assert summary["missing_days"] == ["2016-02-05", "2016-02-17", "2016-02-18", "2016-02-19"]
    fig = reports.chart_daily(summary)
    ax = next(a for a in fig.axes if a.get_ylabel() == reports.LN_LABEL)
    lo, hi = ax.get_xlim()
    assert lo == pytest.approx(mdates.date2num(datetime(2016, 2, 1))) and hi == pytest.approx(mdates.date2num(datetime(2016, 3, 1)))
    daily = next(line for line in ax.get_lines() if line.get_label() == "daily mean ln DECI")
    y = np.asarray(daily.get_ydata(), dtype=float)
    assert len(y) == 29
    assert [i + 1 for i in np.flatnonzero(np.isnan(y))] == [5, 17, 18, 19]
    local = minutes["minute"].dt.tz_convert(TZ)
    expected_day3 = minutes.loc[local.dt.day == 3, "ln_deci"].mean()
    assert y[2] == pytest.approx(expected_day3, rel=1e-12)
    hourly = next(line for line in ax.get_lines() if line.get_label().startswith("ln DECI at the first minute"))
    x = mdates.date2num(hourly.get_xdata())
    hy = np.asarray(hourly.get_ydata(), dtype=float)
    gaps = np.flatnonzero(np.isnan(hy))
    # one break inside each run of missing days: 4-6 February and 16-20 February
    assert len(gaps) == 2
    assert all(mdates.num2date(x[i]).day in (5, 17, 18, 19) for i in gaps)


@pytest.mark.parametrize("name", ["service.reports", "service.reports_areas"])
def test_examples_pass(name):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.NORMALIZE_WHITESPACE, report=True)
    assert result.attempted > 0 and result.failed == 0


def test_the_api_path_lists_the_same_alert_episodes(month_store):
    from starlette.testclient import TestClient

    from service.api.app import create_app

    settings, _ = month_store
    with TestClient(create_app(settings), client=("127.0.0.1", 40000)) as client:
        via_api = reports.summarise(reports.data_from_api(client, AREA, FEB, settings=settings))
    from_store = reports.summarise(reports.data_from_store(settings, AREA, FEB))
    assert via_api["alerts"] == from_store["alerts"]
    assert len(via_api["alerts"]) == 3
