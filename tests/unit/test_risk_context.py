"""service.risk.context: percentile, level and trend against a direct loop over the stored minutes."""

from __future__ import annotations

import math
from datetime import UTC, datetime
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.risk.context import (
    ContextParams,
    ContextWindow,
    context_frame,
    context_of_row,
    minute_context,
)

MIN = 60_000
DAY = 86_400_000
# 2026-10-24 22:00 UTC: the night Europe/Rome goes back from CEST to CET (02:00-03:00 twice).
AUTUMN_MS = int(datetime(2026, 10, 24, 22, tzinfo=UTC).timestamp() * 1000)


def brute(t: list[int], v: list[float], i: int, tz: str, p: ContextParams):
    """Context of minute i by a plain loop: datetime hours, no bisection, no numpy."""
    zone = ZoneInfo(tz)
    m, x = t[i], v[i]
    hour = datetime.fromtimestamp(m / 1000, UTC).astimezone(zone).hour
    base = [
        v[j]
        for j in range(len(t))
        if m - p.baseline_days * DAY <= t[j] < m and datetime.fromtimestamp(t[j] / 1000, UTC).astimezone(zone).hour == hour
    ]
    n = len(base)
    pct = None if n == 0 else 100.0 * (sum(b < x for b in base) + 0.5 * sum(b == x for b in base)) / n
    recent = [v[j] for j in range(len(t)) if m - 15 * MIN <= t[j] < m]
    trend = None if not recent else x - math.fsum(recent) / len(recent)
    known = n >= p.min_baseline_minutes and n > 0
    hi = (x >= p.high_ln_deci) if p.high_ln_deci is not None else (known and pct >= p.levels_high)
    el = (x >= p.elevated_ln_deci) if p.elevated_ln_deci is not None else (known and pct >= p.levels_elevated)
    if hi:
        level = "high"
    elif el:
        level = "elevated"
    elif not known and (p.high_ln_deci is None or p.elevated_ln_deci is None):
        level = "unknown"
    else:
        level = "normal"
    return pct, level, n, trend


def _same(got, want):
    pct, level, n, trend = want
    assert got.baseline_minutes == n
    assert got.level == level
    assert got.percentile == pct  # same formula on the same counts: exact
    if trend is None:
        assert got.trend_15m is None
    else:
        assert got.trend_15m == pytest.approx(trend, abs=1e-9)


minutes_strategy = st.lists(
    st.tuples(st.integers(1, 90), st.sampled_from([0.0, 1.0, 1.5, 2.0, 3.25, 7.0])), min_size=1, max_size=120
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    steps=minutes_strategy,
    baseline_days=st.integers(1, 2),
    min_baseline=st.integers(0, 4),
    fixed=st.sampled_from([(None, None), (2.0, None), (None, 3.0), (1.5, 3.0)]),
    tz=st.sampled_from(["Europe/Rome", "America/Los_Angeles", "UTC"]),
)
def test_window_frame_and_direct_agree_with_brute_force(steps, baseline_days, min_baseline, fixed, tz):
    p = ContextParams(
        baseline_days=baseline_days, min_baseline_minutes=min_baseline, levels_elevated=60.0, levels_high=85.0,
        elevated_ln_deci=fixed[0], high_ln_deci=fixed[1],
    )
    # Minutes a few to 90 minutes apart, starting just before the autumn DST change, over a few days.
    t, v, m = [], [], AUTUMN_MS - 6 * 3_600_000
    for gap, x in steps:
        m += gap * MIN * 7
        t.append(m)
        v.append(x)
    window = ContextWindow(tz, p)
    frame = context_frame(pd.DataFrame({"minute": pd.to_datetime(t, unit="ms", utc=True), "ln_deci": v}), tz, p)
    for i in range(len(t)):
        want = brute(t, v, i, tz, p)
        _same(window.observe(t[i], v[i]), want)
        _same(context_of_row(frame.iloc[i]), want)
        _same(minute_context(t[i], v[i], t, v, tz, p), want)


def test_dst_repeated_hour_holds_both_passes():
    # 00:30 UTC is 02:30 CEST, 01:30 UTC is 02:30 CET: the same local hour 2 on the wall clock.
    first = AUTUMN_MS + 150 * MIN  # 2026-10-25 00:30 UTC
    second = first + 60 * MIN
    ctx = minute_context(second, 5.0, [first], [4.0], "Europe/Rome", ContextParams(min_baseline_minutes=1))
    assert (ctx.baseline_minutes, ctx.percentile, ctx.level) == (1, 100.0, "high")
    # Not in the baseline of the next UTC hour (local 03:30 CET).
    ctx = minute_context(second + 60 * MIN, 5.0, [first], [4.0], "Europe/Rome", ContextParams(min_baseline_minutes=1))
    assert ctx.baseline_minutes == 0 and ctx.percentile is None and ctx.level == "unknown"


def test_mid_rank_levels_and_unknown():
    tz = "UTC"
    start = int(datetime(2026, 1, 1, tzinfo=UTC).timestamp() * 1000)
    # 100 days of one minute at 12:00 with ln DECI 0..99: a value equal to 95 has 95 below and 1 equal.
    t = [start + d * DAY + 12 * 3_600_000 for d in range(100)]
    v = [float(d) for d in range(100)]
    m = t[-1] + DAY
    p = ContextParams(baseline_days=200, min_baseline_minutes=100)
    ctx = minute_context(m, 95.0, t, v, tz, p)
    assert ctx.percentile == pytest.approx(95.5) and ctx.level == "elevated" and ctx.baseline_minutes == 100
    assert minute_context(m, 99.0, t, v, tz, p).level == "high"  # 99.5
    assert minute_context(m, 10.0, t, v, tz, p).level == "normal"
    assert minute_context(m, 99.0, t, v, tz, ContextParams(baseline_days=200, min_baseline_minutes=101)).level == "unknown"
    # Only 28 days count by default: the baseline is the last 28 days' minutes (72..99).
    ctx = minute_context(m, 95.0, t, v, tz, ContextParams(min_baseline_minutes=1))
    assert ctx.baseline_minutes == 28 and ctx.percentile == pytest.approx(100 * (23 + 0.5) / 28)
    # Fixed limits decide even without a baseline.
    fixed = ContextParams(elevated_ln_deci=5.0, high_ln_deci=9.0)
    assert [minute_context(m, x, [], [], tz, fixed).level for x in (4.9, 5.0, 9.0)] == ["normal", "elevated", "high"]
    # No previous minute within 15 minutes: no trend.
    assert minute_context(m, 1.0, t, v, tz, p).trend_15m is None


def test_trend_is_over_the_previous_fifteen_minutes_only():
    t = [0, 5 * MIN, 10 * MIN, 20 * MIN, 24 * MIN]
    v = [100.0, 1.0, 2.0, 3.0, 4.0]
    ctx = minute_context(25 * MIN, 10.0, t, v, "UTC", ContextParams())
    assert ctx.trend_15m == pytest.approx(10.0 - (2.0 + 3.0 + 4.0) / 3)  # 10, 20, 24 are in [10, 25)


def test_window_replaces_a_restored_minute_and_seeds_from_history():
    p = ContextParams(baseline_days=1, min_baseline_minutes=0)
    hist_t = [i * 60 * MIN for i in range(30)]  # one minute an hour, 30 hours
    hist_v = [float(i % 7) for i in range(30)]
    w = ContextWindow("UTC", p)
    w.seed(hist_t[::-1], hist_v[::-1])
    m = hist_t[-1] + 60 * MIN
    want = minute_context(m, 3.0, hist_t, hist_v, "UTC", p)
    assert w.context(m, 3.0) == want
    w.observe(m, 3.0)
    w.add(m, 6.0)  # stored again with another value
    nxt = m + DAY
    assert w.context(nxt, 4.0) == minute_context(nxt, 4.0, [*hist_t, m], [*hist_v, 6.0], "UTC", p)
    assert len(w) <= 25  # only a day is kept


def test_context_frame_since_and_integer_minutes():
    t = np.arange(0, 200 * MIN, MIN, dtype=np.int64)
    v = np.sin(np.arange(200))
    full = context_frame(pd.DataFrame({"minute": t, "ln_deci": v}), "Europe/Rome", ContextParams(min_baseline_minutes=5))
    part = context_frame(
        pd.DataFrame({"minute": t, "ln_deci": v}), "Europe/Rome", ContextParams(min_baseline_minutes=5),
        since=pd.Timestamp(150 * MIN, unit="ms", tz="UTC"),
    )
    assert len(full) == 200 and len(part) == 50
    pd.testing.assert_frame_equal(full.iloc[150:].reset_index(drop=True), part)
    assert set(full["level"]) <= {"unknown", "normal", "elevated", "high"}


@pytest.mark.parametrize("name", ["service.risk.context", "service.risk.explain", "service.risk.alerts"])
def test_doctests_of_the_risk_modules(name):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0


def test_empty_frame_and_windows_from_settings():
    from service.risk.context import windows_from_settings
    from service.settings import load_settings

    out = context_frame(pd.DataFrame({"minute": pd.to_datetime([], utc=True), "ln_deci": []}), "UTC")
    assert out.empty and list(out.columns) == ["minute", "percentile", "level", "baseline_minutes", "trend_15m"]
    s = load_settings(environ={"DECI_CONTEXT__BASELINE_DAYS": "3"})
    windows = windows_from_settings(s)
    assert list(windows) == [a.name for a in s.areas]
    assert windows["socal"].tz == ZoneInfo("America/Los_Angeles") and windows["messina"].params.baseline_days == 3
