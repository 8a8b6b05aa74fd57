"""The report job's numbers and files (service.reports), on a real store in tmp_path.

Expected numbers are recomputed here from the rows the test wrote, with plain
numpy and hand-derived local times (Europe/Rome is UTC+1 all through January
to March 2016, before the 27 March switch), not with the report's code.
"""

from __future__ import annotations

import csv
import json
from datetime import UTC, datetime

import numpy as np
import pandas as pd
import pytest

from ingest.errors import InputError
from service import reports
from service.settings import load_settings
from service.store import open_store
from tests import config_files

AREA = "messina"
TZ = "Europe/Rome"
FEB_START = pd.Timestamp("2016-01-31T23:00Z")   # 2016-02-01 00:00 CET
FEB_END = pd.Timestamp("2016-02-29T23:00Z")     # 2016-03-01 00:00 CET


def make_minutes(seed: int = 7, start: str = "2015-11-20", end: str = "2016-03-05") -> pd.DataFrame:
    """Per-minute rows with gaps, a daily cycle and some DECI = 0 minutes (ln_deci 0)."""
    rng = np.random.default_rng(seed)
    t = pd.date_range(start, end, freq="1min", tz="UTC", inclusive="left")
    t = t[rng.random(len(t)) < 0.25]
    hour = t.hour.to_numpy()
    deci = rng.lognormal(0.5 + 0.4 * np.sin(hour / 24 * 2 * np.pi), 0.3, len(t))
    deci[rng.random(len(t)) < 0.05] = 0.0
    ln = np.zeros_like(deci)
    np.log(deci, out=ln, where=deci > 0)
    n_ships = rng.integers(1, 45, len(t))
    return pd.DataFrame(
        {
            "area": AREA,
            "minute": t,
            "deci": deci,
            "ln_deci": ln,
            "n_ships": n_ships.astype(np.int64),
            "n_moving": (n_ships // 3).astype(np.int64),
            "n_no_length": (n_ships // 4).astype(np.int64),
            "n_no_interval": (n_ships // 6).astype(np.int64),
            "coord_mode": "degrees",
        }
    )


def make_ships(minutes: pd.DataFrame, seed: int = 3) -> pd.DataFrame:
    """Three ship rows at every 40th minute, MMSIs drawn from a pool of 60."""
    rng = np.random.default_rng(seed)
    sel = minutes.iloc[::40]
    n = len(sel) * 3
    pool = 200_000_000 + np.arange(60)
    mmsi = np.concatenate([rng.choice(pool, 3, replace=False) for _ in range(len(sel))])
    lon = rng.uniform(15.5, 15.7, n)
    lat = rng.uniform(38.0, 38.3, n)
    return pd.DataFrame(
        {
            "area": AREA,
            "minute": np.repeat(sel["minute"].to_numpy(), 3),
            "mmsi": mmsi.astype(np.int64),
            "lon": lon,
            "lat": lat,
            "x_deg": lon,
            "y_deg": lat,
            "sog_knots": rng.uniform(0, 20, n),
            "ship_class": "A",
            "length_m": rng.uniform(20, 200, n),
            "interval_s": np.full(n, 10.0),
            "d_min_deg": rng.uniform(0.001, 0.01, n),
            "radius_deg": rng.uniform(0, 0.05, n),
            "k": rng.integers(1, 4, n).astype(np.int64),
            "entropy": rng.uniform(0.1, 2, n),
            "deci": rng.uniform(0.5, 10, n),
        }
    ).assign(minute=lambda f: pd.to_datetime(f["minute"], utc=True))


def make_stats() -> pd.DataFrame:
    rows = [
        ("replay:a.nmea", "2016-02-03T10:00Z", 100, 80, 10, 5, 1, 4, {"bad_checksum": 3, "not_ais": 1}),
        ("replay:a.nmea", "2016-02-20T10:00Z", 50, 40, 5, 2, 0, 3, {"bad_checksum": 1, "bad_mmsi": 2}),
        ("replay:b.nmea", "2016-02-29T22:59Z", 10, 9, 1, 0, 0, 0, {}),
        ("replay:a.nmea", "2016-01-31T22:59Z", 999, 999, 0, 0, 0, 7, {"bad_time": 7}),  # January in Rome
    ]
    cols = ["source", "minute", "messages", "positions", "statics", "duplicates", "late", "rejected", "rejects_json"]
    frame = pd.DataFrame(rows, columns=cols)
    frame["minute"] = pd.to_datetime(frame["minute"], utc=True)
    return frame


@pytest.fixture
def settings(tmp_path):
    areas = [{"name": AREA, "bbox": config_files.MESSINA_BBOX, "timezone": TZ},
             {"name": "empty", "bbox": [10.0, 40.0, 11.0, 41.0]}]
    return load_settings(config_files.write_config(tmp_path, areas))


@pytest.fixture
def filled(settings):
    minutes = make_minutes()
    ships = make_ships(minutes)
    stats = make_stats()
    with open_store(settings) as store:
        store.write(minutes, ships, stats)
    return settings, minutes, ships, stats


def feb(frame: pd.DataFrame) -> pd.DataFrame:
    return frame[(frame["minute"] >= FEB_START) & (frame["minute"] < FEB_END)]


# --------------------------------------------------------------------------- periods


def test_periods_months_years_and_previous():
    assert reports.Period.month("2016-02").months == ["2016-02"]
    assert reports.Period.year(2016).months == [f"2016-{m:02d}" for m in range(1, 13)]
    assert reports.Period.month("2016-01").comparison_months() == ["2015-10", "2015-11", "2015-12"]
    now = datetime(2026, 3, 1, 0, 30, tzinfo=UTC)
    # In Rome it is already 1 March (previous: February); in Los Angeles still 28 February.
    assert reports.Period.previous_month(now, "Europe/Rome").label == "2026-02"
    assert reports.Period.previous_month(now, "America/Los_Angeles").label == "2026-01"
    assert reports.Period.previous_month(datetime(2026, 1, 5, tzinfo=UTC), "UTC").label == "2025-12"
    for bad in ("2016-13", "16-01", "2016/01", ""):
        with pytest.raises(InputError, match="YYYY-MM"):
            reports.Period.month(bad)
    with pytest.raises(InputError, match="--year"):
        reports.Period.year("16")


def test_month_bounds_follow_the_area_time_zone():
    assert reports.month_start_utc("2016-02", TZ) == datetime(2016, 1, 31, 23, tzinfo=UTC)
    assert reports.month_start_utc("2016-04", TZ) == datetime(2016, 3, 31, 22, tzinfo=UTC)  # CEST
    assert reports.Period.month("2016-02").utc_bounds("UTC") == (
        datetime(2016, 2, 1, tzinfo=UTC),
        datetime(2016, 3, 1, tzinfo=UTC),
    )
    assert len(reports.Period.month("2016-02").dates()) == 29


# --------------------------------------------------------------------------- numbers


def test_aggregate_minutes_by_hand():
    minutes = pd.DataFrame(
        {
            "minute": pd.to_datetime(
                ["2016-01-31T22:59Z", "2016-01-31T23:00Z", "2016-01-31T23:05Z", "2016-02-01T09:30Z", "2016-02-01T09:10Z"],
                utc=True,
            ),
            "ln_deci": [5.0, 1.0, 3.0, -2.0, 0.5],
            "n_ships": [9, 2, 4, 7, 8],
        }
    )
    monthly, hourly, points = reports.aggregate_minutes(minutes, TZ)
    assert monthly.to_dict("records") == [
        {"month": "2016-01", "max": 5.0, "min": 5.0, "mean": 5.0, "minutes": 1},
        {"month": "2016-02", "max": 3.0, "min": -2.0, "mean": pytest.approx((1 + 3 - 2 + 0.5) / 4), "minutes": 4},
    ]
    feb_hours = hourly[hourly["month"] == "2016-02"].set_index("hour")
    assert feb_hours.loc[0, "mean"] == pytest.approx(2.0) and feb_hours.loc[0, "minutes"] == 2
    assert feb_hours.loc[10, "mean"] == pytest.approx(-0.75)
    # Figure 22: the first minute of each local hour (09:10 UTC, not 09:30 UTC, for 10:00 CET).
    p = points[points["date"] == "2016-02-01"].set_index("hour")
    assert p.loc[0, "ln_deci"] == 1.0 and p.loc[0, "n_ships"] == 2
    assert p.loc[10, "ln_deci"] == 0.5 and p.loc[10, "n_ships"] == 8


def test_summary_from_the_store_matches_an_independent_computation(filled):
    settings, minutes, ships, _ = filled
    s = reports.summarise(reports.data_from_store(settings, AREA, reports.Period.month("2016-02")))
    f = feb(minutes)
    ln = f["ln_deci"].to_numpy()
    assert s["table10"] == [
        {"month": "2016-02", "max": ln.max(), "min": ln.min(), "mean": pytest.approx(ln.mean(), rel=1e-12),
         "minutes": len(f)}
    ]
    assert s["total"]["minutes_in_period"] == 29 * 1440
    assert s["total"]["coverage"] == pytest.approx(len(f) / (29 * 1440))
    assert s["total"]["ln_of_mean_deci"] == pytest.approx(np.log(f["deci"].mean()))

    local_hour = (f["minute"].dt.hour.to_numpy() + 1) % 24          # CET = UTC+1 in February
    expected = {h: ln[local_hour == h].mean() for h in range(24)}
    got = {row["hour"]: row["mean"] for row in s["hour_of_day"]}
    assert got.keys() == expected.keys()
    for h in range(24):
        assert got[h] == pytest.approx(expected[h], rel=1e-12)
    busiest = max(expected, key=expected.get)
    quietest = min(expected, key=expected.get)
    assert s["busiest_hours"][0]["hour"] == busiest
    assert s["quietest_hours"][0]["hour"] == quietest
    assert [r["mean"] for r in s["busiest_hours"]] == sorted((r["mean"] for r in s["busiest_hours"]), reverse=True)

    local_date = (f["minute"] + pd.Timedelta(hours=1)).dt.strftime("%Y-%m-%d").to_numpy()
    day_means = {d: ln[local_date == d].mean() for d in np.unique(local_date)}
    assert s["busiest_days"][0]["date"] == max(day_means, key=day_means.get)
    assert s["quietest_days"][0]["date"] == min(day_means, key=day_means.get)
    assert len(s["daily"]) == len(day_means)

    # Figure 22 over the month: one point per (local date, hour) present, at the first minute.
    key = pd.Series(local_date) + "T" + pd.Series(local_hour).astype(str)
    assert len(s["hour_points"]) == key.nunique()
    first = f.iloc[0]
    assert s["hour_points"][0]["ln_deci"] == first["ln_deci"]
    assert s["hour_points"][0]["n_ships"] == first["n_ships"]

    assert s["ships"]["mean_n_ships"] == pytest.approx(f["n_ships"].mean())
    assert s["ships"]["max_n_ships"] == f["n_ships"].max()
    assert s["ships"]["distinct_mmsi"] == feb(ships)["mmsi"].nunique()
    assert s["ships"]["ship_minutes"] == f["n_ships"].sum()
    assert s["ships"]["n_no_length_ship_minutes"] == f["n_no_length"].sum() > 0
    assert s["ships"]["n_no_interval_ship_minutes"] == f["n_no_interval"].sum() > 0
    assert s["hour_of_day_by_month"].keys() == {"2015-11", "2015-12", "2016-01", "2016-02"}


def test_ingest_figures_sum_the_period_only(filled):
    settings = filled[0]
    s = reports.summarise(reports.data_from_store(settings, AREA, reports.Period.month("2016-02")))
    assert s["ingest"]["messages"] == 160 and s["ingest"]["positions"] == 129
    assert s["ingest"]["duplicates"] == 7 and s["ingest"]["rejected"] == 7
    assert s["ingest"]["rejects_by_reason"] == {"bad_checksum": 4, "bad_mmsi": 2, "not_ais": 1}
    assert s["ingest"]["reject_rate"] == pytest.approx(7 / 160)
    assert s["ingest"]["sources"] == ["replay:a.nmea", "replay:b.nmea"]


def test_sql_aggregates_parquet_and_sql_rows_give_the_same_report(filled):
    settings = filled[0]
    period = reports.Period.month("2016-02")
    a = reports.summarise(reports.data_from_aggregates(settings, AREA, period))
    b = reports.summarise(reports.data_from_store(settings, AREA, period))
    c = reports.summarise(reports.data_from_store(settings, AREA, period, source="parquet"))
    assert_same_report(a, b)
    assert_same_report(b, c)


def assert_same_report(a, b, path="report"):
    """Equal structure, equal ints and strings, floats equal to 1e-12 (summation order differs)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), (path, set(a) ^ set(b))
        for k in a:
            assert_same_report(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), (path, len(a), len(b))
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_report(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert b == pytest.approx(a, rel=1e-12, abs=1e-12), path
    else:
        assert a == b, path


def test_year_report_has_a_table10_row_per_month(filled):
    settings, minutes, _, _ = filled
    s = reports.summarise(reports.data_from_aggregates(settings, AREA, reports.Period.year(2016)))
    assert [r["month"] for r in s["table10"]] == ["2016-01", "2016-02", "2016-03"]
    y = minutes[(minutes["minute"] >= pd.Timestamp("2015-12-31T23:00Z"))]
    assert s["total"]["minutes"] == len(y)
    assert sum(r["minutes"] for r in s["table10"]) == len(y)
    assert s["total"]["mean"] == pytest.approx(y["ln_deci"].mean(), rel=1e-12)


# --------------------------------------------------------------------------- files


def test_report_files_are_complete_idempotent_and_self_contained(filled, tmp_path):
    settings = filled[0]
    out = tmp_path / "out"
    data = reports.data_from_aggregates(settings, AREA, reports.Period.month("2016-02"))
    summary = reports.write_report(data, out)
    first = {name: (out / name).read_bytes() for name in reports.REPORT_FILES}
    assert all(first.values())
    reports.write_report(reports.data_from_aggregates(settings, AREA, reports.Period.month("2016-02")), out)
    second = {name: (out / name).read_bytes() for name in reports.REPORT_FILES}
    assert first == second, [n for n in first if first[n] != second[n]]

    assert json.loads(first["report.json"]) == json.loads(json.dumps(summary))
    assert first["hourly_profile.png"].startswith(b"\x89PNG")
    page = first["report.html"].decode("utf-8")
    assert page.count("<svg") == 3 and page.count("data:image/png;base64,") == 3
    assert "src=\"http" not in page and "href=\"http" not in page and "<script" not in page
    assert "DECI = 0 counts as 0" in page and "Table 10" in page

    rows = list(csv.DictReader(first["report.csv"].decode().splitlines()))
    t10 = {r["sub"]: float(r["value"]) for r in rows if r["section"] == "table10" and r["key"] == "2016-02"}
    assert t10 == {k: pytest.approx(summary["table10"][0][k], rel=1e-15) for k in ("max", "min", "mean", "minutes")}
    hours = [r for r in rows if r["section"] == "hour_of_day" and r["sub"] == "mean"]
    assert len(hours) == 24 and all(r["unit"] == "ln DECI" for r in hours)
    assert any(r["section"] == "ingest" and r["sub"] == "bad_checksum" and r["value"] == "4" for r in rows)
    no_length, total = summary["ships"]["n_no_length_ship_minutes"], summary["ships"]["ship_minutes"]
    assert "ship-minutes without length" in page and f"{no_length} of {total} (" in page
    assert any(r["section"] == "ships" and r["key"] == "n_no_length_ship_minutes" and r["value"] == str(no_length)
               and r["unit"] == "ship-minutes" for r in rows)


def test_charts_state_units_and_the_log_convention(filled):
    settings = filled[0]
    data = reports.data_from_aggregates(settings, AREA, reports.Period.month("2016-02"))
    s = reports.summarise(data)
    hourly = reports.chart_hourly(s).axes[0]
    assert "natural log" in hourly.get_ylabel() and "DECI = 0 shown as 0" in hourly.get_ylabel()
    assert TZ in hourly.get_xlabel()
    assert len(hourly.get_lines()) == 4          # February against the three months before
    daily = reports.chart_daily(s)
    labels = {ax.get_ylabel() for ax in daily.axes}
    assert reports.LN_LABEL in labels and any("count" in label for label in labels)
    dist = reports.chart_distribution(s, data.minutes["ln_deci"].to_numpy()).axes[0]
    assert "natural log" in dist.get_xlabel() and "count" in dist.get_ylabel()
    heights = sum(p.get_height() for p in dist.patches)
    assert heights == len(data.minutes)


def test_no_data_is_an_error_and_writes_nothing(filled, tmp_path):
    settings = filled[0]
    out = tmp_path / "none"
    for data in (
        reports.data_from_aggregates(settings, AREA, reports.Period.month("2016-06")),
        reports.data_from_store(settings, "empty", reports.Period.month("2016-02")),
    ):
        with pytest.raises(reports.NoData, match="no stored minutes"):
            reports.write_report(data, out)
    assert not out.exists()


def test_output_dir_fills_area_and_period():
    p = reports.Period.month("2016-02")
    assert str(reports.output_dir("r/{area}/{period}", area="messina", period=p)) == "r/messina/2016-02"
    with pytest.raises(InputError, match="placeholders"):
        reports.output_dir("r/{month}", area="messina", period=p)


def test_a_missing_store_is_no_data_and_is_not_created(settings):
    db = settings.data_dir / "deci.sqlite"
    assert not db.exists()
    for load in (reports.data_from_aggregates, reports.data_from_store):
        with pytest.raises(reports.NoData, match="no store at"):
            load(settings, AREA, reports.Period.month("2016-02"))
    assert not db.exists() and not settings.data_dir.exists()
