"""The baseline rows a minute's context reads are kept across new minutes (service.api.risk.HourHistory):
after appends only the new minutes are read, after an edit of the past everything is read again, and
the rows are always those of a pandas selection of what was written."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from zoneinfo import ZoneInfo

import pandas as pd

from service.api.risk import HourHistory, local_months, minute_ms
from service.store import Store
from service.store.read import Reader
from tests.api_helpers import simulated_minutes

TZ = "Europe/Rome"
BASELINE = timedelta(days=28)


class CountingReader(Reader):
    """A reader that remembers how many rows each ``hour_values`` call returned."""

    def __init__(self, engine) -> None:
        super().__init__(engine)
        self.reads: list[tuple[bool, int]] = []  # (whole, rows)

    def hour_values(self, area, local_hour, local_months, *, after=None):
        rows = super().hour_values(area, local_hour, local_months, after=after)
        self.reads.append((after is None, len(rows)))
        return rows


def _expected(written: pd.DataFrame, at: datetime) -> dict[int, float]:
    """``{minute ms: ln_deci}`` of the written minutes at ``at``'s local hour in the 28 days before it
    (the last row of a minute written twice wins), by pandas and zoneinfo."""
    rows = written.drop_duplicates("minute", keep="last")
    local = rows["minute"].dt.tz_convert(TZ)
    hour = at.astimezone(ZoneInfo(TZ)).hour
    pick = (rows["minute"] >= at - BASELINE) & (rows["minute"] < at) & (local.dt.hour == hour)
    sel = rows[pick]
    ms = pd.DatetimeIndex(sel["minute"]).as_unit("ms").asi8.tolist()
    return dict(zip(ms, sel["ln_deci"].astype(float).tolist(), strict=True))


def _values(history: HourHistory, at: datetime) -> dict[int, float]:
    start = at - BASELINE
    hour = at.astimezone(ZoneInfo(TZ)).hour
    return history.values("messina", hour, local_months(start, at, ZoneInfo(TZ)), minute_ms(start), minute_ms(at))


def test_the_kept_rows_follow_appends_reading_only_the_new_minutes_and_an_edit_reads_them_whole(tmp_path):
    first = datetime(2026, 10, 1, tzinfo=UTC)
    now = datetime(2026, 10, 30, 13, 0, tzinfo=UTC)
    frame = simulated_minutes("messina", first, now, keep_fraction=0.9, seed=7)
    url = f"sqlite:///{tmp_path / 'h.sqlite'}"
    with Store.open(data_dir=tmp_path / "var", database_url=url, area_timezones={"messina": TZ}) as store:
        store.write(frame)
        written = frame
        reader = CountingReader(store.sql.engine)
        history = HourHistory(reader)

        at = now
        assert _values(history, at) == _expected(written, at)
        assert reader.reads[-1][0] and reader.reads[-1][1] > 27 * 50  # read whole: every day's hour

        # appends: each new minute of the hour reads only what was stored since
        for step in range(1, 6):
            new = simulated_minutes("messina", at, at + timedelta(minutes=1), keep_fraction=1.0, seed=step)
            store.write(new)
            written = pd.concat([written, new], ignore_index=True)
            at = at + timedelta(minutes=1)
            assert _values(history, at + timedelta(minutes=1)) == _expected(written, at + timedelta(minutes=1))
            assert reader.reads[-1] == (False, 1)

        # an edit of a minute of the baseline: read whole again, and the new value is the one given
        old = written[(written["minute"].dt.tz_convert(TZ).dt.hour == now.astimezone(ZoneInfo(TZ)).hour)
                      & (written["minute"] < now - timedelta(days=3))].tail(1).copy()
        old["ln_deci"] = old["ln_deci"] + 1.25
        old["deci"] = old["deci"] * 3.49
        store.write(old)
        written = pd.concat([written, old], ignore_index=True)
        got = _values(history, at + timedelta(minutes=1))
        assert reader.reads[-1][0]
        assert got == _expected(written, at + timedelta(minutes=1))
        edited_ms = minute_ms(old["minute"].iloc[0].to_pydatetime())
        assert got[edited_ms] == float(old["ln_deci"].iloc[0])


def test_another_hour_or_area_is_kept_apart(tmp_path):
    first = datetime(2026, 10, 1, tzinfo=UTC)
    now = datetime(2026, 10, 20, 9, 0, tzinfo=UTC)
    frame = simulated_minutes("messina", first, now, keep_fraction=0.95, seed=3)
    url = f"sqlite:///{tmp_path / 'h.sqlite'}"
    with Store.open(data_dir=tmp_path / "var", database_url=url,
                    area_timezones={"messina": TZ, "other": TZ}) as store:
        store.write(frame)
        reader = CountingReader(store.sql.engine)
        history = HourHistory(reader)
        for at in (now, now - timedelta(hours=5), now):
            assert _values(history, at) == _expected(frame, at)
        assert [whole for whole, _ in reader.reads] == [True, True, False]  # the third reuses the first's rows
        start = now - BASELINE
        hour = now.astimezone(ZoneInfo(TZ)).hour
        assert history.values("other", hour, local_months(start, now, ZoneInfo(TZ)), minute_ms(start),
                              minute_ms(now)) == {}
