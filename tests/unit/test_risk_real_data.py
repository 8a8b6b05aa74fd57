"""service.risk on real AIS: the southern California minute one ship dominates, and alerts over its day.

The issue's own observation (box [-118.5, 33.5, -117.9, 33.9], 2016-01-10 23:30 UTC): one ship at
about 0.5 kn whose neighbourhood is three nearly collinear points carries more than 99.9999 % of
the minute's DECI. Checked here on the rows the pipeline stores, against the engine run anew.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import sqlalchemy as sa

from service.engine import compute_deci
from service.risk.alerts import AlertEngine, AlertRule, alert_minutes
from service.risk.context import ContextParams, context_frame
from service.risk.explain import explain_ships
from service.settings import load_settings
from tests.config_files import write_config
from tests.conftest import ais_corpus

BOX = {"name": "lab", "bbox": [-118.5, 33.5, -117.9, 33.9], "timezone": "America/Los_Angeles"}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from service.backfill import backfill

    path = ais_corpus("simpleais") / "sample.ais"
    folder = tmp_path_factory.mktemp("risk_real")
    settings = load_settings(write_config(folder, [BOX]), environ={})
    backfill(settings, [str(path)], progress=False)
    engine = sa.create_engine(settings.store.database_url)
    with engine.connect() as conn:
        minutes = pd.read_sql(sa.text("SELECT minute, ln_deci, n_ships FROM minutes WHERE area = 'lab' ORDER BY minute"), conn)
        ships = pd.read_sql(sa.text("SELECT * FROM ships WHERE area = 'lab'"), conn)
    engine.dispose()
    minutes["minute"] = pd.to_datetime(minutes["minute"], utc=True)
    ships["minute"] = pd.to_datetime(ships["minute"], utc=True)
    return minutes, ships


def test_the_dominant_ship_of_2330(store):
    _, ships = store
    snap = ships[ships["minute"] == pd.Timestamp("2016-01-10 23:30", tz="UTC")].reset_index(drop=True)
    assert len(snap) > 3
    ex = explain_ships(snap)
    again = compute_deci(snap[["x_deg", "y_deg"]].to_numpy(), snap["radius_deg"].to_numpy())
    assert np.array_equal(again.neighbours, np.array([len(nb) + 1 for nb in ex.neighbours]))
    assert math.fsum(ex.share.tolist()) == pytest.approx(1.0, rel=1e-12)
    top = ex.top()
    assert round(100 * top[0]["share"], 4) >= 99.9999
    assert top[0]["k"] == 3 and len(top[0]["neighbours"]) == 2
    assert top[0]["sog_knots"] == pytest.approx(0.5, abs=0.3)
    assert ex.sentence().startswith("Over 99 % of this minute's DECI comes from 1 ship (MMSI ")


def test_every_stored_minute_explains_its_k_and_alerts_run_over_the_day(store):
    minutes, ships = store
    for _, snap in ships.groupby("minute"):
        ex = explain_ships(snap.reset_index(drop=True))
        assert np.array_equal(snap["k"].to_numpy(), np.array([len(nb) + 1 for nb in ex.neighbours]))
    ctx = context_frame(minutes, "America/Los_Angeles", ContextParams(min_baseline_minutes=5))
    assert len(ctx) == len(minutes)
    joined = minutes.merge(ctx, on="minute")
    threshold = float(np.quantile(minutes["ln_deci"], 0.9))
    events = AlertEngine([AlertRule("top-decile", above_ln_deci=threshold, for_minutes=1)]).run(
        ("lab", am) for am in alert_minutes(joined)
    )
    opened = [e for e in events if e.kind == "opened"]
    above = minutes["ln_deci"].to_numpy() >= threshold
    first_above = minutes["minute"][above].iloc[0]
    assert opened and opened[0].episode.opened_minute_ms == first_above.value // 1_000_000
    # Every episode's peak is the largest ln DECI stored between its opening and its closing.
    for e in events:
        if e.kind != "closed":
            continue
        ep = e.episode
        span = minutes[(minutes["minute"] >= pd.Timestamp(ep.opened_minute_ms, unit="ms", tz="UTC"))
                       & (minutes["minute"] < pd.Timestamp(ep.closed_minute_ms, unit="ms", tz="UTC"))]
        assert ep.peak_ln_deci == span["ln_deci"].max()
