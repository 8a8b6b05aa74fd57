"""``GET /api/v1/overview``: every configured area at once, the most worrying first."""

from __future__ import annotations

import json
from typing import Any

from service.api.context import Ctx
from service.api.feed import live_dict
from service.api.routes import api_router
from service.api.schemas import JSONBytes, OverviewOut

router = api_router()

LEVEL_ORDER = {"high": 0, "elevated": 1, "normal": 2, "unknown": 3}
"""Sort rank of a level in the overview (an area with no data yet comes last)."""


def overview_order(item: dict[str, Any]) -> tuple[int, float, str]:
    """Level (high, elevated, normal, unknown, no data), then percentile highest first, then name."""
    context = item.get("context")
    if context is None:
        return (len(LEVEL_ORDER), 0.0, item["area"])
    pct = context.get("percentile")
    return (LEVEL_ORDER[context["level"]], -(pct if pct is not None else -1.0), item["area"])


@router.get(
    "/overview",
    response_model=OverviewOut,
    summary="Every area at once",
    description="One item per configured area: its newest stored minute (minute, ln_deci, n_ships, n_moving, "
    "age_s), that minute's context and the count of its open alerts; ordered by level (high, elevated, normal, "
    "unknown) then percentile, highest first. Areas with no stored minute yet come last, with nulls.",
    tags=["areas"],
)
async def overview(ctx: Ctx) -> JSONBytes:
    names = [a.name for a in ctx.settings.areas]

    def latest() -> tuple[dict[str, Any], dict[tuple[str, str], int]]:
        rows = {name: ctx.reader.latest_minute(name) for name in names}
        return rows, ctx.reader.open_alert_counts()

    # one read of every area's newest minute per store version (while it is read, the other requests answer
    # with the version before's); the contexts are memoised per minute
    rows, open_counts = await ctx.cache.get(("overview",), latest, stale_ok=True)

    def contexts() -> dict[str, dict[str, Any]]:
        return {
            name: ctx.risk.context(name, row["minute"], float(row["ln_deci"])).as_dict()
            for name, row in rows.items()
            if row
        }

    cached = {name: ctx.risk.context_cached(name, row["minute"], float(row["ln_deci"]))
              for name, row in rows.items() if row}
    if all(c is not None for c in cached.values()):
        found = {name: c.as_dict() for name, c in cached.items() if c is not None}
    else:
        key = ("overview-contexts", *((name, row["minute"], float(row["ln_deci"])) for name, row in rows.items() if row))
        found = await ctx.cache.get(key, contexts)
    items = []
    for name in names:
        row = rows.get(name)
        n_open = sum(n for (area, _), n in open_counts.items() if area == name)
        if not row:
            items.append({"area": name, "minute": None, "ln_deci": None, "n_ships": None, "n_moving": None,
                          "age_s": None, "context": None, "open_alerts": n_open})
            continue
        live = live_dict(name, row)
        items.append({"area": name, "minute": live["minute"], "ln_deci": live["ln_deci"], "n_ships": live["n_ships"],
                      "n_moving": live["n_moving"], "age_s": live["age_s"], "context": found[name],
                      "open_alerts": n_open})
    items.sort(key=overview_order)
    return JSONBytes(json.dumps({"items": items}, separators=(",", ":")).encode())
