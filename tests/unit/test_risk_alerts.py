"""service.risk.alerts: hand-made minute sequences, a dense-timeline oracle, restarts and live == batch."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ingest.errors import ConfigError
from service.risk.alerts import AlertEngine, AlertMinute, AlertRule, Episode, alert_minutes
from service.risk.context import ContextParams, ContextWindow, context_frame

MIN = 60_000
T0 = 1_760_000_000_000 // MIN * MIN


def rec(i: int, x: float, n: int = 5, level: str = "normal") -> AlertMinute:
    return AlertMinute(T0 + i * MIN, x, n, level, 50.0, ({"mmsi": 1000 + i, "share": 1.0},))


RULE = AlertRule("hot", "*", above_ln_deci=5.0)  # for 3, clear 10, cooldown 30


def kinds(events):
    return [(e.kind, (e.minute_ms - T0) // MIN) for e in events]


def test_opens_after_for_minutes_consecutive_and_the_first_is_the_opening_minute():
    eng = AlertEngine([RULE])
    ev = eng.run(("a", rec(i, x)) for i, x in enumerate([6, 6, 1, 6, 7, 6]))
    assert kinds(ev) == [("opened", 5)]
    ep = ev[0].episode
    assert (ep.opened_minute_ms - T0) // MIN == 3 and ep.state == "open"
    assert (ep.peak_minute_ms - T0) // MIN == 4 and ep.peak_ln_deci == 7
    assert ep.top == ({"mmsi": 1004, "share": 1.0},)


def test_peaks_clear_and_cooldown():
    eng = AlertEngine([RULE])
    seq = [6, 6, 6, 8, 7, 9] + [1] * 10 + [9] * 40
    ev = eng.run(("a", rec(i, x)) for i, x in enumerate(seq))
    # open at 2; peaks at 3 and 5; last above 5 -> closes at 15; cooldown to 45; run 45, 46, 47 -> opens at 47.
    assert kinds(ev) == [("opened", 2), ("peak", 3), ("peak", 5), ("closed", 15), ("opened", 47)]
    closed = ev[3].episode
    assert closed.state == "closed" and (closed.closed_minute_ms - T0) // MIN == 15
    assert (closed.peak_minute_ms - T0) // MIN == 5 and closed.peak_ln_deci == 9
    assert (ev[4].episode.opened_minute_ms - T0) // MIN == 45
    assert [e.key for e in eng.open_episodes()] == [ev[4].episode.key]


def test_a_minute_with_no_ships_is_below_and_a_gap_breaks_a_run():
    eng = AlertEngine([RULE])
    # 1: no ships (n = 0) although its ln_deci is high; 5 missing.
    ev = eng.run([("a", rec(0, 6)), ("a", rec(1, 9, n=0)), ("a", rec(2, 6)), ("a", rec(3, 6)),
                  ("a", rec(4, 6)), ("a", rec(6, 6)), ("a", rec(7, 6))])
    assert kinds(ev) == [("opened", 4)]
    eng2 = AlertEngine([RULE])
    ev2 = eng2.run([("a", rec(0, 6)), ("a", rec(1, 6)), ("a", rec(3, 6)), ("a", rec(4, 6)), ("a", rec(5, 6))])
    assert kinds(ev2) == [("opened", 5)] and (ev2[0].episode.opened_minute_ms - T0) // MIN == 3


def test_a_long_gap_closes_at_last_above_plus_clear_minutes():
    eng = AlertEngine([RULE])
    ev = eng.run([("a", rec(i, 6)) for i in range(4)] + [("a", rec(30, 1))])
    assert kinds(ev) == [("opened", 2), ("closed", 13)]
    # A gap shorter than clear_minutes does not close; the missing minutes count towards it.
    eng = AlertEngine([RULE])
    ev = eng.run([("a", rec(i, 6)) for i in range(4)] + [("a", rec(9, 1)), ("a", rec(12, 1)), ("a", rec(13, 1))])
    assert kinds(ev) == [("opened", 2), ("closed", 13)]
    # advance() closes on time with nothing stored; the later minute then changes nothing.
    eng = AlertEngine([RULE])
    eng.run([("a", rec(i, 6)) for i in range(4)])
    assert kinds(eng.advance("a", T0 + 12 * MIN)) == []
    assert kinds(eng.advance("a", T0 + 20 * MIN)) == [("closed", 13)]
    assert eng.step("a", rec(20, 9)) == []  # already final
    assert kinds(eng.run([("a", rec(i, 9)) for i in range(43, 47)])) == [("opened", 45)]


def test_level_rules_areas_and_replays():
    high = AlertRule("high-m", "messina", level="high", for_minutes=1)
    elev = AlertRule("elev", "*", level="elevated", for_minutes=2, clear_minutes=1)
    eng = AlertEngine([high, elev])
    seq = [("messina", rec(0, 1, level="high")), ("solent", rec(0, 1, level="elevated")),
           ("solent", rec(1, 1, level="high")), ("messina", rec(1, 1, level="unknown")),
           ("solent", rec(2, 1, level="normal"))]
    got = [(e.episode.rule, e.episode.area, e.kind, (e.minute_ms - T0) // MIN) for e in eng.run(seq)]
    # messina 1 is "unknown": below for both rules, but high-m needs 10 minutes below to close.
    assert got == [("high-m", "messina", "opened", 0), ("elev", "solent", "opened", 1), ("elev", "solent", "closed", 2)]
    # The same minutes again (a replay after a restart): nothing new.
    assert eng.run(seq) == []
    with pytest.raises(ConfigError, match="exactly one"):
        AlertRule("bad", level="high", above_ln_deci=3.0)
    with pytest.raises(ConfigError, match="exactly one"):
        AlertRule("bad")


def oracle(rule: AlertRule, stored: dict[int, tuple[float, int]]):
    """Episodes on a dense timeline of minute numbers: a missing minute is below. Independent of the engine's gaps."""
    out, run, start, peak, ep, last, cool = [], 0, None, None, None, None, -10**9
    for m in range(min(stored), max(stored) + 1):
        x, n = stored.get(m, (0.0, 0))
        above = n > 0 and x >= rule.above_ln_deci
        if ep is not None:
            if above:
                last = m
                if x > ep["peak"][1]:
                    ep["peak"] = (m, x)
                    out.append(("peak", m))
            elif m - last >= rule.clear_minutes:
                out.append(("closed", m))
                ep, cool = None, m + rule.cooldown_minutes
        elif above and m >= cool:
            run += 1
            if run == 1:
                start, peak = m, (m, x)
            elif x > peak[1]:
                peak = (m, x)
            if run >= rule.for_minutes:
                ep, last, run = {"open": start, "peak": peak}, m, 0
                out.append(("opened", m))
        else:
            run = 0
    return out


sequences = st.lists(
    st.tuples(st.integers(1, 14), st.sampled_from([0.0, 2.5, 4.0, 5.0, 6.5, 8.0, 9.0, 9.5]), st.integers(0, 5)),
    min_size=1, max_size=80,
)
rules = st.builds(
    AlertRule, name=st.just("r"), above_ln_deci=st.sampled_from([3.0, 5.0, 8.0]),
    for_minutes=st.integers(1, 4), clear_minutes=st.integers(1, 12), cooldown_minutes=st.integers(0, 20),
)


def _stored(steps):
    out, m = {}, 0
    for gap, x, n in steps:
        m += gap if gap > 3 else 1  # mostly consecutive minutes, sometimes a gap
        out[m] = (round(x, 3), n)
    return out


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(steps=sequences, rule=rules)
def test_engine_equals_dense_oracle_and_survives_a_restart_at_every_split(steps, rule):
    stored = _stored(steps)
    minutes = [("a", rec(m, x, n)) for m, (x, n) in sorted(stored.items())]
    straight = AlertEngine([rule]).run(minutes)
    assert kinds(straight) == oracle(rule, stored)
    for split in range(len(minutes) + 1):
        first = AlertEngine([rule])
        before = first.run(minutes[:split])
        state = json.loads(json.dumps(first.state()))  # what the store persists
        second = AlertEngine.restored([rule], state)
        replayed = second.run(minutes[max(0, split - 3) : split])  # a replay of minutes already counted
        after = second.run(minutes[split:])
        assert replayed == []
        assert before + after == straight


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(steps=sequences, rule=rules)
def test_rebuilt_from_stored_episodes_and_recent_minutes_continues_exactly(steps, rule):
    # After a kill -9 without a saved state: the store's episodes and last minutes are enough.
    stored = _stored(steps)
    minutes = [("a", rec(m, x, n)) for m, (x, n) in sorted(stored.items())]
    straight = AlertEngine([rule]).run(minutes)
    for split in range(1, len(minutes) + 1):
        first = AlertEngine([rule])
        before = first.run(minutes[:split])
        table: dict[str, Episode] = {}  # the alerts table: each episode as last written
        for ev in before:
            table[ev.episode.key] = ev.episode
        last = minutes[split - 1][1].minute_ms
        span = first.history_minutes() * MIN
        recent = {"a": [am for _, am in minutes[:split] if am.minute_ms > last - span]}
        second = AlertEngine.rebuild([rule], table.values(), recent, {"a": last})
        assert before + second.run(minutes[split:]) == straight


def test_load_refuses_another_state_version_and_reports_dropped_rules():
    eng = AlertEngine([RULE, AlertRule("other", above_ln_deci=1.0, for_minutes=1)])
    eng.run([("a", rec(0, 6))])
    state = eng.state()
    assert AlertEngine([RULE]).load(state) == ["other:a"]
    with pytest.raises(ConfigError, match="version"):
        AlertEngine([RULE]).load({**state, "version": 99})


def test_episode_json_and_event_ids_are_stable():
    ev = AlertEngine([RULE]).run(("a", rec(i, 6 + i)) for i in range(5))
    again = AlertEngine([RULE]).run(("a", rec(i, 6 + i)) for i in range(5))
    assert [e.id for e in ev] == [e.id for e in again] and len({e.id for e in ev}) == len(ev)
    ep = ev[-1].episode
    assert Episode.from_json(json.loads(json.dumps(ep.to_json()))) == ep
    d = ep.as_dict()
    assert d["opened_minute"] == pd.Timestamp(T0, unit="ms", tz="UTC").strftime("%Y-%m-%dT%H:%M:%SZ")
    assert d["closed_minute"] is None and d["peak_ln_deci"] == 10.0
    json.dumps(ev[-1].as_dict(), allow_nan=False)


def test_live_and_batch_give_the_same_episodes():
    # Three days of a noisy series with two bursts; live: ContextWindow + step per minute;
    # batch: context_frame over the whole range + the same engine over the rows.
    rng = np.random.default_rng(7)
    n = 3 * 1440
    t = T0 + np.arange(n, dtype=np.int64) * MIN
    keep = rng.random(n) > 0.05  # some minutes with no ships: not stored
    v = rng.normal(3.0, 0.5, n)
    v[2 * 1440 + 100 : 2 * 1440 + 130] += 6.0
    v[2 * 1440 + 300 : 2 * 1440 + 304] += 6.0
    t, v = t[keep], v[keep]
    params = ContextParams(baseline_days=1, min_baseline_minutes=30)
    rules = [AlertRule("high-any", level="high"), AlertRule("abs", above_ln_deci=8.0, for_minutes=2)]

    window = ContextWindow("Europe/Rome", params)
    live_engine = AlertEngine(rules)
    live = []
    for m, x in zip(t.tolist(), v.tolist(), strict=True):
        live.extend(live_engine.step("messina", AlertMinute.of(m, x, 4, window.observe(m, x))))

    frame = pd.DataFrame({"minute": pd.to_datetime(t, unit="ms", utc=True), "ln_deci": v, "n_ships": 4})
    ctx = context_frame(frame, "Europe/Rome", params)
    joined = frame.merge(ctx, on="minute")
    batch = AlertEngine(rules).run(("messina", am) for am in alert_minutes(joined))
    assert [e.as_dict() for e in live] == [e.as_dict() for e in batch]
    opened = [e for e in live if e.kind == "opened"]
    assert {e.episode.rule for e in opened} == {"high-any", "abs"}  # the bursts were found
