"""What every route needs: settings, the store's reader, the result cache, the feed hub."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends
from fastapi import Path as PathParam
from starlette.requests import HTTPConnection

from ingest.errors import NotFound
from service import metrics
from service.api.db import (
    Coalesced,
    ResultCache,
    SettledCache,
    StoreFacts,
    StoreVersion,
    Unversioned,
)
from service.api.feed import FeedHub
from service.api.risk import RiskViews
from service.settings import AreaSettings, Settings
from service.status import status_dir
from service.store.faults import store_folders
from service.store.read import Reader


@dataclass(frozen=True)
class Folders:
    status: Path
    """``<store.data_dir>/status``: the workers' heartbeat files."""
    store: list[Path]
    """The folders the store writes to (:func:`service.store.faults.store_folders`)."""


@dataclass
class ApiContext:
    settings: Settings
    reader: Reader
    version: StoreVersion
    cache: ResultCache
    hub: FeedHub
    risk: RiskViews
    facts: StoreFacts | None = None
    """What /readyz and /metrics read from the store, kept per store version and api.stream_poll_s."""
    snapshots: ResultCache = field(default_factory=lambda: ResultCache(Unversioned(), size=64, max_bytes=32 << 20))
    """Snapshot bodies keyed by their minute's stored row: a write of other minutes keeps them."""
    settled: SettledCache | None = None
    """Answers about ranges ending at or before the newest stored minute, kept until a write edits the past."""
    scrapes: Coalesced = field(default_factory=lambda: Coalesced(metrics.render))
    """``/metrics``'s rendering: scrapes that come while one renders share it."""
    live_bodies: dict[str, tuple] = field(default_factory=dict)
    """Per area, ``/live``'s body encoded once per newest row and its risk, all but ``age_s``."""
    _areas: dict[str, AreaSettings] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._areas = {a.name: a for a in self.settings.areas}

    def area(self, name: str) -> AreaSettings:
        """The configured area ``name``; 404 listing the known ones otherwise."""
        found = self._areas.get(name)
        if found is None:
            known = ", ".join(self._areas) or "(none configured)"
            raise NotFound(f"unknown area {name!r}; configured areas: {known}", details={"area": name})
        return found

    async def settled_or_cached(self, key: tuple, area: str, end: Any, compute: Callable[[], Any]) -> Any:
        """The answer ``compute()`` gives about ``area``'s range ending at ``end`` (exclusive): from
        :attr:`settled` when the range is settled (kept across writes), else from :attr:`cache` (one
        store version); computed once (single-flight) in a worker thread on a miss."""
        if self.settled is None:
            return await self.cache.get(key, compute)
        found = await self.settled.lookup(key)
        if found is not None:
            return found
        settled = self.settled
        return await self.cache.get(key, lambda: settled.compute(key, area, end, compute))

    async def stored_span(self, area: str) -> tuple[Any, Any]:
        """First and last stored minute of ``area`` (``(None, None)`` when none), cached per store version."""
        span = await self.cache.get(("span", area), lambda: self.reader.stored_span([area]), stale_ok=True)
        return span.get(area, (None, None))

    @cached_property
    def folders(self) -> Folders:
        """The status folder and the store's folders, resolved once (``/readyz`` looks at them per request)."""
        return Folders(status=status_dir(self.settings), store=store_folders(self.settings))

    @cached_property
    def geometries(self) -> dict[str, dict[str, Any]]:
        return {a.name: area_geometry(self.settings, a) for a in self.settings.areas}


def area_geometry(settings: Settings, area: AreaSettings) -> dict[str, Any]:
    """An area's GeoJSON geometry (Polygon or MultiPolygon, lon/lat)."""
    from ingest.areas import areas_from_config

    built = areas_from_config(
        [area.model_dump()], settings.config_dir, settings.engine.coord_mode,
        earth_radius_m=settings.engine.earth_radius_m,
    )[0]
    geometry: dict[str, Any] = built.geometry_geojson()["geometry"]
    return geometry


async def get_context(conn: HTTPConnection) -> ApiContext:
    """The app's :class:`ApiContext` (HTTP requests and WebSockets alike)."""
    return conn.app.state.deci


AREA_PATH = PathParam(description="area name, as configured (GET /api/v1/areas lists them)", examples=["messina"])

Ctx = Annotated[ApiContext, Depends(get_context)]
"""The route parameter that receives the app's :class:`ApiContext` (async: no worker thread)."""
