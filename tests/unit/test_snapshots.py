"""The per-minute snapshot builder (docs/method.md §6) on hand-made positions."""

from __future__ import annotations

import inspect
from datetime import UTC, datetime

import numpy as np
import pandas as pd
import pytest

from ingest.areas import Area
from ingest.errors import InputError
from ingest.radius import radius_terms, radius_terms_batch, search_radii
from ingest.schema import POSITION_COLUMNS, SNAPSHOT_COLUMNS
from ingest.snapshots import (
    SnapshotParams,
    build_snapshots,
    build_snapshots_chunked,
    history_ms,
)
from service.compute import compute_minutes
from service.settings import Settings

M = 60_000
T0 = 1_700_000_040_000  # a whole minute
BOX = Area.from_bbox("box", [15.0, 38.0, 16.0, 39.0])
EAST = Area.from_bbox("east", [15.5, 38.0, 16.5, 39.0], coord_mode="local")


def frame(rows: list[dict]) -> pd.DataFrame:
    base = {"msg_type": 1, "sog_knots": 10.0, "cog_deg": np.nan, "heading_deg": np.nan, "nav_status": 0,
            "ship_class": "A"}
    return pd.DataFrame([{**base, **r} for r in rows]).astype(POSITION_COLUMNS)


def rep(mmsi: int, t_ms: int, lon: float, lat: float = 38.5, **kw) -> dict:
    return {"mmsi": mmsi, "time_ms": t_ms, "lon": lon, "lat": lat, **kw}


def test_last_report_inside_the_area_and_ties_by_arrival() -> None:
    pos = frame([
        rep(211000001, T0 + 1000, 15.1), rep(211000001, T0 + 30_000, 15.2),
        rep(211000001, T0 + 30_000, 15.3),          # same time, received later: wins
        rep(211000001, T0 + 50_000, 17.0),          # outside: does not make or move the row
        rep(211000002, T0 + 10_000, 15.4), rep(211000002, T0 + M + 1, 15.5),
    ])
    snap = build_snapshots(pos, None, [BOX], SnapshotParams(), start_ms=T0, end_ms=T0 + 2 * M)
    assert list(snap.columns) == list(SNAPSHOT_COLUMNS)
    assert snap.dtypes.astype(str).to_dict() == SNAPSHOT_COLUMNS
    first = snap[snap["minute"] == pd.Timestamp(T0, unit="ms", tz="UTC")]
    assert first["mmsi"].tolist() == [211000001, 211000002]
    assert first["lon"].tolist() == [15.3, 15.4]
    second = snap[snap["minute"] == pd.Timestamp(T0 + M, unit="ms", tz="UTC")]
    assert second["mmsi"].tolist() == [211000002]


def test_positions_outside_every_area_make_no_rows() -> None:
    pos = frame([rep(211000001, T0, 20.0), rep(211000002, T0 + 5, 21.0)])
    assert build_snapshots(pos, None, [BOX]).empty


def test_overlapping_areas_and_row_order() -> None:
    pos = frame([rep(211000003, T0 + 5, 15.7), rep(211000001, T0 + 6, 15.2), rep(211000002, T0 + 7, 16.2)])
    snap = build_snapshots(pos, None, [BOX, EAST])
    assert list(zip(snap["area"], snap["mmsi"], strict=True)) == [
        ("box", 211000001), ("box", 211000003), ("east", 211000002), ("east", 211000003)]
    east = snap[snap["area"] == "east"]
    x, y = EAST.to_xy(east["lon"].to_numpy(), east["lat"].to_numpy())
    assert np.array_equal(east["x_deg"].to_numpy(), x) and np.array_equal(east["y_deg"].to_numpy(), y)
    box = snap[snap["area"] == "box"]
    assert np.array_equal(box["x_deg"].to_numpy(), box["lon"].to_numpy())


def test_interval_length_and_radius_columns() -> None:
    # ship 1 reports every 10 s for 3 minutes; ship 2 every 30 s; ship 3 once (class B, 1 kn -> 180 s)
    rows = [rep(211000001, T0 + k * 10_000, 15.2 + k * 1e-4) for k in range(18)]
    rows += [rep(211000002, T0 + k * 30_000, 15.6, sog_knots=5.0) for k in range(6)]
    rows += [rep(211000003, T0 + 2 * M + 5000, 15.9, sog_knots=1.0, ship_class="B")]
    pos = frame(rows)
    st = pd.DataFrame({"time_ms": [T0 + M + 59_000, T0 + 2 * M + 1], "mmsi": [211000001, 211000002],
                       "length_m": [150.0, 60.0]})
    snap = build_snapshots(pos, st, [BOX], SnapshotParams(default_length_m=0.0))
    last = snap[snap["minute"] == pd.Timestamp(T0 + 2 * M, unit="ms", tz="UTC")].set_index("mmsi")
    assert last.loc[211000001, "interval_s"] == pytest.approx(10.0)
    assert last.loc[211000002, "interval_s"] == pytest.approx(30.0)
    assert last.loc[211000003, "interval_s"] == 180.0
    assert last.loc[211000001, "length_m"] == 150.0
    assert last.loc[211000002, "length_m"] == 60.0
    assert np.isnan(last.loc[211000003, "length_m"])
    # radius against the single-snapshot function on the same rows
    terms = radius_terms(last["x_deg"], last["y_deg"], last["sog_knots"], last["interval_s"], last["length_m"])
    assert np.array_equal(last["radius_deg"].to_numpy(), terms.radius_deg)
    assert last.loc[211000003, "radius_deg"] == 0.0  # unknown length
    # minute 1: static of ship 1 arrived at 59.0 s of the minute (at or before its end): used
    m1 = snap[snap["minute"] == pd.Timestamp(T0 + M, unit="ms", tz="UTC")].set_index("mmsi")
    assert m1.loc[211000001, "length_m"] == 150.0 and np.isnan(m1.loc[211000002, "length_m"])
    # default length
    snap_d = build_snapshots(pos, st, [BOX], SnapshotParams(default_length_m=90.0))
    assert snap_d.set_index(["minute", "mmsi"]).loc[(pd.Timestamp(T0 + 2 * M, unit="ms", tz="UTC"), 211000003),
                                                   "length_m"] == 90.0


def test_hold_keeps_silent_ship_at_its_last_position() -> None:
    pos = frame([rep(211000001, T0 + 50_000, 15.2)] + [rep(211000002, T0 + k * M + 1, 15.5) for k in range(5)])
    counts0 = build_snapshots(pos, None, [BOX], SnapshotParams(hold_s=0)).groupby("minute").size().tolist()
    assert counts0 == [2, 1, 1, 1, 1]
    # minute m is held while m - (T0 + 50 s) <= hold_s: 10 s, 70 s, 130 s, 190 s after the report
    held = build_snapshots(pos, None, [BOX], SnapshotParams(hold_s=129))
    assert held.groupby("minute").size().tolist() == [2, 2, 2, 1, 1]
    h = held[held["mmsi"] == 211000001]
    assert h["lon"].tolist() == [15.2] * 3
    held = build_snapshots(pos, None, [BOX], SnapshotParams(hold_s=130))  # inclusive
    assert held.groupby("minute").size().tolist() == [2, 2, 2, 2, 1]
    # a ship that reported in the minute (even outside the area) is not held
    pos2 = pd.concat([pos, frame([rep(211000001, T0 + M + 5, 30.0)])], ignore_index=True)
    held2 = build_snapshots(pos2, None, [BOX], SnapshotParams(hold_s=129))
    assert held2[held2["mmsi"] == 211000001]["minute"].tolist() == [pd.Timestamp(T0, unit="ms", tz="UTC")]


def test_start_end_restrict_minutes_and_must_be_whole() -> None:
    pos = frame([rep(211000001, T0 + k * M, 15.2) for k in range(10)])
    snap = build_snapshots(pos, None, [BOX], start_ms=T0 + 2 * M, end_ms=T0 + 5 * M)
    assert snap["minute"].tolist() == [pd.Timestamp(T0 + k * M, unit="ms", tz="UTC") for k in (2, 3, 4)]
    with pytest.raises(InputError, match="start_ms"):
        build_snapshots(pos, None, [BOX], start_ms=T0 + 1)


def synthetic(seed: int, minutes: int, ships: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    n = minutes * ships * 3
    t = T0 + np.sort(rng.integers(0, minutes * M, n))
    return pd.DataFrame({
        "time_ms": t, "mmsi": 211000000 + rng.integers(0, ships, n), "msg_type": np.int16(1),
        "lat": rng.uniform(38.0, 39.0, n), "lon": rng.uniform(14.9, 16.1, n),
        "sog_knots": np.where(rng.random(n) < 0.1, np.nan, rng.uniform(0, 25, n)),
        "cog_deg": np.nan, "heading_deg": np.nan, "nav_status": rng.choice([0, 1, 5], n).astype(np.int16),
        "ship_class": rng.choice(["A", "B"], n).astype(object),
    })


@pytest.mark.parametrize("hold_s", [0.0, 150.0])
def test_chunked_and_live_minute_by_minute_give_the_batch_numbers(hold_s: float) -> None:
    pos = synthetic(1, 90, 12)
    st = pd.DataFrame({"time_ms": T0 + np.arange(12) * 200_000, "mmsi": 211000000 + np.arange(12),
                       "length_m": 50.0 + np.arange(12) * 10})
    params = SnapshotParams(hold_s=hold_s)
    batch = build_snapshots(pos, st, [BOX, EAST], params)
    chunks = list(build_snapshots_chunked(pos, st, [BOX, EAST], params, chunk_ms=7 * M))
    assert len(chunks) == 13  # 90 minutes in chunks of 7, every chunk with ships
    chunked = pd.concat(chunks, ignore_index=True)
    key = ["area", "minute", "mmsi"]
    pd.testing.assert_frame_equal(batch.sort_values(key, kind="stable").reset_index(drop=True),
                                  chunked.sort_values(key, kind="stable").reset_index(drop=True))
    # a live worker: one minute at a time, with only history_ms of positions
    back = history_ms(params)
    for k in (0, 17, 45, 89):
        m = T0 + k * M
        t = pos["time_ms"].to_numpy()
        window = pos[(t >= m - back) & (t < m + M)]
        live = build_snapshots(window, st, [BOX, EAST], params, start_ms=m, end_ms=m + M)
        expected = batch[batch["minute"] == pd.Timestamp(m, unit="ms", tz="UTC")].reset_index(drop=True)
        pd.testing.assert_frame_equal(live.reset_index(drop=True), expected)


def test_counts_per_minute_against_pandas() -> None:
    pos = synthetic(2, 60, 25)
    snap = build_snapshots(pos, None, [BOX])
    inside = pos[(pos.lon >= 15.0) & (pos.lon <= 16.0) & (pos.lat >= 38.0) & (pos.lat <= 39.0)]
    expected = inside.assign(minute=inside.time_ms // M).groupby("minute")["mmsi"].nunique()
    got = snap.groupby("minute").size()
    assert got.to_numpy().tolist() == expected.to_numpy().tolist()
    assert (pd.DatetimeIndex(got.index).asi8 // 1_000_000 // M).tolist() == expected.index.tolist()


def test_results_per_area_and_minute_with_the_areas_coordinate_modes() -> None:
    """The snapshot frame as the pipeline uses it: one result per (area, minute), modes from the areas."""
    pos = synthetic(3, 5, 6)
    areas = [BOX, EAST]
    snap = build_snapshots(pos, None, areas)
    minutes, ships = compute_minutes(snap, {a.name: a.coord_mode for a in areas})
    expected = snap.groupby(["area", "minute"]).size()
    assert list(zip(minutes["area"], minutes["minute"], strict=True)) == expected.index.tolist()
    assert minutes["n_ships"].tolist() == expected.tolist()
    assert dict(zip(minutes["area"], minutes["coord_mode"], strict=True)) == {"box": "degrees", "east": "local"}
    first = minutes["minute"].min().to_pydatetime()
    assert first == datetime.fromtimestamp(T0 / 1000, tz=UTC)
    assert (pd.DatetimeIndex(minutes["minute"]).asi8 % (M * 1_000_000) == 0).all()
    assert len(ships) == len(snap)


def test_params_validation_and_history() -> None:
    with pytest.raises(InputError, match="hold_s"):
        SnapshotParams(hold_s=-1)
    with pytest.raises(InputError, match="max_gap_s"):
        SnapshotParams(max_gap_s=0)
    assert history_ms(SnapshotParams()) == 600_000
    assert history_ms(SnapshotParams(hold_s=900)) == 900_000
    p = SnapshotParams.from_settings({"hold_s": 30, "default_length_m": 100.0}, {"coeff": 500.0})
    assert (p.hold_s, p.default_length_m, p.coeff, p.interval_window_s) == (30.0, 100.0, 500.0, 600.0)
    # a value that is not a number keeps the default; an engine key in the snapshot section is ignored
    q = SnapshotParams.from_settings({"max_gap_s": "long", "coeff": 1.0}, {"earth_radius_m": 6_000_000})
    assert (q.max_gap_s, q.coeff, q.earth_radius_m) == (600.0, 1000.0, 6_000_000.0)


def test_defaults_agree_with_the_settings() -> None:
    """The keyword defaults of the snapshot and the radius are the settings' defaults."""
    dumped = Settings().model_dump()
    assert SnapshotParams() == SnapshotParams.from_settings(dumped["snapshot"], dumped["engine"])
    for function in (search_radii, radius_terms, radius_terms_batch):
        parameters = inspect.signature(function).parameters
        assert parameters["coeff"].default == dumped["engine"]["coeff"]
        assert parameters["min_distance_m"].default == dumped["snapshot"]["min_distance_m"]
        if "earth_radius_m" in parameters:
            assert parameters["earth_radius_m"].default == dumped["engine"]["earth_radius_m"]


def test_empty_input() -> None:
    empty = frame([rep(211000001, T0, 15.2)]).iloc[:0]
    out = build_snapshots(empty, None, [BOX])
    assert out.empty and list(out.columns) == list(SNAPSHOT_COLUMNS)
