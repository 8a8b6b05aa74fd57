"""Per-minute snapshots of two real AIS samples, checked against independent computations.

* stonesoup_solent: 85 minutes of decoded positions (export reader -> snapshots);
* simpleais/sample.ais: a 7-minute raw NMEA log with receive-time prefixes and
  duplicates heard by two receivers (NMEA decoder -> snapshots).

The expected ship counts, positions and report intervals are recomputed here
with the standard library, pandas and pyais directly, not with the modules
under test.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from datetime import datetime

import numpy as np
import pandas as pd
import pytest

from ingest.areas import Area
from ingest.exports import read_export
from ingest.nmea import NmeaDecoder
from ingest.radius import radius_terms
from ingest.snapshots import SnapshotParams, build_snapshots
from tests.conftest import ais_corpus

MINUTE_MS = 60_000
SOLENT = Area.from_bbox("solent", [-1.60, 50.50, -0.70, 50.95])
SOCAL = Area.from_bbox("socal", [-121.5, 32.0, -117.0, 34.6])


def nominal_a(sog: float) -> float:
    """ITU-R M.1371 Class A, status unknown (the Solent file has no status)."""
    if math.isnan(sog) or sog <= 14:
        return 10.0
    return 6.0 if sog <= 23 else 2.0


@pytest.fixture(scope="module")
def solent_rows() -> list[tuple[int, int, float, float, float]]:
    path = next(ais_corpus("stonesoup_solent").glob("*.csv"))
    seen: set[tuple[str, str, str, str]] = set()
    rows = []
    with path.open(newline="") as fh:
        for r in csv.DictReader(fh):
            key = (r["MMSI"], r["Time"], r["Latitude_degrees"], r["Longitude_degrees"])
            if key in seen:
                continue
            seen.add(key)
            t = datetime.fromisoformat(r["Time"] + "+00:00")
            ms = int(t.timestamp()) * 1000 + t.microsecond // 1000
            rows.append((ms, int(r["MMSI"]), float(r["Latitude_degrees"]), float(r["Longitude_degrees"]),
                         float(r["SOG_knots"])))
    return rows


@pytest.fixture(scope="module")
def solent_snapshots() -> pd.DataFrame:
    path = next(ais_corpus("stonesoup_solent").glob("*.csv"))
    got = read_export(path)
    return build_snapshots(got.positions, got.statics, [SOLENT], SnapshotParams(default_length_m=100.0))


def test_solent_ship_counts_per_minute(solent_rows, solent_snapshots) -> None:
    lon0, lat0, lon1, lat1 = SOLENT.bbox
    ships: dict[int, set[int]] = defaultdict(set)
    for ms, mmsi, lat, lon, _ in solent_rows:
        if lon0 <= lon <= lon1 and lat0 <= lat <= lat1:
            ships[ms // MINUTE_MS * MINUTE_MS].add(mmsi)
    expected = {m: len(s) for m, s in ships.items()}
    got = solent_snapshots.groupby("minute").size()
    got_ms = dict(zip(pd.DatetimeIndex(got.index).asi8 // 1_000_000, got.to_numpy(), strict=True))
    assert len(expected) == 85
    assert got_ms == expected
    assert 34 <= min(expected.values()) and max(expected.values()) <= 55


def test_solent_last_positions_and_intervals(solent_rows, solent_snapshots) -> None:
    by_ship: dict[int, list[tuple[int, float, float, float]]] = defaultdict(list)
    for ms, mmsi, lat, lon, sog in solent_rows:  # file order = arrival order
        by_ship[mmsi].append((ms, lat, lon, sog))
    lon0, lat0, lon1, lat1 = SOLENT.bbox
    sample = solent_snapshots.iloc[::7]
    for row in sample.itertuples(index=False):
        m = int(pd.Timestamp(row.minute).value // 1_000_000)
        end = m + MINUTE_MS
        reports = by_ship[row.mmsi]
        inside = [r for r in reports if m <= r[0] < end and lon0 <= r[2] <= lon1 and lat0 <= r[1] <= lat1]
        last = max(range(len(inside)), key=lambda i: (inside[i][0], i))
        assert (row.lat, row.lon, row.sog_knots) == inside[last][1:]
        times = sorted({r[0] for r in reports if end - 600_000 <= r[0] < end})
        gaps = [b - a for a, b in zip(times, times[1:], strict=False) if 0 < b - a <= 600_000]
        if gaps:
            assert row.interval_s == pytest.approx(sum(gaps) / len(gaps) / 1000.0, rel=1e-12)
        else:
            before = [r for r in reports if r[0] < end]
            last_any = max(range(len(before)), key=lambda i: (before[i][0], i))
            assert row.interval_s == nominal_a(before[last_any][3])
        assert row.length_m == 100.0


def test_solent_radii_match_one_snapshot_at_a_time(solent_snapshots) -> None:
    snaps = [ships for _, ships in solent_snapshots.groupby("minute", sort=True)]
    assert len(snaps) == 85
    moving = 0
    for sh in snaps[::10]:
        terms = radius_terms(sh["x_deg"], sh["y_deg"], sh["sog_knots"], sh["interval_s"], sh["length_m"])
        assert np.array_equal(sh["radius_deg"].to_numpy(), terms.radius_deg)
        assert np.array_equal(sh["d_min_deg"].to_numpy(), terms.d_min_deg)
        moving += int((terms.radius_deg > 0).sum())
        assert np.array_equal(sh["radius_deg"].to_numpy() > 0, sh["sog_knots"].fillna(0).to_numpy() > 0)
    assert moving > 0


def test_solent_local_mode_counts_equal_degrees_mode() -> None:
    path = next(ais_corpus("stonesoup_solent").glob("*.csv"))
    got = read_export(path)
    local = Area.from_bbox("solent", list(SOLENT.bbox), coord_mode="local")
    a = build_snapshots(got.positions, got.statics, [SOLENT], SnapshotParams(default_length_m=100.0))
    b = build_snapshots(got.positions, got.statics, [local], SnapshotParams(default_length_m=100.0))
    assert a[["minute", "mmsi"]].equals(b[["minute", "mmsi"]])
    assert not np.allclose(a["x_deg"], b["x_deg"])
    x, y = local.to_xy(b["lon"].to_numpy(), b["lat"].to_numpy())
    assert np.array_equal(b["x_deg"].to_numpy(), x) and np.array_equal(b["y_deg"].to_numpy(), y)


def independent_simpleais_counts(path) -> dict[int, int]:
    """Ships with a valid position report inside socal per minute, via pyais and our own dedup."""
    from pyais import decode
    from pyais.exceptions import AISBaseException

    first_seen: dict[str, int] = {}
    ships: dict[int, set[int]] = defaultdict(set)
    pending: list[str] = []
    lon0, lat0, lon1, lat1 = SOCAL.bbox
    t_first = None
    with open(path, encoding="ascii", errors="replace") as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            epoch, _, sentence = line.partition(" ")
            parts = sentence.split(",")
            count, index = int(parts[1]), int(parts[2])
            if index == 1:
                pending = []
                t_first = int(round(float(epoch) * 1000))
            pending.append(sentence)
            if index != count:
                continue
            payload = "".join(p.split(",")[5] for p in pending)
            ms = t_first
            prev = first_seen.get(payload)
            if prev is not None and ms - prev <= 10_000:
                continue
            first_seen[payload] = ms
            try:
                msg = decode(*pending)
            except (AISBaseException, ValueError):
                continue
            if msg.msg_type not in (1, 2, 3, 18, 19, 27):
                continue
            lat, lon = msg.lat, msg.lon
            if lat is None or lon is None or lat == 91 or lon == 181 or not (100_000_000 <= msg.mmsi <= 999_999_999):
                continue
            if lon0 <= lon <= lon1 and lat0 <= lat <= lat1:
                ships[ms // MINUTE_MS * MINUTE_MS].add(msg.mmsi)
    return {m: len(s) for m, s in ships.items()}


def test_simpleais_ship_counts_per_minute() -> None:
    path = ais_corpus("simpleais") / "sample.ais"
    dec = NmeaDecoder(dedup_window_s=10)
    with open(path, encoding="ascii", errors="replace") as fh:
        for line in fh:
            dec.feed(line)
    dec.finish()
    positions, statics = dec.take_positions(), dec.take_statics()
    snap = build_snapshots(positions, statics, [SOCAL], SnapshotParams(default_length_m=100.0))
    got = snap.groupby("minute").size()
    got_ms = dict(zip(pd.DatetimeIndex(got.index).asi8 // 1_000_000, got.to_numpy(), strict=True))
    expected = independent_simpleais_counts(path)
    assert len(expected) == 8  # 23:29 ... 23:36
    assert got_ms == expected
    full = [v for m, v in sorted(expected.items())][1:-1]
    assert all(175 <= v <= 200 for v in full)  # PROVENANCE: 182-192 a minute, before our stricter area
    # ships with a type 5 / 24 B static get their own length, the others the default
    assert (snap["length_m"] != 100.0).any() and (snap["length_m"] == 100.0).any()
