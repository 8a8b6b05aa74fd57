"""`deci coastline` and its clipping: hand-made land against boxes whose answers are known by geometry."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ingest.errors import InputError
from service.cli import main
from service.dashboard.coastline import build_coastline, clip_ring, margin_bounds, read_land


def shoelace(ring) -> float:
    x, y = np.asarray(ring, dtype=float).T
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def test_a_square_half_inside_the_box_keeps_exactly_its_inside_half():
    square = np.array([[0, 0], [2, 0], [2, 2], [0, 2], [0, 0]], dtype=float)
    clipped = clip_ring(square, (1.0, -5.0, 5.0, 5.0))
    assert shoelace(clipped) == pytest.approx(2.0)          # x in [1, 2], y in [0, 2]
    assert clipped[:, 0].min() == pytest.approx(1.0)
    assert np.array_equal(clipped[0], clipped[-1])            # closed
    assert len(clip_ring(square, (3.0, 3.0, 4.0, 4.0))) == 0  # wholly outside: nothing


def test_a_triangle_cut_by_a_box_corner_has_the_area_of_the_polygon_left():
    tri = np.array([[0, 0], [4, 0], [0, 4]], dtype=float)
    # box [0,2]x[0,2]: the triangle x + y <= 4 covers all of it
    assert shoelace(clip_ring(tri, (0.0, 0.0, 2.0, 2.0))) == pytest.approx(4.0)
    # box [1,3]x[1,3]: inside x + y <= 4 is the box minus the corner triangle beyond it, 4 - 2 = 2
    assert shoelace(clip_ring(tri, (1.0, 1.0, 3.0, 3.0))) == pytest.approx(2.0)


def test_topojson_arcs_are_decoded_with_their_transform_and_reversal(tmp_path):
    # one square of side 1 degree at (10, 40), quantized to steps of 0.5 degree, its ring as arc 0 then arc ~1
    topo = {
        "type": "Topology",
        "transform": {"scale": [0.5, 0.5], "translate": [10.0, 40.0]},
        "arcs": [[[0, 0], [2, 0], [0, 2]], [[0, 0], [0, 2], [2, 0]]],
        "objects": {"land": {"type": "GeometryCollection", "geometries": [{"type": "Polygon", "arcs": [[0, -2]]}]}},
    }
    src = tmp_path / "land.json"
    src.write_text(json.dumps(topo))
    (rings,) = read_land(src)
    ring = rings[0]
    assert shoelace(ring) == pytest.approx(1.0)
    assert ring.min(axis=0) == pytest.approx([10.0, 40.0]) and ring.max(axis=0) == pytest.approx([11.0, 41.0])
    out = build_coastline("x", (10.5, 40.5, 12.0, 42.0), src, margin_frac=0.0)
    (feature,) = out["features"]
    # margin 0 still widens by the 0.1 degree minimum: box from 10.4, 40.4 -> inside part 0.6 x 0.6
    assert shoelace(feature["geometry"]["coordinates"][0]) == pytest.approx(0.36)
    assert margin_bounds((10.5, 40.5, 12.0, 42.0), 0.0) == pytest.approx((10.4, 40.4, 12.1, 42.1))


def test_the_command_writes_the_area_and_its_index_and_refuses_bad_sources(tmp_path, capsys):
    cfg = tmp_path / "deci.toml"
    cfg.write_text('[[areas]]\nname = "box"\nbbox = [10.2, 40.2, 10.8, 40.8]\n')
    land = tmp_path / "land.geojson"
    land.write_text(json.dumps({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
        "geometry": {"type": "Polygon", "coordinates": [[[10, 40], [11, 40], [11, 41], [10, 41], [10, 40]]]}}]}))
    out = tmp_path / "coast"
    assert main(["coastline", "--config", str(cfg), "--area", "box", "--source", str(land), "--out", str(out)]) == 0
    written = json.loads((out / "box.geojson").read_text())
    # box widened by 25 % of 0.6 = 0.15 on each side: [10.05, 10.95] x [40.05, 40.95], all land
    assert shoelace(written["features"][0]["geometry"]["coordinates"][0]) == pytest.approx(0.9 * 0.9)
    assert json.loads((out / "index.json").read_text())["areas"] == ["box"]
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2")
    assert main(["coastline", "--config", str(cfg), "--area", "box", "--source", str(bad), "--out", str(out)]) == 2
    assert "not a JSON file" in capsys.readouterr().err
    with pytest.raises(InputError):
        read_land(tmp_path / "missing.json")


@pytest.mark.parametrize("area", ["messina", "solent", "socal", "boston"])
def test_every_default_area_ships_a_coastline_that_covers_it(area):
    from service.dashboard.coastline import COASTLINE_DIR

    index = json.loads((COASTLINE_DIR / "index.json").read_text())
    assert area in index["areas"]
    doc = json.loads((COASTLINE_DIR / f"{area}.geojson").read_text())
    lon0, lat0, lon1, lat1 = doc["properties"]["clip_bbox"]
    a0, b0, a1, b1 = doc["properties"]["area_bbox"]
    assert lon0 < a0 and lat0 < b0 and lon1 > a1 and lat1 > b1      # the margin is there
    pts = np.concatenate([np.asarray(r) for f in doc["features"] for r in f["geometry"]["coordinates"]])
    assert len(doc["features"]) >= 1
    assert pts[:, 0].min() >= lon0 - 1e-9 and pts[:, 0].max() <= lon1 + 1e-9
    assert pts[:, 1].min() >= lat0 - 1e-9 and pts[:, 1].max() <= lat1 + 1e-9


def test_the_messina_coastline_has_land_and_sea_where_they_are():
    from matplotlib.path import Path as MplPath

    from service.dashboard.coastline import COASTLINE_DIR

    doc = json.loads((COASTLINE_DIR / "messina.geojson").read_text())
    land = [MplPath(np.asarray(f["geometry"]["coordinates"][0])) for f in doc["features"]]

    def on_land(lon: float, lat: float) -> bool:
        return any(p.contains_point((lon, lat)) for p in land)

    assert on_land(15.85, 38.15) and on_land(15.45, 38.15)           # Aspromonte (Calabria), Peloritani (Sicily)
    assert not on_land(15.55, 38.05) and not on_land(15.50, 38.35)   # mid-strait; the Tyrrhenian off Capo Peloro
