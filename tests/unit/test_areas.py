"""Sea areas: bbox and polygon membership (inclusive edges), GeoJSON shapes, the local projection."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pyproj import Geod

from ingest.areas import Area, areas_from_config
from ingest.errors import ConfigError, InputError
from ingest.units import EARTH_RADIUS_M

SPHERE = Geod(a=EARTH_RADIUS_M, b=EARTH_RADIUS_M)


def deg(metres: float) -> float:
    return metres / EARTH_RADIUS_M * 180.0 / math.pi


def test_bbox_inclusive_edges_and_corners() -> None:
    a = Area.from_bbox("m", [15.45, 37.90, 15.80, 38.35])
    lon = [15.45, 15.80, 15.60, 15.60, 15.45, 15.80, 15.4499999, 15.8000001, 15.6, np.nan]
    lat = [38.00, 38.00, 37.90, 38.35, 37.90, 38.35, 38.0, 38.0, 38.3500001, 38.0]
    assert a.contains(lon, lat).tolist() == [True] * 6 + [False] * 4


def test_bbox_rejects_bad_order() -> None:
    with pytest.raises(InputError, match="bbox"):
        Area.from_bbox("m", [15.8, 37.9, 15.45, 38.35])


def test_triangle_polygon_inside_outside_and_edges() -> None:
    tri = Area("tri", (([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]],),))
    lon = [0.5, 1.0, 0.0, 2.0, 1.0, 1.5, 1.01, -0.001]
    lat = [0.5, 1.0, 0.0, 0.0, 0.0, 1.5, 1.0, 0.5]
    #        in   hyp  vtx  vtx  edge  out  out  out
    assert tri.contains(lon, lat).tolist() == [True, True, True, True, True, False, False, False]
    # orientation does not matter
    tri_cw = Area("tri", (([[0.0, 0.0], [0.0, 2.0], [2.0, 0.0]],),))
    assert tri_cw.contains(lon, lat).tolist() == tri.contains(lon, lat).tolist()


def test_polygon_with_hole() -> None:
    outer = [[0, 0], [4, 0], [4, 4], [0, 4], [0, 0]]
    hole = [[1, 1], [3, 1], [3, 3], [1, 3], [1, 1]]
    a = Area.from_geojson({"type": "Polygon", "coordinates": [outer, hole]}, name="ring")
    assert a.contains([0.5, 2.0, 1.0, 3.5], [0.5, 2.0, 2.0, 3.5]).tolist() == [True, False, True, True]
    # centroid of a symmetric ring is its centre
    assert a.centroid == pytest.approx((2.0, 2.0))


def test_geojson_shapes(tmp_path) -> None:
    poly = {"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]]}
    multi = {"type": "MultiPolygon", "coordinates": [poly["coordinates"], [[[5, 5], [6, 5], [6, 6], [5, 5]]]]}
    feature = {"type": "Feature", "properties": {"name": "f"}, "geometry": poly}
    fc = {"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {"name": "c"},
                                                     "geometry": multi}]}
    path = tmp_path / "a.geojson"
    path.write_text(json.dumps(fc))
    assert Area.from_geojson(feature).name == "f"
    m = Area.from_geojson(path)
    assert m.name == "c"
    assert m.contains([0.5, 5.9, 5.1, 3.0], [0.5, 5.5, 5.9, 3.0]).tolist() == [True, True, False, False]
    assert m.bbox == (0.0, 0.0, 6.0, 6.0)
    assert m.geometry_geojson()["geometry"]["type"] == "MultiPolygon"
    two = {"type": "FeatureCollection", "features": [feature, feature]}
    with pytest.raises(InputError, match="exactly one"):
        Area.from_geojson(two)
    with pytest.raises(InputError, match="name"):
        Area.from_geojson(poly)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"\xff\xfe{not json", "not valid JSON"),
        (json.dumps({"type": "Polygon"}).encode(), "no coordinates list"),
        (json.dumps({"type": "Feature", "properties": "x", "geometry": 3}).encode(), "got None"),
        (json.dumps({"type": "FeatureCollection", "features": [1, {"geometry": "x"}]}).encode(), "found 0"),
        (json.dumps({"type": "MultiPolygon", "coordinates": [7]}).encode(), "ring 0"),
    ],
)
def test_a_damaged_geojson_file_is_an_input_error(tmp_path, content: bytes, message: str) -> None:
    path = tmp_path / "bad.geojson"
    path.write_bytes(content)
    with pytest.raises(InputError, match=message):
        Area.from_geojson(path, name="bad")


def test_geojson_rectangle_is_exact_like_bbox() -> None:
    rect = {"type": "Polygon", "coordinates": [[[-1.6, 50.5], [-0.7, 50.5], [-0.7, 50.95], [-1.6, 50.95],
                                                 [-1.6, 50.5]]]}
    a = Area.from_geojson(rect, name="solent")
    b = Area.from_bbox("solent", [-1.60, 50.50, -0.70, 50.95])
    rng = np.random.default_rng(3)
    lon = np.r_[rng.uniform(-1.7, -0.6, 1000), -1.6, -0.7]
    lat = np.r_[rng.uniform(50.4, 51.0, 1000), 50.95, 50.5]
    assert np.array_equal(a.contains(lon, lat), b.contains(lon, lat))
    assert a.contains([-1.6], [50.95])[0]


def test_degrees_mode_is_identity() -> None:
    a = Area.from_bbox("m", [15.45, 37.90, 15.80, 38.35])
    x, y = a.to_xy([15.5, 15.6], [38.0, 38.1])
    assert x.tolist() == [15.5, 15.6] and y.tolist() == [38.0, 38.1]


@pytest.mark.parametrize("azimuth", [90.0, 0.0, 225.0])
def test_local_mode_point_1000_m_from_centroid(azimuth: float) -> None:
    a = Area.from_bbox("m", [15.45, 37.90, 15.80, 38.35], coord_mode="local")
    lon0, lat0 = a.centroid
    assert (lon0, lat0) == pytest.approx((15.625, 38.125))
    lon, lat, _ = SPHERE.fwd(lon0, lat0, azimuth, 1000.0)
    x, y = a.to_xy([lon], [lat])
    assert math.hypot(x[0], y[0]) == pytest.approx(deg(1000.0), rel=1e-9)
    az = math.radians(azimuth)
    assert x[0] == pytest.approx(deg(1000.0) * math.sin(az), abs=1e-12)
    assert y[0] == pytest.approx(deg(1000.0) * math.cos(az), abs=1e-12)


def test_local_mode_removes_the_longitude_shrink() -> None:
    # 0.01 degree of longitude at 38 N is cos(38) of 0.01 degree of latitude in local mode
    a = Area.from_bbox("m", [15.45, 37.90, 15.80, 38.35], coord_mode="local")
    x, _ = a.to_xy([15.62, 15.63], [38.125, 38.125])
    assert x[1] - x[0] == pytest.approx(0.01 * math.cos(math.radians(38.125)), rel=1e-4)


def test_areas_from_config(tmp_path) -> None:
    (tmp_path / "areas").mkdir()
    (tmp_path / "areas" / "s.geojson").write_text(json.dumps(
        {"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": [
            [[0, 0], [1, 0], [0, 1], [0, 0]]]}}))
    dicts = [
        {"name": "m", "bbox": (15.45, 37.90, 15.80, 38.35), "geojson": None, "timezone": "Europe/Rome",
         "coord_mode": None},
        {"name": "s", "bbox": None, "geojson": "areas/s.geojson", "timezone": "UTC", "coord_mode": "degrees"},
    ]
    got = areas_from_config(dicts, tmp_path, "local")
    assert [(a.name, a.coord_mode, a.timezone) for a in got] == [("m", "local", "Europe/Rome"), ("s", "degrees", "UTC")]
    assert got[1].contains([0.25, 0.9], [0.25, 0.9]).tolist() == [True, False]
    with pytest.raises(ConfigError, match="'x'"):
        areas_from_config([{"name": "x", "geojson": "missing.geojson"}], tmp_path, "degrees")


def test_shipped_config_areas_load() -> None:
    from service.settings import load_settings

    settings = load_settings()
    areas = areas_from_config(settings.model_dump()["areas"], settings.config_dir, settings.engine.coord_mode)
    names = {a.name for a in areas}
    assert {"messina", "solent", "socal"} <= names
    solent = next(a for a in areas if a.name == "solent")
    assert solent.bbox == pytest.approx((-1.60, 50.50, -0.70, 50.95))
