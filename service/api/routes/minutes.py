"""Per-minute resources: ``/live``, ``/minutes`` (paged, JSON or CSV), ``/minutes/{minute}``."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterator
from datetime import datetime, timedelta
from typing import Literal

import anyio
from fastapi import Path, Query, Request
from fastapi.responses import Response, StreamingResponse

from ingest.errors import NotFound
from service.api.context import AREA_PATH, Ctx
from service.api.encoding import Variants, variant_response, with_gzip
from service.api.errors import invalid_parameter
from service.api.feed import live_dict
from service.api.params import (
    check_order,
    check_range,
    decode_cursor,
    encode_cursor,
    parse_minute,
    parse_time,
    utc,
)
from service.api.risk import explain_rows
from service.api.routes import api_router
from service.api.schemas import (
    JSONBytes,
    LiveOut,
    MinutesPage,
    ShipCollection,
    ShipFeature,
    SnapshotOut,
    encode,
)
from service.store.read import SERIES_COLUMNS

router = api_router()

START_Q = Query(None, description="first minute, inclusive: ISO 8601 (no offset = UTC), e.g. 2026-03-01T00:00:00Z "
                "or 2026-03-01T01:00:00%2B01:00 (write + as %2B)")
END_Q = Query(None, description="end, exclusive: ISO 8601 (no offset = UTC); end - start at most "
              "api.max_range_days days (GET /api/v1/config)")
MINUTE = timedelta(minutes=1)
CSV_BODY_RANGE = timedelta(days=7)
"""A CSV range up to this long (some 10,000 minutes, under 1 MB) is built at once and kept; longer ones stream."""
CSV_TYPE = "text/csv; charset=utf-8"


def _clean(value: object) -> object:
    """NaN (unknown) and infinities become null in JSON."""
    return None if isinstance(value, float) and not math.isfinite(value) else value


def _ship(row: dict) -> dict:
    return {k: _clean(v) for k, v in row.items()}


@router.get(
    "/areas/{area}/live",
    response_model=LiveOut,
    summary="Latest closed minute",
    description="The newest stored minute of the area: deci, ln_deci, n_ships, n_moving, n_no_length and "
    "n_no_interval (ships whose radius is 0 for want of a length or a report interval), and age_s, the seconds "
    "since the minute closed; its context (percentile among the same local hour of the last "
    "context.baseline_days days, level, trend over 15 minutes), the up-to-5 ships carrying most of its DECI "
    "(top) and one sentence saying so (explanation). `?ships=true` adds the per-ship rows. 404 when the area "
    "has no minute yet.",
    tags=["minutes"],
)
async def live(
    ctx: Ctx,
    area: str = AREA_PATH,
    ships: bool = Query(False, description="add the per-ship rows of the minute"),
) -> JSONBytes:
    ctx.area(area)
    # Once per store version (while it is read, the other requests answer with the version before's).
    row, risk, snapshot_body = await ctx.cache.get(("live", area), lambda: _newest_and_risk(ctx, area),
                                                   stale_ok=True)
    if row is _NO_MINUTE:
        raise NotFound(f"area {area!r} has no stored minute yet", details={"area": area})
    if snapshot_body is not None:
        ctx.snapshots.put_absent(*snapshot_body)
    out = live_dict(area, row)
    if not ships:
        return JSONBytes(_live_body(ctx.live_bodies, area, row, risk, out))
    out.update(risk)
    rows = await anyio.to_thread.run_sync(ctx.reader.minute_ships, area, row["minute"])
    out["ships"] = [_ship(s) for s in rows]
    return JSONBytes(json.dumps(out, separators=(",", ":")).encode())


_NO_MINUTE: dict = {}


def _newest_and_risk(ctx: Ctx, area: str) -> tuple[dict, dict, tuple[tuple, Variants] | None]:
    """The newest stored minute of ``area`` (:data:`_NO_MINUTE` when none), its risk summary (memoised
    per minute by :class:`~service.api.risk.RiskViews`) and its snapshot's body with the key it is kept by.

    A dashboard asks for the snapshot of the minute ``/live`` gives it. That
    body is built here, before ``/live`` answers with the minute (the others
    answer with the minute before meanwhile), so no client waits for it. It
    is None when the minute's body is kept already, or when not all its
    ships are stored (that body is built once per store version on request).
    """
    row = ctx.reader.latest_minute(area)
    if not row:
        return _NO_MINUTE, {}, None
    risk = ctx.risk.summary(area, row["minute"], float(row["ln_deci"]), int(row["n_ships"]))
    at = utc(row["minute"])
    key = ("snapshot", area, at, _row_key(area, row))
    if ctx.snapshots.holds(key):
        return row, risk, None
    variants = with_gzip(_snapshot_body(ctx, area, at, complete_only=True))
    return row, risk, ((key, variants) if variants[0] else None)


def _row_key(area: str, row: dict) -> bytes:
    """A stored minute's row as the key its snapshot's body is kept by (its ``/live`` JSON but the age)."""
    return json.dumps({k: v for k, v in live_dict(area, row).items() if k != "age_s"}).encode()


_AGE_MARK = "\x00age_s\x00"
"""Stands for ``age_s`` in a kept ``/live`` body; JSON writes it as ``"\\u0000age_s\\u0000"``."""


def _live_body(kept: dict[str, tuple], area: str, row: dict, risk: dict, out: dict) -> bytes:
    """``/live``'s JSON: ``out`` (:func:`~service.api.feed.live_dict`) with ``risk``'s keys after it.

    Everything but ``age_s`` is the same for every request between two store
    versions: the body is encoded once per ``row`` and ``risk`` (the cached
    objects themselves, compared by identity, and held so that they are not
    reused) and each request writes only its own ``age_s`` into it. The bytes
    are those ``json.dumps`` gives the whole object.
    """
    found = kept.get(area)
    if found is None or found[0] is not row or found[1] is not risk:
        whole = json.dumps({**out, "age_s": _AGE_MARK, **risk}, separators=(",", ":")).encode()
        parts = whole.split(json.dumps(_AGE_MARK).encode())
        found = kept[area] = (row, risk, *parts) if len(parts) == 2 else (row, risk)
    if len(found) != 4:  # the mark is also in a value: encode the whole object
        return json.dumps({**out, **risk}, separators=(",", ":")).encode()
    return found[2] + json.dumps(out["age_s"]).encode() + found[3]




@router.get(
    "/areas/{area}/minutes",
    response_model=MinutesPage,
    summary="Per-minute series",
    description="Stored minutes in [start, end), in time order, one page at a time: pass `next_cursor` back as "
    "`cursor` for the next page (null on the last). `?format=csv` streams the whole range as CSV "
    "(minute,deci,ln_deci,n_ships,n_moving,n_no_length,n_no_interval) instead; with `limit` it is one page of "
    "at most `limit` rows, and when more follow the response has a `Link: <URL of the next page>; rel=\"next\"` "
    "header (RFC 8288; the URL is this one with `cursor` set, `access_token` left out). `?context=true` adds each "
    "minute's context (as /live's; JSON only, it costs a read of the baseline_days before the page).",
    tags=["minutes"],
    responses={200: {"content": {"text/csv": {}}, "description": "JSON page, or CSV with ?format=csv"}},
)
async def list_minutes(
    ctx: Ctx,
    request: Request,
    area: str = AREA_PATH,
    start: str | None = START_Q,
    end: str | None = END_Q,
    limit: int | None = Query(None, description="page size: 1..api.max_page_size (default api.default_page_size)"),
    cursor: str | None = Query(None, description="next_cursor of the previous page (opaque)"),
    format: Literal["json", "csv"] = Query("json", description="json (paged) or csv (streamed)"),
    context: bool = Query(False, description="add each minute's context (percentile, level, baseline_minutes, "
                          "trend_15m); JSON only"),
):
    ctx.area(area)
    t0, t1 = parse_time("start", start), parse_time("end", end)
    check_order("start", t0, "end", t1)
    after = decode_cursor(cursor)
    api = ctx.settings.api
    check_range("start", t0, "end", t1, api.max_range_days)
    if limit is not None and not 1 <= limit <= api.max_page_size:
        raise invalid_parameter("limit", f"{limit} is out of range; give 1..{api.max_page_size} (api.max_page_size)")
    if format == "csv":
        if context:
            raise invalid_parameter("context", "context=true is for JSON pages; leave it out with format=csv")
        if t0 is None or t1 is None:  # an open CSV range is the stored span: bounded like any other
            lo, hi = await ctx.stored_span(area)
            check_range("start", t0 or (utc(lo) if lo else None), "end",
                        t1 or (utc(hi) + MINUTE if hi else None), api.max_range_days, stored=True)
        headers = {"Content-Disposition": f'attachment; filename="{area}-minutes.csv"'}
        every = api.max_page_size
        if limit is None and (t0 is None or t1 is None or t1 - t0 > CSV_BODY_RANGE):  # streamed
            rows = ctx.reader.iter_minutes(area, start=t0, end=t1, after=after, chunk=every)
            return StreamingResponse(_csv(rows, every=every), media_type=CSV_TYPE, headers=headers)

        def body() -> tuple[bytes, str | None]:
            """The CSV text of the range (or of one page of ``limit`` rows) and the next page's cursor."""
            if limit is None:
                rows = ctx.reader.iter_minutes(area, start=t0, end=t1, after=after, chunk=every)
                return "".join(_csv(rows, every=every)).encode(), None
            page_rows = ctx.reader.minutes_page(area, start=t0, end=t1, after=after, limit=limit + 1)
            more = len(page_rows) > limit
            page_rows = page_rows[:limit]
            return ("".join(_csv(iter(page_rows), every=every)).encode(),
                    encode_cursor(page_rows[-1][0]) if more else None)

        # a day of minutes (or one page) is built at once and kept: while the range is settled, across writes
        text, next_cursor = await ctx.settled_or_cached(("minutes csv", area, t0, t1, after, limit), area, t1, body)
        if next_cursor is not None:
            headers["Link"] = next_link(request, next_cursor)
        return Response(text, media_type=CSV_TYPE, headers=headers)
    size = limit or api.default_page_size

    def page() -> bytes:
        rows = ctx.reader.minutes_page(area, start=t0, end=t1, after=after, limit=size + 1)
        more = len(rows) > size
        rows = rows[:size]
        items = [
            {"minute": utc(m).isoformat(), "deci": d, "ln_deci": ln, "n_ships": ns, "n_moving": nm,
             "n_no_length": nl, "n_no_interval": ni}
            for m, d, ln, ns, nm, nl, ni in rows
        ]
        if context:
            for item, ctx_item in zip(items, ctx.risk.context_page(area, rows), strict=True):
                item["context"] = ctx_item
        body = {"area": area, "items": items, "next_cursor": encode_cursor(rows[-1][0]) if more else None}
        return json.dumps(body, separators=(",", ":")).encode()

    return JSONBytes(await ctx.settled_or_cached(("minutes", area, t0, t1, after, size, context), area, t1, page))


def _snapshot_body(ctx: Ctx, area: str, at: datetime, *, complete_only: bool = False) -> bytes:
    """The encoded ``SnapshotOut`` of a stored minute; empty when it is not stored, or (``complete_only``)
    when not every ship of it is (``store.write_ships`` off, or its Parquet half not yet written)."""
    row = ctx.reader.minute(area, at)
    if row is None:
        return b""
    ship_rows = ctx.reader.minute_ships(area, at)
    if complete_only and len(ship_rows) != int(row["n_ships"]):
        return b""
    explained = explain_rows(ship_rows, int(row["n_ships"]), earth_radius_m=ctx.risk.earth_radius_m)
    ex = explained["ships"]
    features = []
    for i, raw in enumerate(ship_rows):
        s = _ship(raw)
        props = {k: v for k, v in s.items() if k not in ("lon", "lat")}
        props.update(ex.ship_properties(i))
        features.append(ShipFeature(geometry={"type": "Point", "coordinates": [s["lon"], s["lat"]]}, properties=props))
    live_row = live_dict(area, row)
    return encode(SnapshotOut(
        area=area,
        minute=live_row["minute"],
        deci=live_row["deci"],
        ln_deci=live_row["ln_deci"],
        n_ships=live_row["n_ships"],
        n_moving=live_row["n_moving"],
        n_no_length=live_row["n_no_length"],
        n_no_interval=live_row["n_no_interval"],
        coord_mode=live_row["coord_mode"],
        ships=ShipCollection(features=features),
        top=explained["top"],
        explanation=explained["explanation"],
    ))


def next_link(request: Request, cursor: str) -> str:
    """An RFC 8288 ``Link`` header value: this request's URL with ``cursor`` set, ``rel="next"``.

    ``access_token`` is left out of it (a header is logged more readily than a
    query): a client that sends its key in the query adds it again.
    """
    url = request.url.remove_query_params("access_token").include_query_params(cursor=cursor)
    return f'<{url}>; rel="next"'


def _csv(rows: Iterator[tuple], *, every: int) -> Iterator[str]:
    """CSV text in pieces of ``every`` rows: one piece per page the store is read in.

    Starlette runs each step of a sync iterator in a worker thread; under load
    every step waits for a thread and for the event loop, so fewer, larger
    pieces answer sooner (one piece for a day of minutes).
    """
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(SERIES_COLUMNS)
    n = 0
    for m, d, ln, ns, nm, nl, ni in rows:
        writer.writerow((utc(m).isoformat(), repr(float(d)), repr(float(ln)), ns, nm, nl, ni))
        n += 1
        if n % every == 0:
            yield buf.getvalue()
            buf.seek(0)
            buf.truncate()
    yield buf.getvalue()


@router.get(
    "/areas/{area}/minutes/{minute}",
    response_model=SnapshotOut,
    summary="One minute in full",
    description="One stored minute with its ships as a GeoJSON FeatureCollection of points (position, sog, "
    "length, interval, d_min, radius, k, entropy h, deci; share of the minute's DECI, neighbours inside its "
    "search radius, nearest_m): the thesis's Figure 21, with the up-to-5 ships of largest share (top) and one "
    "sentence on them (explanation). `minute` is the minute's start in ISO 8601 (no offset = UTC; URL-encode "
    "'+' as %2B). A large body (the neighbour lists grow as the square of the ships) is sent gzip-compressed "
    "(Content-Encoding: gzip) to a client whose Accept-Encoding takes gzip.",
    tags=["minutes"],
)
async def snapshot(
    ctx: Ctx,
    request: Request,
    area: str = AREA_PATH,
    minute: str = Path(description="the minute's start, ISO 8601, e.g. 2026-03-01T12:00:00Z", examples=["2026-03-01T12:00:00Z"]),
) -> JSONBytes:
    ctx.area(area)
    at = parse_minute("minute", minute)

    def fingerprint() -> bytes:
        row = ctx.reader.minute(area, at)
        return b"" if row is None else _row_key(area, row)  # b"" is cached too: the next write may store it

    # Every client of the live dashboard asks for the newest minute. A stored minute rarely changes, so its
    # body is kept by its stored row (one index look-up per store version), across writes of other minutes;
    # a minute whose ships are not all stored is built once per store version. The newest minute's body is
    # built by /live (_newest_and_risk). Each body is gzip-compressed once, kept with it (service.api.encoding).
    found = await ctx.cache.get(("snapshot-row", area, at), fingerprint, stale_ok=True)
    variants: Variants = (b"", b"")
    if found:
        variants = await ctx.snapshots.get(
            ("snapshot", area, at, found), lambda: with_gzip(_snapshot_body(ctx, area, at, complete_only=True)))
        if not variants[0]:
            variants = await ctx.cache.get(("snapshot", area, at), lambda: with_gzip(_snapshot_body(ctx, area, at)),
                                           stale_ok=True)
    if not variants[0]:
        raise NotFound(f"area {area!r} has no stored minute {at.isoformat()}", details={"area": area,
                                                                                     "minute": at.isoformat()})
    return variant_response(variants, request.headers.get("accept-encoding"))
