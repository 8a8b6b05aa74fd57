"""`deci coastline`: the offline coastline of a configured area for the dashboard's map."""

from __future__ import annotations

import argparse
from pathlib import Path

from service.commands._common import add_config, load


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "coastline",
        help="build the dashboard's offline coastline of an area",
        description=(
            "Clip Natural Earth land polygons (the shipped world-atlas land-10m TopoJSON, or --source) "
            "to a configured area's bounding box widened by a margin, and write "
            "<out>/<area>.geojson plus the folder's index.json, which the dashboard reads."
        ),
    )
    add_config(p)
    p.add_argument("--area", required=True, metavar="NAME", help="a configured area")
    p.add_argument("--source", metavar="FILE", default=None,
                   help="TopoJSON (object 'land') or GeoJSON of land polygons (default: the shipped land-10m.json)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="output folder (default: the dashboard's static/coastlines)")
    p.add_argument("--margin", type=float, default=0.25, metavar="FRACTION",
                   help="margin around the area as a fraction of its larger side (default 0.25, at least 0.1 degrees)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ingest.areas import areas_from_config
    from ingest.errors import InputError
    from service.dashboard.coastline import (
        COASTLINE_DIR,
        DEFAULT_SOURCE,
        build_coastline,
        geometry_bounds,
        write_coastline,
    )

    settings = load(args)
    area = settings.area(args.area)
    if not 0 <= args.margin <= 10:
        raise InputError(f"--margin: {args.margin} must be between 0 and 10")
    built = areas_from_config(
        [area.model_dump()], settings.config_dir, settings.engine.coord_mode,
        earth_radius_m=settings.engine.earth_radius_m,
    )[0]
    bounds = geometry_bounds(built.geometry_geojson()["geometry"])
    source = Path(args.source) if args.source else DEFAULT_SOURCE
    collection = build_coastline(area.name, bounds, source, margin_frac=args.margin)
    path = write_coastline(collection, Path(args.out) if args.out else COASTLINE_DIR)
    n = len(collection["features"])
    print(f"{path}: {n} land polygon{'s' if n != 1 else ''} in {collection['properties']['clip_bbox']}")
    return 0
