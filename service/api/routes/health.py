"""``/healthz`` (process up), ``/readyz`` (store reachable, live feed fresh), ``/metrics`` (Prometheus)."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import anyio
from fastapi import APIRouter
from fastapi.responses import Response

from service import metrics, status
from service.api.context import Ctx
from service.api.errors import NotReady
from service.api.params import iso, utc
from service.api.routes import CheckedRoute
from service.api.schemas import (
    ComponentOut,
    ErrorOut,
    HealthOut,
    JSONBytes,
    ReadyAreaOut,
    ReadyOut,
    WebhooksOut,
)
from service.compute import NO_LENGTH_WARN_SHARE
from service.store.faults import check_store_folders
from service.store.queue import COMPONENT as STORE_COMPONENT

router = APIRouter(tags=["operations"], route_class=CheckedRoute)


_HEALTHY = HealthOut().model_dump_json().encode()


@router.get("/healthz", response_model=HealthOut, summary="Process up",
            description="Always 200 while the process serves requests; needs no API key.")
async def healthz() -> JSONBytes:
    return JSONBytes(_HEALTHY)


@router.get(
    "/readyz",
    response_model=ReadyOut,
    summary="Store reachable and live feed fresh",
    description="200 when the store answers, its folders are writable and not full (store.check_data_dir, "
    "store.min_free_mb), at least one area's newest minute closed less than api.live_fresh_s seconds ago "
    "and no component (feed source, store writer) reported by a running worker or this process is down; "
    "otherwise 503 (code not_ready) with the same facts in details: details.store names the store's fault "
    "(error = unreachable, read_only, permission, disk_full, locked, io_error, ...). details.webhooks gives the "
    "webhook outbox (pending, failed, delivered, last_error); undelivered webhooks never fail readiness (the "
    "API serves without them; deci_webhook_deliveries_total{result} is the figure to alert on). Each area gives its "
    "newest minute's n_ships, n_no_length and n_no_interval, and data_quality: a warning when more than 20 % of "
    "its ships have no length (a live worker's own warning is its data_quality:<source> component, degraded); "
    "neither fails readiness.",
    responses={503: {"model": ErrorOut, "description": "store unreachable, not writable or down, or no area fresh"}},
)
async def readyz(ctx: Ctx) -> ReadyOut:
    # on the event loop while the store's facts are kept (a few file and statvfs look-ups) or being read again
    # (the facts of a moment ago meanwhile), else in a thread
    if ctx.facts is None:
        return await anyio.to_thread.run_sync(_readyz, ctx, None)
    kept = ctx.facts.peek("readyz") or ctx.facts.while_read("readyz")
    if kept is None:
        with ctx.facts.reading("readyz"):  # from now: the others answer with the facts before
            return await anyio.to_thread.run_sync(_readyz, ctx, None)
    return _readyz(ctx, kept)


def _readyz(ctx: Ctx, kept: Any) -> ReadyOut:
    """``/readyz``'s answer; ``kept``: the store's facts when already read (else read here)."""
    reported = status.read_status(ctx.folders.status, status.board())
    components = {
        name: ComponentOut(state=c.state, message=c.message, process=c.process,
                           since=iso(datetime.fromtimestamp(c.since_s, UTC)) or "")
        for name, c in sorted(reported.items())
    }
    comp_details = {k: v.model_dump() for k, v in components.items()}
    try:
        spans, quality, webhooks = kept if kept is not None else (
            ctx.facts.get("readyz", lambda: _store_facts(ctx)) if ctx.facts is not None else _store_facts(ctx))
    except Exception as exc:
        first_line = (str(exc).splitlines() or [""])[0][:200]
        raise NotReady(f"store unreachable: {type(exc).__name__}: {first_line}",
                       details={"store": "error", "components": comp_details}) from None
    # The API's own look at the data folder: a worker's heartbeat file lives in it, so when it is
    # read-only or full the worker's report of the fault cannot reach this process.
    folder_faults = check_store_folders(ctx.settings, ctx.folders.store)
    if folder_faults:
        raise NotReady("store not writable: " + "; ".join(f["message"] for f in folder_faults),
                       details={"store": folder_faults[0]["kind"], "data_dir": folder_faults,
                                "components": comp_details})
    down = [k for k, v in components.items() if v.state == "down"]
    if down:  # a feed source that lost its server, a worker that cannot write (disk full, locked, ...)
        writer = reported.get(STORE_COMPONENT)
        store_kind = writer.details.get("kind", "error") if writer is not None and writer.state == "down" else "ok"
        raise NotReady(
            "down: " + "; ".join(f"{k} ({components[k].message})" for k in down),
            details={"store": store_kind, "components": comp_details,
                     **({"store_writer": writer.details} if store_kind != "ok" and writer is not None else {})},
        )
    now = datetime.now(UTC)
    areas = {}
    for a in ctx.settings.areas:
        last = spans.get(a.name, (None, None))[1]
        age = None if last is None else (now - utc(last)).total_seconds() - 60.0
        fresh = age is not None and age <= ctx.settings.api.live_fresh_s
        areas[a.name] = ReadyAreaOut(last_minute=iso(last), age_s=age, fresh=fresh,
                                     **quality.get(a.name, {}) if last is not None else {})
    if not any(r.fresh for r in areas.values()):
        raise NotReady(
            f"live feed stale: no area has a minute closed within api.live_fresh_s = "
            f"{ctx.settings.api.live_fresh_s:g} s",
            details={"store": "ok", "areas": {k: v.model_dump() for k, v in areas.items()},
                     "components": comp_details, "webhooks": webhooks.model_dump() if webhooks else None},
        )
    return ReadyOut(areas=areas, components=components, webhooks=webhooks)


def _store_facts(ctx: Ctx) -> tuple[dict[str, Any], dict[str, dict[str, Any]], WebhooksOut | None]:
    """What /readyz reads from the store: ``(spans, quality by area, webhook figures)``; raises when the store
    does not answer. Key look-ups only (first/last minute and newest row per area, the outbox's counts by
    its ``(state, seq)`` index), and kept in ``ctx.facts`` per store version and ``api.stream_poll_s``."""
    ctx.reader.ping()
    names = [a.name for a in ctx.settings.areas]
    spans = ctx.reader.stored_span(names)
    quality = {name: _quality(ctx, name) for name in names if spans.get(name, (None, None))[1] is not None}
    return spans, quality, webhook_status(ctx)


def _quality(ctx: Ctx, area: str) -> dict[str, Any]:
    """The data-quality figures of ``area``'s newest minute and its warning (see :class:`ReadyAreaOut`)."""
    try:
        row = ctx.reader.latest_minute(area)
    except Exception:  # an older store without the columns: readiness does not depend on them
        return {}
    if row is None:
        return {}
    n, no_length = int(row["n_ships"]), int(row["n_no_length"])
    warning = None
    if n and no_length / n > NO_LENGTH_WARN_SHARE:
        warning = (f"{no_length} of the {n} ships of the last minute have no length: their search radius is 0 "
                   "and DECI undercounts. Feed static data (AIS type 5/24 messages, or a length column in the "
                   "export), or set snapshot.default_length_m")
    return {"n_ships": n, "n_no_length": no_length, "n_no_interval": int(row["n_no_interval"]),
            "data_quality": warning}


def _redacted_url(url: str) -> str:
    """A receiver's URL without credentials, query or fragment (they may carry tokens)."""
    try:
        parts = urlsplit(url)
        host = parts.hostname or ""
        netloc = host + (f":{parts.port}" if parts.port else "")
        return urlunsplit((parts.scheme, netloc, parts.path, "", ""))
    except ValueError:
        return "(unparsable url)"


def webhook_status(ctx: Ctx) -> WebhooksOut | None:
    """The webhook outbox's figures, or None when the store has no outbox (an older schema)."""
    try:
        counts = ctx.reader.webhook_counts()
        last = ctx.reader.webhook_last_error()
    except Exception:
        return None
    if last is not None:
        last = {**last, "url": _redacted_url(str(last["url"])), "created_at": iso(last["created_at"])}
    return WebhooksOut(pending=counts.get("pending", 0), failed=counts.get("failed", 0),
                       delivered=counts.get("delivered", 0), last_error=last)


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    description="Request counts and latencies, minutes computed and ingest figures counted in this process, "
    "ingest_stats of the last hour read from the store, feed lag and clients, and the state of every "
    "component (deci_component_up, deci_component_state_seconds) reported by a running worker or this process.",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}}},
)
async def prometheus(ctx: Ctx) -> Response:
    return Response(await ctx.scrapes(), media_type=metrics.CONTENT_TYPE)
