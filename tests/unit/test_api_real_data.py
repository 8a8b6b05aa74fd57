"""Every endpoint against a store the pipeline filled from real AIS (stonesoup_solent, simpleais).

Values are checked against pandas on the stored rows and against docs/method.md §2 (DECI = mean of the
ships' deci; n_moving = ships with r > 0), never against numbers printed by the API.
"""

from __future__ import annotations

import math

import pandas as pd
import pytest
import sqlalchemy as sa

from service.api.app import create_app
from service.settings import load_settings
from tests.api_helpers import (
    TestClient,
    compare_aggregates,
    pandas_daily,
    pandas_hourly,
    pandas_monthly,
    read_minutes_frame,
)
from tests.conftest import ais_corpus

CORPORA = {
    "solent": ("stonesoup_solent", "SolentAIS_20160112_130211.csv", "Europe/London"),
    "socal": ("simpleais", "sample.ais", "America/Los_Angeles"),
}


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    from service.backfill import backfill

    files = [str(ais_corpus(corpus) / name) for corpus, name, _ in CORPORA.values()]
    folder = tmp_path_factory.mktemp("real")
    url = f"sqlite:///{folder / 'real.sqlite'}"
    settings = load_settings().with_overrides(store={"database_url": url, "data_dir": str(folder)})
    for path in files:
        backfill(settings, [path], progress=False)
    with TestClient(create_app(settings), client=("127.0.0.1", 1)) as client:
        yield url, client


@pytest.mark.parametrize("area", list(CORPORA))
def test_sql_aggregates_equal_pandas_on_real_data(real, area):
    url, _ = real
    assert compare_aggregates(url, area, CORPORA[area][2], dates=2) > 0


@pytest.mark.parametrize("area", list(CORPORA))
def test_endpoints_on_real_data(real, area):
    url, client = real
    tz = CORPORA[area][2]
    engine = sa.create_engine(url)
    frame = read_minutes_frame(engine, area)
    engine.dispose()
    assert len(frame) > 5
    base = f"/api/v1/areas/{area}"

    meta = {a["name"]: a for a in client.get("/api/v1/areas").json()}[area]
    assert meta["first_minute"] == frame["minute"].iloc[0].isoformat()
    assert meta["last_minute"] == frame["minute"].iloc[-1].isoformat()

    items, cursor = [], None
    for _ in range(100):
        page = client.get(f"{base}/minutes", params={"limit": 7, **({"cursor": cursor} if cursor else {})}).json()
        items += page["items"]
        cursor = page["next_cursor"]
        if not cursor:
            break
    assert [i["minute"] for i in items] == [t.isoformat() for t in frame["minute"]]
    assert [i["deci"] for i in items] == frame["deci"].tolist()

    live = client.get(f"{base}/live", params={"ships": "true"}).json()
    assert live["minute"] == frame["minute"].iloc[-1].isoformat() and len(live["ships"]) == live["n_ships"]

    monthly = client.get(f"{base}/monthly").json()["items"]
    want = pandas_monthly(frame, tz)
    assert [m["minutes"] for m in monthly] == want["minutes"].tolist()
    assert [m["mean"] for m in monthly] == pytest.approx(want["mean"].tolist(), rel=1e-12)
    hourly = client.get(f"{base}/hourly").json()["items"]
    want_h = pandas_hourly(frame, tz)
    assert [(h["hour"], h["minutes"]) for h in hourly] == list(zip(want_h["hour"], want_h["minutes"], strict=True))
    day = frame["minute"].iloc[0].tz_convert(tz).strftime("%Y-%m-%d")
    daily = client.get(f"{base}/daily", params={"date": day}).json()["items"]
    want_d = pandas_daily(frame, tz, day)
    assert [d["minute"] for d in daily] == [t.isoformat() for t in want_d["minute"]]
    assert [d["n_ships"] for d in daily] == want_d["n_ships"].tolist()


@pytest.mark.parametrize("area", list(CORPORA))
def test_snapshot_ships_add_up_to_the_minute(real, area):
    url, client = real
    engine = sa.create_engine(url)
    frame = read_minutes_frame(engine, area)
    engine.dispose()
    for minute in frame["minute"].iloc[[0, len(frame) // 2, -1]]:
        snap = client.get(f"/api/v1/areas/{area}/minutes/{minute.isoformat().replace('+', '%2B')}").json()
        feats = snap["ships"]["features"]
        assert len(feats) == snap["n_ships"]
        per_ship = [f["properties"]["deci"] for f in feats]
        assert math.isclose(sum(per_ship) / len(per_ship), snap["deci"], rel_tol=1e-9, abs_tol=1e-12)  # Eq. 20
        radii = [f["properties"]["radius_deg"] for f in feats]
        assert snap["n_moving"] == sum(1 for r in radii if r is None or r > 0)
        assert snap["ln_deci"] == (math.log(snap["deci"]) if snap["deci"] > 0 else 0.0)
        lons = pd.Series([f["geometry"]["coordinates"][0] for f in feats])
        assert lons.between(-180, 180).all()
