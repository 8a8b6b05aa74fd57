"""Point-cloud files for DEDA: PLY (ASCII and binary), XYZ and CSV in; CSV and PLY out.

Every reader returns an ``(n, 3)`` float64 array of x, y, z or raises an
:class:`~ingest.errors.InputError` that names the file and, for text, the line
(1 = the file's first line): a wrong column count, a value that is not a
number or not finite, 2-D data, an empty cloud. Nothing is dropped silently.

* ``.ply``: the ``vertex`` element's ``x``, ``y``, ``z`` properties, through
  ``plyfile``; a bad value in an ASCII file is reported by line, in a binary
  file by vertex number.
* ``.xyz`` / ``.txt`` / ``.pts``: whitespace-separated numbers, ``#`` starts a
  comment; every data line has as many columns as the first (at least 3);
  x, y, z are the first three, further columns (normals, colours) are ignored.
* ``.csv``: a header row naming ``x``, ``y`` and ``z`` (any case, other
  columns allowed), or no header and exactly three columns.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ingest.errors import InputError

FloatArray = npt.NDArray[np.float64]

TEXT_SUFFIXES = (".xyz", ".txt", ".pts")
SUFFIXES = (".ply", ".csv") + TEXT_SUFFIXES


def read_cloud(path: str | Path) -> FloatArray:
    """The x, y, z of a PLY, XYZ or CSV file as an ``(n, 3)`` array (see the module docstring)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in SUFFIXES:
        raise InputError(f"{p}: unknown point-cloud format {suffix or '(no suffix)'!r}; use {', '.join(SUFFIXES)}")
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    if suffix == ".ply":
        pts = _read_ply(p)
    elif suffix == ".csv":
        pts = _read_csv(p)
    else:
        pts = _read_xyz(p)
    if pts.shape[0] == 0:
        raise InputError(f"{p}: no points (an empty cloud has no deviation)")
    return pts


# --------------------------------------------------------------------------- PLY


def _read_ply(p: Path) -> FloatArray:
    from plyfile import PlyData, PlyElementParseError, PlyParseError

    try:
        ply = PlyData.read(str(p))
    except PlyElementParseError as exc:
        where = f"vertex {exc.row}" if exc.row is not None else "its data"
        raise InputError(f"{p}: not a readable PLY file at {where} ({exc.message})") from None
    except (PlyParseError, UnicodeDecodeError, ValueError, EOFError) as exc:
        raise InputError(f"{p}: not a readable PLY file ({exc})") from None
    names = [e.name for e in ply.elements]
    if "vertex" not in names:
        raise InputError(f"{p}: no 'vertex' element (elements: {', '.join(names) or 'none'})")
    vertex = ply["vertex"]
    props = [q.name for q in vertex.properties]
    missing = [c for c in ("x", "y", "z") if c not in props]
    if missing:
        two_d = " (2-D data: DEDA needs x, y and z)" if missing == ["z"] else ""
        raise InputError(f"{p}: the vertex element has no {', '.join(missing)} property{two_d}; it has {', '.join(props)}")
    pts = np.column_stack([np.asarray(vertex[c], dtype=np.float64) for c in ("x", "y", "z")])
    bad = np.flatnonzero(~np.isfinite(pts).all(axis=1))
    if bad.size:
        row = int(bad[0])
        if ply.text:
            before = sum(e.count for e in ply.elements[: names.index("vertex")])
            where = f"line {_ply_header_lines(p) + before + row + 1} (vertex {row})"
        else:
            where = f"vertex {row}"
        raise InputError(f"{p}: {where}: x, y, z must be finite numbers; {bad.size} vertex/vertices are not")
    return pts


def _ply_header_lines(p: Path) -> int:
    with p.open("rb") as fh:
        for number, line in enumerate(fh, start=1):
            if line.strip() == b"end_header":
                return number
    return 0


# --------------------------------------------------------------------------- text


def _read_xyz(p: Path) -> FloatArray:
    try:
        import pandas as pd

        frame = pd.read_csv(p, sep=r"\s+", header=None, comment="#", dtype=np.float64, engine="c")
        pts = frame.to_numpy(dtype=np.float64)
        if pts.ndim == 2 and pts.shape[1] >= 3 and np.isfinite(pts).all():
            return np.ascontiguousarray(pts[:, :3])
    except Exception:  # noqa: BLE001 - any failure of the fast path is explained by the exact scan below
        pass
    return _scan_text(p, lambda line: line.split("#", 1)[0].split())


def _read_csv(p: Path) -> FloatArray:
    with p.open(newline="", encoding="utf-8", errors="replace") as fh:
        first = fh.readline()
    header = next(csv.reader([first]), [])
    names = [h.strip().lower() for h in header]
    if not names:
        raise InputError(f"{p}: no points (an empty cloud has no deviation)")
    if all(_is_number(h) for h in names):
        if len(names) != 3:
            raise InputError(
                f"{p}: line 1: {len(names)} column(s) and no header; give a header row naming x,y,z"
                + (" (2-D data: DEDA needs x, y and z)" if len(names) == 2 else "")
            )
        columns, skip = [0, 1, 2], 0
    else:
        missing = [c for c in ("x", "y", "z") if c not in names]
        if missing:
            two_d = " (2-D data: DEDA needs x, y and z)" if missing == ["z"] else ""
            raise InputError(f"{p}: line 1: no column {', '.join(missing)}{two_d}; the header is {first.strip()!r}")
        columns, skip = [names.index(c) for c in ("x", "y", "z")], 1
    width = len(names)
    try:
        import pandas as pd

        frame = pd.read_csv(p, header=None, skiprows=skip, usecols=columns, dtype=np.float64, engine="c")
        pts = frame[columns].to_numpy(dtype=np.float64)
        if np.isfinite(pts).all() and _csv_widths_ok(p, width):
            return np.ascontiguousarray(pts)
    except Exception:  # noqa: BLE001 - explained by the exact scan below
        pass
    rows = csv.reader

    def split(line: str) -> list[str]:
        return next(rows([line]), [])

    return _scan_text(p, split, skip=skip, width=width, columns=columns)


def _csv_widths_ok(p: Path, width: int) -> bool:
    # pandas fills short rows with NaN (caught) but a long row only when it is the widest; check every row
    with p.open(newline="", encoding="utf-8", errors="replace") as fh:
        return all(len(row) == width for row in csv.reader(fh) if row)


def _scan_text(
    p: Path, split: Callable[[str], list[str]], *, skip: int = 0, width: int | None = None,
    columns: Sequence[int] = (0, 1, 2),
) -> FloatArray:
    """The exact, slow reader: every line checked, the first bad one named."""
    out: list[tuple[float, float, float]] = []
    with p.open(encoding="utf-8", errors="replace") as fh:
        for number, line in enumerate(fh, start=1):
            if number <= skip:
                continue
            fields = split(line)
            if not fields:
                continue
            if width is None:
                width = len(fields)
                if width < 3:
                    raise InputError(
                        f"{p}: line {number}: {width} column(s), need x y z"
                        + (" (2-D data: DEDA needs x, y and z)" if width == 2 else "")
                    )
            if len(fields) != width:
                raise InputError(
                    f"{p}: line {number}: {len(fields)} column(s), expected {width} like "
                    + ("the header" if skip else "the first line")
                )
            try:
                xyz = tuple(float(fields[c]) for c in columns)
            except ValueError:
                raise InputError(f"{p}: line {number}: not a number in {line.strip()!r}") from None
            if not all(math.isfinite(v) for v in xyz):
                raise InputError(f"{p}: line {number}: x, y, z must be finite, got {line.strip()!r}")
            out.append((xyz[0], xyz[1], xyz[2]))
    return np.array(out, dtype=np.float64).reshape(-1, 3)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


# --------------------------------------------------------------------------- per-point output


def write_per_point(path: str | Path, points: FloatArray, columns: dict[str, npt.NDArray[np.generic]],
                    colour: npt.NDArray[np.uint8] | None = None) -> None:
    """Write joint points with per-point columns: CSV (``.csv``) or binary PLY (``.ply``, with ``colour``)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".csv":
        import pandas as pd

        table = pd.DataFrame({"x": points[:, 0], "y": points[:, 1], "z": points[:, 2], **columns})
        table.to_csv(p, index=False, lineterminator="\n")  # floats round-trip
    elif suffix == ".ply":
        from plyfile import PlyData, PlyElement

        fields = [("x", "f8"), ("y", "f8"), ("z", "f8")]
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")] if colour is not None else []
        # PLY has no 64-bit integers: counts are written as int32
        cols = {name: (np.asarray(v).astype(np.int32) if np.asarray(v).dtype == np.int64 else np.asarray(v))
                for name, v in columns.items()}
        fields += [(name, v.dtype.str.lstrip("<>|=")) for name, v in cols.items()]
        data = np.empty(points.shape[0], dtype=fields)
        data["x"], data["y"], data["z"] = points[:, 0], points[:, 1], points[:, 2]
        if colour is not None:
            data["red"], data["green"], data["blue"] = colour[:, 0], colour[:, 1], colour[:, 2]
        for name, v in cols.items():
            data[name] = v
        PlyData([PlyElement.describe(data, "vertex")], text=False).write(str(p))
    else:
        raise InputError(f"--per-point {p}: use a .csv or .ply file name")
