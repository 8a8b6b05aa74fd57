"""`deci deda`: PLY (ASCII, binary), XYZ and CSV in, JSON lines out, per-point files, PNG, bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from service.cli import main

C3 = (2 * math.pi * math.e) ** 3


def _sphere(seed: int, n: int = 1500, noise_mm: float = 0.01) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    return v * (6.0 + rng.normal(scale=noise_mm, size=n))[:, None]


def write_ply(path: Path, pts: np.ndarray, *, text: bool, props=("x", "y", "z")) -> Path:
    data = np.empty(pts.shape[0], dtype=[(p, "f8") for p in props])
    for c, p in enumerate(props):
        data[p] = pts[:, c]
    PlyData([PlyElement.describe(data, "vertex")], text=text).write(str(path))
    return path


def write_xyz(path: Path, pts: np.ndarray) -> Path:
    path.write_text("# x y z\n" + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in pts.tolist()))
    return path


def write_csv(path: Path, pts: np.ndarray, header: str = "x,y,z") -> Path:
    path.write_text(header + "\n" + "".join(f"{x!r},{y!r},{z!r}\n" for x, y, z in pts.tolist()))
    return path


def run(capsys, *argv: str) -> tuple[int, list[dict], str]:
    code = main(["deda", "--no-progress", *argv])
    out, err = capsys.readouterr()
    return code, [json.loads(line) for line in out.splitlines() if line.strip()], err


@pytest.fixture
def clouds(tmp_path: Path) -> dict[str, Path]:
    model = _sphere(1)
    test = _sphere(2, noise_mm=0.05)
    return {
        "model.ply": write_ply(tmp_path / "model.ply", model, text=True),
        "model_bin.ply": write_ply(tmp_path / "model_bin.ply", model, text=False),
        "model.xyz": write_xyz(tmp_path / "model.xyz", model),
        "model.csv": write_csv(tmp_path / "model.csv", model),
        "test.csv": write_csv(tmp_path / "test.csv", test[:, [2, 0, 1]], header="z,x,y"),  # columns by name
        "test.xyz": write_xyz(tmp_path / "test.xyz", test),
    }


def test_every_format_gives_the_same_answer(capsys, clouds: dict[str, Path]) -> None:
    answers = []
    for model in ("model.ply", "model_bin.ply", "model.xyz", "model.csv"):
        for test in ("test.csv", "test.xyz"):
            code, lines, err = run(capsys, str(clouds[model]), str(clouds[test]), "--radius", "1,1.5")
            assert code == 0, err
            assert [set(line) for line in lines] == [{"radius", "Q", "H_sep", "H_joint", "n_model", "n_test"}] * 2
            answers.append([(d["radius"], d["Q"], d["H_sep"], d["H_joint"], d["n_model"], d["n_test"]) for d in lines])
    assert all(a == answers[0] for a in answers)
    (r1, q1, sep1, joint1, nm, nt), _ = answers[0]
    assert (r1, nm, nt) == (1.0, 1500, 1500)
    assert q1 == pytest.approx(joint1 - sep1, abs=1e-15) and q1 > 0


def test_model_against_itself_prints_zero(capsys, clouds: dict[str, Path]) -> None:
    code, lines, _ = run(capsys, str(clouds["model.ply"]), str(clouds["model_bin.ply"]), "--radius", "1.5")
    assert code == 0 and lines[0]["Q"] == 0.0 and lines[0]["H_joint"] == lines[0]["H_sep"] > 0


def test_per_point_csv_and_ply(capsys, clouds: dict[str, Path], tmp_path: Path) -> None:
    import pandas as pd

    out_csv = tmp_path / "q.csv"
    code, lines, _ = run(capsys, str(clouds["model.xyz"]), str(clouds["test.xyz"]), "--radius", "1.5",
                         "--per-point", str(out_csv))
    assert code == 0
    table = pd.read_csv(out_csv)
    assert list(table.columns) == ["x", "y", "z", "origin", "k", "h_joint", "h_own", "q"]
    assert len(table) == 3000 and set(table["origin"]) == {1, 2}
    np.testing.assert_allclose(table["q"], table["h_joint"] - table["h_own"], rtol=0, atol=1e-15)
    # H_joint is the mean of h over the joint points; check one point's h by hand
    assert table["h_joint"].mean() == pytest.approx(lines[0]["H_joint"], rel=1e-12)
    pts = table[["x", "y", "z"]].to_numpy()
    i = int(np.argmax(table["k"]))
    near = pts[np.sum((pts - pts[i]) ** 2, axis=1) <= 1.5**2]
    assert near.shape[0] == table["k"][i]
    h = 0.5 * math.log1p(C3 * np.linalg.det(np.cov(near.T)))
    assert table["h_joint"][i] == pytest.approx(h, rel=1e-9)

    out_ply = tmp_path / "q.ply"
    code, _, _ = run(capsys, str(clouds["model.xyz"]), str(clouds["test.xyz"]), "--radius", "1,1.5",
                     "--per-point", str(out_ply))
    assert code == 0
    for r in ("1", "1.5"):
        vertex = PlyData.read(str(tmp_path / f"q_r{r}.ply"))["vertex"]
        names = [p.name for p in vertex.properties]
        assert {"x", "y", "z", "red", "green", "blue", "q"} <= set(names) and vertex.count == 3000
        q = np.asarray(vertex["q"])
        red = np.asarray(vertex["red"]).astype(int)
        blue = np.asarray(vertex["blue"]).astype(int)
        # the diverging map: the most positive q is reddest, the most negative bluest
        assert red[np.argmax(q)] > blue[np.argmax(q)] and blue[np.argmin(q)] > red[np.argmin(q)]


def test_png(capsys, clouds: dict[str, Path], tmp_path: Path) -> None:
    png = tmp_path / "q.png"
    code, _, _ = run(capsys, str(clouds["model.csv"]), str(clouds["test.csv"]), "--radius", "1.5", "--png", str(png))
    assert code == 0
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def _bad(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("name", "content", "expected"),
    [
        ("cols.csv", "x,y,z\n1,2,3\n1,2\n", "cols.csv: line 3: 2 column(s), expected 3"),
        ("long.csv", "x,y,z\n1,2,3\n4,5,6\n1,2,3,4\n", "long.csv: line 4: 4 column(s)"),
        ("nan.csv", "x,y,z\n1,2,3\n4,nan,6\n", "nan.csv: line 3: x, y, z must be finite"),
        ("word.csv", "x,y,z\n1,2,3\n4,five,6\n", "word.csv: line 3: not a number"),
        ("flat.csv", "x,y\n1,2\n3,4\n", "flat.csv: line 1: no column z (2-D data"),
        ("empty.csv", "x,y,z\n", "empty.csv: no points"),
        ("cols.xyz", "1 2 3\n4 5 6\n7 8 9 10\n", "cols.xyz: line 3: 4 column(s), expected 3"),
        ("inf.xyz", "# scan\n1 2 3\n4 5 inf\n", "inf.xyz: line 3: x, y, z must be finite"),
        ("flat.xyz", "1 2\n3 4\n", "flat.xyz: line 1: 2 column(s), need x y z (2-D data"),
        ("empty.xyz", "# nothing\n\n", "empty.xyz: no points"),
        ("cloud.obj", "v 1 2 3\n", "unknown point-cloud format '.obj'"),
        ("junk.ply", "not a ply file\n", "junk.ply: not a readable PLY file"),
    ],
)
def test_bad_text_input(capsys, clouds: dict[str, Path], tmp_path: Path, name: str, content: str, expected: str) -> None:
    bad = _bad(tmp_path, name, content)
    code = main(["deda", "--no-progress", str(clouds["model.csv"]), str(bad), "--radius", "1"])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    assert expected in err and "Traceback" not in err


def test_bad_ply_values_are_named(capsys, clouds: dict[str, Path], tmp_path: Path) -> None:
    pts = _sphere(3, n=20)
    pts[7, 1] = np.nan
    ascii_ply = write_ply(tmp_path / "nan.ply", pts, text=True)
    binary_ply = write_ply(tmp_path / "nan_bin.ply", pts, text=False)
    flat_ply = write_ply(tmp_path / "flat.ply", pts[:, :2], text=False, props=("x", "y"))
    header_lines = ascii_ply.read_bytes().split(b"end_header")[0].count(b"\n") + 1
    expected = {
        ascii_ply: f"nan.ply: line {header_lines + 8} (vertex 7): x, y, z must be finite",
        binary_ply: "nan_bin.ply: vertex 7: x, y, z must be finite",
        flat_ply: "flat.ply: the vertex element has no z property (2-D data",
    }
    for path, message in expected.items():
        code = main(["deda", "--no-progress", str(path), str(clouds["test.csv"]), "--radius", "1"])
        _, err = capsys.readouterr()
        assert code == 2 and message in err, err
    assert ascii_ply.read_text().splitlines()[header_lines + 7].split()[1] == "nan"  # the named line


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--radius", "0"], "'0' must be a finite number > 0"),
        (["--radius", "-1"], "must be a finite number > 0"),
        (["--radius", "1,inf"], "'inf' must be a finite number > 0"),
        (["--radius", "wide"], "'wide' is not a number"),
        (["--radius", "1", "--per-point", "q.txt"], "--per-point q.txt: use a .csv or .ply"),
        (["--radius", "1", "--png", "q.jpg"], "--png q.jpg: use a .png"),
    ],
)
def test_bad_options(capsys, clouds: dict[str, Path], args: list[str], expected: str) -> None:
    code = main(["deda", "--no-progress", str(clouds["model.csv"]), str(clouds["test.csv"]), *args])
    _, err = capsys.readouterr()
    assert code == 2 and expected in err and "Traceback" not in err


def test_missing_file(capsys, clouds: dict[str, Path], tmp_path: Path) -> None:
    code = main(["deda", str(tmp_path / "gone.ply"), str(clouds["test.csv"]), "--radius", "1"])
    _, err = capsys.readouterr()
    assert code == 2 and "gone.ply: no such file" in err


def test_extra_xyz_columns_and_headerless_csv(capsys, clouds: dict[str, Path], tmp_path: Path) -> None:
    model = _sphere(1)
    normals = model / np.linalg.norm(model, axis=1)[:, None]
    with_normals = tmp_path / "normals.xyz"
    with_normals.write_text("".join(" ".join(repr(v) for v in row) + "\n" for row in np.hstack((model, normals)).tolist()))
    bare = tmp_path / "bare.csv"
    bare.write_text("".join(f"{x!r},{y!r},{z!r}\n" for x, y, z in model.tolist()))
    reference = run(capsys, str(clouds["model.ply"]), str(clouds["test.xyz"]), "--radius", "1.5")[1]
    for path in (with_normals, bare):
        code, lines, err = run(capsys, str(path), str(clouds["test.xyz"]), "--radius", "1.5")
        assert code == 0, err
        assert lines == reference
