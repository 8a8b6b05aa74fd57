"""DEDA (service.deda): hand cases, a plain per-point loop, and the thesis's robustness claims.

The thesis's scans are not public, so the surfaces are synthetic: a sphere, a
torus and a wavy plate sampled at a scanner-like density (~6 points/mm², a
0.4 mm spacing) with 0.01 mm of normal scanner noise, in millimetres.
"""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest

from ingest.errors import InputError
from service.deda import BOTH, MODEL, TEST, deviation, deviation_sweep

DENSITY_PER_MM2 = 6.0
SCAN_NOISE_MM = 0.01
RADII_MM = (1.5, 2.0, 2.5, 3.0)
C3 = (2 * math.pi * math.e) ** 3


# --------------------------------------------------------------------------- surfaces


def sphere(rng: np.random.Generator, radius_mm: float = 10.0, noise_mm: float = SCAN_NOISE_MM,
           density: float = DENSITY_PER_MM2) -> np.ndarray:
    n = int(4 * math.pi * radius_mm**2 * density)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    return v * (radius_mm + rng.normal(scale=noise_mm, size=n))[:, None]


def torus(rng: np.random.Generator, big_mm: float = 12.0, small_mm: float = 4.0,
          noise_mm: float = SCAN_NOISE_MM) -> np.ndarray:
    n = int(4 * math.pi**2 * big_mm * small_mm * DENSITY_PER_MM2)
    theta = rng.uniform(0, 2 * math.pi, 3 * n)
    phi = rng.uniform(0, 2 * math.pi, 3 * n)
    keep = rng.uniform(0, big_mm + small_mm, 3 * n) < big_mm + small_mm * np.cos(phi)  # area weight
    theta, phi = theta[keep][:n], phi[keep][:n]
    a = small_mm + rng.normal(scale=noise_mm, size=theta.shape[0])
    ring = big_mm + a * np.cos(phi)
    return np.column_stack((ring * np.cos(theta), ring * np.sin(theta), a * np.sin(phi)))


def plate_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return 1.5 * np.sin(2 * math.pi * x / 16.0) * np.cos(2 * math.pi * y / 20.0)


def wavy_plate(rng: np.random.Generator, side_mm: float = 36.0, noise_mm: float = SCAN_NOISE_MM,
               density: float = DENSITY_PER_MM2, offset_mm: float = 0.0) -> np.ndarray:
    """A plate seen from above (uniform in x, y as a scanner's grid), ``offset_mm`` a bump of that amplitude."""
    n = int(side_mm**2 * density)
    x = rng.uniform(-side_mm / 2, side_mm / 2, n)
    y = rng.uniform(-side_mm / 2, side_mm / 2, n)
    bump = offset_mm * np.exp(-(x**2 + y**2) / (2 * 6.0**2))
    return np.column_stack((x, y, plate_height(x, y) + bump + rng.normal(scale=noise_mm, size=n)))


def rotate_z(points: np.ndarray, degrees: float) -> np.ndarray:
    c = points.mean(axis=0)
    t = math.radians(degrees)
    rot = np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])
    return (points - c) @ rot.T + c


SURFACES = {"sphere": sphere, "torus": torus, "plate": wavy_plate}


# --------------------------------------------------------------------------- references


def loop_entropy(points: np.ndarray, members: np.ndarray, radius: float) -> np.ndarray:
    """Plain per-point loop: brute-force neighbourhood, np.cov (ddof 1), np.linalg.det."""
    out = np.zeros(points.shape[0])
    for n, p in enumerate(points):
        near = members[np.sum((members - p) ** 2, axis=1) <= radius * radius]
        if near.shape[0] >= 4:
            det = np.linalg.det(np.cov(near.T, ddof=1))
            out[n] = 0.5 * math.log1p(C3 * max(det, 0.0))
    return out


def mp_entropy(neighbourhood: list[tuple[float, float, float]]) -> mpmath.mpf:
    """``h`` of one neighbourhood at 50 digits."""
    with mpmath.workdps(50):
        k = len(neighbourhood)
        pts = [[mpmath.mpf(v) for v in p] for p in neighbourhood]
        mean = [sum(p[a] for p in pts) / k for a in range(3)]
        cov = mpmath.matrix(3, 3)
        for a in range(3):
            for b in range(3):
                cov[a, b] = sum((p[a] - mean[a]) * (p[b] - mean[b]) for p in pts) / (k - 1)
        c = (2 * mpmath.pi * mpmath.e) ** 3
        return mpmath.log(1 + c * mpmath.det(cov)) / 2


# --------------------------------------------------------------------------- exact cases


def test_tetrahedron_by_hand() -> None:
    # Corners 0, e1, e2, e3: scatter I - J/4 (eigenvalues 1/4, 1, 1), so det Σ = (1/4) / 3³ = 1/108.
    tet = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    res = deviation(tet, tet, 1.5)  # every corner within sqrt(2) of the others
    assert res.neighbours_joint.tolist() == [4, 4, 4, 4]
    by_hand = 0.5 * math.log1p(C3 / 108)
    np.testing.assert_allclose(res.entropy_joint, by_hand, rtol=1e-13)
    assert float(mp_entropy([tuple(p) for p in tet])) == pytest.approx(by_hand, rel=1e-15)
    # three points lie in a plane: h = 0 (Eq. 18), and a radius that keeps each corner alone too
    assert np.all(deviation(tet[:3], tet[:3], 5.0).entropy_joint == 0.0)
    assert np.all(deviation(tet, tet, 0.5).entropy_joint == 0.0)


def test_skew_tetrahedron_far_from_origin_matches_50_digits() -> None:
    # Offsets from each point keep the digits of a part 10 m from the scanner's origin.
    base = np.array([[0.0, 0.0, 0.0], [0.9, 0.1, 0.05], [0.2, 1.1, -0.1], [0.3, 0.4, 0.7]])
    for shift in (0.0, 1e4):
        pts = base + shift
        res = deviation(pts, pts, 2.0)
        expected = float(mp_entropy([tuple(p) for p in pts]))
        np.testing.assert_allclose(res.entropy_joint, expected, rtol=1e-11)


def test_two_tetrahedra_q_by_hand() -> None:
    # Model: the unit-corner tetrahedron; test: the same moved by 10 (out of reach). Joint = both apart,
    # so every h is the hand value in both clouds and Q = 0; moved within reach, Q follows 50-digit sums.
    tet = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    far = deviation(tet, tet + 10.0, 1.5)
    assert far.n_joint == 8 and far.Q == 0.0
    near_test = tet + [0.3, 0.0, 0.0]
    res = deviation(tet, near_test, 10.0)  # every point sees all 8
    joint = [tuple(p) for p in np.vstack((tet, near_test))]
    h_joint = float(mp_entropy(joint))
    h_own = float(mp_entropy([tuple(p) for p in tet]))
    expected_q = h_joint - h_own  # the same for all 8 (a translate has the same covariance)
    np.testing.assert_allclose(res.q, expected_q, rtol=1e-12)
    assert res.Q == pytest.approx(h_joint - h_own, rel=1e-12)


def test_planar_and_collinear_neighbourhoods_are_zero() -> None:
    rng = np.random.default_rng(5)
    x, y = rng.uniform(0, 5, (2, 400))
    tilted = np.column_stack((x, y, 0.3 * x + 0.2 * y + 100.0))  # a plane, rounded: det within its error
    line = np.column_stack((x, 2 * x + 1.0, -0.5 * x + 3.0))
    for cloud in (tilted, line):
        res = deviation(cloud, cloud, 1.0)
        assert res.neighbours_joint.min() >= 4
        assert np.all(res.entropy_joint == 0.0)


@pytest.mark.parametrize("name", ["sphere", "torus", "plate"])
def test_matches_a_plain_per_point_loop(name: str) -> None:
    rng = np.random.default_rng(11)
    surface = SURFACES[name]
    model = surface(rng)[:1500]
    test = surface(rng, noise_mm=0.05)[:1500] if name != "torus" else torus(rng, noise_mm=0.05)[:1500]
    test = np.vstack((test, model[:100]))  # 100 shared points
    r = 2.5
    res = deviation(model, test, r)
    assert res.n_joint == 3000
    np.testing.assert_allclose(res.entropy_joint, loop_entropy(res.points, res.points, r), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(res.entropy_model, loop_entropy(model, model, r), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(res.entropy_test, loop_entropy(test, test, r), rtol=1e-9, atol=1e-12)
    expected_q = (res.total_joint / res.n_joint) - (res.total_model + res.total_test) / (1500 + 1600)
    assert res.Q == pytest.approx(expected_q, rel=1e-12)
    assert np.count_nonzero(res.origin == BOTH) == 100
    # q of a shared point uses the mean of its two own-cloud entropies
    both = np.flatnonzero(res.origin == BOTH)
    rows_m = np.flatnonzero(np.isin(res.model_row, both))
    own = {int(res.model_row[i]): res.entropy_model[i] for i in rows_m}
    rows_t = np.flatnonzero(np.isin(res.test_row, both))
    for i in rows_t:
        row = int(res.test_row[i])
        assert res.entropy_own[row] == pytest.approx(0.5 * (own[row] + res.entropy_test[i]), rel=1e-15)


# --------------------------------------------------------------------------- robustness (Table 8)


@pytest.mark.parametrize("name", ["sphere", "torus", "plate"])
def test_cloud_against_itself_is_zero(name: str) -> None:
    cloud = SURFACES[name](np.random.default_rng(1))
    for res in deviation_sweep(cloud, cloud, RADII_MM):
        assert res.Q == 0.0
        assert np.all(res.q == 0.0)
        assert res.n_joint == cloud.shape[0] and np.all(res.origin == BOTH)
        assert res.h_joint > 0


def test_duplicates_inside_a_cloud_are_kept_and_matched() -> None:
    cloud = sphere(np.random.default_rng(2))
    doubled = np.vstack((cloud, cloud[:50]))  # 50 points scanned twice
    res = deviation(doubled, doubled, 2.0)
    assert res.Q == 0.0 and np.all(res.q == 0.0) and res.n_joint == doubled.shape[0]
    one = deviation(cloud, doubled, 2.0)  # the union keeps max(1, 2) copies
    assert one.n_joint == doubled.shape[0]
    assert np.count_nonzero(one.origin == TEST) == 50 and np.count_nonzero(one.origin == MODEL) == 0


@pytest.mark.parametrize("name", ["sphere", "torus", "plate"])
def test_symmetric(name: str) -> None:
    rng = np.random.default_rng(3)
    a = SURFACES[name](rng)
    b = SURFACES[name](rng, noise_mm=0.04)
    for r in (1.5, 2.5):
        ab, ba = deviation(a, b, r), deviation(b, a, r)
        assert ab.Q == ba.Q
        assert ab.Q > 0
        np.testing.assert_array_equal(np.sort(ab.q), np.sort(ba.q))
        np.testing.assert_array_equal(ab.entropy_test, ba.entropy_model)


def test_isolated_background_points_add_nothing() -> None:
    rng = np.random.default_rng(4)
    a = sphere(rng)
    b = sphere(rng)
    g = np.arange(-2, 3) * 8.0  # 125 points 8 mm apart, 30 mm out: each alone within any radius here
    background = np.stack(np.meshgrid(g, g, g), axis=-1).reshape(-1, 3) + [40.0, 0.0, 0.0]
    m = background.shape[0]
    for r in (1.5, 2.5):
        clean = deviation(a, b, r)
        noisy = deviation(a, np.vstack((b, background)), r)
        bg_rows = noisy.test_row[-m:]
        assert np.all(noisy.neighbours_joint[bg_rows] == 1)
        assert np.all(noisy.q[bg_rows] == 0.0) and np.all(noisy.entropy_test[-m:] == 0.0)
        for total in ("total_model", "total_test", "total_joint"):
            assert getattr(noisy, total) == pytest.approx(getattr(clean, total), rel=1e-12)
        # the points only count in the divisors of Eq. 13-14
        expected = clean.total_joint / (clean.n_joint + m) - (clean.total_model + clean.total_test) / (
            clean.n_model + clean.n_test + m)
        assert noisy.Q == pytest.approx(expected, rel=1e-9)
        # RA1: the scan plus background against the scan is ~0 (only the divisors move it)
        ra1 = deviation(b, np.vstack((b, background)), r)
        assert abs(ra1.Q) < 0.05 * deviation(b, b + [1.0, 0.0, 0.0], r).Q


@pytest.mark.parametrize("name", ["sphere", "plate"])
def test_hole_and_density_change_q_less_than_misalignment(name: str) -> None:
    rng = np.random.default_rng(6)
    scan = SURFACES[name](rng)
    centre = scan[np.argmax(scan[:, 2])]
    hole = scan[np.sum((scan - centre) ** 2, axis=1) > 3.0**2]  # a 3 mm hole at the top
    half = scan[rng.permutation(scan.shape[0])[: scan.shape[0] // 2]]  # 50 % downsampled
    for r in (1.5, 2.0):  # radii a few point spacings wide, as the thesis's 1.5-3.5 mm at 0.15 mm
        q_hole = deviation(scan, hole, r).Q
        q_half = deviation(scan, half, r).Q
        q_moved = deviation(scan, scan + [1.0, 0.0, 0.0], r).Q
        misaligned = [q_moved]
        if name == "plate":  # a sphere is unchanged by a turn about its z axis
            misaligned.append(deviation(scan, rotate_z(scan, 1.0), r).Q)
        for q_bad in misaligned:
            assert abs(q_hole) < 0.1 * q_bad  # Table 8: one to two orders of magnitude
            assert abs(q_half) < 0.5 * q_bad


@pytest.mark.parametrize("kind", ["noise", "offset"])
@pytest.mark.parametrize("name", ["sphere", "plate"])
def test_growing_print_error_grows_q_at_every_radius(kind: str, name: str) -> None:
    rng = np.random.default_rng(7)
    model = sphere(rng, density=3.0) if name == "sphere" else wavy_plate(rng, density=3.0)  # a sparser model
    if kind == "noise":
        levels = (0.03, 0.08, 0.2)
        scans = [sphere(rng, noise_mm=s) if name == "sphere" else wavy_plate(rng, noise_mm=s) for s in levels]
    else:
        levels = (0.1, 0.25, 0.5)
        scans = [sphere(rng, radius_mm=10.0 + d) if name == "sphere" else wavy_plate(rng, offset_mm=d)
                 for d in levels]
    q = np.array([[res.Q for res in deviation_sweep(model, scan, RADII_MM)] for scan in scans])
    assert np.all(q[0] > 0)
    assert np.all(np.diff(q, axis=0) > 0), q  # J1 < J2 < J3 at every radius


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("model", "test", "radius", "match"),
    [
        (np.zeros((5, 2)), np.zeros((5, 3)), 1.0, "2-D points"),
        (np.zeros((0, 3)), np.zeros((5, 3)), 1.0, "empty"),
        (np.zeros((5, 3)), np.full((5, 3), np.nan), 1.0, "finite"),
        (np.zeros((5, 3)), np.zeros((5, 3)), 0.0, "> 0"),
        (np.zeros((5, 3)), np.zeros((5, 3)), -1.0, "> 0"),
        (np.zeros((5, 3)), np.zeros((5, 3)), math.inf, "finite"),
        (np.zeros((5, 3)), np.zeros((5, 3)), math.nan, "finite"),
    ],
)
def test_bad_input_is_refused(model, test, radius, match) -> None:
    with pytest.raises(InputError, match=match):
        deviation(model, test, radius)


def test_doctests() -> None:
    import doctest

    import service.deda

    result = doctest.testmod(service.deda, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 8 and result.failed == 0


def test_progress_counts_every_joint_point_of_every_radius() -> None:
    rng = np.random.default_rng(8)
    a, b = sphere(rng), sphere(rng)
    done: list[int] = []
    deviation_sweep(a, b, (1.5, 2.5), progress=done.append)
    assert sum(done) == 2 * (a.shape[0] + b.shape[0]) and len(done) >= 2
