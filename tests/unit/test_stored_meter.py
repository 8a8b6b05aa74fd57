"""StoredMeter: /metrics counters follow what the store holds, each row's counts once.

The live worker rewrites the ingest_stats rows of the last hour on every close; here the same
minute is written again and again with growing counts, a write is retried, and a minute is read
back from the store, and the counters must end equal to the last stored values (summed here by hand).
"""

from __future__ import annotations

from collections import Counter

import pandas as pd

from ingest.counts import MinuteCounts
from service import metrics
from service.pipeline import StoredMeter, stats_frame

T0 = 1_514_764_800_000


def value(name: str, **labels: str) -> float:
    got = metrics.REGISTRY.get_sample_value(name, labels)
    return 0.0 if got is None else got


def counts(messages: int, positions: int, bad: int = 0, late: int = 0, heading: int = 0) -> MinuteCounts:
    c = MinuteCounts(messages=messages, positions=positions, late=late, rejected=bad,
                     rejects=Counter({"bad_checksum": bad} if bad else {}))
    if heading:
        c.warn("heading_out_of_range", heading)
    return c


def minutes(area: str, *ms: int) -> pd.DataFrame:
    return pd.DataFrame({"area": [area] * len(ms), "minute": pd.to_datetime(list(ms), unit="ms", utc=True)})


def test_rewritten_rows_retried_writes_and_rows_read_back_are_counted_once():
    source, area = "meter:test-once", "meter-area"
    before = {k: value("deci_ingest_rejects_total", reason=k) for k in ("bad_checksum", "late")}
    warned_before = value("deci_ingest_field_warnings_total", reason="heading_out_of_range")
    meter = StoredMeter(source)
    m0, m1, m2 = T0, T0 + 60_000, T0 + 120_000
    per = {m0: counts(10, 8, bad=1)}
    meter.stored(minutes(area, m0), stats_frame(source, per, [m0]))
    per[m0] = counts(12, 9, bad=1, late=2)  # late reports add to the closed minute
    per[m1] = counts(5, 5, heading=1)
    batch = (minutes(area, m1), stats_frame(source, per, [m0, m1]))
    meter.stored(*batch)
    meter.stored(*batch)  # the same write retried (the checkpoint failed after the store took it)
    meter.forget_before(m2 + 3_600_000)  # an hour later: both minutes forgotten
    stored_m0 = counts(12, 9, bad=1, late=2)
    meter.known(m0, stored_m0)  # a very late report: the stored row is read back, then added to
    per = {m0: counts(13, 10, bad=1, late=3)}
    meter.stored(None, stats_frame(source, per, [m0]))
    # the store now holds m0 = (13, 10, bad 1, late 3) and m1 = (5, 5, heading 1)
    assert value("deci_ingest_messages_total", source=source) == 13 + 5
    assert value("deci_ingest_positions_total", source=source) == 10 + 5
    assert value("deci_ingest_rejects_total", reason="bad_checksum") - before["bad_checksum"] == 1
    assert value("deci_ingest_rejects_total", reason="late") - before["late"] == 3
    assert value("deci_ingest_field_warnings_total", reason="heading_out_of_range") - warned_before == 1
    assert value("deci_minutes_computed_total", area=area) == 2
