"""``GET /api/v1/alerts`` (cursor pages, newest first) and ``GET /api/v1/alerts/{id}``.

The alerts are read from the store's ``alerts`` table, written by the worker's
alert monitor (:mod:`service.risk.alerts`); this module only reads.
"""

from __future__ import annotations

import base64
import binascii
import json
from datetime import datetime
from typing import Any, Literal

from fastapi import Path, Query

from ingest.errors import NotFound
from service.api.context import Ctx
from service.api.errors import invalid_parameter
from service.api.params import check_order, iso, parse_time, utc
from service.api.routes import api_router
from service.api.schemas import AlertOut, AlertsPage, JSONBytes

router = api_router()

_TIMES = ("opened_minute", "closed_minute", "peak_minute", "updated_at")


def alert_dict(row: dict[str, Any]) -> dict[str, Any]:
    """An ``alerts`` row (from :meth:`service.store.read.Reader.alerts_page`) as the API's JSON object."""
    out = dict(row)
    for key in _TIMES:
        out[key] = iso(out.get(key))
    return out


def encode_alert_cursor(opened: datetime, alert_id: str) -> str:
    """An opaque cursor naming the last alert of a page (its opened minute and id)."""
    return base64.urlsafe_b64encode(f"a1:{utc(opened).isoformat()}|{alert_id}".encode()).decode().rstrip("=")


def decode_alert_cursor(raw: str | None) -> tuple[datetime, str] | None:
    if not raw:
        return None
    try:
        text = base64.urlsafe_b64decode(raw + "=" * (-len(raw) % 4)).decode()
        if not text.startswith("a1:") or "|" not in text:
            raise ValueError(text)
        when, ident = text[3:].split("|", 1)
        return utc(datetime.fromisoformat(when)), ident
    except (ValueError, OverflowError, binascii.Error, UnicodeDecodeError):
        raise invalid_parameter(
            "cursor", "not a cursor of /alerts; pass the next_cursor of the previous page unchanged"
        ) from None


@router.get(
    "/alerts",
    response_model=AlertsPage,
    summary="Alert episodes",
    description="Alerts (episodes of an area's minutes at or above a rule's level or ln DECI threshold), newest "
    "first by opened_minute, one page at a time: pass `next_cursor` back as `cursor` (null on the last page). "
    "`since`/`until` keep the alerts that overlap [since, until): opened before until and open or closed at or "
    "after since.",
    tags=["alerts"],
)
async def list_alerts(
    ctx: Ctx,
    area: str | None = Query(None, description="only this area (as configured)"),
    state: Literal["open", "closed"] | None = Query(None, description="only open or only closed alerts"),
    since: str | None = Query(None, description="ISO 8601 (no offset = UTC): alerts still open at or after it"),
    until: str | None = Query(None, description="ISO 8601 (no offset = UTC): alerts opened before it"),
    limit: int | None = Query(None, description="page size: 1..api.max_page_size (default api.default_page_size)"),
    cursor: str | None = Query(None, description="next_cursor of the previous page (opaque)"),
) -> JSONBytes:
    if area is not None:
        ctx.area(area)
    t0, t1 = parse_time("since", since), parse_time("until", until)
    check_order("since", t0, "until", t1)
    before = decode_alert_cursor(cursor)
    api = ctx.settings.api
    if limit is not None and not 1 <= limit <= api.max_page_size:
        raise invalid_parameter("limit", f"{limit} is out of range; give 1..{api.max_page_size} (api.max_page_size)")
    size = limit or api.default_page_size

    def page() -> bytes:
        rows = ctx.reader.alerts_page(area=area, state=state, since=t0, until=t1, before=before, limit=size + 1)
        more = len(rows) > size
        rows = rows[:size]
        nxt = encode_alert_cursor(rows[-1]["opened_minute"], rows[-1]["id"]) if more else None
        body = {"items": [alert_dict(r) for r in rows], "next_cursor": nxt}
        return json.dumps(body, separators=(",", ":")).encode()

    return JSONBytes(await ctx.cache.get(("alerts", area, state, t0, t1, before, size), page))


@router.get(
    "/alerts/{alert_id}",
    response_model=AlertOut,
    summary="One alert",
    description="One alert by its id (as in /alerts, the SSE `alert` events and the webhooks); 404 when unknown.",
    tags=["alerts"],
)
async def get_alert(
    ctx: Ctx,
    alert_id: str = Path(description="the alert's id, e.g. al_3f2a9c0d1e", max_length=64),
) -> JSONBytes:
    def one() -> bytes:
        row = ctx.reader.alert(alert_id)
        return b"" if row is None else json.dumps(alert_dict(row), separators=(",", ":")).encode()

    body = await ctx.cache.get(("alert", alert_id), one)
    if not body:
        raise NotFound(f"no alert with id {alert_id!r}; GET /api/v1/alerts lists them", details={"id": alert_id})
    return JSONBytes(body)
