"""service.risk.explain: shares, neighbours (against brute force and the engine's k), nearest ship, top, sentence."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ingest.units import EARTH_RADIUS_M, metres_to_degrees
from service.engine import compute_deci
from service.risk.explain import explain_snapshot, neighbour_indices, shares


def great_circle_m(lon1, lat1, lon2, lat2):
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * math.asin(math.sqrt(a))


def snapshot(rng, n, *, spread_deg=0.02, dup=0):
    lon = 15.56 + rng.uniform(-spread_deg, spread_deg, n)
    lat = 38.19 + rng.uniform(-spread_deg, spread_deg, n)
    if dup and n > 1:
        lon[-dup:], lat[-dup:] = lon[0], lat[0]  # ships at exactly one spot
    r = rng.choice([0.0, metres_to_degrees(300.0), metres_to_degrees(1500.0), np.inf], n, p=[0.2, 0.4, 0.35, 0.05])
    return lon, lat, r


def explained(lon, lat, r):
    res = compute_deci(np.column_stack((lon, lat)), r)
    mmsi = np.arange(n := lon.shape[0]) + 200_000_000
    ex = explain_snapshot(mmsi=mmsi, x_deg=lon, y_deg=lat, radius_deg=r, deci=res.values, k=res.neighbours,
                          lon=lon, lat=lat, sog_knots=np.full(n, 5.0), length_m=np.full(n, np.nan))
    return res, ex, mmsi


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n=st.integers(1, 40), dup=st.integers(0, 3))
def test_neighbours_match_brute_force_and_the_engines_k(seed, n, dup):
    rng = np.random.default_rng(seed)
    lon, lat, r = snapshot(rng, n, dup=min(dup, n - 1))
    res, ex, mmsi = explained(lon, lat, r)
    for i in range(n):
        want = [int(mmsi[j]) for j in range(n)
                if j != i and (lon[j] - lon[i]) ** 2 + (lat[j] - lat[i]) ** 2 <= r[i] ** 2]
        assert list(ex.neighbours[i]) == want
        assert int(res.neighbours[i]) == len(ex.neighbours[i]) + 1  # k counts itself
        others = [great_circle_m(lon[i], lat[i], lon[j], lat[j]) for j in range(n) if j != i]
        if others:
            assert ex.nearest_m[i] == pytest.approx(min(others), rel=1e-9, abs=1e-6)
        else:
            assert math.isnan(ex.nearest_m[i]) and ex.ship_properties(i)["nearest_m"] is None
    total = math.fsum(res.values.tolist())
    if total > 0:
        assert math.fsum(ex.share.tolist()) == pytest.approx(1.0, rel=1e-12)
        assert np.allclose(ex.share * total, res.values, rtol=1e-12)
    else:
        assert not ex.share.any() and ex.top() == []


def test_k_identity_holds_on_a_large_snapshot_too():
    # Over 256 ships the engine goes through its row-block / KD-tree kernels.
    rng = np.random.default_rng(3)
    lon, lat, r = snapshot(rng, 700, spread_deg=0.2, dup=4)
    res, ex, _ = explained(lon, lat, r)
    assert np.array_equal(res.neighbours, np.array([len(nb) + 1 for nb in ex.neighbours]))
    idx = neighbour_indices(lon, lat, r)
    assert all(i not in set(js.tolist()) for i, js in enumerate(idx))


def test_shares_of_zero_and_of_values():
    assert shares([0.0, 0.0]).tolist() == [0.0, 0.0]
    assert shares([2.0, 6.0]).tolist() == [0.25, 0.75]


def test_top_and_sentence_name_the_ships_that_carry_the_index():
    # Two ships 85 m apart moving slowly near 38.19 N 15.56 E, three others far apart.
    lat0, lon0 = 38.19, 15.56
    dlat = metres_to_degrees(85.0)
    lon = np.array([lon0, lon0, lon0 + 0.1, lon0 - 0.1, lon0 + 0.2])
    lat = np.array([lat0, lat0 + dlat, lat0 + 0.1, lat0 - 0.1, lat0 - 0.2])
    deci = np.array([40.0, 53.0, 4.0, 3.0, 0.0])
    ex = explain_snapshot(mmsi=[1, 2, 3, 4, 5], x_deg=lon, y_deg=lat, radius_deg=np.full(5, metres_to_degrees(200.0)),
                          deci=deci, k=[2, 2, 1, 1, 1], lon=lon, lat=lat, sog_knots=[0.5, 1.0, 9.0, 9.0, 0.0],
                          length_m=[20.0, 30.0, 100.0, 100.0, np.nan])
    top = ex.top()
    assert [t["mmsi"] for t in top] == [2, 1, 3, 4]  # share 0 left out
    assert top[0]["share"] == pytest.approx(53 / 100) and top[0]["neighbours"] == [1]
    assert top[0]["k"] == 2 and top[0]["length_m"] == 30.0 and top[0]["sog_knots"] == 1.0
    assert top[0]["nearest_m"] == pytest.approx(great_circle_m(lon0, lat0, lon0, lat0 + dlat))
    assert ex.ship_properties(4)["share"] == 0.0 and ex.top(n=1)[0]["mmsi"] == 2
    apart = round(great_circle_m(lon0, lat0, lon0, lat0 + dlat))
    assert ex.sentence() == f"93 % of this minute's DECI comes from 2 ships {apart} m apart near 38.19 N 15.56 E"


def test_sentence_for_one_dominant_ship_and_for_none():
    lon = np.array([-118.2, -118.21, -118.3])
    lat = np.array([33.7, 33.71, 33.8])
    ex = explain_snapshot(mmsi=[7, 8, 9], x_deg=lon, y_deg=lat, radius_deg=[1.0, 1.0, 1.0],
                          deci=[1.5e11, 1.0, 0.0], k=[3, 3, 3], lon=lon, lat=lat)
    assert ex.sentence() == "Over 99 % of this minute's DECI comes from 1 ship (MMSI 7) near 33.70 N 118.20 W"
    none = explain_snapshot(mmsi=[7], x_deg=[0.0], y_deg=[0.0], radius_deg=[0.0], deci=[0.0], k=[1], lon=[0.0], lat=[0.0])
    assert "No ship contributes" in none.sentence()


@pytest.mark.parametrize("seed", [1, 7, 42])
def test_top_only_gives_the_same_top_and_sentence_without_the_other_ships_neighbours(seed):
    rng = np.random.default_rng(seed)
    lon, lat, r = snapshot(rng, 300, spread_deg=0.05)
    res = compute_deci(np.column_stack((lon, lat)), r)
    mmsi = np.arange(300) + 200_000_000
    cols = dict(mmsi=mmsi, x_deg=lon, y_deg=lat, radius_deg=r, deci=res.values, k=res.neighbours, lon=lon, lat=lat)
    full = explain_snapshot(**cols)
    cheap = explain_snapshot(**cols, top_only=True)
    assert cheap.top() == full.top() and cheap.sentence() == full.sentence()
    listed = set(full.top_indices())
    assert listed and all(cheap.neighbours[i] == (() if i not in listed else full.neighbours[i]) for i in range(300))


@pytest.mark.parametrize("block_pairs", [1000, 1 << 20])
def test_every_pair_in_blocks_gives_the_tree_paths_answer(monkeypatch, block_pairs):
    """Up to DENSE_MAX_POINTS points every pair is tested in blocks of rows; asked for given rows, the
    tree path answers. Both apply the same test to the same numbers: the same indices, in order."""
    import service.risk.explain as explain

    monkeypatch.setattr(explain, "_DENSE_BLOCK_PAIRS", block_pairs)  # 1000: a block of 3 rows of 300
    rng = np.random.default_rng(11)
    lon, lat, r = snapshot(rng, 300, spread_deg=0.05, dup=5)
    lon[7], lat[7] = lon[6] + 1e-13, lat[6]  # a degree-scale close pair
    dense = neighbour_indices(lon, lat, r)
    tree = neighbour_indices(lon, lat, r, rows=range(300))
    assert len(dense) == len(tree) == 300
    for a, b in zip(dense, tree, strict=True):
        assert a.dtype == b.dtype == np.int64 and np.array_equal(a, b)
    assert any(len(a) > 0 for a in dense) and any(len(a) == 0 for a in dense)
