"""The report-interval tracker and the static lookup (docs/method.md §5-6) on hand-made sequences."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from ingest.errors import InputError
from ingest.vessels import PositionHistory, StaticHistory, latest_statics, nominal_interval_s

S = 1000  # ms per second
T0 = 1_700_000_040_000  # a whole minute


def positions(rows: list[tuple[int, float, float, int, str]]) -> pd.DataFrame:
    """rows of (mmsi, t_s after T0, sog_knots, nav_status, class)."""
    return pd.DataFrame({
        "time_ms": [T0 + int(round(t * S)) for _, t, _, _, _ in rows],
        "mmsi": [m for m, *_ in rows],
        "sog_knots": [s for _, _, s, _, _ in rows],
        "nav_status": [n for *_, n, _ in rows],
        "ship_class": [c for *_, c in rows],
    })


def interval(pos: pd.DataFrame, mmsi: int, end_s: float, **kw) -> float:
    return float(PositionHistory(pos).interval_s([mmsi], [T0 + int(end_s * S)], **kw)[0])


def test_mean_of_regular_gaps() -> None:
    pos = positions([(211000001, t, 10.0, 0, "A") for t in (0, 10, 20, 30, 40)])
    assert interval(pos, 211000001, 60) == pytest.approx(10.0)


def test_mean_of_irregular_gaps_is_sum_over_count() -> None:
    times = [0, 4, 10, 22, 23]
    pos = positions([(211000001, t, 10.0, 0, "A") for t in times])
    expected = np.mean(np.diff(times))
    assert interval(pos, 211000001, 60) == pytest.approx(expected)


def test_duplicate_timestamps_give_no_gap() -> None:
    pos = positions([(211000001, t, 10.0, 0, "A") for t in (0, 10, 10, 10, 30)])
    # gaps 10 and 20 (the zero gaps do not count)
    assert interval(pos, 211000001, 60) == pytest.approx(15.0)


def test_gap_longer_than_max_gap_is_left_out() -> None:
    pos = positions([(211000001, t, 10.0, 0, "A") for t in (0, 6, 12, 400, 406)])
    assert interval(pos, 211000001, 420, max_gap_s=300) == pytest.approx(6.0)
    # a gap of exactly max_gap_s is kept
    pos2 = positions([(211000001, t, 10.0, 0, "A") for t in (0, 100, 400)])
    assert interval(pos2, 211000001, 420, max_gap_s=300) == pytest.approx(200.0)


def test_window_edges_start_inclusive_end_exclusive() -> None:
    # window [E - 600, E) with E = 700: reports at 100 (in, start edge), 90 (out), 700 (out, end edge)
    pos = positions([(211000001, t, 10.0, 0, "A") for t in (90, 100, 130, 700)])
    assert interval(pos, 211000001, 700) == pytest.approx(30.0)  # only 100 -> 130
    # 1 s later the window [101, 701) has lost 100 and gained 700: only 130 -> 700 is left
    assert interval(pos, 211000001, 701) == pytest.approx(570.0)


def test_only_past_reports_count() -> None:
    pos = positions([(211000001, t, 10.0, 0, "A") for t in (0, 10, 20, 25, 26, 27)])
    assert interval(pos, 211000001, 21) == pytest.approx(10.0)
    assert interval(pos, 211000001, 27) == pytest.approx(np.mean([10, 10, 5, 1]))


def test_ships_do_not_mix() -> None:
    pos = positions([(211000001, 0, 10, 0, "A"), (211000002, 5, 10, 0, "A"),
                     (211000001, 10, 10, 0, "A"), (211000002, 25, 10, 0, "A")])
    h = PositionHistory(pos)
    got = h.interval_s([211000001, 211000002], [T0 + 60 * S] * 2)
    assert got.tolist() == pytest.approx([10.0, 20.0])


@pytest.mark.parametrize(
    ("cls", "sog", "nav", "expected"),
    [("A", 0.0, 1, 180.0), ("A", 3.0, 5, 180.0), ("A", 3.1, 5, 10.0), ("A", 0.0, 0, 10.0),
     ("A", 14.0, 0, 10.0), ("A", 14.1, 0, 6.0), ("A", 23.0, 0, 6.0), ("A", 23.5, 0, 2.0),
     ("B", 2.0, -1, 180.0), ("B", 2.1, -1, 30.0), ("A", np.nan, 0, 10.0), ("A", np.nan, 1, 180.0),
     ("B", np.nan, -1, 30.0)],
)
def test_fallback_nominal_interval(cls: str, sog: float, nav: int, expected: float) -> None:
    # one report only: no gap, so t is the nominal interval of that (last) report
    pos = positions([(211000001, 5, sog, nav, cls)])
    assert interval(pos, 211000001, 60) == expected


def test_fallback_uses_the_last_report_before_the_window_end() -> None:
    # a coverage hole: gaps of 700 s are left out; the last report (class A at 20 kn) gives 6 s
    pos = positions([(211000001, 0, 5.0, 0, "A"), (211000001, 700, 20.0, 0, "A"), (211000001, 1400, 30.0, 0, "A")])
    assert interval(pos, 211000001, 800) == 6.0
    assert interval(pos, 211000001, 1401) == 2.0
    assert interval(pos, 211000001, 800, fallback=False) != interval(pos, 211000001, 800)


def test_unknown_ship_or_no_past_report_is_nan() -> None:
    pos = positions([(211000001, 30, 5.0, 0, "A")])
    h = PositionHistory(pos)
    got = h.interval_s([211000009, 211000001], [T0 + 60 * S, T0 + 10 * S])
    assert np.isnan(got).all()


def test_nominal_vectorised_matches_scalars() -> None:
    got = nominal_interval_s(["A", "B", "A"], [1.0, 1.0, 30.0], [5, 0, 0])
    assert got.tolist() == [180.0, 180.0, 2.0]


def test_interval_rejects_bad_window() -> None:
    pos = positions([(211000001, 0, 5.0, 0, "A")])
    with pytest.raises(InputError, match="interval_window_s"):
        PositionHistory(pos).interval_s([211000001], [T0], interval_window_s=0)


def statics(rows: list[tuple[int, float, float]]) -> pd.DataFrame:
    return pd.DataFrame({"mmsi": [m for m, _, _ in rows], "time_ms": [T0 + int(t * S) for _, t, _ in rows],
                         "length_m": [L for *_, L in rows]})


def test_length_latest_at_or_before() -> None:
    st = statics([(211000001, 10, 100.0), (211000001, 50, 120.0), (211000001, 70, np.nan),
                  (211000002, 0, 30.0)])
    h = StaticHistory(st)
    at = [T0 + 5 * S, T0 + 10 * S, T0 + 49 * S, T0 + 50 * S, T0 + 90 * S]
    got = h.length_at([211000001] * 5, at)
    assert np.isnan(got[0])
    assert got[1:].tolist() == [100.0, 100.0, 120.0, 120.0]  # the NaN static at 70 does not erase 120
    assert h.length_at([211000002, 211000003], [T0 + 90 * S] * 2, default_length_m=80.0).tolist() == [30.0, 80.0]


def test_zero_length_is_unknown() -> None:
    h = StaticHistory(statics([(211000001, 0, 0.0)]))
    assert np.isnan(h.length_at([211000001], [T0 + S])[0])


def test_latest_statics_keeps_one_known_row_per_ship() -> None:
    st = statics([(211000001, 10, 100.0), (211000001, 50, 120.0), (211000001, 70, np.nan), (211000002, 0, 30.0)])
    got = latest_statics(st)
    assert dict(zip(got["mmsi"], got["length_m"], strict=True)) == {211000001: 120.0, 211000002: 30.0}
    assert latest_statics(st, at_ms=T0 + 20 * S)["length_m"].tolist() == [100.0, 30.0]


def test_queries_before_the_first_row_find_nothing() -> None:
    # the earliest static of all ships is at T0; a question just before it must not see it
    h = StaticHistory(statics([(211000001, 0, 100.0), (211000002, 0, 50.0)]))
    got = h.length_at([211000001, 211000002, 211000002], [T0 - 1, T0 - 1, T0])
    assert np.isnan(got[:2]).all() and got[2] == 50.0
    ph = PositionHistory(positions([(211000001, 0, 5.0, 0, "A"), (211000002, 0, 5.0, 0, "A")]))
    assert ph.last_before([211000002, 211000002], [T0, T0 + 1]).tolist()[0] == -1


def test_a_later_static_with_zero_dimensions_makes_the_length_unknown() -> None:
    """docs/method.md §6: the most recent static report gives the length; 0 means unknown."""
    statics = pd.DataFrame({
        "time_ms": [1_000, 2_000, 3_000, 4_000],
        "mmsi": [211111111, 211111111, 222222222, 222222222],
        "length_m": [100.0, np.nan, 50.0, np.nan],
        "to_bow_m": [60.0, 0.0, 30.0, np.nan],      # 211111111 then sends 0/0: unknown
        "to_stern_m": [40.0, 0.0, 20.0, np.nan],    # 222222222 then sends no dimensions (24 part A)
    })
    hist = StaticHistory(statics)
    got = hist.length_at(np.array([211111111, 211111111, 222222222]), np.array([1_500, 2_500, 4_500]))
    assert got[0] == 100.0 and np.isnan(got[1]) and got[2] == 50.0
    assert hist.length_at(np.array([211111111]), np.array([2_500]), default_length_m=80.0)[0] == 80.0
    kept = latest_statics(statics).set_index("mmsi")
    assert np.isnan(kept.loc[211111111, "length_m"]) and kept.loc[222222222, "length_m"] == 50.0
