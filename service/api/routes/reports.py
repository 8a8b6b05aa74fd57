"""The report folders of ``deci report``, served read-only: ``/areas/{area}/reports[/{period}/{file}]``.

``deci report`` writes ``<api.reports_dir>/<area>/<period>/`` (its default
``--out``): ``report.html``, ``report.json``, ``report.csv`` and the charts as
PNG and SVG. Only those names are served, from folders named like a period
(``YYYY-MM`` or ``YYYY``) of a configured area, and only when the file, once
every symbolic link is followed, still lies inside ``api.reports_dir``.
Anything else is 404: ``..``, encoded or not, absolute paths, backslashes,
NUL bytes, unknown names and links that lead out of the folder never reach
the file system as a path.
"""

from __future__ import annotations

import re
from pathlib import Path as FsPath

import anyio
from fastapi import Path
from fastapi.responses import FileResponse

from ingest.errors import NotFound
from service.api.context import AREA_PATH, Ctx
from service.api.routes import api_router
from service.api.schemas import ReportFolderOut, ReportsOut
from service.reports import REPORT_FILES

router = api_router()

MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".json": "application/json",
    ".csv": "text/csv; charset=utf-8",
    ".png": "image/png",
    ".svg": "image/svg+xml",
}
"""Content type of each served file kind."""

SERVED_FILES = frozenset(REPORT_FILES)
"""The only file names served: those ``deci report`` writes."""

_PERIOD = re.compile(r"^\d{4}(-(0[1-9]|1[0-2]))?$")

SAFE_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    # report.html is self-contained (inline CSS and SVG, data: PNGs) and runs no script
    "Content-Security-Policy": "default-src 'none'; img-src 'self' data:; style-src 'unsafe-inline'; "
    "frame-ancestors 'self'",
    "Cache-Control": "no-cache",
}


def _root(ctx: Ctx) -> FsPath:
    return FsPath(ctx.settings.api.reports_dir).resolve()


def _inside(root: FsPath, path: FsPath) -> FsPath | None:
    """``path`` with every link followed, when it is still under ``root``; else ``None``."""
    try:
        real = path.resolve(strict=True)
    except (OSError, RuntimeError):  # missing, a loop of links, unreadable
        return None
    return real if real.is_relative_to(root) else None


def list_folders(root: FsPath, area: str) -> list[tuple[str, list[str]]]:
    """``(period, files)`` of every report folder of ``area`` under ``root``, oldest period first."""
    base = _inside(root, root / area)
    if base is None or not base.is_dir():
        return []
    out = []
    for entry in sorted(base.iterdir(), key=lambda p: p.name):
        if not _PERIOD.match(entry.name):
            continue
        folder = _inside(root, entry)
        if folder is None or not folder.is_dir():
            continue
        files = [name for name in REPORT_FILES if (real := _inside(root, folder / name)) is not None and real.is_file()]
        if files:
            out.append((entry.name, files))
    return out


def find_file(root: FsPath, area: str, period: str, name: str) -> FsPath | None:
    """The report file, or ``None`` when the names are not a report's or it is absent or outside ``root``."""
    if name not in SERVED_FILES or not _PERIOD.match(period):
        return None
    real = _inside(root, root / area / period / name)
    return real if real is not None and real.is_file() else None


@router.get(
    "/areas/{area}/reports",
    response_model=ReportsOut,
    summary="Report folders",
    description="The reports `deci report` wrote for the area under api.reports_dir (one folder per month "
    "YYYY-MM or year YYYY), oldest first, each with the files present and their URLs. An empty list when "
    "none has been written.",
    tags=["reports"],
)
async def list_reports(ctx: Ctx, area: str = AREA_PATH) -> ReportsOut:
    ctx.area(area)
    folders = await anyio.to_thread.run_sync(list_folders, _root(ctx), area)
    base = f"/api/v1/areas/{area}/reports"
    return ReportsOut(
        area=area,
        items=[ReportFolderOut(period=period, files=files, html=f"{base}/{period}/report.html"
                               if "report.html" in files else None) for period, files in folders],
    )


@router.get(
    "/areas/{area}/reports/{period}/{file}",
    summary="One report file",
    description="A file of a report folder, read-only: report.html, report.json, report.csv or a chart "
    "(hourly_profile, daily_trend, distribution as .png or .svg). 404 for any other name, for a period that "
    "is not YYYY-MM or YYYY, and for a file that is absent or lies outside api.reports_dir.",
    response_class=FileResponse,
    responses={200: {"content": {t.split(";")[0]: {} for t in MEDIA_TYPES.values()},
                     "description": "the file, with its content type"}},
    tags=["reports"],
)
async def report_file(
    ctx: Ctx,
    area: str = AREA_PATH,
    period: str = Path(description="YYYY-MM (a month's report) or YYYY (a year's)", examples=["2026-03"]),
    file: str = Path(description="a file name deci report writes, e.g. report.html", examples=["report.html"]),
) -> FileResponse:
    ctx.area(area)
    real = await anyio.to_thread.run_sync(find_file, _root(ctx), area, period, file)
    if real is None:
        raise NotFound(
            f"no report file {file!r} for area {area!r} and period {period!r}; "
            f"GET /api/v1/areas/{area}/reports lists them",
            details={"area": area, "period": period, "file": file},
        )
    return FileResponse(real, media_type=MEDIA_TYPES[FsPath(file).suffix], headers=SAFE_HEADERS)
