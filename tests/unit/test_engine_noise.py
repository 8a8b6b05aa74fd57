"""The optional position noise of docs/method.md §11: ``Σ_i + σ² I`` before the trace or determinant.

σ = 0 must be the thesis's index bit for bit on every path (stacked, row blocks, k-d tree, batch);
σ > 0 is checked against a 60-digit mpmath computation and a plain numpy loop written from the
formula (not from the engine's expansion ``det Σ + s tr Σ + s²``), and on the real California
minute of issue 14, whose top ship's share must fall as σ grows.
"""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pandas as pd
import pytest

from ingest.errors import ConfigError, InputError
from ingest.schema import SNAPSHOT_COLUMNS
from service import engine
from service.compute import compute_minutes, position_noise_deg
from service.engine import compute_deci, compute_deci_batch
from service.settings import Settings, load_settings
from tests.config_files import write_config

C = (2 * math.pi * math.e) ** 2
METRES_PER_DEGREE = math.pi * 6_371_000.0 / 180.0
"""Length of one degree of arc on the default sphere, written out (not taken from ingest.units)."""


# --------------------------------------------------------------------------- independent references


def mp_entropy(points: np.ndarray, radii: np.ndarray, sigma: np.ndarray) -> list[float]:
    """``h_i`` in 60-digit arithmetic: exact neighbourhood, centred covariance, ``+ σ²`` on the diagonal."""
    mpmath.mp.dps = 60
    n = points.shape[0]
    out = []
    for i in range(n):
        d2 = (points[:, 0] - points[i, 0]) ** 2 + (points[:, 1] - points[i, 1]) ** 2
        nb = points[d2 <= radii[i] ** 2]
        k = nb.shape[0]
        if radii[i] <= 0 or k < 2:
            out.append(0.0)
            continue
        xs = [mpmath.mpf(float(v)) for v in nb[:, 0]]
        ys = [mpmath.mpf(float(v)) for v in nb[:, 1]]
        mx, my = sum(xs) / k, sum(ys) / k
        cxx = sum((x - mx) ** 2 for x in xs) / (k - 1)
        cyy = sum((y - my) ** 2 for y in ys) / (k - 1)
        cxy = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / (k - 1)
        s = mpmath.mpf(float(sigma[i])) ** 2
        a, b = cxx + s, cyy + s  # the noisy covariance, its determinant taken directly
        arg = (a + b) ** 2 if k == 2 else max(a * b - cxy * cxy, mpmath.mpf(0))
        out.append(float(mpmath.log1p(mpmath.mpf(C) * arg) / 2))
    return out


def loop_entropy(points: np.ndarray, radii: np.ndarray, sigma: float) -> np.ndarray:
    """Plain numpy loop: neighbourhood by norm, ``numpy.cov + σ² I``, ``numpy.linalg.det``."""
    h = np.zeros(points.shape[0])
    for i in range(points.shape[0]):
        nb = points[np.linalg.norm(points - points[i], axis=1) <= radii[i]]
        if radii[i] <= 0 or nb.shape[0] < 2:
            continue
        cov = np.cov(nb[:, 0], nb[:, 1]) + sigma**2 * np.eye(2)
        arg = np.trace(cov) ** 2 if nb.shape[0] == 2 else float(np.linalg.det(cov))
        h[i] = 0.5 * math.log1p(C * arg)
    return h


def _same(a: engine.DeciResult, b: engine.DeciResult) -> None:
    assert a.index == b.index or (a.index is None and b.index is None)
    for x, y in ((a.values, b.values), (a.entropy, b.entropy), (a.neighbours, b.neighbours)):
        assert x.dtype == y.dtype and np.array_equal(x, y)


def _degenerate_clouds() -> list[tuple[np.ndarray, np.ndarray]]:
    base = np.array([15.5, 38.0])
    return [
        (np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]), np.full(4, 5.0)),  # collinear
        (np.array([[1.0, 1.0]] * 5), np.full(5, 1.0)),  # five ships at one spot
        (np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]]), np.full(3, 2.0)),  # two at one spot and a third
        (base + np.array([[0.0, 0.0], [1e-5, 1e-5], [2e-5, 2e-5 + 1e-12]]), np.full(3, 1e-4)),  # sub-mm off a line
        (np.array([[0.0, 0.0], [3.0, 4.0], [100.0, 0.0]]), np.array([5.0, 5.0, 0.0])),  # k = 2 and r = 0
        (np.array([[7.0, 7.0]]), np.array([np.inf])),  # alone
        (np.empty((0, 2)), np.empty(0)),  # empty
    ]


# --------------------------------------------------------------------------- σ = 0 is the thesis's index


@pytest.mark.usefixtures("engine_kernel")
@pytest.mark.parametrize("seed", range(4))
def test_zero_noise_is_bit_identical_on_small_and_degenerate_clouds(seed):
    rng = np.random.default_rng(seed)
    clouds = _degenerate_clouds()
    for n in (2, 3, 9, 40, 256):
        pts = rng.uniform([15.45, 37.90], [15.80, 38.35], size=(n, 2))
        radii = rng.uniform(0, 0.2, size=n)
        radii[rng.random(n) < 0.15] = 0.0
        radii[rng.random(n) < 0.1] = np.inf
        clouds.append((pts, radii))
    for pts, radii in clouds:
        plain = compute_deci(pts, radii)
        _same(plain, compute_deci(pts, radii, position_noise=0.0))
        _same(plain, compute_deci(pts, radii, position_noise=np.zeros(pts.shape[0])))


@pytest.mark.usefixtures("engine_kernel")
@pytest.mark.parametrize("small_radii", [True, False], ids=["kdtree", "dense"])
def test_zero_noise_is_bit_identical_on_large_snapshots(small_radii):
    rng = np.random.default_rng(7)
    n = 600
    assert n > engine.SMALL_SNAPSHOT_MAX
    pts = rng.uniform([15.45, 37.90], [15.80, 38.35], size=(n, 2))
    radii = rng.uniform(0, 0.02, size=n) if small_radii else rng.uniform(0.1, 0.6, size=n)
    radii[rng.random(n) < 0.1] = 0.0
    pts[:20] = pts[20]  # a pile of ships at one spot
    _same(compute_deci(pts, radii), compute_deci(pts, radii, position_noise=0.0))


@pytest.mark.usefixtures("engine_kernel")
def test_zero_noise_is_bit_identical_in_the_batch():
    rng = np.random.default_rng(11)
    keys, xs, ys, rs = [], [], [], []
    for key, n in enumerate([1, 2, 3, 30, 30, 257, 300, *rng.integers(5, 50, size=40)]):
        pts = rng.uniform([15.45, 37.90], [15.80, 38.35], size=(n, 2))
        keys += [key] * n
        xs += pts[:, 0].tolist()
        ys += pts[:, 1].tolist()
        rs += rng.uniform(0, 0.1, size=n).tolist()
    plain = compute_deci_batch(keys, xs, ys, rs)
    for noise in (0.0, np.zeros(len(keys))):
        got = compute_deci_batch(keys, xs, ys, rs, position_noise=noise)
        for name in ("keys", "index", "n", "values", "entropy", "neighbours"):
            assert np.array_equal(getattr(plain, name), getattr(got, name)), name


# --------------------------------------------------------------------------- σ > 0 against references


@pytest.mark.usefixtures("engine_kernel")
def test_hand_cases_of_the_formula():
    s = 0.1**2
    # Collinear, k = 3 at every point: var x = 1, var y = 0, so det(Σ + sI) = (1 + s) s.
    res = compute_deci([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], 5.0, position_noise=0.1)
    np.testing.assert_allclose(res.entropy, 0.5 * math.log1p(C * (1 + s) * s), rtol=1e-14)
    # Five ships at one spot: Σ = 0, det = s².
    res = compute_deci([[1.0, 1.0]] * 5, 1.0, position_noise=0.1)
    np.testing.assert_allclose(res.entropy, 0.5 * math.log1p(C * s * s), rtol=1e-14)
    # k = 2: (3, 4) apart, trace 12.5, so (12.5 + 2s)²; the lone third point and r = 0 stay at 0.
    res = compute_deci([[0.0, 0.0], [3.0, 4.0], [100.0, 0.0]], [5.0, 5.0, 0.0], position_noise=0.1)
    np.testing.assert_allclose(res.entropy[:2], 0.5 * math.log1p(C * (12.5 + 2 * s) ** 2), rtol=1e-14)
    assert res.entropy[2] == 0.0 and res.values[2] == 0.0
    res = compute_deci([[0.0, 0.0], [100.0, 0.0]], 1.0, position_noise=5.0)  # k = 1 both
    assert res.entropy.tolist() == [0.0, 0.0] and res.index == 0.0


@pytest.mark.usefixtures("engine_kernel")
@pytest.mark.parametrize("seed", range(3))
def test_noise_agrees_with_60_digit_arithmetic(seed):
    rng = np.random.default_rng(100 + seed)
    sigma_deg = 10.0 / METRES_PER_DEGREE
    clouds = _degenerate_clouds()[:5]
    for n in (3, 12, 40):
        pts = rng.uniform([15.45, 37.90], [15.47, 37.92], size=(n, 2))
        pts[1] = pts[0] + [1e-7, 0.0]  # 1 cm apart
        pts[2] = pts[0] + [2e-7, 1e-13]  # almost on their line
        radii = rng.uniform(0, 0.01, size=n)
        radii[0] = 1e-6  # the three-ship, nearly collinear neighbourhood
        radii[rng.random(n) < 0.1] = 0.0
        clouds.append((pts, radii))
    for pts, radii in clouds:
        for sigma in (sigma_deg, 0.3, np.linspace(0.1 * sigma_deg, 2 * sigma_deg, pts.shape[0])):
            sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (pts.shape[0],))
            got = compute_deci(pts, radii, position_noise=sigma)
            want = mp_entropy(pts, radii, sig)
            np.testing.assert_allclose(got.entropy, want, rtol=1e-12, atol=0)
            assert np.array_equal(got.values > 0, np.array(want) > 0)


@pytest.mark.usefixtures("engine_kernel")
def test_noise_makes_the_degenerate_neighbourhood_finite_and_bounded():
    # Three ships a few centimetres off one line: without noise h is 0 or ruled by sub-metre geometry;
    # with σ = 10 m their deci is at most that of three ships at one spot, 2 / (C s²) to first order.
    pts = np.array([[15.5, 38.0], [15.5 + 1e-4, 38.0 + 1e-4], [15.5 + 2e-4, 38.0 + 2e-4 + 3e-9]])
    s = (10.0 / METRES_PER_DEGREE) ** 2
    plain = compute_deci(pts, 1e-3)
    noisy = compute_deci(pts, 1e-3, position_noise=10.0 / METRES_PER_DEGREE)
    assert np.all(noisy.entropy > plain.entropy)
    assert np.all(noisy.values < 2.0 / (C * s * s))
    assert np.all(noisy.values < plain.values)


@pytest.mark.usefixtures("engine_kernel")
@pytest.mark.parametrize("sigma_m", [5.0, 25.0])
def test_noise_agrees_with_a_numpy_loop(sigma_m):
    rng = np.random.default_rng(int(sigma_m))
    sigma = sigma_m / METRES_PER_DEGREE
    for n in (2, 5, 30, 120, 400):  # 400: the large-snapshot path
        pts = rng.uniform([15.45, 37.90], [15.80, 38.35], size=(n, 2))
        radii = rng.uniform(0, 0.15, size=n)
        radii[rng.random(n) < 0.1] = 0.0
        got = compute_deci(pts, radii, position_noise=sigma)
        np.testing.assert_allclose(got.entropy, loop_entropy(pts, radii, sigma), rtol=1e-9, atol=0)


@pytest.mark.usefixtures("engine_kernel")
def test_large_snapshot_kernels_with_noise():
    rng = np.random.default_rng(3)
    n = 500
    pts = rng.uniform([15.45, 37.90], [15.80, 38.35], size=(n, 2))
    sigma = 10.0 / METRES_PER_DEGREE
    for radii in (rng.uniform(0, 0.01, size=n), rng.uniform(0.2, 0.5, size=n)):  # k-d tree, then dense
        got = compute_deci(pts, radii, position_noise=sigma)
        np.testing.assert_allclose(got.entropy, loop_entropy(pts, radii, sigma), rtol=1e-9, atol=0)


# --------------------------------------------------------------------------- batch == single


@pytest.mark.usefixtures("engine_kernel")
def test_batch_equals_single_with_noise_bit_for_bit():
    rng = np.random.default_rng(21)
    keys, xs, ys, rs, ss, clouds = [], [], [], [], [], []
    for key, n in enumerate([1, 2, 3, 3, 30, 30, 257, 300, *rng.integers(5, 50, size=30)]):
        pts = rng.uniform([15.45, 37.90], [15.80, 38.35], size=(n, 2))
        radii = rng.uniform(0, 0.05 if n > 256 else 0.2, size=n)
        sigma = float(rng.choice([0.0, 5.0, 25.0])) / METRES_PER_DEGREE  # one σ per snapshot (its area's)
        clouds.append((key, pts, radii, sigma))
        keys += [key] * n
        xs += pts[:, 0].tolist()
        ys += pts[:, 1].tolist()
        rs += radii.tolist()
        ss += [sigma] * n
    perm = rng.permutation(len(keys))  # rows in any order
    arr = [np.asarray(v)[perm] for v in (keys, xs, ys, rs, ss)]
    batch = compute_deci_batch(arr[0], arr[1], arr[2], arr[3], position_noise=arr[4])
    for key, _, _, sigma in clouds:
        rows = np.flatnonzero(arr[0] == key)  # the snapshot's rows in the order the batch got them
        one = compute_deci(np.column_stack((arr[1][rows], arr[2][rows])), arr[3][rows], position_noise=sigma)
        assert batch.index[np.searchsorted(batch.keys, key)] == one.index
        assert np.array_equal(batch.entropy[rows], one.entropy)
        assert np.array_equal(batch.values[rows], one.values)
    # A scalar σ is the same as that σ on every row.
    sigma = 10.0 / METRES_PER_DEGREE
    a = compute_deci_batch(arr[0], arr[1], arr[2], arr[3], position_noise=sigma)
    b = compute_deci_batch(arr[0], arr[1], arr[2], arr[3], position_noise=np.full(len(keys), sigma))
    assert np.array_equal(a.values, b.values) and np.array_equal(a.index, b.index)


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), 1e200, [1.0, 2.0]])
def test_bad_noise_is_refused_with_the_parameter(bad):
    with pytest.raises(InputError) as info:
        compute_deci([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], 2.0, position_noise=bad)
    assert info.value.details["parameter"] == "position_noise"
    with pytest.raises(InputError):
        compute_deci_batch([1, 1, 1], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [2.0] * 3, position_noise=bad)


# --------------------------------------------------------------------------- settings and compute_minutes


def test_settings_default_override_and_conversion(tmp_path):
    areas = [
        {"name": "a", "bbox": [15.45, 37.90, 15.80, 38.35]},
        {"name": "b", "bbox": [15.45, 37.90, 15.80, 38.35], "coord_mode": "local", "position_noise_m": 25.0},
    ]
    default = load_settings(write_config(tmp_path, areas), environ={})
    assert default.engine.position_noise_m == 0.0
    assert position_noise_deg(default) == {"a": 0.0, "b": pytest.approx(25.0 / METRES_PER_DEGREE, rel=1e-15)}
    env = load_settings(write_config(tmp_path, areas), environ={"DECI_ENGINE__POSITION_NOISE_M": "10"})
    got = position_noise_deg(env)
    assert got["a"] == pytest.approx(10.0 / METRES_PER_DEGREE, rel=1e-15)  # the engine's value
    assert got["b"] == pytest.approx(25.0 / METRES_PER_DEGREE, rel=1e-15)  # the area's own
    assert list(position_noise_deg(env, ["b"])) == ["b"]
    with pytest.raises(ConfigError) as info:
        load_settings(write_config(tmp_path, areas), environ={"DECI_ENGINE__POSITION_NOISE_M": "-1"})
    assert "engine.position_noise_m" in info.value.message
    with pytest.raises(ConfigError) as info:
        Settings().with_overrides(areas=[{**areas[0], "position_noise_m": float("nan")}])
    assert "position_noise_m" in info.value.message


def _snapshot_frame(rng) -> pd.DataFrame:
    """Snapshot rows of two areas and three minutes, random positions and radii."""
    rows = []
    for area in ("north", "south"):
        for minute in pd.date_range("2024-05-01 10:00", periods=3, freq="min", tz="UTC"):
            n = int(rng.integers(3, 25))
            pts = rng.uniform([15.45, 37.90], [15.80, 38.35], size=(n, 2))
            for j in range(n):
                rows.append({
                    "area": area, "minute": minute, "mmsi": 100 + j, "lon": pts[j, 0], "lat": pts[j, 1],
                    "x_deg": pts[j, 0], "y_deg": pts[j, 1], "sog_knots": 5.0, "ship_class": "A", "length_m": 50.0,
                    "interval_s": 10.0, "d_min_deg": 0.01, "radius_deg": float(rng.uniform(0, 0.2)),
                })
    return pd.DataFrame(rows)[list(SNAPSHOT_COLUMNS)].astype(SNAPSHOT_COLUMNS)


def test_compute_minutes_uses_each_areas_noise():
    snaps = _snapshot_frame(np.random.default_rng(5))
    modes = {"north": "degrees", "south": "local"}
    plain_m, plain_s = compute_minutes(snaps, modes)
    for same in ({}, {"north": 0.0, "south": 0.0}, {"elsewhere": 1.0}):
        m, s = compute_minutes(snaps, modes, position_noise_deg=same)
        pd.testing.assert_frame_equal(m, plain_m)
        pd.testing.assert_frame_equal(s, plain_s)
    sigma = {"north": 25.0 / METRES_PER_DEGREE}  # south: not given, so 0
    minutes, ships = compute_minutes(snaps, modes, position_noise_deg=sigma)
    for (area, minute), g in snaps.groupby(["area", "minute"]):
        one = compute_deci(g[["x_deg", "y_deg"]].to_numpy(), g["radius_deg"].to_numpy(),
                           position_noise=sigma.get(area, 0.0))
        row = minutes[(minutes["area"] == area) & (minutes["minute"] == minute)].iloc[0]
        assert row["deci"] == one.index
        assert np.array_equal(ships.loc[g.index, "entropy"].to_numpy(), one.entropy)
    north = minutes["area"] == "north"
    assert np.all(minutes.loc[north, "deci"].to_numpy() != plain_m.loc[north, "deci"].to_numpy())
    assert np.array_equal(minutes.loc[~north, "deci"].to_numpy(), plain_m.loc[~north, "deci"].to_numpy())


# --------------------------------------------------------------------------- the real California minute


@pytest.fixture
def california_2330(shared_ais):
    from tests.benchmarks.study_position_noise import california_snapshots

    snaps = california_snapshots(shared_ais("simpleais"))
    snap = snaps[snaps["minute"] == pd.Timestamp("2016-01-10 23:30", tz="UTC")].reset_index(drop=True)
    assert len(snap) > 50
    return snap


def test_the_top_ships_share_falls_as_the_noise_grows(california_2330):
    snap = california_2330
    pts = snap[["x_deg", "y_deg"]].to_numpy()
    radii = snap["radius_deg"].to_numpy()
    shares, tops, lns = [], [], []
    for sigma_m in (0.0, 5.0, 10.0, 25.0):
        res = compute_deci(pts, radii, position_noise=sigma_m / METRES_PER_DEGREE)
        top = int(np.argmax(res.values))
        shares.append(res.values[top] / math.fsum(res.values.tolist()))
        tops.append(int(snap["mmsi"].iloc[top]))
        lns.append(res.ln_index)
        # The top ship's entropy, by 60-digit arithmetic from its own neighbourhood.
        sig = np.full(len(snap), sigma_m / METRES_PER_DEGREE)
        d2 = ((pts - pts[top]) ** 2).sum(axis=1)
        nb = np.flatnonzero(d2 <= radii[top] ** 2)
        h_top = mp_entropy(pts[nb], np.where(nb == top, radii[top], 0.0), sig[nb])[int(np.flatnonzero(nb == top)[0])]
        assert res.entropy[top] == pytest.approx(h_top, rel=1e-9)
    # The observation: ship 367471080 (k = 3) carries more than 99.9999 % at σ = 0.
    assert tops[0] == 367471080 and round(100 * shares[0], 4) >= 99.9999
    assert all(a > b for a, b in zip(shares, shares[1:], strict=False)), shares
    assert all(a > b for a, b in zip(lns, lns[1:], strict=False)), lns
