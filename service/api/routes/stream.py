"""The live feed over HTTP: ``/areas/{area}/stream`` (Server-Sent Events) and ``/areas/{area}/ws``.

SSE: one event per closed minute, ``id: <minute ISO>``, ``event: minute``,
``data: <the /live JSON>`` (its minute fields: the context, top ships and
explanation are /live's, fetched when an event arrives); an ``event: alert`` (``data``: the alert as of the
change, with ``type`` ``alert.opened`` | ``alert.peak`` | ``alert.closed``) on
every open, new peak and close of an alert of the area, in the order of the
changes; keep-alive comments (``: keep-alive``) between minutes. A client
reconnecting with ``Last-Event-ID`` (or giving ``?after=``) first gets every
stored minute after that one, and the alert events of those minutes.
WebSocket: the same JSON objects as text messages (an alert's with ``"event":
"alert"``), resuming with ``?after=``.
"""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from contextlib import aclosing
from datetime import datetime

import anyio
from fastapi import Header, Query, WebSocket, WebSocketDisconnect
from fastapi.responses import StreamingResponse

from ingest.errors import DeciError
from service.api.context import AREA_PATH, Ctx
from service.api.errors import error_bytes
from service.api.feed import ALERT_EVENT, alert_payload, live_dict, sse_alert_event, sse_event
from service.api.params import parse_time
from service.api.routes import api_router, check_query

router = api_router()

def ws_close_code(status: int) -> int:
    """The WebSocket close code of a refusal with HTTP ``status``: ``4000 + status`` (4404, 4422)."""
    return 4000 + status


AFTER_Q = Query(None, description="resume after this minute (ISO 8601): every stored minute after it comes first")


@router.get(
    "/areas/{area}/stream",
    summary="Live feed (Server-Sent Events)",
    description="One `minute` event per closed minute, id = the minute (ISO 8601), data = the /live JSON "
    "without context, top and explanation (GET /live on an event for those). "
    "Reconnect with Last-Event-ID (or ?after=) to get the minutes missed; without either, the newest stored "
    "minute comes first. An `alert` event (no id; data = the alert as of the change with its type "
    "alert.opened | alert.peak | alert.closed, as /api/v1/alerts/{id} and the webhooks give it) on every open, "
    "new peak and close of an alert of the area, right after the minute that caused it. "
    "Browsers' EventSource cannot send headers: use ?access_token= when keys are set. "
    "The WebSocket twin is /api/v1/areas/{area}/ws (?after= to resume; one text message of the /live JSON "
    "per minute, and the alert JSON with \"event\": \"alert\" per alert change); it refuses an unknown area "
    "or a bad parameter with one message of the error shape and close code 4000 + status (4404, 4422).",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}, "description": "an endless event stream"}},
    tags=["feed"],
)
async def stream(
    ctx: Ctx,
    area: str = AREA_PATH,
    after: str | None = AFTER_Q,
    last_event_id: str | None = Header(None, alias="Last-Event-ID", description="the id of the last event seen"),
) -> StreamingResponse:
    ctx.area(area)
    resume: datetime | None = (
        parse_time("Last-Event-ID", last_event_id) if last_event_id else parse_time("after", after)
    )
    hub = ctx.hub

    async def events() -> AsyncIterator[str]:
        yield f"retry: {int(max(1.0, ctx.settings.api.stream_poll_s) * 1000)}\n\n"
        async with aclosing(hub.follow(area, resume)) as rows:
            async for row in rows:
                if row is None:
                    yield ": keep-alive\n\n"
                elif row.get("event") == ALERT_EVENT:
                    yield sse_alert_event(row)
                else:
                    yield sse_event(area, row)

    return StreamingResponse(
        events(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


@router.websocket("/areas/{area}/ws", name="live feed (WebSocket)")
async def websocket_feed(
    ctx: Ctx,
    websocket: WebSocket,
    area: str,
    after: str | None = None,
) -> None:
    """The SSE feed's twin: one text message (the /live JSON) per closed minute; ``?after=ISO`` resumes.

    A refused connection (unknown area, bad or unknown parameter) is accepted,
    gets one text message with the error shape, and is closed with code
    ``4000 + status`` (4404 unknown area, 4422 bad parameter) and the message
    as the reason: a browser sees why, where an HTTP 403 would read as an
    authentication failure.
    """
    try:
        check_query(websocket)
        ctx.area(area)
        resume = parse_time("after", after)
    except DeciError as exc:
        await websocket.accept()
        await websocket.send_text(error_bytes(exc.status, exc.code, exc.message, exc.details).decode())
        await websocket.close(code=ws_close_code(exc.status), reason=exc.message.encode()[:120].decode(errors="ignore"))
        return
    await websocket.accept()
    hub = ctx.hub
    async with anyio.create_task_group() as tg:

        async def watch_disconnect() -> None:
            try:
                while True:
                    message = await websocket.receive()
                    if message["type"] == "websocket.disconnect":
                        break
            finally:
                tg.cancel_scope.cancel()

        tg.start_soon(watch_disconnect)
        try:
            async with aclosing(hub.follow(area, resume)) as rows:
                async for row in rows:
                    if row is None:
                        continue
                    if row.get("event") == ALERT_EVENT:
                        await websocket.send_text(json.dumps({**alert_payload(row), "event": ALERT_EVENT}))
                    else:
                        await websocket.send_text(json.dumps(live_dict(area, row)))
        except (WebSocketDisconnect, RuntimeError):
            pass
        tg.cancel_scope.cancel()
    if websocket.client_state.name == "CONNECTED":
        try:
            await websocket.close(code=1001)
        except RuntimeError:
            pass
