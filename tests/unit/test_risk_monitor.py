"""service.risk.monitor over a real SQLite store: hand-made episodes, live == backfill, restarts, speed."""

from __future__ import annotations

import json
import math
import sqlite3
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import sqlalchemy as sa

from ingest.errors import StoreError
from ingest.units import MINUTE_MS
from service.risk.context import ContextParams, minute_context
from service.risk.monitor import RiskMonitor
from service.settings import Settings, load_settings
from service.store import Store, open_store
from service.store.schema import ALERT_STATE_KEY

MIN = MINUTE_MS
T0 = pd.Timestamp("2026-03-02 00:00", tz="UTC").value // 1_000_000  # a Monday, far from DST changes

RULE_HOT = {"name": "hot", "area": "*", "above_ln_deci": 5.0, "for_minutes": 3, "clear_minutes": 4, "cooldown_minutes": 10}


def _toml(value: Any) -> str:
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


def make_settings(
    folder: Path,
    rules: list[dict[str, Any]],
    *,
    webhooks: list[dict[str, Any]] = (),  # type: ignore[assignment]
    context: dict[str, Any] | None = None,
    alerts: dict[str, Any] | None = None,
    database_url: str | None = None,
    busy_timeout_s: float | None = None,
) -> Settings:
    """A config file with two areas, ``rules`` and ``webhooks``, its store under ``folder/var``."""
    folder.mkdir(parents=True, exist_ok=True)
    url = database_url or f"sqlite:///{folder / 'var' / 'deci.sqlite'}"
    lines = ["[store]", f"data_dir = {_toml(str(folder / 'var'))}", f"database_url = {_toml(url)}"]
    lines += [] if busy_timeout_s is None else [f"busy_timeout_s = {busy_timeout_s}"]
    lines += [""]
    lines += ["[context]", *(f"{k} = {_toml(v)}" for k, v in (context or {}).items()), ""]
    lines += ["[alerts]", *(f"{k} = {_toml(v)}" for k, v in (alerts or {}).items()), ""]
    for rule in rules:
        lines += ["[[alerts.rules]]", *(f"{k} = {_toml(v)}" for k, v in rule.items()), ""]
    for hook in webhooks:
        lines += ["[[alerts.webhooks]]", *(f"{k} = {_toml(v)}" for k, v in hook.items()), ""]
    lines += ["[[areas]]", 'name = "messina"', "bbox = [15.4, 38.0, 15.8, 38.4]", 'timezone = "Europe/Rome"', ""]
    lines += ["[[areas]]", 'name = "socal"', "bbox = [-118.5, 33.5, -117.9, 33.9]", 'timezone = "America/Los_Angeles"', ""]
    path = folder / "deci.toml"
    path.write_text("\n".join(lines), encoding="utf-8")
    return load_settings(path, environ={})


def minutes_df(area: str, minute_ms: list[int] | np.ndarray, ln_deci: list[float] | np.ndarray,
               n_ships: list[int] | np.ndarray | None = None) -> pd.DataFrame:
    ms = np.asarray(minute_ms, dtype=np.int64)
    ln = np.asarray(ln_deci, dtype=np.float64)
    n = np.full(ms.size, 3, dtype=np.int64) if n_ships is None else np.asarray(n_ships, dtype=np.int64)
    return pd.DataFrame({
        "area": area,
        "minute": pd.to_datetime(ms, unit="ms", utc=True),
        "deci": np.exp(ln),
        "ln_deci": ln,
        "n_ships": n,
        "n_moving": n,
        "n_no_length": 0,
        "n_no_interval": 0,
        "coord_mode": "degrees",
    })


def ships_df(minutes: pd.DataFrame) -> pd.DataFrame | None:
    """Three ships per minute: two close together (they carry the DECI), one far away; None for no minute."""
    rows = []
    for area, minute, ln in zip(minutes["area"], minutes["minute"], minutes["ln_deci"], strict=True):
        d = math.exp(ln)
        for j, (lon, lat, deci) in enumerate(((15.50, 38.20, 0.75 * d), (15.501, 38.20, 0.25 * d), (15.7, 38.3, 0.0))):
            rows.append({
                "area": area, "minute": minute, "mmsi": 211_000_001 + j, "lon": lon, "lat": lat,
                "x_deg": lon, "y_deg": lat, "sog_knots": 10.0 + j, "ship_class": "A", "length_m": 100.0 + j,
                "interval_s": 10.0, "d_min_deg": 0.001, "radius_deg": 0.01, "k": 2 if j < 2 else 1,
                "entropy": 0.0, "deci": deci,
            })
    return pd.DataFrame(rows) if rows else None


def alert_rows(store: Store) -> list[dict[str, Any]]:
    """``alerts`` and ``alert_events`` as plain rows (without the wall-clock columns), in stored order."""
    with store.sql.engine.connect() as conn:
        alerts = [dict(r._mapping) for r in conn.execute(sa.text(
            "SELECT id, area, rule, state, opened_minute, closed_minute, peak_minute, peak_ln_deci, peak_percentile, top "
            "FROM alerts ORDER BY id"))]
        events = [dict(r._mapping) for r in conn.execute(sa.text(
            "SELECT seq, event_id, alert_id, area, type, minute, data FROM alert_events ORDER BY seq"))]
    for a in alerts + events:
        for k, v in a.items():
            if isinstance(v, str) and k.endswith("minute"):
                a[k] = pd.Timestamp(v, tz="UTC")
            elif hasattr(v, "tzinfo"):
                a[k] = pd.Timestamp(v).tz_convert("UTC")
    return [{"alerts": alerts}, {"events": events}]


def idx(ts: Any) -> int:
    """Minutes after T0 of a stored time."""
    return int((pd.Timestamp(ts).tz_convert("UTC").value // 1_000_000 - T0) // MIN)


def events_of(store: Store) -> list[tuple[str, str, int]]:
    return [(e["area"], e["type"].removeprefix("alert."), idx(e["minute"])) for e in alert_rows(store)[1]["events"]]


def episodes_of(store: Store) -> list[tuple[str, str, int, int | None, int, float]]:
    out = []
    for a in alert_rows(store)[0]["alerts"]:
        closed = None if a["closed_minute"] is None or pd.isna(a["closed_minute"]) else idx(a["closed_minute"])
        out.append((a["area"], a["state"], idx(a["opened_minute"]), closed, idx(a["peak_minute"]), a["peak_ln_deci"]))
    return sorted(out, key=lambda e: (e[0], e[2]))


# --------------------------------------------------------------------------- a hand-made sequence


def hand_made() -> tuple[list[int], list[float], list[int]]:
    """Minute offsets, ln DECI and ship counts of the sequence below (threshold 5, for 3, clear 4, cooldown 10)."""
    seq: dict[int, tuple[float, int]] = {0: (6.0, 3), 1: (20.0, 0)}  # no ships at 1: below, breaks the run
    seq.update({2: (6.0, 3), 3: (7.0, 3), 4: (6.0, 3), 5: (8.0, 3)})  # opens at 4 (from 2); peak 8 at 5
    seq.update({m: (1.0, 3) for m in (6, 7, 8)})  # three below: not enough to clear
    seq[9] = (6.0, 3)  # above again: the episode goes on
    seq.update({m: (1.0, 3) for m in (10, 11, 12, 13)})  # 9 + 4 = 13: closes at 13, cooldown to 23
    seq.update({m: (9.0, 3) for m in range(14, 26)})  # 14-22 in the cooldown; run 23, 24, 25: opens at 25
    seq[26] = (9.5, 3)  # new peak at 26
    # 27-29 not stored (below); 30 stored with no ships: 26 + 4 = 30, closes at 30; cooldown to 40
    seq[30] = (20.0, 0)
    seq.update({m: (6.0, 3) for m in (40, 41, 42)})  # opens at 42 (from 40); then nothing stored
    offsets = sorted(seq)
    return offsets, [seq[m][0] for m in offsets], [seq[m][1] for m in offsets]


EXPECTED_EPISODES = [
    ("messina", "closed", 2, 13, 5, 8.0),
    ("messina", "closed", 23, 30, 26, 9.5),
    ("messina", "closed", 40, 46, 40, 6.0),  # closed by the empty minutes 43-46 (advance to 60)
]
EXPECTED_EVENTS = [("messina", k, m) for k, m in
                   [("opened", 4), ("peak", 5), ("closed", 13), ("opened", 25), ("peak", 26), ("closed", 30),
                    ("opened", 42), ("closed", 46)]]


def run_hand_made(settings, store, style: str, *, restart_at: int | None = None) -> RiskMonitor:
    """Write the hand-made sequence and observe it: in one batch, or minute by minute (``live``),
    with a new monitor over the same store after minute ``restart_at`` when given."""
    offsets, values, ships = hand_made()
    frame = minutes_df("messina", [T0 + m * MIN for m in offsets], values, ships)
    monitor = RiskMonitor(settings, store, deliver=False).start()
    if style == "batch":
        store.write(frame, ships_df(frame))
        monitor.observe(frame, ships_df(frame), until=T0 + 60 * MIN)
        return monitor
    for m in range(61):
        rows = frame.loc[frame["minute"] == pd.Timestamp(T0 + m * MIN, unit="ms", tz="UTC")]
        store.write(rows, ships_df(rows))
        monitor.observe(rows, ships_df(rows), until=T0 + (m + 1) * MIN)
        if m == restart_at:
            monitor = RiskMonitor(settings, store, deliver=False).start()
    return monitor


@pytest.mark.parametrize("style", ["batch", "live"])
def test_hand_made_sequence_gives_the_episodes_worked_out_by_hand(tmp_path, style):
    settings = make_settings(tmp_path, [RULE_HOT])
    with open_store(settings) as store:
        monitor = run_hand_made(settings, store, style)
        assert episodes_of(store) == EXPECTED_EPISODES
        assert events_of(store) == EXPECTED_EVENTS
        # the peak's top contributors: the two close ships, 75 % and 25 %, 88 m apart
        first = next(a for a in alert_rows(store)[0]["alerts"] if idx(a["opened_minute"]) == 2)
        top = json.loads(first["top"])
        assert [t["mmsi"] for t in top] == [211_000_001, 211_000_002]
        assert [t["share"] for t in top] == pytest.approx([0.75, 0.25])
        assert top[0]["neighbours"] == [211_000_002] and top[0]["nearest_m"] == pytest.approx(87.4, abs=0.5)
        assert monitor.open_counts() == {("messina", "hot"): 0, ("socal", "hot"): 0}
        monitor.stop()


def test_open_episode_is_counted_and_the_state_is_saved(tmp_path):
    settings = make_settings(tmp_path, [RULE_HOT])
    frame = minutes_df("socal", [T0 + m * MIN for m in range(5)], [6.0] * 5)
    with open_store(settings) as store:
        monitor = RiskMonitor(settings, store, deliver=False)
        store.write(frame)
        events = monitor.observe(frame, None, until=T0 + 5 * MIN)  # starts itself
        assert [(e.kind, (e.minute_ms - T0) // MIN) for e in events] == [("opened", 2)]
        assert events[0].episode.top == ()  # no ships given: no top
        assert monitor.open_counts()[("socal", "hot")] == 1 and monitor.open_by_area() == {"messina": 0, "socal": 1}
        assert [e.id for e in store.open_alerts()] == [events[0].episode.id]
        state = store.alert_state()
        assert state is not None and state["through_ms"] == {"messina": T0 + 4 * MIN, "socal": T0 + 4 * MIN}
        assert json.loads(store.sql.get_meta(ALERT_STATE_KEY) or "{}") == state


# --------------------------------------------------------------------------- live == backfill


SPAN = 180
"""Minutes evaluated by the live, batch and restart tests (after two days of history)."""
SPAN_T0 = T0 + 2 * 1440 * MIN


def history_and_day(seed: int = 7) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Two days of quiet minutes per area, then ``SPAN`` minutes with bursts (the minutes evaluated)."""
    rng = np.random.default_rng(seed)
    frames = []
    for area in ("messina", "socal"):
        n_all = 2 * 1440 + SPAN
        ms = T0 + np.arange(n_all, dtype=np.int64) * MIN
        keep = rng.random(ms.size) > 0.03  # some minutes with no ships are not stored
        ln = rng.normal(3.0, 0.5, ms.size)
        for start in rng.choice(np.arange(2 * 1440, n_all - 30, 3), size=8, replace=False):
            ln[start : start + rng.integers(3, 22)] += rng.uniform(1.5, 4.0)
        n = rng.integers(1, 9, ms.size)
        n[rng.random(ms.size) < 0.02] = 0
        frames.append(minutes_df(area, ms[keep], ln[keep], n[keep]))
    every = pd.concat(frames, ignore_index=True)
    day = every["minute"] >= pd.Timestamp(SPAN_T0, unit="ms", tz="UTC")
    return every.loc[~day].reset_index(drop=True), every.loc[day].reset_index(drop=True)


RULES_LEVEL = [
    {"name": "elevated", "area": "*", "level": "elevated", "for_minutes": 3, "clear_minutes": 5, "cooldown_minutes": 15},
    {"name": "high-messina", "area": "messina", "level": "high", "for_minutes": 2, "clear_minutes": 8,
     "cooldown_minutes": 5},
    {"name": "abs", "area": "*", "above_ln_deci": 5.5, "for_minutes": 1, "clear_minutes": 3, "cooldown_minutes": 0},
]
CONTEXT = {"baseline_days": 2, "min_baseline_minutes": 30}


def feed_live(store: Store, monitor: RiskMonitor, day: pd.DataFrame, lo: int, hi: int, *, observe_last: bool = True) -> None:
    """Minutes ``lo`` to ``hi - 1`` of the span, each written then observed (the last one not, with ``observe_last``)."""
    start = SPAN_T0
    for m in range(lo, hi):
        rows = day.loc[day["minute"] == pd.Timestamp(start + m * MIN, unit="ms", tz="UTC")]
        ships = ships_df(rows)
        store.write(rows, ships)
        if m < hi - 1 or observe_last:
            monitor.observe(rows, ships, until=start + (m + 1) * MIN)


def run_live(settings: Settings, history: pd.DataFrame, day: pd.DataFrame) -> Store:
    store = open_store(settings)
    store.write(history)
    monitor = RiskMonitor(settings, store, deliver=False).start()
    feed_live(store, monitor, day, 0, SPAN)
    return store


def run_batch(settings: Settings, history: pd.DataFrame, day: pd.DataFrame) -> Store:
    store = open_store(settings)
    store.write(history)
    monitor = RiskMonitor(settings, store, deliver=False).start()
    ships = ships_df(day)
    store.write(day, ships)
    monitor.observe(day, ships, until=SPAN_T0 + SPAN * MIN)
    return store


def test_live_minute_by_minute_equals_one_backfill_batch(tmp_path):
    history, day = history_and_day()
    live = run_live(make_settings(tmp_path / "live", RULES_LEVEL, context=CONTEXT), history, day)
    batch = run_batch(make_settings(tmp_path / "batch", RULES_LEVEL, context=CONTEXT), history, day)
    try:
        got_live, got_batch = alert_rows(live), alert_rows(batch)
        assert got_live == got_batch
        kinds = {e["type"] for e in got_live[1]["events"]}
        assert kinds == {"alert.opened", "alert.peak", "alert.closed"}
        assert {a["rule"] for a in got_live[0]["alerts"]} == {"elevated", "high-messina", "abs"}
        assert len(got_live[0]["alerts"]) >= 6
        # every stored peak percentile is the mid-rank of the peak in its baseline, computed directly
        every = pd.concat([history, day], ignore_index=True)
        for a in got_live[0]["alerts"]:
            rows = every.loc[every["area"] == a["area"]]
            ms = pd.DatetimeIndex(rows["minute"]).as_unit("ms").asi8
            peak = pd.Timestamp(a["peak_minute"]).value // 1_000_000
            x = float(rows["ln_deci"].to_numpy()[ms == peak][0])
            assert x == a["peak_ln_deci"]
            tz = "Europe/Rome" if a["area"] == "messina" else "America/Los_Angeles"
            hours = pd.DatetimeIndex(rows["minute"]).tz_convert(tz).hour.to_numpy()
            same = (hours == pd.Timestamp(peak, unit="ms", tz="UTC").tz_convert(tz).hour)
            base = rows["ln_deci"].to_numpy()[same & (ms < peak) & (ms >= peak - 2 * 1440 * MIN)]
            want = 100.0 * (np.sum(base < x) + 0.5 * np.sum(base == x)) / base.size
            assert a["peak_percentile"] == pytest.approx(want, abs=1e-9)
    finally:
        live.close()
        batch.close()


def test_the_batch_path_gives_the_contexts_of_the_per_minute_path(tmp_path):
    history, day = history_and_day(seed=3)
    settings = make_settings(tmp_path / "a", RULES_LEVEL, context=CONTEXT)
    store = run_batch(settings, history, day)
    try:
        monitor = RiskMonitor(settings, store, deliver=False).start()
        params = ContextParams(baseline_days=2, min_baseline_minutes=30)
        every = pd.concat([history, day], ignore_index=True)
        for area, tz in (("messina", "Europe/Rome"), ("socal", "America/Los_Angeles")):
            rows = every.loc[every["area"] == area]
            ms = pd.DatetimeIndex(rows["minute"]).as_unit("ms").asi8
            want = minute_context(int(ms[-1]), float(rows["ln_deci"].iloc[-1]), ms[:-1],
                                  rows["ln_deci"].to_numpy()[:-1], tz, params)
            got = monitor.latest_context(area)
            assert got is not None and got[0] == int(ms[-1])
            assert got[2].percentile == want.percentile and got[2].level == want.level
            assert got[2].baseline_minutes == want.baseline_minutes
            assert got[2].trend_15m == pytest.approx(want.trend_15m, rel=1e-12)
    finally:
        store.close()


# --------------------------------------------------------------------------- restarts


def open_episode_minute(day: pd.DataFrame, reference: Store) -> int:
    """A minute of the day (0-1439) at which some episode of the reference run is open."""
    a = next(a for a in alert_rows(reference)[0]["alerts"] if a["rule"] == "elevated" and a["closed_minute"] is not None
             and idx(a["closed_minute"]) - idx(a["opened_minute"]) >= 8)
    return idx(a["opened_minute"]) - 2 * 1440 + 5  # a few minutes into it (the span starts at 2 days)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The span fed live without a stop: its alert rows and a minute inside one of its episodes."""
    history, day = history_and_day()
    store = run_live(make_settings(tmp_path_factory.mktemp("ref"), RULES_LEVEL, context=CONTEXT), history, day)
    try:
        return alert_rows(store), open_episode_minute(day, store)
    finally:
        store.close()


@pytest.mark.parametrize("how", ["stop", "crash_before_observe", "no_saved_state"])
def test_a_restart_mid_episode_continues_it(tmp_path, how, reference):
    history, day = history_and_day()
    want, cut = reference
    want = json.loads(json.dumps(want, default=str))
    settings = make_settings(tmp_path / "run", RULES_LEVEL, context=CONTEXT)
    with open_store(settings) as store:
        store.write(history)
        first = RiskMonitor(settings, store, deliver=False).start()
        # ``crash``: minute cut - 1 is stored but never observed (kill -9 between the two writes)
        feed_live(store, first, day, 0, cut, observe_last=how != "crash_before_observe")
        assert any(e.area for e in store.open_alerts())  # stopped mid-episode
        first.stop()
        if how == "no_saved_state":
            with store.sql.engine.begin() as conn:
                conn.execute(sa.text("DELETE FROM deci_meta WHERE key = :k"), {"k": ALERT_STATE_KEY})
        second = RiskMonitor(settings, store, deliver=False).start()
        feed_live(store, second, day, cut, SPAN)
        got = json.loads(json.dumps(alert_rows(store), default=str))
    assert got == want
    ids = [e["event_id"] for e in got[1]["events"]]
    assert len(ids) == len(set(ids))


def test_observing_the_same_minutes_again_changes_nothing(tmp_path):
    settings = make_settings(tmp_path, [RULE_HOT])
    offsets, values, ships = hand_made()
    frame = minutes_df("messina", [T0 + m * MIN for m in offsets], values, ships)
    with open_store(settings) as store:
        store.write(frame)
        monitor = RiskMonitor(settings, store, deliver=False).start()
        monitor.observe(frame, None, until=T0 + 60 * MIN)
        before = alert_rows(store)
        assert monitor.observe(frame, None, until=T0 + 60 * MIN) == []
        again = RiskMonitor(settings, store, deliver=False).start()
        assert again.observe(frame, None, until=T0 + 60 * MIN) == []
        assert alert_rows(store) == before
        assert again.counters.snapshot()["ignored"] == len(frame)


def test_a_store_error_loses_nothing_and_the_next_call_catches_up(tmp_path):
    settings = make_settings(tmp_path, [RULE_HOT], busy_timeout_s=0.2)
    offsets, values, ships = hand_made()
    frame = minutes_df("messina", [T0 + m * MIN for m in offsets], values, ships)
    with open_store(settings) as store:
        monitor = RiskMonitor(settings, store, deliver=False).start()
        for m in range(61):
            rows = frame.loc[frame["minute"] == pd.Timestamp(T0 + m * MIN, unit="ms", tz="UTC")]
            store.write(rows, ships_df(rows))
            if m in (4, 5):  # the opening and the peak: another connection holds the write lock
                other = sqlite3.connect(tmp_path / "var" / "deci.sqlite", isolation_level=None)
                other.execute("BEGIN IMMEDIATE")
                try:
                    with pytest.raises(StoreError) as info:
                        monitor.observe(rows, ships_df(rows), until=T0 + (m + 1) * MIN)
                    assert info.value.kind == "locked"
                finally:
                    other.execute("ROLLBACK")
                    other.close()
                continue  # the caller gives up on this minute: the next call evaluates it from the store
            monitor.observe(rows, ships_df(rows), until=T0 + (m + 1) * MIN)
        assert events_of(store) == EXPECTED_EVENTS
        assert episodes_of(store) == EXPECTED_EPISODES
        assert monitor.counters.snapshot()["store_errors"] == 2


def test_a_bad_batch_is_logged_and_counted_not_raised(tmp_path, caplog):
    settings = make_settings(tmp_path, [RULE_HOT])
    with open_store(settings) as store:
        monitor = RiskMonitor(settings, store, deliver=False).start()
        bad = minutes_df("messina", [T0], [6.0]).drop(columns=["n_ships"])
        assert monitor.observe(bad) == []
        c = monitor.counters.snapshot()
        assert c["errors"] == 1 and "n_ships" in (c["last_error"] or "")
        good = minutes_df("messina", [T0 + m * MIN for m in range(3)], [6.0] * 3)
        store.write(good)
        assert [e.kind for e in monitor.observe(good)] == ["opened"]


# --------------------------------------------------------------------------- a month at once


def test_a_month_batch_takes_seconds(tmp_path):
    settings = make_settings(tmp_path, [RULE_HOT, *RULES_LEVEL], context={"baseline_days": 28, "min_baseline_minutes": 60})
    rng = np.random.default_rng(11)
    n = 31 * 1440
    ms = T0 + np.arange(n, dtype=np.int64) * MIN
    ln = rng.normal(3.0, 0.6, n)
    ln[rng.choice(n, 300, replace=False)] += 3.0
    month = minutes_df("messina", ms, ln)
    with open_store(settings) as store:
        monitor = RiskMonitor(settings, store, deliver=False).start()
        ships = ships_df(month.loc[month["ln_deci"] > 5.0])  # the ships of the minutes that need a top
        store.write(month, ships)
        t0 = time.perf_counter()
        events = monitor.observe(month, ships, until=int(ms[-1]) + MIN)
        took_s = time.perf_counter() - t0
        assert monitor.counters.snapshot()["minutes"] == n
        assert any(e.kind == "opened" for e in events)
        assert took_s < 20.0, f"a month took {took_s:.1f} s"
