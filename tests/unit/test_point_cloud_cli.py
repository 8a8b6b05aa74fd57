"""`deci point-cloud`, run as a real process (``python -m service``)."""

from __future__ import annotations

import io
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = PROJECT_ROOT / "config" / "examples" / "cloud_100.csv"
C = (2 * math.pi * math.e) ** 2


def deci(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "service", "point-cloud", *args],
        input=stdin,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=PROJECT_ROOT,
        check=False,
    )


def summary(proc: subprocess.CompletedProcess[str]) -> pd.DataFrame:
    assert proc.returncode == 0, proc.stderr
    return pd.read_csv(io.StringIO(proc.stdout), keep_default_na=False)


def loop_deci(points: np.ndarray, radius: float) -> float:
    """DECI by a plain loop per point (numpy.cov: centred, divisor k - 1)."""
    total = 0.0
    for p in points:
        nb = points[np.linalg.norm(points - p, axis=1) <= radius]
        if nb.shape[0] < 2 or radius <= 0:
            continue
        cov = np.cov(nb[:, 0], nb[:, 1])
        arg = (cov[0, 0] + cov[1, 1]) ** 2 if nb.shape[0] == 2 else max(np.linalg.det(cov), 0.0)
        h = 0.5 * math.log1p(C * arg)
        total += 1 / h if h > 0 else 0.0
    return total / points.shape[0]


@pytest.fixture
def hand_csv(tmp_path):
    path = tmp_path / "hand.csv"
    path.write_text("x,y,r\n0,0,5\n3,4,5\n100,100,0\n", encoding="utf-8")
    return path


def test_single_radius_hand_computed(hand_csv):
    out = summary(deci(str(hand_csv), "--radius", "5"))
    assert list(out.columns) == ["radius", "deci", "ln_deci", "n"]
    # (0,0) and (3,4) are 5 apart: trace of their covariance 4.5 + 8 = 12.5; (100,100) is alone.
    h = 0.5 * math.log1p(C * 12.5**2)
    assert out["n"].tolist() == [3]
    assert float(out["deci"][0]) == pytest.approx(2 / h / 3, rel=1e-14)
    assert float(out["ln_deci"][0]) == pytest.approx(math.log(2 / h / 3), rel=1e-14)


def test_table9_sweep_on_the_bundled_example():
    points = pd.read_csv(EXAMPLE)[["x", "y"]].to_numpy()
    assert points.shape == (100, 2)
    out = summary(deci(str(EXAMPLE), "--radius", "10,20,30,40,50,60,70,inf"))
    assert out["radius"].astype(str).tolist() == ["10.0", "20.0", "30.0", "40.0", "50.0", "60.0", "70.0", "inf"]
    assert (out["n"] == 100).all()
    got = out["deci"].astype(float).to_numpy()
    for radius, value in zip([10, 20, 30, 40, 50, 60, 70], got[:7], strict=True):
        assert value == pytest.approx(loop_deci(points, radius), rel=1e-9)
    cov = np.cov(points[:, 0], points[:, 1])
    h = 0.5 * math.log1p(C * np.linalg.det(cov))
    assert got[7] == pytest.approx(1 / h, rel=1e-12)  # inf: 1/h of the whole cloud


def test_per_point_output(hand_csv):
    proc = deci(str(hand_csv), "--radius", "5,inf", "--per-point")
    table = summary(proc)
    assert list(table.columns) == ["radius", "x", "y", "k", "h", "deci"]
    assert len(table) == 6
    five = table[table["radius"].astype(str) == "5.0"]
    assert five["k"].tolist() == [2, 2, 1]
    h = 0.5 * math.log1p(C * 12.5**2)
    np.testing.assert_allclose(five["h"].to_numpy(float), [h, h, 0.0], rtol=1e-14)
    np.testing.assert_allclose(five["deci"].to_numpy(float), [1 / h, 1 / h, 0.0], rtol=1e-14)
    inf = table[table["radius"].astype(str) == "inf"]
    assert inf["k"].tolist() == [3, 3, 3]


def test_radius_column_and_renamed_columns(tmp_path):
    path = tmp_path / "ships.csv"
    path.write_text("lon,lat,reach\n0,0,5\n3,4,0\n100,100,inf\n", encoding="utf-8")
    table = summary(deci(str(path), "--radius-column", "reach", "--x-column", "lon", "--y-column", "lat",
                         "--per-point"))
    # Point 0 reaches point 1 (k = 2); point 1 has r = 0 (h = 0); point 2 sees everyone (k = 3).
    assert table["k"].tolist() == [2, 1, 3]
    assert table["h"][1] == 0.0
    h0 = 0.5 * math.log1p(C * 12.5**2)
    assert table["h"][0] == pytest.approx(h0, rel=1e-14)
    line = summary(deci(str(path), "--radius-column", "reach", "--x-column", "lon", "--y-column", "lat"))
    assert line["radius"].tolist() == ["column"]


def test_reads_stdin():
    out = summary(deci("-", "--radius", "inf", stdin="x,y\n0,0\n2,0\n0,2\n"))
    h = 0.5 * math.log1p(C * 4 / 3)  # det of the triangle's covariance, by hand in test_engine
    assert float(out["deci"][0]) == pytest.approx(1 / h, rel=1e-14)


def test_header_only_cloud_is_a_no_points_error(tmp_path):
    path = tmp_path / "empty.csv"
    path.write_text("x,y\n", encoding="utf-8")
    proc = deci(str(path), "--radius", "1")
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert "no points" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    ("content", "args", "message"),
    [
        (None, ["--radius", "1"], "no such file"),
        ("x,y\n1,2\n", ["--radius", "ten"], "'ten' is not a number or 'inf'"),
        ("x,y\n1,2\n", ["--radius", "-3"], "must be a number >= 0"),
        ("x,y\n1,2\n", ["--radius", "nan"], "must be a number >= 0"),
        ("x,y\n1,2\n", ["--radius", ","], "needs at least one value"),
        ("a,b\n1,2\n", ["--radius", "1"], "no column 'x'; columns are a, b"),
        ("x,y\n1,2\nfoo,3\n", ["--radius", "1"], "x and y must be numbers"),
        ("x,y\n1,2\n4,\n", ["--radius", "1"], "x/y must be finite numbers; 1 row(s) are not (data rows 2)"),
        ("x,y\n1,2\ninf,3\n", ["--radius", "1"], "x/y must be finite numbers"),
        ("x,y,r\n1,2,1\n3,4,-1\n", ["--radius-column", "r"], "radius column 'r' must be >= 0 or inf"),
        ("x,y,r\n1,2,1\n3,4,\n", ["--radius-column", "r"], "radius column 'r' must be >= 0 or inf"),
        ("x,y,r\n1,2,1\n3,4,far\n", ["--radius-column", "r"], "--radius-column 'r' must hold numbers"),
    ],
)
def test_bad_input_exits_2_with_a_message(tmp_path, content, args, message):
    path = tmp_path / "in.csv"
    if content is not None:
        path.write_text(content, encoding="utf-8")
    proc = deci(str(path), *args)
    assert proc.returncode == 2, proc.stdout
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""


def test_radius_and_radius_column_exclude_each_other(hand_csv):
    proc = deci(str(hand_csv), "--radius", "1", "--radius-column", "r")
    assert proc.returncode == 2
    assert "not allowed with argument" in proc.stderr
    assert deci("--help").returncode == 0
