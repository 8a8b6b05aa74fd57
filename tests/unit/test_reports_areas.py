"""`deci report --all-areas`: the comparison of every area (service.reports_areas), on a real SQLite store.

Levels are recomputed here by a direct loop over the stored frame (the baseline of every minute: the same
area's stored minutes of the same local hour in the 28 days before it; the mid-rank percentile; the default
thresholds), not with service.risk.context.
"""

from __future__ import annotations

import csv
import html
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from service import reports, reports_areas
from service.risk.alerts import Episode
from service.settings import load_settings
from service.store import open_store
from tests import config_files

PROJECT_ROOT = Path(__file__).resolve().parents[2]
FEB = reports.Period.month("2016-02")
AREAS = [
    {"name": "messina", "bbox": config_files.MESSINA_BBOX, "timezone": "Europe/Rome"},
    {"name": "harbour", "bbox": [-118.5, 33.5, -117.9, 33.9], "timezone": "America/Los_Angeles"},
    {"name": "late", "bbox": [10.0, 40.0, 10.5, 40.4], "timezone": "UTC"},
    {"name": "empty", "bbox": [11.0, 40.0, 11.5, 40.4], "timezone": "UTC"},
]


def area_minutes(area: str, start: str, end: str, *, every: str, seed: int, spikes: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    t = pd.date_range(start, end, freq=every, tz="UTC", inclusive="left")
    ln = rng.normal(2.0 + seed, 0.4, len(t))
    hit = rng.choice(np.flatnonzero(t >= pd.Timestamp("2016-02-01", tz="UTC")), spikes, replace=False)
    ln[hit] += rng.uniform(1.0, 3.0, spikes)
    return pd.DataFrame({"area": area, "minute": t, "deci": np.exp(ln), "ln_deci": ln,
                         "n_ships": np.full(len(t), 5, dtype=np.int64), "n_moving": np.full(len(t), 3, dtype=np.int64),
                         "n_no_length": 0, "n_no_interval": 0,
                         "coord_mode": "degrees"})


def ms(text: str) -> int:
    return int(pd.Timestamp(text).value // 1_000_000)


EPISODES = [
    Episode("messina", "high-any", "closed", ms("2016-02-03T10:15Z"), ms("2016-02-03T10:40Z"), ms("2016-02-03T10:20Z"),
            9.5, 99.7, ({"mmsi": 1, "share": 0.95, "neighbours": [2], "nearest_m": 40.0, "sog_knots": 3.0},)),
    Episode("harbour", "elevated", "open", ms("2016-02-28T07:00Z"), None, ms("2016-02-28T07:04Z"), 21.0, 96.0, ()),
    Episode("harbour", "elevated", "closed", ms("2016-01-02T07:00Z"), ms("2016-01-02T08:00Z"), ms("2016-01-02T07:10Z"),
            20.0, 95.0, ()),
]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("areas")
    cfg = config_files.write_config(tmp, AREAS)
    settings = load_settings(cfg)
    minutes = pd.concat([
        area_minutes("messina", "2016-01-01", "2016-03-02", every="20min", seed=1, spikes=120),
        area_minutes("harbour", "2016-01-01", "2016-03-02", every="20min", seed=18, spikes=30),
        area_minutes("late", "2016-02-10", "2016-03-02", every="10min", seed=3, spikes=60),
    ], ignore_index=True)
    with open_store(settings) as s:
        s.write(minutes)
        s.record_alert_changes(EPISODES, [], [], {})
    return cfg, settings, minutes


def expected_levels(frame: pd.DataFrame, timezone: str, period: reports.Period) -> pd.Series:
    """Level of every stored minute of the period by a direct computation (the issue's definition)."""
    start, end = (pd.Timestamp(x) for x in period.utc_bounds(timezone))
    f = frame.sort_values("minute").reset_index(drop=True)
    hours = f["minute"].dt.tz_convert(timezone).dt.hour.to_numpy()
    t = f["minute"].to_numpy()
    v = f["ln_deci"].to_numpy()
    out = {}
    for i in np.flatnonzero((f["minute"] >= start) & (f["minute"] < end)):
        base = v[(hours == hours[i]) & (t < t[i]) & (t >= t[i] - np.timedelta64(28, "D"))]
        n = len(base)
        if n < 60:
            out[i] = "unknown"
            continue
        pct = 100.0 * ((base < v[i]).sum() + 0.5 * (base == v[i]).sum()) / n
        out[i] = "high" if pct >= 99 else "elevated" if pct >= 90 else "normal"
    return pd.Series(out)


def test_levels_rankings_and_profiles_match_a_direct_computation(store):
    _, settings, minutes = store
    summary = reports_areas.summarise_areas(reports_areas.areas_from_store(settings, FEB), FEB)
    items = {a["area"]: a for a in summary["areas"]}
    assert list(items) == [a["name"] for a in AREAS]
    for spec in AREAS[:3]:
        name, tz = spec["name"], spec["timezone"]
        f = minutes[minutes["area"] == name]
        levels = expected_levels(f, tz, reports.Period.month("2016-02"))
        got = items[name]
        assert got["levels"] == {lv: int((levels == lv).sum()) for lv in ("high", "elevated", "normal", "unknown")}
        assert got["minutes"] == len(levels)
        start, end = (pd.Timestamp(x) for x in FEB.utc_bounds(tz))
        month = f[(f["minute"] >= start) & (f["minute"] < end)]
        assert got["mean"] == pytest.approx(month["ln_deci"].mean(), rel=1e-12)
        by_hour = month.groupby(month["minute"].dt.tz_convert(tz).dt.hour)["ln_deci"].mean()
        assert {r["hour"]: r["mean"] for r in got["hour_of_day"]} == pytest.approx(by_hour.to_dict(), rel=1e-12)
        assert got["minutes_in_period"] == int((end - start) / pd.Timedelta(minutes=1))
    # the area that starts on 10 February has no baseline at first: unknown minutes
    assert items["late"]["levels"]["unknown"] > 0
    assert items["empty"]["minutes"] == 0 and items["empty"]["mean"] is None

    have = [a for a in summary["areas"] if a["minutes"]]
    by_level = sorted(have, key=lambda a: (-(a["levels"]["elevated"] + a["levels"]["high"]), -a["levels"]["high"]))
    assert summary["ranking_by_level"] == [a["area"] for a in by_level] + ["empty"]
    means = {n: minutes.loc[minutes["area"] == n, "ln_deci"].to_numpy() for n in ("messina", "harbour", "late")}
    assert summary["ranking_by_mean"][0] == "harbour" and summary["ranking_by_mean"][-1] == "empty"
    assert [items[n]["rank_by_mean"] for n in summary["ranking_by_mean"][:3]] == [1, 2, 3]
    assert means  # the three stored areas

    # extents: the harbour box of the caveat, independently on a sphere of 6371.0088 km
    r = 6371.0088
    lon0, lat0, lon1, lat1 = AREAS[1]["bbox"]
    km2 = r * r * np.radians(lon1 - lon0) * (np.sin(np.radians(lat1)) - np.sin(np.radians(lat0)))
    assert items["harbour"]["extent_km2"] == pytest.approx(km2, rel=1e-3)


def test_alert_episodes_per_area(store):
    _, settings, _ = store
    summary = reports_areas.summarise_areas(reports_areas.areas_from_store(settings, FEB), FEB)
    items = {a["area"]: a for a in summary["areas"]}
    assert [a["id"] for a in items["messina"]["alerts"]] == [EPISODES[0].id]
    assert [a["id"] for a in items["harbour"]["alerts"]] == [EPISODES[1].id]   # the January one is not listed
    assert items["late"]["alerts"] == [] and items["empty"]["alerts"] == []
    assert items["messina"]["alerts"][0]["contributors"].startswith("1 ship carries 95 %")


def test_comparison_files_state_the_caveat_and_chart_every_area(store, tmp_path):
    _, settings, _ = store
    out = tmp_path / "cmp"
    summary = reports_areas.write_comparison(reports_areas.areas_from_store(settings, FEB), FEB, out)
    assert sorted(p.name for p in out.iterdir()) == sorted(reports_areas.COMPARISON_FILES)
    assert json.loads((out / "report.json").read_text()) == json.loads(json.dumps(summary))
    page = (out / "report.html").read_text()
    text = html.unescape(re.sub(r"<[^>]+>", " ", re.sub(r"<svg.*?</svg>", " ", page, flags=re.S)))
    for needle in ("19 to 21", "[-118.5, 33.5, -117.9, 33.9]", "0.1 to 2.8", "socal", "similar extent"):
        assert needle in text
    assert text.lower().count("thesis") == 1 and "compact" in text
    assert page.count("<svg") == 1 and "src=\"http" not in page and "<script" not in page
    # the first ranking lists the areas in its order
    first = page[page.index("Ranked by minutes at elevated or high level"):page.index("Ranked by mean ln DECI")]
    positions = [first.index(f"<td>{n}</td>") for n in summary["ranking_by_level"]]
    assert positions == sorted(positions)
    # episodes: one section per area
    section = page[page.index("<h2>Alert episodes</h2>"):page.index("<h2>Chart</h2>")]
    assert [re.sub(r"<[^>]+>", "", h) for h in re.findall(r"<h3>.*?</h3>", section)] == [a["name"] for a in AREAS]
    assert "still open" in section
    # partial: every area here has gaps (a minute every 20)
    assert "partial: messina 2,088 of 41,760 minutes" in page
    fig = reports_areas.chart_profiles(summary)
    visible = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in visible] == [f"{a['name']} ({a['timezone']})" for a in AREAS]
    harbour = visible[1].get_lines()[0]
    assert len(harbour.get_xdata()) == 24
    rows = list(csv.DictReader((out / "report.csv").read_text().splitlines()))
    ranks = {r["area"]: int(r["value"]) for r in rows if r["section"] == "ranking" and r["key"] == "by_level" and r["value"]}
    assert sorted(ranks, key=ranks.get) == summary["ranking_by_level"][:3]


def test_no_minutes_in_any_area_is_no_data(store, tmp_path):
    _, settings, _ = store
    period = reports.Period.month("2015-06")
    with pytest.raises(reports.NoData, match="no area has stored minutes in 2015-06"):
        reports_areas.write_comparison(reports_areas.areas_from_store(settings, period), period, tmp_path / "x")
    assert not (tmp_path / "x").exists()


def deci(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT), "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, "-m", "service", *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=120)


def test_deci_report_all_areas_writes_the_comparison(store, tmp_path):
    cfg, settings, _ = store
    out = tmp_path / "r" / "{area}" / "{period}"
    run = deci("report", "--config", str(cfg), "--all-areas", "--month", "2016-02", "--out", str(out), cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    folder = tmp_path / "r" / reports_areas.ALL_AREAS / "2016-02"
    assert sorted(p.name for p in folder.iterdir()) == sorted(reports_areas.COMPARISON_FILES)
    expected = reports_areas.summarise_areas(reports_areas.areas_from_store(settings, FEB), FEB)
    assert json.loads((folder / "report.json").read_text()) == json.loads(json.dumps(expected))
    both = deci("report", "--config", str(cfg), "--all-areas", "--area", "messina", "--month", "2016-02", cwd=tmp_path)
    assert both.returncode == 2 and "not allowed with argument" in both.stderr
    api = deci("report", "--config", str(cfg), "--all-areas", "--month", "2016-02", "--api", "http://127.0.0.1:9",
               cwd=tmp_path)
    assert api.returncode == 2 and "leave out --api" in api.stderr and "Traceback" not in api.stderr
    empty = deci("report", "--config", str(cfg), "--all-areas", "--month", "2015-06", "--out", str(out), cwd=tmp_path)
    assert empty.returncode == 3 and "no area has stored minutes" in empty.stderr
