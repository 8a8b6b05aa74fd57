"""SQL aggregates (service.aggregates) against the pandas restatement of docs/method.md §8."""

from __future__ import annotations

import math
from datetime import UTC, datetime

import pandas as pd
import pytest
import sqlalchemy as sa

from ingest.errors import InputError
from service import aggregates
from tests.api_helpers import compare_aggregates, fill_store, simulated_minutes


@pytest.mark.parametrize(
    ("area", "tz", "start", "end"),
    [
        ("messina", "Europe/Rome", datetime(2026, 9, 28, tzinfo=UTC), datetime(2026, 11, 3, tzinfo=UTC)),  # fall back
        ("socal", "America/Los_Angeles", datetime(2026, 2, 25, tzinfo=UTC), datetime(2026, 3, 20, tzinfo=UTC)),
        ("messina", "UTC", datetime(2026, 1, 1, tzinfo=UTC), datetime(2026, 1, 8, tzinfo=UTC)),
    ],
)
def test_sql_equals_pandas(tmp_path, area, tz, start, end):
    url = f"sqlite:///{tmp_path / 'a.sqlite'}"
    fill_store(url, simulated_minutes(area, start, end, seed=3), {area: tz}).dispose()
    assert compare_aggregates(url, area, tz, dates=6) > 0.8 * (end - start).total_seconds() / 60


def test_repeated_hour_takes_the_earlier_first_minute(tmp_path):
    # 2026-10-25 in Rome: 02:00-03:00 local happens twice (00:00-01:00 CEST and 01:00-02:00 UTC CET)
    url = f"sqlite:///{tmp_path / 'b.sqlite'}"
    frame = simulated_minutes("messina", datetime(2026, 10, 25, 0, 30, tzinfo=UTC),
                              datetime(2026, 10, 25, 2, 0, tzinfo=UTC), keep_fraction=1.0)
    engine = fill_store(url, frame, {"messina": "Europe/Rome"})
    with engine.connect() as conn:
        rows = aggregates.daily(conn, "messina", "2026-10-25")
        hourly = aggregates.hourly(conn, "messina")
    engine.dispose()
    assert [r.hour for r in rows] == [2]  # 00:30-02:00 UTC is all local hour 2
    assert pd.Timestamp(rows[0].minute) == pd.Timestamp("2026-10-25T00:30Z")
    assert rows[0].ln_deci == frame["ln_deci"].iloc[0]
    cell = {h.hour: h for h in hourly}[2]
    assert cell.minutes == 90  # both 02:xx hours: 30 + 60 minutes
    assert cell.mean == pytest.approx(frame["ln_deci"].iloc[:90].mean(), rel=1e-12)


def test_linear_scale_keeps_ln0_convention(tmp_path):
    url = f"sqlite:///{tmp_path / 'c.sqlite'}"
    frame = simulated_minutes("messina", datetime(2026, 1, 1, tzinfo=UTC), datetime(2026, 1, 1, 0, 4, tzinfo=UTC),
                              keep_fraction=1.0)
    frame["deci"] = [0.0, 0.5, 2.0, 0.0]
    frame["ln_deci"] = [0.0, math.log(0.5), math.log(2.0), 0.0]
    engine = fill_store(url, frame, {"messina": "UTC"})
    with engine.connect() as conn:
        (log,) = aggregates.monthly(conn, "messina")
        (lin,) = aggregates.monthly(conn, "messina", scale="linear")
        assert aggregates.monthly(conn, "solent") == []
        with pytest.raises(InputError, match="scale"):
            aggregates.monthly(conn, "messina", scale="sqrt")
    engine.dispose()
    assert (log.max, log.min, log.minutes) == (math.log(2.0), math.log(0.5), 4)
    assert log.mean == pytest.approx((math.log(0.5) + math.log(2.0)) / 4)
    assert lin.min == 0.0  # ln(min DECI = 0) -> 0
    assert lin.max == math.log(2.0) and lin.mean == pytest.approx(math.log(2.5 / 4))


def test_aggregates_run_in_sql(tmp_path):
    url = f"sqlite:///{tmp_path / 'd.sqlite'}"
    frame = simulated_minutes("messina", datetime(2026, 1, 1, tzinfo=UTC), datetime(2026, 1, 3, tzinfo=UTC))
    engine = fill_store(url, frame, {"messina": "UTC"})
    statements: list[str] = []
    sa.event.listen(engine, "before_cursor_execute", lambda *a: statements.append(a[2]))
    with engine.connect() as conn:
        aggregates.monthly(conn, "messina")
        aggregates.hourly(conn, "messina")
        aggregates.daily(conn, "messina", "2026-01-02")
        summary_statements = list(statements)
        statements.clear()
        aggregates.monthly(conn, "messina", source="minutes")
        aggregates.hourly(conn, "messina", source="minutes")
        aggregates.daily(conn, "messina", "2026-01-02", source="minutes")
    engine.dispose()
    assert len(summary_statements) == 3 and all("FROM hour_stats" in s for s in summary_statements)
    assert all("minutes" not in s.replace("hour_stats.minutes", "") for s in summary_statements)
    assert len(statements) == 3 and all("GROUP BY" in s and "FROM minutes" in s for s in statements)


def test_rows_written_by_the_store_aggregate_the_same(tmp_path):
    """The same minutes through service.store.Store (its own local-time columns) give the same answers."""
    from service.store import Store

    frame = simulated_minutes("messina", datetime(2026, 10, 20, tzinfo=UTC), datetime(2026, 11, 2, tzinfo=UTC), seed=8)
    ours = f"sqlite:///{tmp_path / 'ours.sqlite'}"
    fill_store(ours, frame, {"messina": "Europe/Rome"}).dispose()
    theirs = f"sqlite:///{tmp_path / 'store.sqlite'}"
    with Store.open(data_dir=tmp_path, database_url=theirs, area_timezones={"messina": "Europe/Rome"}) as store:
        store.write(frame)
    results = []
    for url in (ours, theirs):
        engine = sa.create_engine(url)
        with engine.connect() as conn:
            results.append((
                [m.as_dict() for m in aggregates.monthly(conn, "messina", scale="linear")],
                [h.as_dict() for h in aggregates.hourly(conn, "messina")],
                [{**d.as_dict(), "minute": pd.Timestamp(d.minute)} for d in aggregates.daily(conn, "messina", "2026-10-25")],
            ))
        engine.dispose()
    assert results[0] == results[1]
    assert compare_aggregates(theirs, "messina", "Europe/Rome", dates=3) == len(frame)
