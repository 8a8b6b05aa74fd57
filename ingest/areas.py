"""Sea areas: named polygons in lon/lat, membership tests and engine coordinates (docs/method.md §3, §6).

An :class:`Area` is one or more polygons (each an exterior ring and optional
holes, vertices as ``(lon, lat)`` degrees), a time zone for hour-of-day
aggregates, and a coordinate mode:

``degrees``
    ``x = lon``, ``y = lat`` (the thesis's choice).
``local``
    an azimuthal equidistant projection centred on the area's centroid (pyproj,
    on the sphere of radius ``earth_radius_m`` of docs/method.md §3, so that
    distances agree with :func:`ingest.units.metres_to_degrees`), the metres
    then expressed in degrees with ``deg(L) = L / R * 180 / pi``.

Membership is inclusive: a point on an edge or a vertex is inside. An
axis-aligned rectangle (a ``bbox``, or a GeoJSON polygon that is exactly its
own bounding box) is tested with exact comparisons; other polygons with
:class:`matplotlib.path.Path`, whose edge test is made inclusive by a tolerance
of ``EDGE_TOLERANCE_DEG`` (about 0.1 mm). A point inside a hole is outside; a
point on a hole's edge is inside.

``ingest`` never imports ``service``: :func:`areas_from_config` takes the plain
dicts of ``settings.model_dump()["areas"]``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt
from matplotlib.path import Path as MplPath
from pyproj import Transformer

from ingest.errors import ConfigError, InputError
from ingest.units import EARTH_RADIUS_M, metres_to_degrees

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

COORD_MODES = ("degrees", "local")
EDGE_TOLERANCE_DEG: float = 1e-9
"""How far outside a non-rectangular polygon's edge a point still counts as on it."""

Ring = FloatArray  # (k, 2) lon/lat, closed or not
Polygon = tuple[Ring, ...]  # exterior ring, then holes


def _ring(coords: Any, *, what: str) -> Ring:
    arr = np.asarray(coords, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 2 or arr.shape[0] < 3:
        raise InputError(
            f"{what} must be a list of at least 3 [lon, lat] positions, got shape {arr.shape}",
            details={"parameter": what},
        )
    arr = arr[:, :2]
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{what} holds a non-finite coordinate", details={"parameter": what})
    if np.any(np.abs(arr[:, 0]) > 180) or np.any(np.abs(arr[:, 1]) > 90):
        raise InputError(f"{what} must be [lon, lat] in degrees (lon within ±180, lat within ±90)",
                         details={"parameter": what})
    if np.array_equal(arr[0], arr[-1]):
        arr = arr[:-1]
    if arr.shape[0] < 3:
        raise InputError(f"{what} needs at least 3 distinct vertices", details={"parameter": what})
    return np.ascontiguousarray(arr)


def _ring_area_centroid(ring: Ring) -> tuple[float, float, float]:
    """Signed planar area and centroid (shoelace) of an open ring."""
    x, y = ring[:, 0], ring[:, 1]
    x0, y0 = x.mean(), y.mean()  # shift for precision
    xs, ys = x - x0, y - y0
    xn, yn = np.roll(xs, -1), np.roll(ys, -1)
    cross = xs * yn - xn * ys
    a = 0.5 * float(cross.sum())
    if a == 0.0:
        return 0.0, float(x0), float(y0)
    cx = float(((xs + xn) * cross).sum()) / (6.0 * a) + x0
    cy = float(((ys + yn) * cross).sum()) / (6.0 * a) + y0
    return a, cx, cy


@dataclass(frozen=True, eq=False)
class Area:
    """A named sea area.

    Parameters
    ----------
    name : str
        The area's name (key of every stored result).
    polygons : sequence of sequence of (k, 2) arrays
        Each polygon is its exterior ring followed by its holes, vertices
        ``(lon, lat)`` in degrees.
    timezone : str, optional
        IANA zone for hour-of-day aggregates, default ``"UTC"``.
    coord_mode : {"degrees", "local"}, optional
        How :meth:`to_xy` makes engine coordinates, default ``"degrees"``.
    earth_radius_m : float, optional
        Sphere radius of the local projection and of metres -> degrees.
    """

    name: str
    polygons: tuple[Polygon, ...]
    timezone: str = "UTC"
    coord_mode: str = "degrees"
    earth_radius_m: float = EARTH_RADIUS_M
    _rectangle: bool = field(default=False, repr=False)

    def __post_init__(self) -> None:
        if not self.name:
            raise InputError("area name must not be empty", details={"parameter": "name"})
        if self.coord_mode not in COORD_MODES:
            raise InputError(
                f"coord_mode of area {self.name!r} must be 'degrees' or 'local', got {self.coord_mode!r}",
                details={"parameter": "coord_mode"},
            )
        polys = tuple(
            tuple(_ring(r, what=f"area {self.name!r} polygon {i} ring {j}") for j, r in enumerate(p))
            for i, p in enumerate(self.polygons)
        )
        if not polys or any(len(p) == 0 for p in polys):
            raise InputError(f"area {self.name!r} needs at least one polygon", details={"parameter": "polygons"})
        object.__setattr__(self, "polygons", polys)
        if not self._rectangle and len(polys) == 1 and len(polys[0]) == 1:
            ring = polys[0][0]
            lo, hi = ring.min(axis=0), ring.max(axis=0)
            corners = {(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])}
            if ring.shape[0] == 4 and {tuple(v) for v in ring} == corners:
                object.__setattr__(self, "_rectangle", True)

    # ------------------------------------------------------------------ constructors

    @classmethod
    def from_bbox(
        cls,
        name: str,
        bbox: Sequence[float],
        *,
        timezone: str = "UTC",
        coord_mode: str = "degrees",
        earth_radius_m: float = EARTH_RADIUS_M,
    ) -> Area:
        """An axis-aligned rectangle ``bbox = [lon_min, lat_min, lon_max, lat_max]``."""
        if len(bbox) != 4:
            raise InputError(
                f"bbox of area {name!r} must be [lon_min, lat_min, lon_max, lat_max], got {list(bbox)}",
                details={"parameter": "bbox"},
            )
        lon0, lat0, lon1, lat1 = (float(v) for v in bbox)
        if not (-180 <= lon0 < lon1 <= 180 and -90 <= lat0 < lat1 <= 90):
            raise InputError(
                f"bbox of area {name!r} must be [lon_min, lat_min, lon_max, lat_max] with min < max, in degrees",
                details={"parameter": "bbox"},
            )
        ring = np.array([[lon0, lat0], [lon1, lat0], [lon1, lat1], [lon0, lat1]])
        return cls(name, ((ring,),), timezone, coord_mode, earth_radius_m, _rectangle=True)

    @classmethod
    def from_geojson(
        cls,
        source: str | Path | Mapping[str, Any],
        *,
        name: str | None = None,
        timezone: str = "UTC",
        coord_mode: str = "degrees",
        earth_radius_m: float = EARTH_RADIUS_M,
    ) -> Area:
        """An area from a GeoJSON file or dict: a Polygon, MultiPolygon, Feature or FeatureCollection.

        A FeatureCollection must hold exactly one (Multi)Polygon feature. The
        name defaults to the feature's ``properties.name``.
        """
        if isinstance(source, Mapping):
            doc: Any = source
            where = "GeoJSON"
        else:
            path = Path(source)
            where = str(path)
            try:
                doc = json.loads(path.read_text(encoding="utf-8"))
            except FileNotFoundError:
                raise InputError(f"GeoJSON file {path} not found", details={"parameter": "geojson"}) from None
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise InputError(f"{path} is not valid JSON: {exc}", details={"parameter": "geojson"}) from None
            except OSError as exc:
                raise InputError(f"GeoJSON file {path} is not readable: {exc.strerror or exc}",
                                 details={"parameter": "geojson"}) from None
        props: Mapping[str, Any] = {}
        kind = doc.get("type") if isinstance(doc, Mapping) else None
        if kind == "FeatureCollection":
            feats = [f for f in doc.get("features") or [] if isinstance(f, Mapping)
                     and isinstance(f.get("geometry"), Mapping) and f["geometry"].get("type") in
                     ("Polygon", "MultiPolygon")]
            if len(feats) != 1:
                raise InputError(
                    f"{where}: a FeatureCollection must hold exactly one Polygon or MultiPolygon feature, "
                    f"found {len(feats)}; split it into one file per area",
                    details={"parameter": "geojson"},
                )
            doc = feats[0]
            kind = "Feature"
        if kind == "Feature":
            props = doc.get("properties") or {}
            props = props if isinstance(props, Mapping) else {}
            doc = doc.get("geometry") or {}
            kind = doc.get("type") if isinstance(doc, Mapping) else None
        coords = doc.get("coordinates") if kind in ("Polygon", "MultiPolygon") else None
        if kind in ("Polygon", "MultiPolygon") and not isinstance(coords, list | tuple):
            raise InputError(f"{where}: the {kind} has no coordinates list", details={"parameter": "geojson"})
        if kind == "Polygon":
            polygons: tuple[tuple[Any, ...], ...] = (tuple(cast(Sequence[Any], coords)),)
        elif kind == "MultiPolygon":
            polygons = tuple(tuple(p) if isinstance(p, list | tuple) else (p,) for p in cast(Sequence[Any], coords))
        else:
            raise InputError(
                f"{where}: expected a Polygon, MultiPolygon, Feature or FeatureCollection, got {kind!r}",
                details={"parameter": "geojson"},
            )
        area_name = name or props.get("name")
        if not area_name:
            raise InputError(f"{where}: give the area a name (no properties.name in the file)",
                             details={"parameter": "name"})
        return cls(str(area_name), polygons, timezone, coord_mode, earth_radius_m)

    # ------------------------------------------------------------------ geometry

    @cached_property
    def bbox(self) -> tuple[float, float, float, float]:
        """``(lon_min, lat_min, lon_max, lat_max)`` of all exterior rings."""
        pts = np.concatenate([p[0] for p in self.polygons])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    @cached_property
    def centroid(self) -> tuple[float, float]:
        """Planar area-weighted centroid ``(lon, lat)`` of the polygons (holes subtracted)."""
        total = sx = sy = 0.0
        for poly in self.polygons:
            for j, ring in enumerate(poly):
                a, cx, cy = _ring_area_centroid(ring)
                a = abs(a) if j == 0 else -abs(a)
                total += a
                sx += a * cx
                sy += a * cy
        if total == 0.0:
            lon0, lat0, lon1, lat1 = self.bbox
            return 0.5 * (lon0 + lon1), 0.5 * (lat0 + lat1)
        return float(sx / total), float(sy / total)

    @cached_property
    def _paths(self) -> list[tuple[MplPath, list[MplPath]]]:
        return [(MplPath(p[0]), [MplPath(h) for h in p[1:]]) for p in self.polygons]

    def contains(self, lon: npt.ArrayLike, lat: npt.ArrayLike) -> BoolArray:
        """Whether each point is inside the area (edges and vertices included).

        Parameters
        ----------
        lon, lat : array_like, shape (n,)
            Degrees. NaN is outside.

        Returns
        -------
        ndarray of bool, shape (n,)
        """
        x = np.asarray(lon, dtype=np.float64).ravel()
        y = np.asarray(lat, dtype=np.float64).ravel()
        if x.shape != y.shape:
            raise InputError(f"lon and lat must have the same shape, got {x.shape} and {y.shape}",
                             details={"parameter": "lon/lat"})
        lon0, lat0, lon1, lat1 = self.bbox
        if self._rectangle:
            return (x >= lon0) & (x <= lon1) & (y >= lat0) & (y <= lat1)
        tol = EDGE_TOLERANCE_DEG
        cand = (x >= lon0 - tol) & (x <= lon1 + tol) & (y >= lat0 - tol) & (y <= lat1 + tol)
        out = np.zeros(x.shape, dtype=bool)
        idx = np.flatnonzero(cand)
        if idx.size == 0:
            return out
        pts = np.column_stack((x[idx], y[idx]))
        inside = np.zeros(idx.size, dtype=bool)
        for outer, holes in self._paths:
            # the sign of the radius that grows a path depends on its orientation: try both
            hit = outer.contains_points(pts, radius=tol) | outer.contains_points(pts, radius=-tol)
            for hole in holes:
                hit &= ~(hole.contains_points(pts, radius=tol) & hole.contains_points(pts, radius=-tol))
            inside |= hit
        out[idx] = inside
        return out

    @cached_property
    def _transformer(self) -> Transformer:
        lon0, lat0 = self.centroid
        r = float(self.earth_radius_m)
        proj = f"+proj=aeqd +lat_0={float(lat0)!r} +lon_0={float(lon0)!r} +R={r!r} +units=m +no_defs"
        return Transformer.from_crs(f"+proj=longlat +R={r!r} +no_defs", proj, always_xy=True)

    def to_xy(self, lon: npt.ArrayLike, lat: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Engine coordinates ``(x_deg, y_deg)`` of lon/lat points in this area's mode (docs/method.md §3).

        ``degrees``: ``x = lon``, ``y = lat``. ``local``: azimuthal equidistant
        metres from the centroid, expressed in degrees with ``deg()``.

        Examples
        --------
        >>> a = Area.from_bbox("t", [15.0, 38.0, 16.0, 39.0], coord_mode="local")
        >>> x, y = a.to_xy([a.centroid[0]], [a.centroid[1]])
        >>> float(abs(x[0])) < 1e-12 and float(abs(y[0])) < 1e-12
        True
        """
        x = np.asarray(lon, dtype=np.float64)
        y = np.asarray(lat, dtype=np.float64)
        if self.coord_mode == "degrees":
            return x.copy(), y.copy()
        xm, ym = self._transformer.transform(x, y)
        r = self.earth_radius_m
        return (np.asarray(metres_to_degrees(np.asarray(xm, dtype=np.float64), earth_radius_m=r)),
                np.asarray(metres_to_degrees(np.asarray(ym, dtype=np.float64), earth_radius_m=r)))

    def geometry_geojson(self) -> dict[str, Any]:
        """The area as a GeoJSON Feature (closed rings) with name, timezone and coord_mode."""
        def close(ring: Ring) -> list[list[float]]:
            pts = ring.tolist()
            return pts + [pts[0]]

        polys = [[close(r) for r in p] for p in self.polygons]
        geometry = ({"type": "Polygon", "coordinates": polys[0]} if len(polys) == 1
                    else {"type": "MultiPolygon", "coordinates": polys})
        return {
            "type": "Feature",
            "properties": {"name": self.name, "timezone": self.timezone, "coord_mode": self.coord_mode,
                           "bbox": list(self.bbox)},
            "geometry": geometry,
        }

    def __repr__(self) -> str:
        return f"Area({self.name!r}, bbox={self.bbox}, timezone={self.timezone!r}, coord_mode={self.coord_mode!r})"


def areas_from_config(
    area_dicts: Iterable[Mapping[str, Any]],
    config_dir: str | Path,
    default_coord_mode: str = "degrees",
    *,
    earth_radius_m: float = EARTH_RADIUS_M,
) -> list[Area]:
    """Build the configured areas from plain dicts (``settings.model_dump()["areas"]``).

    Each dict has ``name``, one of ``bbox`` or ``geojson`` (relative to
    ``config_dir``), ``timezone`` and an optional ``coord_mode`` (else
    ``default_coord_mode``).

    Raises
    ------
    ConfigError
        When an area is malformed or its file is missing; the message names the area.
    """
    out: list[Area] = []
    for spec in area_dicts:
        name = str(spec.get("name", ""))
        mode = spec.get("coord_mode") or default_coord_mode
        tz = spec.get("timezone") or "UTC"
        try:
            if spec.get("bbox") is not None:
                area = Area.from_bbox(name, spec["bbox"], timezone=tz, coord_mode=mode, earth_radius_m=earth_radius_m)
            elif spec.get("geojson"):
                p = Path(spec["geojson"])
                p = p if p.is_absolute() else Path(config_dir) / p
                area = Area.from_geojson(p, name=name, timezone=tz, coord_mode=mode, earth_radius_m=earth_radius_m)
            else:
                raise InputError("give bbox = [lon_min, lat_min, lon_max, lat_max] or geojson = 'file'")
        except InputError as exc:
            raise ConfigError(f"area {name!r}: {exc.message}", details={"area": name}) from None
        out.append(area)
    return out


