"""Offline coastlines for the dashboard: Natural Earth land, clipped to an area with a margin.

The source is the ``land`` object of a TopoJSON topology (world-atlas's ``land-10m.json``,
shipped in ``service/dashboard/data/``) or a GeoJSON file of land polygons. The result is a
GeoJSON FeatureCollection of land polygons inside the area's bounding box widened by a margin,
written to ``service/dashboard/static/coastlines/<area>.geojson`` and listed in that folder's
``index.json`` so that the page asks only for coastlines that exist.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ingest.errors import InputError

DATA_DIR = Path(__file__).resolve().parent / "data"
DEFAULT_SOURCE = DATA_DIR / "land-10m.json"
COASTLINE_DIR = Path(__file__).resolve().parent / "static" / "coastlines"
INDEX_NAME = "index.json"
DIGITS = 5
"""Decimal places of the output coordinates (1e-5 degrees is about 1 m)."""

Ring = list[tuple[float, float]]
Bounds = tuple[float, float, float, float]


def margin_bounds(bounds: Bounds, margin_frac: float = 0.25, min_margin_deg: float = 0.1) -> Bounds:
    """``bounds`` widened on every side by ``max(margin_frac * larger side, min_margin_deg)`` degrees."""
    lon0, lat0, lon1, lat1 = bounds
    pad = max(margin_frac * max(lon1 - lon0, lat1 - lat0), min_margin_deg)
    return (max(lon0 - pad, -180.0), max(lat0 - pad, -90.0), min(lon1 + pad, 180.0), min(lat1 + pad, 90.0))


# ---------------------------------------------------------------------- reading land polygons


def _topology_arcs(topo: dict[str, Any]) -> list[np.ndarray]:
    """Every arc of a TopoJSON topology as an (n, 2) array of lon/lat degrees."""
    transform = topo.get("transform")
    out = []
    for arc in topo["arcs"]:
        a = np.asarray(arc, dtype=np.float64).reshape(-1, 2)
        if transform:
            a = np.cumsum(a, axis=0) * np.asarray(transform["scale"]) + np.asarray(transform["translate"])
        out.append(a)
    return out


def _ring_from_arcs(indices: Sequence[int], arcs: list[np.ndarray]) -> np.ndarray:
    parts = []
    for i, idx in enumerate(indices):
        a = arcs[idx] if idx >= 0 else arcs[~idx][::-1]
        parts.append(a if i == 0 else a[1:])
    return np.concatenate(parts) if parts else np.empty((0, 2))


def _topology_polygons(topo: dict[str, Any], name: str) -> Iterable[list[np.ndarray]]:
    objects = topo.get("objects") or {}
    if name not in objects:
        raise InputError(f"TopoJSON has no object {name!r}; it has {', '.join(objects) or 'none'}")
    arcs = _topology_arcs(topo)

    def walk(geom: dict[str, Any]) -> Iterable[list[np.ndarray]]:
        kind = geom.get("type")
        if kind == "GeometryCollection":
            for g in geom.get("geometries", []):
                yield from walk(g)
        elif kind == "Polygon":
            yield [_ring_from_arcs(r, arcs) for r in geom["arcs"]]
        elif kind == "MultiPolygon":
            for poly in geom["arcs"]:
                yield [_ring_from_arcs(r, arcs) for r in poly]

    yield from walk(objects[name])


def _geojson_polygons(doc: dict[str, Any]) -> Iterable[list[np.ndarray]]:
    kind = doc.get("type")
    if kind == "FeatureCollection":
        for f in doc.get("features", []):
            yield from _geojson_polygons(f)
    elif kind == "Feature":
        if doc.get("geometry"):
            yield from _geojson_polygons(doc["geometry"])
    elif kind == "GeometryCollection":
        for g in doc.get("geometries", []):
            yield from _geojson_polygons(g)
    elif kind == "Polygon":
        yield [np.asarray(r, dtype=np.float64)[:, :2] for r in doc["coordinates"]]
    elif kind == "MultiPolygon":
        for poly in doc["coordinates"]:
            yield [np.asarray(r, dtype=np.float64)[:, :2] for r in poly]


def read_land(source: Path, object_name: str = "land") -> list[list[np.ndarray]]:
    """Land polygons (each a list of rings, the first the outer one) from TopoJSON or GeoJSON."""
    try:
        doc = json.loads(Path(source).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{source}: no such file") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{source}: not a JSON file ({exc})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{source}: not a TopoJSON or GeoJSON object")
    try:
        if doc.get("type") == "Topology":
            return list(_topology_polygons(doc, object_name))
        polys = list(_geojson_polygons(doc))
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputError(f"{source}: malformed geometry ({exc})") from None
    if not polys and doc.get("type") not in ("FeatureCollection", "GeometryCollection"):
        raise InputError(f"{source}: not a TopoJSON topology or GeoJSON of polygons (type {doc.get('type')!r})")
    return polys


# ---------------------------------------------------------------------- clipping


def clip_ring(ring: np.ndarray, bounds: Bounds) -> np.ndarray:
    """Sutherland–Hodgman clip of a closed ring to an axis-aligned box (lon/lat degrees).

    Returns the clipped ring, closed (first point repeated), or an empty array when
    nothing of it lies inside. Parts of the ring outside the box become runs along its edge.
    """
    pts = np.asarray(ring, dtype=np.float64)
    if len(pts) and np.array_equal(pts[0], pts[-1]):
        pts = pts[:-1]
    lon0, lat0, lon1, lat1 = bounds
    # each edge: (axis, limit, keep points with coordinate >= limit when sign = +1)
    for axis, limit, sign in ((0, lon0, 1.0), (0, lon1, -1.0), (1, lat0, 1.0), (1, lat1, -1.0)):
        if len(pts) == 0:
            break
        inside = sign * (pts[:, axis] - limit) >= 0
        prev = np.roll(pts, 1, axis=0)
        prev_inside = np.roll(inside, 1)
        out: list[np.ndarray] = []
        for p, q, p_in, q_in in zip(pts, prev, inside, prev_inside, strict=True):
            if p_in != q_in:  # the edge q -> p crosses the limit
                t = (limit - q[axis]) / (p[axis] - q[axis])
                x = q + t * (p - q)
                x[axis] = limit
                out.append(x)
            if p_in:
                out.append(p)
        pts = np.asarray(out).reshape(-1, 2)
    if len(pts) < 3:
        return np.empty((0, 2))
    return np.vstack([pts, pts[:1]])


def _ring_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def clip_land(polygons: Iterable[list[np.ndarray]], bounds: Bounds) -> list[list[Ring]]:
    """The parts of ``polygons`` inside ``bounds``, as GeoJSON polygon coordinates (rounded)."""
    lon0, lat0, lon1, lat1 = bounds
    out: list[list[Ring]] = []
    for rings in polygons:
        if not rings or len(rings[0]) < 3:
            continue
        outer = rings[0]
        if (outer[:, 0].max() < lon0 or outer[:, 0].min() > lon1
                or outer[:, 1].max() < lat0 or outer[:, 1].min() > lat1):
            continue
        clipped = [clip_ring(r, bounds) for r in rings]
        if len(clipped[0]) == 0 or _ring_area(clipped[0]) == 0.0:
            continue
        out.append([
            [(round(float(x), DIGITS), round(float(y), DIGITS)) for x, y in r]
            for r in clipped if len(r) and _ring_area(r) > 0.0
        ])
    return out


# ---------------------------------------------------------------------- building and writing


def build_coastline(
    area_name: str, area_bounds: Bounds, source: Path = DEFAULT_SOURCE, margin_frac: float = 0.25
) -> dict[str, Any]:
    """The land of ``source`` around an area, as a GeoJSON FeatureCollection with provenance."""
    bounds = margin_bounds(area_bounds, margin_frac)
    polys = clip_land(read_land(source), bounds)
    return {
        "type": "FeatureCollection",
        "properties": {
            "area": area_name,
            "area_bbox": [round(v, DIGITS) for v in area_bounds],
            "clip_bbox": [round(v, DIGITS) for v in bounds],
            "source": Path(source).name,
            "licence": "Natural Earth (public domain) via world-atlas (ISC); see PROVENANCE.md",
        },
        "features": [
            {"type": "Feature", "properties": {"kind": "land"},
             "geometry": {"type": "Polygon", "coordinates": [[list(p) for p in r] for r in rings]}}
            for rings in polys
        ],
    }


def geometry_bounds(geometry: dict[str, Any]) -> Bounds:
    """Bounding box of a GeoJSON Polygon or MultiPolygon geometry."""
    coords = geometry["coordinates"]
    rings = coords if geometry["type"] == "Polygon" else [r for p in coords for r in p]
    pts = np.concatenate([np.asarray(r, dtype=np.float64)[:, :2] for r in rings])
    return (float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max()))


def write_coastline(collection: dict[str, Any], out_dir: Path = COASTLINE_DIR) -> Path:
    """Write ``<area>.geojson`` into ``out_dir`` and add the area to its ``index.json``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    area = collection["properties"]["area"]
    path = out_dir / f"{area}.geojson"
    path.write_text(json.dumps(collection, separators=(",", ":")) + "\n", encoding="utf-8")
    index_path = out_dir / INDEX_NAME
    try:
        index = json.loads(index_path.read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        index = {"areas": []}
    index["areas"] = sorted(set(index.get("areas", [])) | {area})
    index_path.write_text(json.dumps(index, indent=1) + "\n", encoding="utf-8")
    return path
